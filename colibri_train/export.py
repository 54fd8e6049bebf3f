"""``colibri-train export``: ONNX models + ``models.json`` + ``MODEL_CARD.md`` for the runtime.

``models.json`` (format ``colibridoc-models``, version 2; read by :mod:`colibri_infer.model_files`):

* top level: ``created`` (UTC), ``written_by`` (``colibri-train export``, or ``colibri-train card``
  when :func:`update_card` rewrote the card's content only), ``git`` (``commit``, ``dirty``) of the
  writing checkout, ``files`` (``{name: {"sha256", "size_bytes"}}``, what the loaders check),
  ``total_size_bytes``, ``card_extra`` (:mod:`colibri_train.model_card`);
* ``tep``: everything :class:`colibri_infer.tep_detector.TepDetector` needs: the ONNX file, the input
  (NCHW float32 RGB in [0, 1]), where normalisation happens (inside the model), the input size
  policy (edge-pad to a multiple of 32, crop the output back; the expected camera size), the output
  (sigmoid heatmap), the decoder settings and the coarse-to-fine parameters;
* ``pose``: the same for :class:`colibri_infer.axis_regressor.AxisRegressor` (see ``pose_export``);
* in both: ``weights`` (``fp32``, or ``fp16`` storage with fp32 compute and its measured difference
  to fp32), ``source_checkpoint`` + ``source_checkpoint_sha256``, ``step``, ``exported``, ``git``, and
  ``training``: the checkpoint's config, the run's training options (``config.yaml`` beside the
  checkpoint) and the datasets the config names (a summary of each ``dataset.json``).

:func:`export_models` is the command: it writes everything into a temp folder beside ``--out`` and
then puts that folder in place of ``--out`` (renames), so a failure at any point leaves an
existing ``--out`` as it was. Sections of an existing export that are not re-exported are kept
with their files (checked against their hashes first); other files there are carried over.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from colibri_core.dataset import atomic_write_bytes, atomic_write_json
from colibri_infer.model_files import (
    MODEL_CARD,
    MODELS_FORMAT,
    MODELS_JSON,
    MODELS_VERSION,
    ModelFilesError,
    expected_sha256,
    read_models_json,
    sha256_bytes,
    sha256_file,
    verify_file,
    verify_models_dir,
)
from colibri_infer.tep_detector import STRIDE

EXPORT_JSON = MODELS_JSON
TEP_ONNX = "tep.onnx"
SHIPPED_LIMIT_MB = 120.0      # both shipped models together (issue 13)
WEIGHTS_DTYPES = ("fp32", "fp16")


class ExportError(ValueError):
    """An export that cannot be written or is refused (one line)."""


@dataclass
class PrecisionTolerance:
    """How far fp16-stored weights may move the outputs on the check frames (else refused)."""

    tep_px: float = 0.25      # max decoded TEP difference [px]; a found/missed flip always refuses
    axis_deg: float = 0.25    # max axis difference [deg]


@dataclass
class ExportOptions:
    """What ``colibri-train export`` does (one object for :func:`export_models`)."""

    out: Path
    tep: Path | None = None
    pose: Path | None = None
    opset: int = 17
    coarse_to_fine: bool = False
    crop_size: tuple[int, int] = (256, 256)
    coarse_fallback: bool = False
    min_peak: float | None = None      # the detector's decoder threshold in models.json (None: the training's)
    weights_dtype: str = "fp32"
    check_data: list[Path] = field(default_factory=list)   # frames for the fp16-vs-fp32 measurement
    check_frames: int = 8
    tolerance: PrecisionTolerance = field(default_factory=PrecisionTolerance)
    card_extra: Path | None = None     # the lead's commands + accuracy tables (.md or .json) for the card
    max_total_mb: float | None = None  # None: SHIPPED_LIMIT_MB for the shipped folder, no limit elsewhere
    check: bool = True                 # ONNX Runtime vs torch on a random input


# ----------------------------------------------------------------------------- provenance


def git_state(root: Path | None = None) -> dict | None:
    """``{"commit", "dirty"}`` of the checkout this code runs from, or None (no git / not a checkout)."""
    from colibri_core.config import repo_root

    root = root or repo_root()
    if not (root / ".git").exists():
        return None
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=30, check=True).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": bool(status.strip())}


def dataset_summary(path: str, role: str) -> dict:
    """What a training dataset was: its ``dataset.json`` in short (generator, seed, size, config)."""
    import json

    out: dict = {"path": str(path), "role": role}
    meta_path = Path(path) / "dataset.json"
    try:
        raw = meta_path.read_bytes()
        meta = json.loads(raw)
    except (OSError, ValueError):
        return {**out, "found": False}
    cam = meta.get("camera") if isinstance(meta, dict) else None
    out.update({"found": True, "dataset_json_sha256": sha256_bytes(raw)})
    if isinstance(meta, dict):
        out.update({k: meta[k] for k in ("generator", "generator_version", "seed", "frame_count", "config")
                    if k in meta})
    if isinstance(cam, dict) and "width" in cam and "height" in cam:
        out["image_size"] = [cam["width"], cam["height"]]
    return out


def _data_dirs(cfg: dict) -> list[tuple[str, str]]:
    """``(path, role)`` of the datasets a task config names (TEP: data.train/val; pose: data/val)."""
    data = cfg.get("data")
    if isinstance(data, dict):
        train, val = data.get("train") or [], data.get("val") or []
    else:
        train, val = data or [], cfg.get("val") or []
    return [(str(p), "train") for p in train] + [(str(p), "val") for p in val]


def provenance(ckpt_path: Path, ckpt: dict) -> dict:
    """The section fields that say where a model came from (see the module docstring)."""
    from colibri_core.config import ConfigError, read_yaml

    run = None
    run_cfg = ckpt_path.parent / "config.yaml"
    if run_cfg.is_file():
        try:
            run = (read_yaml(run_cfg) or {}).get("train")
        except (ConfigError, AttributeError):
            run = None
    cfg = ckpt["config"]
    return {
        "source_checkpoint": str(ckpt_path),
        "source_checkpoint_sha256": sha256_file(ckpt_path),
        "step": int(ckpt.get("step", 0)),
        "exported": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "git": git_state(),
        "training": {"config": cfg, "run": run, "datasets": [dataset_summary(p, r) for p, r in _data_dirs(cfg)]},
    }


# ----------------------------------------------------------------------------- weights storage


def store_weights(proto, fp32: bytes, weights_dtype: str, section: dict, compare: Callable[[bytes], dict]) -> bytes:
    """The ONNX bytes to ship: ``fp32`` as is, or fp16-stored weights (``proto`` converted in place)
    after ``compare(fp16_bytes)`` measured them against fp32 (it raises when out of tolerance)."""
    from colibri_train.onnx_weights import store_fp16

    if weights_dtype not in WEIGHTS_DTYPES:
        raise ExportError(f"--weights-dtype {weights_dtype!r}: expected one of {', '.join(WEIGHTS_DTYPES)}")
    if weights_dtype == "fp32":
        section["weights"] = {"dtype": "fp32", "compute": "fp32"}
        return fp32
    stats = store_fp16(proto)
    fp16 = proto.SerializeToString()
    section["weights"] = {"dtype": "fp16", "compute": "fp32",
                          "storage": "fp16 initializers, each followed by a Cast to float (ONNX Runtime folds "
                                     "the casts at session start: fp32 weights in memory, fp32 speed)",
                          **stats, "fp16_vs_fp32": compare(fp16)}
    return fp16


def write_model(out_dir: Path, name: str, data: bytes, section: dict) -> None:
    """Write ``out_dir/name`` atomically; record its name, sha256 and size in ``section``."""
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(Path(out_dir) / name, data)
    section.update({"file": name, "sha256": sha256_bytes(data), "size_bytes": len(data)})


def onnx_session(data: bytes):
    import onnxruntime as ort

    return ort.InferenceSession(data, providers=["CPUExecutionProvider"])


def check_records(data: list[Path], require: str, n: int) -> list:
    """Up to ``n`` frames spread over ``data`` (the fp16 measurement frames)."""
    from colibri_train.data import collect_frames

    records = collect_frames(data, require=require)
    step = max(1, len(records) // max(1, n))
    return records[::step][:n]


# ----------------------------------------------------------------------------- the TEP model


def export_tep(ckpt_path: str | Path, out_dir: str | Path, opset: int = 17, coarse_to_fine: bool = False,
               crop_size: tuple[int, int] = (256, 256), check: bool = True, coarse_fallback: bool = False,
               weights_dtype: str = "fp32", check_records: list | None = None,
               tolerance: PrecisionTolerance | None = None, min_peak: float | None = None) -> dict:
    """Write ``out_dir/tep.onnx``; returns the ``tep`` section of ``models.json``. With ``check``,
    ONNX Runtime's output on a random input is compared with torch's (max abs diff recorded).
    ``weights_dtype="fp16"`` needs ``check_records`` (frames to measure fp16 against fp32 on);
    ``min_peak`` replaces the training config's decoder threshold (tuned on held-out frames)."""
    import torch

    from colibri_train.checkpoint import load_checkpoint, load_model_weights
    from colibri_train.onnx_weights import attach_state_dict, export_graph
    from colibri_train.tep.model import TepProbabilities, build_tep_model

    if weights_dtype == "fp16" and not check_records:
        raise ExportError("--weights-dtype fp16 needs --check-data DIR (frames to measure it against fp32 on)")
    ckpt_path = Path(ckpt_path).resolve()
    ckpt = load_checkpoint(ckpt_path, expected_task="tep")
    cfg = ckpt["config"]
    net = build_tep_model(cfg)
    load_model_weights(net, ckpt["model"], ckpt_path)
    wrapper = TepProbabilities(net).eval()
    axes = {"image": {0: "batch", 2: "height", 3: "width"}, "heatmap": {0: "batch", 2: "height", 3: "width"}}
    proto = export_graph(wrapper, torch.rand(1, 3, 64, 96), "image", "heatmap", axes, opset)
    attach_state_dict(proto, "net.", net.state_dict())
    fp32 = proto.SerializeToString()
    section = _tep_section(cfg, coarse_to_fine, crop_size, coarse_fallback, opset)
    if min_peak is not None:
        section["decoder"] = {**(section["decoder"] or {}), "min_peak": float(min_peak)}
    section["onnx_vs_torch_max_abs_diff"] = _check_tep_against_torch(wrapper, fp32, ckpt_path) if check else None
    section.update(provenance(ckpt_path, ckpt))
    data = store_weights(proto, fp32, weights_dtype, section,
                         lambda fp16: compare_tep_precision(section, fp32, fp16, check_records or [],
                                                            tolerance or PrecisionTolerance()))
    write_model(Path(out_dir), TEP_ONNX, data, section)
    return section


