"""``MODEL_CARD.md`` of an export folder, generated from ``models.json`` by ``colibri-train export``,
or by ``colibri-train card`` (new supplied content, the model files and their hashes unchanged).

The card says what each model is, how it was made (data, training, commit) and how well it does:
the commands and accuracy tables are supplied (``--card-extra FILE`` of either command):

* a Markdown file (``.md``): included as it is;
* a JSON file (``.json``) with any of ``data_command`` and ``train_command`` (a string or a list of
  strings: shell lines), ``tables`` (``{title: [row, ...]}`` with rows as ``{column: value}``, or
  ``{title: "markdown"}``) and ``notes`` (Markdown).

The supplied content is stored in ``models.json`` (``card_extra``) so that a later export of one
model regenerates the card with it; ``colibri-train card DIR --card-extra FILE`` replaces it
(:func:`colibri_train.export.update_card`). The card ends with the sha256 of every file, ``models.json``
included (the card is written last and is not itself hashed: edits to it do not block loading).
"""

from __future__ import annotations

import json
from pathlib import Path

from colibri_infer.model_files import MODEL_CARD, MODELS_JSON, sha256_file

EXTRA_KEYS = ("data_command", "train_command", "tables", "notes")


class ModelCardError(ValueError):
    """A ``--card-extra`` file that cannot be used (one line)."""


def load_card_extra(path: str | Path) -> dict:
    """``{"source", "format": "md" | "json", "content"}`` from a ``--card-extra`` file, checked."""
    path = Path(path)
    if not path.is_file():
        raise ModelCardError(f"--card-extra {path}: file not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ModelCardError(f"--card-extra {path}: not readable text ({type(exc).__name__})") from None
    suffix = path.suffix.lower()
    if suffix in (".md", ".markdown"):
        return {"source": path.name, "format": "md", "content": text}
    if suffix != ".json":
        raise ModelCardError(f"--card-extra {path}: expected a .md or .json file")
    try:
        content = json.loads(text)
    except ValueError as exc:
        raise ModelCardError(f"--card-extra {path}: not valid JSON ({exc})") from None
    if not isinstance(content, dict):
        raise ModelCardError(f"--card-extra {path}: expected a JSON object with {', '.join(EXTRA_KEYS)}")
    for key, value in content.items():
        if key not in EXTRA_KEYS:
            raise ModelCardError(f"--card-extra {path}: unknown key '{key}' (expected {', '.join(EXTRA_KEYS)})")
        if key in ("data_command", "train_command") and not (
                isinstance(value, str) or (isinstance(value, list) and all(isinstance(v, str) for v in value))):
            raise ModelCardError(f"--card-extra {path}: '{key}' must be a string or a list of strings")
        if key == "tables" and not _tables_ok(value):
            raise ModelCardError(f"--card-extra {path}: 'tables' must map titles to a list of row objects "
                                 "or to a markdown string")
        if key == "notes" and not isinstance(value, str):
            raise ModelCardError(f"--card-extra {path}: 'notes' must be a string")
    return {"source": path.name, "format": "json", "content": content}


def _tables_ok(value) -> bool:
    if not isinstance(value, dict):
        return False
    return all(isinstance(t, str) or (isinstance(t, list) and all(isinstance(r, dict) for r in t))
               for t in value.values())


def _md_table(rows: list[dict]) -> str:
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]

    def cell(v) -> str:
        if isinstance(v, float):
            v = f"{v:.4g}"
        return str("" if v is None else v).replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines)


def _commands(title: str, value) -> list[str]:
    lines = value if isinstance(value, list) else [value]
    return [f"**{title}**", "", "```sh", *lines, "```", ""]


def render_extra(extra: dict | None) -> list[str]:
    """The supplied section (commands, accuracy tables, notes) as Markdown lines."""
    if not extra:
        return ["_No commands or accuracy tables were supplied (`--card-extra FILE`)._", ""]
    if extra.get("format") == "md":
        return [str(extra.get("content", "")).rstrip(), ""]
    c = extra.get("content") or {}
    out: list[str] = []
    if "data_command" in c:
        out += _commands("Data", c["data_command"])
    if "train_command" in c:
        out += _commands("Training", c["train_command"])
    for title, table in (c.get("tables") or {}).items():
        out += [f"### {title}", "", table.rstrip() if isinstance(table, str) else _md_table(table), ""]
    if c.get("notes"):
        out += [c["notes"].rstrip(), ""]
    return out


