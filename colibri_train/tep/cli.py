"""``colibri-train tep | import-coco | extract-frames | export | card | verify-models | eval tep``.

Heavy imports (torch, smp, onnx) happen inside the commands, so ``colibri-train --help`` is fast.
Every expected failure ends with one ``error: ...`` line on stderr: exit 2 for bad input, 1 for a
failure while running, 130 when interrupted (``colibri_core.cli_errors``).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from colibri_core.cli_errors import exc_line, interrupted, runtime_failure, usage_error


def _expected_errors() -> tuple[type[BaseException], ...]:
    from colibri_core.camera import CalibrationFileError
    from colibri_core.config import ConfigError
    from colibri_core.dataset import DatasetError
    from colibri_train.checkpoint import CheckpointError

    errs: list[type[BaseException]] = [ConfigError, DatasetError, CheckpointError, CalibrationFileError,
                                       FileNotFoundError, ValueError]
    try:
        from colibri_infer.tep_detector import DetectorError
        from colibri_train.engine import TrainError

        errs += [TrainError, DetectorError]
    except ImportError:
        pass
    return tuple(errs)


def _parse_size(text: str | None, flag: str) -> list[int] | None:
    if text is None:
        return None
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        usage_error(f"{flag} {text!r}: expected WxH, e.g. 320x320")
    if w < 8 or h < 8:
        usage_error(f"{flag} {text!r}: both sides must be >= 8 px")
    return [w, h]


def _tep_flags(data, val, input_size, loss, sigma, encoder, encoder_weights, steps, epochs, batch, lr, workers,
               seed, val_every, ckpt_every, amp, no_augment) -> list:
    """The ``tep`` flags as ``(name, key path, value)`` config overrides (None: not given)."""
    paths = lambda ps: [str(p) for p in ps] if ps else None  # noqa: E731
    return [("--data", ("data", "train"), paths(data)), ("--val", ("data", "val"), paths(val)),
            ("--input-size", ("data", "input_size"), _parse_size(input_size, "--input-size")),
            ("--loss", ("loss",), loss), ("--sigma", ("target", "sigma"), sigma),
            ("--encoder", ("model", "encoder"), encoder),
            ("--encoder-weights", ("model", "encoder_weights"), encoder_weights and str(encoder_weights)),
            ("--steps", ("train", "steps"), steps), ("--epochs", ("train", "epochs"), epochs),
            ("--batch", ("train", "batch"), batch), ("--lr", ("train", "lr"), lr),
            ("--workers", ("train", "workers"), workers), ("--seed", ("train", "seed"), seed),
            ("--val-every", ("train", "val_every"), val_every), ("--ckpt-every", ("train", "ckpt_every"), ckpt_every),
            ("--amp", ("train", "amp"), amp), ("--no-augment", ("augment", "enabled"), False if no_augment else None)]


def tep_cmd(
    data: list[Path] = typer.Option(None, "--data", help="Training dataset folder (repeat to mix several)."),
    val: list[Path] = typer.Option(None, "--val", help="Validation dataset folder(s); default: a split "
                                   "of --data by frame id."),
    out: Path = typer.Option(..., "--out", help="Run folder (config.yaml, metrics.jsonl, last.pt, best.pt)."),
    config: Path = typer.Option(None, "--config", help="Config YAML (default configs/train/tep.yaml)."),
    init: Path = typer.Option(None, "--init", help="Fine-tune: start from this checkpoint's weights, an export "
                              "folder's, or 'shipped' (the shipped models)."),
    epochs: int = typer.Option(None, "--epochs", min=1),
    steps: int = typer.Option(None, "--steps", min=1, help="Total optimizer steps (wins over --epochs)."),
    batch: int = typer.Option(None, "--batch", min=1),
    lr: float = typer.Option(None, "--lr"),
    input_size: str = typer.Option(None, "--input-size", help="Train on WxH crops (e.g. 320x320); "
                                   "default whole frames."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N"),
    resume: bool = typer.Option(False, "--resume", help="Continue RUN from last.pt (same config)."),
    loss: str = typer.Option(None, "--loss", help="bce (paper) | focal (CenterNet)."),
    sigma: float = typer.Option(None, "--sigma", help="Gaussian sigma of the target heatmap [px] (paper 1)."),
    encoder: str = typer.Option(None, "--encoder", help="smp encoder (default resnet34)."),
    encoder_weights: Path = typer.Option(None, "--encoder-weights", help="Local encoder state dict."),
    workers: int = typer.Option(None, "--workers", min=0),
    seed: int = typer.Option(None, "--seed"),
    val_every: int = typer.Option(None, "--val-every", min=1),
    ckpt_every: int = typer.Option(None, "--ckpt-every", min=1),
    amp: bool = typer.Option(None, "--amp/--no-amp", help="Mixed precision."),
    no_augment: bool = typer.Option(False, "--no-augment", help="Disable augmentation (crops still taken)."),
    sets: list[str] = typer.Option(None, "--set", help="Any config key, e.g. --set augment.p_blur=0.5"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    stop_after: int = typer.Option(None, "--stop-after", hidden=True, help="Testing: stop at this step."),
    time_budget: float = typer.Option(None, "--time-budget", min=1.0,
                                      help="Seconds: end this invocation (validate, save) once spent; "
                                           "--resume continues towards --steps."),
) -> None:
    """Train (or fine-tune with --init) the TEP heatmap detector."""
    import yaml

    errs = _expected_errors()
    try:
        import torch

        from colibri_infer.model_files import resolve_models_dir
        from colibri_train.engine import TrainInterrupted, TrainOptions, train
        from colibri_train.task_config import run_config
        from colibri_train.tep.task import TepConfig, TepTask, resolve_paths

        init = resolve_models_dir(init) if init is not None else None   # 'shipped' -> the shipped models
        flags = _tep_flags(data, val, input_size, loss, sigma, encoder, encoder_weights, steps, epochs, batch, lr,
                           workers, seed, val_every, ckpt_every, amp, no_augment)
        cfg = run_config(TepConfig, "train/tep.yaml", out, resume, config, sets, flags)
        if not cfg.data.train:
            usage_error("no training data: pass --data DIR (or data.train in the config)")
        cfg = resolve_paths(cfg)
        if device == "cpu":
            torch.set_num_threads(max(1, torch.get_num_threads()))
        task = TepTask(cfg)
        opts = TrainOptions.from_config(cfg.train, out=out, device=device, resume=resume, init=init,
                                        progress=progress and sys.stderr.isatty(), stop_after=stop_after,
                                        time_budget_s=time_budget)
        n_tr, n_val = len(task.train_records), len(task.val_records)
        typer.echo(f"tep: {n_tr} training / {n_val} validation frames, model {cfg.model.encoder} U-Net, "
                   f"loss {cfg.loss}, sigma {cfg.target.sigma} px, run {out}", err=True)
        result = train(task, opts)
    except TrainInterrupted as exc:  # last.pt saved: continue with --resume
        interrupted(str(exc))
    except errs as exc:  # TrainError included: the run refused before training (folder, config, device)
        usage_error(exc_line(exc))
    except yaml.YAMLError as exc:
        usage_error(f"config: {exc_line(exc)}")
    except typer.Exit:  # usage_error() above: typer.Exit is a RuntimeError, let it through
        raise
    except RuntimeError as exc:  # torch failing while training (e.g. CUDA out of memory)
        runtime_failure(exc_line(exc))
    typer.echo(json.dumps({k: v for k, v in result.items() if not isinstance(v, dict)}, indent=1))


def import_coco_cmd(
    annotations: Path = typer.Argument(..., help="COCO keypoints JSON (CVAT / Label Studio export)."),
    images_dir: Path = typer.Argument(..., help="Folder with the images named in the JSON."),
    out: Path = typer.Argument(..., help="Output dataset folder."),
    offset: float = typer.Option(0.5, "--offset", help="Subtracted from COCO x, y: 0.5 for pixel-corner "
                                 "tools (CVAT, Label Studio), 0 for integer pixel indices."),
    category: str = typer.Option(None, "--category", help="Keypoint category name (if several)."),
    keypoint: str = typer.Option(None, "--keypoint", help="Keypoint name (if the category has several)."),
    v0: str = typer.Option("skip", "--v0", help="Points with v=0: skip (not labelled) | negative (no trocar)."),
    unannotated: str = typer.Option("skip", "--unannotated", help="Images without annotation: skip | negative."),
    camera: Path = typer.Option(None, "--camera", help="Camera calibration (FileStorage YAML) of the frames."),
    heatmaps: bool = typer.Option(True, "--heatmaps/--no-heatmaps", help="Also write heatmaps/*.exr."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted import into OUT."),
) -> None:
    """Convert hand-labelled COCO keypoints (one TEP per image) into the dataset layout."""
    from colibri_train.coco import import_coco

    try:
        summary = import_coco(annotations, images_dir, out, offset=offset, category=category, keypoint=keypoint,
                              v0=v0, unannotated=unannotated, camera=camera, heatmaps=heatmaps, resume=resume)
    except _expected_errors() as exc:
        usage_error(exc_line(exc))
    if summary["camera_nominal"]:
        typer.echo("note: no --camera given; dataset.json holds nominal intrinsics", err=True)
    typer.echo(json.dumps(summary))


def extract_frames_cmd(
    video: Path = typer.Argument(..., help="Rig video (anything cv2.VideoCapture reads)."),
    out: Path = typer.Argument(..., help="Output folder (images/, frames.jsonl, coco_template.json)."),
    every: int = typer.Option(10, "--every", min=1, help="Keep every N-th frame."),
    start: int = typer.Option(0, "--start", min=0, help="First frame index."),
    max_frames: int = typer.Option(None, "--max-frames", min=1),
) -> None:
    """Pull every N-th frame of a video as PNGs for labelling."""
    from colibri_train.frames import extract_frames

    try:
        summary = extract_frames(video, out, every=every, start=start, max_frames=max_frames)
    except _expected_errors() as exc:
        usage_error(exc_line(exc))
    typer.echo(json.dumps(summary))


def export_cmd(
    tep: Path = typer.Option(None, "--tep", help="TEP detector checkpoint."),
    pose: Path = typer.Option(None, "--pose", help="Axis regressor checkpoint."),
    out: Path = typer.Option(..., "--out", help="Export folder (models.json, tep.onnx, pose.onnx, MODEL_CARD.md); "
                             "replaced atomically. The shipped models: --out models (in the checkout)."),
    opset: int = typer.Option(17, "--opset"),
    coarse_to_fine: bool = typer.Option(False, "--coarse-to-fine/--naive", help="Runtime default mode."),
    crop: str = typer.Option("256x256", "--crop", help="Coarse-to-fine full-resolution window WxH."),
    coarse_fallback: bool = typer.Option(False, "--coarse-fallback",
                                         help="Coarse-to-fine: whole-frame pass when the coarse pass misses."),
    min_peak: float = typer.Option(None, "--min-peak", min=0.0, max=1.0,
                                   help="The detector's peak threshold in models.json (default: the "
                                        "training config's decoder.min_peak); tune it on held-out frames."),
    weights_dtype: str = typer.Option("fp32", "--weights-dtype",
                                      help="fp32 | fp16 (fp16 storage, fp32 compute: half the size; needs "
                                           "--check-data, refused when it moves the results)."),
    check_data: list[Path] = typer.Option(None, "--check-data", help="Dataset folder(s) whose frames measure "
                                          "fp16 against fp32 (repeatable)."),
    check_frames: int = typer.Option(8, "--check-frames", min=1, help="Frames used from --check-data."),
    fp16_max_tep_px: float = typer.Option(0.25, "--fp16-max-tep-px", min=0.0,
                                          help="Refuse fp16 when the TEP moves more than this [px]."),
    fp16_max_axis_deg: float = typer.Option(0.25, "--fp16-max-axis-deg", min=0.0,
                                            help="Refuse fp16 when the axis moves more than this [deg]."),
    card_extra: Path = typer.Option(None, "--card-extra", help="Markdown or JSON with the data / training "
                                    "commands and accuracy tables for MODEL_CARD.md (docs/training_tep.md)."),
    max_total_mb: float = typer.Option(None, "--max-total-mb", min=0.0, help="Refuse a larger export "
                                       "(default: 120 MB for the shipped models folder, else no limit)."),
) -> None:
    """Export ONNX models, models.json (hashes, provenance) and MODEL_CARD.md for the runtime."""
    if tep is None and pose is None:
        usage_error("nothing to export: pass --tep CKPT and/or --pose CKPT")
    crop_wh = _parse_size(crop, "--crop")
    errs = _expected_errors()
    try:
        from colibri_train.export import ExportOptions, PrecisionTolerance, export_models

        opts = ExportOptions(out=out, tep=tep, pose=pose, opset=opset, coarse_to_fine=coarse_to_fine,
                             crop_size=(crop_wh[0], crop_wh[1]), coarse_fallback=coarse_fallback,
                             min_peak=min_peak, weights_dtype=weights_dtype, check_data=list(check_data or []),
                             check_frames=check_frames, card_extra=card_extra, max_total_mb=max_total_mb,
                             tolerance=PrecisionTolerance(tep_px=fp16_max_tep_px, axis_deg=fp16_max_axis_deg))
        meta = export_models(opts, say=lambda msg: typer.echo(msg, err=True))
    except KeyboardInterrupt:
        interrupted(f"interrupted: {out} is as it was")
    except errs as exc:
        usage_error(exc_line(exc))
    except (RuntimeError, OSError) as exc:
        runtime_failure(exc_line(exc))
    _print_export(out, meta)


def verify_models_cmd(
    models: Path = typer.Argument(None, help="Export folder (default: the shipped models)."),
) -> None:
    """Check every file of an export folder against the sha256 in its models.json."""
    from colibri_infer.model_files import ModelFilesError, read_models_json, resolve_models_dir, verify_models_dir

    try:
        d = resolve_models_dir(models)
        read_models_json(d)
    except ModelFilesError as exc:  # not an export folder (or no shipped models): bad input
        usage_error(exc_line(exc))
    try:
        hashes = verify_models_dir(d)
    except ModelFilesError as exc:  # the check failed: a file is missing or changed
        runtime_failure(exc_line(exc))
    for name, sha in hashes.items():
        typer.echo(f"ok  {d / name}  {sha}")


def card_cmd(
    models: Path = typer.Argument(None, help="Export folder (default: the shipped models)."),
    card_extra: Path = typer.Option(..., "--card-extra", help="Markdown or JSON with the data / training "
                                    "commands and accuracy tables (as for export; docs/training_tep.md)."),
) -> None:
    """Rewrite MODEL_CARD.md (and models.json's card_extra) of an export folder; the models are not re-exported."""
    from colibri_infer.model_files import MODEL_CARD, MODELS_JSON, resolve_models_dir

    d = models
    try:
        d = resolve_models_dir(models)
        from colibri_train.export import update_card

        meta = update_card(d, card_extra)
    except KeyboardInterrupt:
        interrupted(f"interrupted: {d} still loads (models.json and MODEL_CARD.md are each written whole); "
                    "run the command again")
    except ValueError as exc:  # not an export folder, a changed model file, a bad --card-extra: nothing written
        usage_error(exc_line(exc))
    except OSError as exc:
        runtime_failure(exc_line(exc))
    kept = ", ".join(sorted(meta.get("files") or {}))
    typer.echo(f"wrote {d / MODELS_JSON} and {d / MODEL_CARD} (card extra from {card_extra}; "
               f"{kept} unchanged, sha256 checked)")


def eval_tep_cmd(
    ckpt: Path = typer.Option(None, "--ckpt", help="TEP checkpoint or export folder (default: the shipped "
                              "models)."),
    data: list[Path] = typer.Option(..., "--data", help="Labelled dataset folder(s)."),
    json_out: Path = typer.Option(None, "--json", help="Write all metrics and per-frame results here."),
    plots: Path = typer.Option(None, "--plots", help="Folder for the Fig. 5 / Fig. 6 style plots."),
    decoders: str = typer.Option("subpixel,paper", "--decoders", help="Comma list: subpixel, centroid, paper."),
    device: str = typer.Option("cpu", "--device"),
    coarse_to_fine: bool = typer.Option(None, "--coarse-to-fine/--naive", help="Evaluate the coarse-to-fine "
                                        "mode (default: naive for a checkpoint, the export's mode for a folder)."),
    crop_size: str = typer.Option(None, "--crop-size",
                                  help="Coarse-to-fine: full-resolution crop WxH (default 256x256)."),
    coarse_fallback: bool = typer.Option(False, "--coarse-fallback",
                                         help="Coarse-to-fine: whole-frame pass when the coarse pass misses."),
    temporal: bool = typer.Option(False, "--temporal", help="Also the paper's 7-frame filter (sequences)."),
    max_frames: int = typer.Option(None, "--max-frames", min=1),
) -> None:
    """Pixel error (median / mean / std, % of the image), PCK@2/5/10 px, failure rate, per decoder."""
    errs = _expected_errors()
    crop = _parse_size(crop_size, "--crop-size") if crop_size else None
    try:
        from colibri_core.dataset import atomic_write_json
        from colibri_infer.model_files import resolve_models_dir
        from colibri_train.tep.evaluate import evaluate_tep, offsets_and_errors

        ckpt = resolve_models_dir(ckpt)   # None / 'shipped': the shipped models
        names = [d.strip() for d in decoders.split(",") if d.strip()]
        res = evaluate_tep(ckpt, data, names, device=device, coarse_to_fine=coarse_to_fine, temporal=temporal,
                           max_frames=max_frames, progress=sys.stderr.isatty(), crop_size=crop,
                           coarse_fallback=coarse_fallback)
        if json_out is not None:
            atomic_write_json(json_out, res)
        if plots is not None:
            from colibri_train.plots import plot_error_hist, plot_offsets_2d, plot_worst_frames

            for d in names:
                offs, err = offsets_and_errors(res, d)
                plot_offsets_2d(offs, plots / f"tep_offsets_{d}.png", title=f"TEP offset ({d})")
                plot_error_hist(err, plots / f"tep_error_hist_{d}.png", title=f"TEP error ({d})")
                plot_worst_frames(res, d, plots / f"tep_worst_{d}.png")
    except errs as exc:
        usage_error(exc_line(exc))
    except (RuntimeError, OSError) as exc:  # torch / onnxruntime failing, a plot not written
        runtime_failure(exc_line(exc))
    _print_table(res)


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    """Add this module's commands to the colibri-train app."""
    app.command("tep")(tep_cmd)
    app.command("import-coco")(import_coco_cmd)
    app.command("extract-frames")(extract_frames_cmd)
    app.command("export")(export_cmd)
    app.command("verify-models")(verify_models_cmd)
    app.command("card")(card_cmd)
    eval_app.command("tep")(eval_tep_cmd)


def _print_export(out: Path, meta: dict) -> None:
    """One line per model (file, weights, size, fp16 measurement) and the total."""
    files = meta.get("files") or {}
    for key in ("tep", "pose"):
        sec = meta.get(key)
        if not isinstance(sec, dict):
            continue
        w = sec.get("weights") or {}
        size = (files.get(sec["file"]) or {}).get("size_bytes", 0) / 1e6
        line = f"{key}: {out / sec['file']} ({w.get('dtype', 'fp32')} weights, {size:.1f} MB)"
        m = w.get("fp16_vs_fp32") or {}
        if "tep_px_diff_max" in m:
            line += (f"; fp16 vs fp32 on {m['frames']} frames: TEP up to {m['tep_px_diff_max']:.4f} px, "
                     f"heatmap up to {m['max_abs_heatmap_diff']:.2g}")
        if "axis_deg_diff_max" in m:
            line += f"; fp16 vs fp32 on {m['frames']} frames: axis up to {m['axis_deg_diff_max']:.4f} deg"
        typer.echo(line)
    typer.echo(f"wrote {out} (models.json, MODEL_CARD.md; models total {meta.get('total_size_bytes', 0) / 1e6:.1f} MB)")


def _print_table(res: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    w, h = res["image_size"]
    table = Table(title=f"TEP detector on {', '.join(res['data'])} ({w}x{h})")
    for col in ("decoder", "n", "found", "median px", "mean px", "std px", "median %", "mean %", "PCK@2", "PCK@5",
                "PCK@10", "fail", "FP"):
        table.add_column(col, justify="right")
    for name, m in res["decoders"].items():
        table.add_row(name, str(m["n_labelled"]), str(m["n_found"]), f(m["median_px"]), f(m["mean_px"]),
                      f(m["std_px"]), f(m["median_pct"], "{:.3f}"), f(m["mean_pct"], "{:.3f}"),
                      f(m["pck_2px"], "{:.1%}"), f(m["pck_5px"], "{:.1%}"), f(m["pck_10px"], "{:.1%}"),
                      f(m["failure_rate"], "{:.1%}"), f(m["false_positive_rate"], "{:.1%}"))
    Console(width=None if sys.stdout.isatty() else 160).print(table)