def _tep_section(cfg: dict, coarse_to_fine: bool, crop_size: tuple[int, int], coarse_fallback: bool,
                 opset: int) -> dict:
    from colibri_train.tep.model import IMAGENET_MEAN, IMAGENET_STD

    aug = cfg.get("augment") or {}
    return {
        "file": TEP_ONNX,
        "task": "tep",
        "model": cfg.get("model"),
        "input": {"name": "image", "layout": "NCHW", "dtype": "float32", "color": "RGB", "range": [0.0, 1.0],
                  "batch": "dynamic"},
        "normalization": {"inside_model": True, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                          "formula": "(x - mean) / std per channel, on x in [0, 1]"},
        "output": {"name": "heatmap", "layout": "N1HW", "activation": "sigmoid (inside the model)"},
        "input_size_policy": {"mode": "pad_to_multiple", "multiple": STRIDE, "pad": "edge (bottom, right)",
                              "crop_output_to_input": True, "expected_image_size": cfg.get("image_size")},
        "heatmap": cfg.get("target"),
        "decoder": cfg.get("decoder"),
        "coarse_to_fine": {"enabled": bool(coarse_to_fine), "coarse_scale": float(aug.get("coarse_scale", 0.25)),
                           "crop_size": [int(crop_size[0]), int(crop_size[1])], "fallback": bool(coarse_fallback)},
        "onnx_opset": opset,
    }