def _mb(n: int | None) -> str:
    return "-" if n is None else f"{n / 1e6:.1f} MB"


def _weights(sec: dict) -> str:
    w = sec.get("weights") or {}
    return {"fp16": "fp16 storage, fp32 compute", "int8": "int8 (static QDQ), stem + head fp32"}.get(w.get("dtype"),
                                                                                                    "fp32")


def _int8_lines(sec: dict) -> list[str]:
    """An int8 runtime file (``colibri-train quantize``): what it was made from and measured on."""
    w = sec.get("weights") or {}
    m, cal, src = w.get("int8_vs_reference") or {}, w.get("calibration") or {}, sec.get("quantized_from") or {}
    git = sec.get("git") or {}
    out = [f"## Axis regressor, int8 runtime file (`{sec.get('file')}`)", "",
           f"- Made by `colibri-train quantize` on {sec.get('created', '?')} (commit `{git.get('commit', 'unknown')}`"
           + (", uncommitted changes" if git.get("dirty") else "") + f") from `{src.get('file')}` "
           f"(sha256 `{src.get('sha256')}`): {w.get('scheme', 'int8')}; kept fp32: "
           + ", ".join(f"`{n}`" for n in w.get("fp32_nodes") or []),
           f"- Calibrated on {cal.get('frames')} crops of {', '.join(cal.get('data') or [])}; the runtime loads it "
           "instead of the reference (`perception.learned.pose_precision: auto`; `fp`: the reference)"]
    if m:
        out.append(f"- int8 vs the reference on {m.get('frames')} held-out crops of {', '.join(m.get('data') or [])}: "
                   f"axis difference median {m.get('axis_deg_diff_median', 0):.3f} deg, max "
                   f"{m.get('axis_deg_diff_max', 0):.3f} deg (refused above {m.get('tolerance_deg')} deg); error "
                   f"against the labels (median) {m.get('reference_median_error_deg', float('nan')):.2f} deg "
                   f"(reference) vs {m.get('int8_median_error_deg', float('nan')):.2f} deg (int8)")
    return out + [""]


def _model_lines(key: str, sec: dict) -> list[str]:
    if sec.get("quantized_from"):
        return _int8_lines(sec)
    title = {"tep": "TEP detector", "pose": "Axis regressor"}.get(key, key)
    tr = sec.get("training") or {}
    git = sec.get("git") or {}
    out = [f"## {title} (`{sec.get('file')}`)", ""]
    if key == "tep":
        m = sec.get("model") or {}
        c2f = sec.get("coarse_to_fine") or {}
        size = (sec.get("input_size_policy") or {}).get("expected_image_size")
        out.append(f"- Network: U-Net, encoder {m.get('encoder', '?')}; input whole RGB frames"
                   + (f" of {size[0]}x{size[1]}" if size else "") + " (float32 in [0, 1], NCHW); output a sigmoid "
                   "heatmap; coarse-to-fine " + (f"on (coarse scale {c2f.get('coarse_scale')}, full-resolution "
                                                 f"window {c2f.get('crop_size')})" if c2f.get("enabled") else "off"))
    else:
        crop = sec.get("crop") or {}
        out.append(f"- Network: ResNet34 + MLP head -> 6D rotation; input {crop.get('input_size')} px crops of "
                   f"{crop.get('size_px')} px around the TEP (reference width {crop.get('reference_width')}); "
                   f"{'allocentric' if sec.get('allocentric') else 'camera-frame'} target")
    out.append(f"- Weights: {_weights(sec)}; step {sec.get('step')}; exported {sec.get('exported', '?')} from commit "
               f"`{git.get('commit', 'unknown')}`" + (" (uncommitted changes)" if git.get("dirty") else ""))
    out.append(f"- Source checkpoint: `{sec.get('source_checkpoint')}` "
               f"(sha256 `{sec.get('source_checkpoint_sha256')}`)")
    run = tr.get("run") or {}
    if run:
        keys = ("steps", "epochs", "batch", "lr", "lr_schedule", "warmup_steps", "seed", "amp", "init")
        out.append("- Training options: " + ", ".join(f"{k} {run[k]}" for k in keys if run.get(k) is not None))
    out.append("")
    sets = tr.get("datasets") or []
    if sets:
        out += [_md_table([{"dataset": d.get("path"), "role": d.get("role"), "generator": d.get("generator"),
                            "seed": d.get("seed"), "frames": d.get("frame_count"),
                            "size": "x".join(map(str, d["image_size"])) if d.get("image_size") else None}
                           for d in sets]), ""]
    cmp_ = (sec.get("weights") or {}).get("fp16_vs_fp32")
    if cmp_:
        if key == "tep":
            out.append(f"- fp16 vs fp32 on {cmp_.get('frames')} frames of {', '.join(cmp_.get('data') or [])}: "
                       f"max |heatmap difference| {cmp_.get('max_abs_heatmap_diff')}, TEP difference max "
                       f"{cmp_.get('tep_px_diff_max'):.4f} px (median {cmp_.get('tep_px_diff_median'):.4f} px), "
                       f"{cmp_.get('found_flips')} found/missed flips")
        else:
            out.append(f"- fp16 vs fp32 on {cmp_.get('frames')} frames of {', '.join(cmp_.get('data') or [])}: "
                       f"axis difference max {cmp_.get('axis_deg_diff_max'):.4f} deg (median "
                       f"{cmp_.get('axis_deg_diff_median'):.4f} deg), confidence difference max "
                       f"{cmp_.get('confidence_diff_max'):.4f}")
        out.append("")
    return out