def _check_tep_against_torch(wrapper, fp32: bytes, ckpt_path: Path) -> float:
    import torch

    x = np.random.default_rng(0).random((1, 3, 96, 128), dtype=np.float32)
    y_onnx = onnx_session(fp32).run(None, {"image": x})[0]
    with torch.no_grad():
        y_torch = wrapper(torch.from_numpy(x)).numpy()
    diff = np.abs(y_onnx - y_torch)
    # an export bug (wrong op, normalisation, layout) moves probabilities by >> 0.01 over the map;
    # float32 kernel differences on a barely trained net and noise input reach ~2e-3 at single pixels
    if not (float(diff.max()) < 1e-2 and float(diff.mean()) < 1e-4):
        raise ExportError(f"{ckpt_path}: ONNX output differs from torch by {float(diff.max()):.3g} (max) / "
                          f"{float(diff.mean()):.3g} (mean); export refused")
    return float(diff.max())


def compare_tep_precision(section: dict, fp32: bytes, fp16: bytes, records: list,
                          tolerance: PrecisionTolerance) -> dict:
    """fp16-stored vs fp32 detector, both through ONNX Runtime and the runtime's own pre- and
    post-processing (the export's decoder and coarse-to-fine mode): max |heatmap difference| and
    decoded TEP difference on ``records``; refused (:class:`ExportError`) beyond ``tolerance``."""
    from colibri_infer.tep_detector import TepDetector, _OnnxBackend
    from colibri_train.data import read_rgb

    b32, b16 = _OnnxBackend(fp32, source="tep fp32"), _OnnxBackend(fp16, source="tep fp16")
    x = np.random.default_rng(1).random((1, 3, 96, 128), dtype=np.float32)
    d32 = TepDetector.from_section(section, b32, return_heatmap=True)
    d16 = TepDetector.from_section(section, b16, return_heatmap=True)
    hm_diff, px_diff, flips = [], [], 0
    for rec in records:
        img = read_rgb(rec)
        r32, r16 = d32(img), d16(img)
        hm_diff.append(float(np.abs(r32.heatmap - r16.heatmap).max()))
        if r32.found != r16.found:
            flips += 1
        elif r32.found:
            px_diff.append(float(np.linalg.norm(r32.tep_px - r16.tep_px)))
    measured = {"random_input_max_abs_heatmap_diff": float(np.abs(b32(x) - b16(x)).max()),
                "frames": len(records), "data": sorted({str(r.dataset.root) for r in records}),
                "max_abs_heatmap_diff": max(hm_diff, default=None),
                "tep_px_diff_max": max(px_diff, default=0.0), "tep_px_diff_median": float(np.median(px_diff))
                if px_diff else 0.0, "found_flips": flips, "tolerance_px": tolerance.tep_px}
    if flips or measured["tep_px_diff_max"] > tolerance.tep_px:
        raise ExportError(f"tep: fp16 weights change the result on {len(records)} check frames (TEP moves up to "
                          f"{measured['tep_px_diff_max']:.3f} px, tolerance {tolerance.tep_px} px; {flips} found/"
                          "missed flips); export refused: keep --weights-dtype fp32")
    return measured


# ----------------------------------------------------------------------------- models.json


def write_models_json(out_dir: str | Path, sections: dict[str, dict], merge: bool = True,
                      card_extra: dict | None = None, written_by: str = "colibri-train export") -> Path:
    """Write ``out_dir/models.json`` (atomically) with ``sections`` (merged into the existing ones
    with ``merge``), the ``files`` table hashed from the folder and the card's supplied content
    (:mod:`colibri_train.model_card`; kept from the existing file when None); ``written_by`` is
    the command that wrote it (the card's header says so); returns its path."""
    out_dir = Path(out_dir)
    path = out_dir / MODELS_JSON
    meta: dict = {}
    if merge and path.is_file():
        try:
            old = read_models_json(out_dir)
        except ModelFilesError:
            old = {}
        meta = {k: v for k, v in old.items() if isinstance(v, dict) and isinstance(v.get("file"), str)}
        card_extra = card_extra if card_extra is not None else old.get("card_extra")
    meta.update(sections)
    files = {}
    for key, sec in meta.items():
        f = out_dir / sec["file"]
        if not f.is_file():
            raise ExportError(f"{f}: the '{key}' model file is missing")
        files[sec["file"]] = {"sha256": sha256_file(f), "size_bytes": f.stat().st_size}
        if sec.get("sha256") not in (None, files[sec["file"]]["sha256"]):
            raise ExportError(f"{f}: does not match the sha256 its '{key}' section records (changed after export)")
        sec["sha256"], sec["size_bytes"] = files[sec["file"]]["sha256"], files[sec["file"]]["size_bytes"]
    doc = {"format": MODELS_FORMAT, "format_version": MODELS_VERSION,
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "written_by": written_by,
           "git": git_state(),
           "files": files, "total_size_bytes": sum(f["size_bytes"] for f in files.values()),
           "card_extra": card_extra, **meta}
    atomic_write_json(path, doc)
    return path