def render_model_card(meta: dict, file_sha256: dict[str, str]) -> str:
    """The card's Markdown for ``meta`` (a ``models.json``) and the hashes of the folder's files."""
    git = meta.get("git") or {}
    sections = {k: v for k, v in meta.items() if isinstance(v, dict) and isinstance(v.get("file"), str)}
    files = meta.get("files") or {}
    by = meta.get("written_by") or "colibri-train export"   # (folders written before it was recorded: export)
    lines = ["# ColibriDoc perception models: model card", "",
             f"Generated by `{by}` on {meta.get('created', '?')} from commit "
             f"`{git.get('commit', 'unknown')}`" + (" (with uncommitted changes)" if git.get("dirty") else "") + "."
             + ("" if by == "colibri-train export" else " The model files were not re-exported: each model's "
                "export date and commit are in its section below.")
             + " The runtimes load a model file only when its sha256 is the one `models.json` records.", "",
             "## Files", "",
             "| file | model | weights | size | sha256 |", "|---|---|---|---|---|"]
    for key, sec in sections.items():
        name = sec["file"]
        lines.append(f"| {name} | {key} | {_weights(sec)} | {_mb((files.get(name) or {}).get('size_bytes'))} | "
                     f"`{file_sha256.get(name, sec.get('sha256'))}` |")
    for name in sorted(set(file_sha256) - {s['file'] for s in sections.values()}):
        what = "description + hashes" if name == MODELS_JSON else ""
        lines.append(f"| {name} | {what} | | | `{file_sha256[name]}` |")
    lines += ["", f"Model files together: {_mb(meta.get('total_size_bytes'))}.", ""]
    for key, sec in sections.items():
        lines += _model_lines(key, sec)
    lines += ["## Commands and accuracy (supplied with `--card-extra`)", "", *render_extra(meta.get("card_extra")),
              "## Use", "",
              "- Found without a path by `colibri-dock sim --perception render`, `colibri-dock run`, "
              "`colibri-train eval tep|pose|pipeline` (`$COLIBRIDOC_MODELS` points elsewhere).",
              "- Fine-tune from these weights: `colibri-train tep --init shipped ...`, `colibri-train pose --init "
              "shipped ...` (weights read back from the ONNX files; fp16-stored ones come back rounded to fp16).",
              "- Check the files: `colibri-train verify-models` (every sha256 against `models.json`).", ""]
    return "\n".join(lines)


def write_model_card(export_dir: str | Path, meta: dict) -> Path:
    """Write ``export_dir/MODEL_CARD.md`` (after ``models.json``: the card holds its hash too)."""
    from colibri_core.dataset import atomic_write_bytes

    d = Path(export_dir)
    hashes = {p.name: sha256_file(p) for p in sorted(d.iterdir()) if p.is_file() and p.name != MODEL_CARD}
    path = d / MODEL_CARD
    atomic_write_bytes(path, render_model_card(meta, hashes).encode("utf-8"))
    return path