# ----------------------------------------------------------------------------- colibri-train card


def update_card(export_dir: str | Path, card_extra: str | Path) -> dict:
    """``colibri-train card``: replace the supplied part of ``export_dir``'s card (``--card-extra``)
    without re-exporting: the folder is checked first (every sha256), then ``models.json`` is
    rewritten with the new ``card_extra`` (every model section, file and hash kept) and after it
    ``MODEL_CARD.md``, each atomically: an interruption or failure leaves a loadable folder (at
    worst the new ``models.json`` beside the old card). Returns the written ``models.json``."""
    from colibri_train import model_card

    d = Path(export_dir)
    meta = read_models_json(d)                  # not an export folder: one line
    extra = model_card.load_card_extra(card_extra)
    hashes = verify_models_dir(d)               # a file missing or changed: refused, nothing written
    named = {v["file"] for v in meta.values() if isinstance(v, dict) and isinstance(v.get("file"), str)}
    if named != set(hashes):                    # write_models_json keeps the sections' files only
        raise ExportError(f"{d / MODELS_JSON}: lists files no model section names "
                          f"({', '.join(sorted(set(hashes) - named))}); re-export the folder")
    write_models_json(d, {}, merge=True, card_extra=extra, written_by="colibri-train card")
    meta = read_models_json(d)
    if {n: e["sha256"] for n, e in meta["files"].items()} != hashes:   # (write_models_json checks this too)
        raise ExportError(f"{d / MODELS_JSON}: the rewritten file table differs from the verified one")
    model_card.write_model_card(d, meta)
    return meta


# ----------------------------------------------------------------------------- the command


def export_models(opts: ExportOptions, say: Callable[[str], None] | None = None) -> dict:
    """Export ``opts.tep`` and / or ``opts.pose`` into ``opts.out`` atomically (module docstring);
    returns the written ``models.json`` as a dict."""
    say = say or (lambda _msg: None)
    if opts.tep is None and opts.pose is None:
        raise ExportError("nothing to export: pass --tep CKPT and/or --pose CKPT")
    if opts.weights_dtype not in WEIGHTS_DTYPES:
        raise ExportError(f"--weights-dtype {opts.weights_dtype!r}: expected one of {', '.join(WEIGHTS_DTYPES)}")
    from colibri_train.model_card import load_card_extra, write_model_card

    out = Path(opts.out)
    new = {k for k, v in (("tep", opts.tep), ("pose", opts.pose)) if v is not None}
    _clean_stale(out, say)
    old = _existing_export(out, new)
    fp16 = opts.weights_dtype == "fp16"
    if fp16 and not opts.check_data:
        raise ExportError("--weights-dtype fp16 needs --check-data DIR (frames to measure it against fp32 on)")
    extra = load_card_extra(opts.card_extra) if opts.card_extra else (old or {}).get("card_extra")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.export-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        sections = _export_sections(opts, tmp, fp16, say)
        kept = _carry_over(out, tmp, old, sections)
        write_models_json(tmp, {**kept, **sections}, merge=False, card_extra=extra)
        meta = read_models_json(tmp)
        _check_total_size(meta, out, opts.max_total_mb)
        write_model_card(tmp, meta)
        verify_models_dir(tmp)
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return meta


def _export_sections(opts: ExportOptions, tmp: Path, fp16: bool, say: Callable[[str], None]) -> dict:
    from colibri_train.pose.export import export_pose

    sections = {}
    if opts.tep is not None:
        recs = check_records(opts.check_data, "tep", opts.check_frames) if fp16 else None
        say(f"tep: exporting {opts.tep} ({opts.weights_dtype} weights)")
        sections["tep"] = export_tep(opts.tep, tmp, opset=opts.opset, coarse_to_fine=opts.coarse_to_fine,
                                     crop_size=opts.crop_size, check=opts.check, coarse_fallback=opts.coarse_fallback,
                                     weights_dtype=opts.weights_dtype, check_records=recs, tolerance=opts.tolerance,
                                     min_peak=opts.min_peak)
    if opts.pose is not None:
        recs = check_records(opts.check_data, "axis", opts.check_frames) if fp16 else None
        say(f"pose: exporting {opts.pose} ({opts.weights_dtype} weights)")
        sections["pose"] = export_pose(opts.pose, tmp, check=opts.check, weights_dtype=opts.weights_dtype,
                                       check_records=recs, tolerance=opts.tolerance, standalone_json=False)
    return sections


def _existing_export(out: Path, replacing: set[str]) -> dict | None:
    """The export already at ``out`` (None: nothing there); refuses to replace a folder that is
    not an export, or an unreadable one whose models would not all be replaced."""
    if out.is_symlink():
        raise ExportError(f"--out {out}: is a symbolic link; pass the folder it points to")
    if not out.exists():
        return None
    if not out.is_dir():
        raise ExportError(f"--out {out}: exists and is not a folder")
    if not (out / MODELS_JSON).is_file():
        if any(out.iterdir()):
            raise ExportError(f"--out {out}: not an export folder (no {MODELS_JSON}) and not empty; "
                              "refusing to replace it")
        return None
    try:
        return read_models_json(out)
    except ModelFilesError as exc:
        if replacing >= {"tep", "pose"}:
            return {}
        raise ExportError(f"{exc}; export both models (--tep and --pose) to replace it") from None


def _carry_over(out: Path, tmp: Path, old: dict | None, sections: dict) -> dict:
    """Copy what is kept from the old export into ``tmp``: the sections not re-exported (their files
    checked against their hashes; not the int8 pose file of a re-exported pose) and any other file;
    returns the kept sections."""
    from colibri_infer.axis_regressor import INT8_KEY

    if old is None:
        return {}
    # a re-exported pose model drops the int8 file made from the old one (colibri-train quantize)
    gone = set(sections) | ({INT8_KEY} if "pose" in sections else set())
    kept = {k: v for k, v in old.items() if isinstance(v, dict) and isinstance(v.get("file"), str)
            and k not in gone}
    replaced = {v["file"] for k, v in old.items() if isinstance(v, dict) and k in gone
                and isinstance(v.get("file"), str)}
    written = {p.name for p in tmp.iterdir()} | {MODELS_JSON, MODEL_CARD, "pose.json"}
    for src in out.iterdir():
        if src.name in written or src.name in replaced or src.name.startswith(f".{out.name}."):
            continue
        dst = tmp / src.name
        if src.is_dir() and not src.is_symlink():
            shutil.copytree(src, dst, symlinks=True)
        else:
            shutil.copy2(src, dst, follow_symlinks=False)
    for sec in kept.values():
        verify_file(tmp / sec["file"], expected_sha256(old, sec["file"], out / MODELS_JSON))
    return kept


def _check_total_size(meta: dict, out: Path, max_total_mb: float | None) -> None:
    from colibri_core.config import default_models_dir

    limit = max_total_mb
    if limit is None and out.resolve() == default_models_dir().resolve():
        limit = SHIPPED_LIMIT_MB
    total_mb = meta["total_size_bytes"] / 1e6
    if limit is not None and total_mb > limit:
        raise ExportError(f"{out}: the models total {total_mb:.1f} MB, over the {limit:g} MB limit"
                          + (" for the shipped models" if max_total_mb is None else "")
                          + "; export with --weights-dtype fp16")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


def _clean_stale(out: Path, say: Callable[[str], None]) -> None:
    """Remove what a killed export left beside ``out`` (its temp folder; the old folder, put back
    when the kill came between the two renames of :func:`_replace_dir`)."""
    for p in sorted(out.parent.glob(f".{out.name}.*-*")):
        kind, _, pid = p.name[len(out.name) + 2:].rpartition("-")
        if kind not in ("export", "replaced") or not pid.isdigit() or _pid_alive(int(pid)):
            continue
        if kind == "replaced" and not out.exists():
            os.rename(p, out)
            say(f"note: put back {out} (an export was killed while replacing it)")
        else:
            shutil.rmtree(p, ignore_errors=True)


def _replace_dir(tmp: Path, out: Path) -> None:
    """Put ``tmp`` in place of ``out`` (two renames; the old folder is restored if the second fails)."""
    if out.exists():
        old = out.parent / f".{out.name}.replaced-{os.getpid()}"
        shutil.rmtree(old, ignore_errors=True)
        os.rename(out, old)
        try:
            os.rename(tmp, out)
        except BaseException:
            os.rename(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.rename(tmp, out)
    try:
        fd = os.open(out.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
