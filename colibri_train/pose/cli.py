"""``colibri-train pose`` (train / fine-tune the axis regressor), ``label-marker`` (real axis
labels from an ArUco marker), ``eval pose`` and the two-stage ``eval --tep CKPT --pose CKPT``."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer

from colibri_core.cli_errors import exc_line, interrupted, runtime_failure, usage_error
from colibri_core.jsonio import json_default


def _run(fn, *args, **kwargs):
    """Call ``fn``; any expected error becomes one ``error: ...`` line: bad input (a config,
    dataset, checkpoint or missing file; a run refused before training) exit 2, an interrupted
    run 130, a failure while running (torch / onnxruntime, writing) 1."""
    try:
        return fn(*args, **kwargs)
    except typer.Exit:
        raise
    except KeyboardInterrupt:
        interrupted("interrupted")
    except (ValueError, KeyError, FileNotFoundError) as exc:
        usage_error(exc_line(exc))
    except OSError as exc:
        runtime_failure(exc_line(exc))
    except RuntimeError as exc:
        engine = sys.modules.get("colibri_train.engine")  # not imported: exc is no TrainError
        if engine is not None and isinstance(exc, engine.TrainInterrupted):  # last.pt saved: --resume
            interrupted(exc_line(exc))
        if engine is not None and isinstance(exc, engine.TrainError):  # refused before training
            usage_error(exc_line(exc))
        runtime_failure(exc_line(exc))  # torch / onnxruntime failures


def _pct(x) -> str:
    return "-" if x is None else f"{x:.1f}"


def print_summary_table(title: str, rows: dict[str, dict]) -> None:
    """Markdown-ish table of angle summaries (one row per method)."""
    typer.echo(f"\n{title}")
    typer.echo("| method | n | median deg | mean deg | p90 deg | < 5 deg % | < 10 deg % | < 15 deg % |")
    typer.echo("|---|---|---|---|---|---|---|---|")
    for name, s in rows.items():
        if not s or not s.get("n"):
            typer.echo(f"| {name} | 0 | - | - | - | - | - | - |")
            continue
        typer.echo(f"| {name} | {s['n']} | {s['median_deg']:.2f} | {s['mean_deg']:.2f} | {s['p90_deg']:.2f} | "
                   f"{_pct(s['pct_under_5'])} | {_pct(s['pct_under_10'])} | {_pct(s['pct_under_15'])} |")


def _pose_flags(data, val, target, loss, p_hflip, input_size, crop_size, backbone_weights, steps, epochs, batch,
                lr, lr_schedule, warmup_steps, workers, seed, val_every, ckpt_every, log_every, amp,
                no_augment) -> list:
    """The ``pose`` flags as ``(name, key path, value)`` config overrides (None: not given)."""
    paths = lambda ps: [str(p.expanduser().resolve()) for p in ps] if ps else None  # noqa: E731
    return [("--data", ("data", "train"), paths(data)), ("--val", ("data", "val"), paths(val)),
            ("--target", ("target", "rotation"), target), ("--loss", ("loss",), loss),
            ("--p-hflip", ("augment", "p_hflip"), p_hflip), ("--input-size", ("crop", "input_size"), input_size),
            ("--crop-size", ("crop", "size_px"), crop_size),
            ("--backbone-weights", ("model", "backbone_weights"),
             backbone_weights and str(backbone_weights.expanduser().resolve())),
            ("--steps", ("train", "steps"), steps), ("--epochs", ("train", "epochs"), epochs),
            ("--batch", ("train", "batch"), batch), ("--lr", ("train", "lr"), lr),
            ("--lr-schedule", ("train", "lr_schedule"), lr_schedule),
            ("--warmup-steps", ("train", "warmup_steps"), warmup_steps), ("--workers", ("train", "workers"), workers),
            ("--seed", ("train", "seed"), seed), ("--val-every", ("train", "val_every"), val_every),
            ("--ckpt-every", ("train", "ckpt_every"), ckpt_every), ("--log-every", ("train", "log_every"), log_every),
            ("--amp", ("train", "amp"), amp), ("--no-augment", ("augment", "enabled"), False if no_augment else None)]


def pose_cmd(
    data: list[Path] = typer.Option(None, "--data", help="Dataset folder with axis labels (repeatable)."),
    val: list[Path] = typer.Option(None, "--val", help="Validation folder (repeatable); default: split."),
    out: Path = typer.Option(..., "--out", help="Run folder (checkpoints, metrics.jsonl, config.yaml)."),
    config: Path = typer.Option(None, "--config", help="Task config YAML (default configs/train/pose.yaml)."),
    init: Path = typer.Option(None, "--init", help="Fine-tune: start from this pose checkpoint's weights, an "
                              "export folder's, or 'shipped' (the shipped models)."),
    epochs: int = typer.Option(None, "--epochs", min=1),
    steps: int = typer.Option(None, "--steps", min=1, help="Optimizer steps (wins over --epochs)."),
    batch: int = typer.Option(None, "--batch", min=1),
    lr: float = typer.Option(None, "--lr"),
    lr_schedule: str = typer.Option(None, "--lr-schedule", help="constant | cosine"),
    warmup_steps: int = typer.Option(None, "--warmup-steps", min=0),
    input_size: int = typer.Option(None, "--input-size", help="Network input side N (crops are NxN)."),
    crop_size: float = typer.Option(None, "--crop-size", help="Crop side in source px (at the reference width)."),
    target: str = typer.Option(None, "--target", help="plain (the paper's R_cam_trocar) | allocentric"),
    loss: str = typer.Option(None, "--loss", help="mse (the paper's, on R_Z) | cosine | angle"),
    backbone_weights: Path = typer.Option(None, "--backbone-weights", help="Local ResNet34 state dict."),
    p_hflip: float = typer.Option(None, "--p-hflip", help="Share of mirrored training crops."),
    device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N"),
    resume: bool = typer.Option(False, "--resume", help="Continue the run in --out from last.pt (same config)."),
    workers: int = typer.Option(None, "--workers", min=0),
    seed: int = typer.Option(None, "--seed"),
    val_every: int = typer.Option(None, "--val-every", min=1),
    ckpt_every: int = typer.Option(None, "--ckpt-every", min=1),
    log_every: int = typer.Option(None, "--log-every", min=1),
    amp: bool = typer.Option(None, "--amp/--no-amp", help="Mixed precision (bf16 on CPU, fp16 on CUDA)."),
    no_augment: bool = typer.Option(False, "--no-augment", help="Disable augmentation (crops at the TEP)."),
    sets: list[str] = typer.Option(None, "--set", help="Any config key, e.g. --set augment.p_blur=0.5"),
    progress: bool = typer.Option(True, "--progress/--no-progress"),
    time_budget: float = typer.Option(None, "--time-budget", min=1.0,
                                      help="Seconds: end this invocation (validate, save) once spent; "
                                           "--resume continues towards --steps."),
) -> None:
    """Train (or fine-tune with --init) the trocar-axis regressor on TEP-centred crops."""
    from colibri_train.engine import TrainOptions, train
    from colibri_train.pose.task import PoseConfig, PoseTask
    from colibri_train.task_config import run_config

    flags = _pose_flags(data, val, target, loss, p_hflip, input_size, crop_size, backbone_weights, steps, epochs,
                        batch, lr, lr_schedule, warmup_steps, workers, seed, val_every, ckpt_every, log_every, amp,
                        no_augment)
    cfg = _run(run_config, PoseConfig, "train/pose.yaml", out, resume, config, sets, flags)
    if not cfg.data.train:
        usage_error("no training data: pass --data DIR (or data.train in the config)")
    cfg.data.resolve_paths()
    if init is not None:
        from colibri_infer.model_files import resolve_models_dir

        init = _run(resolve_models_dir, init)   # 'shipped' -> the shipped models
    task = PoseTask(cfg)
    opts = TrainOptions.from_config(cfg.train, out=Path(out), device=device, resume=resume, init=init,
                                    progress=progress and sys.stderr.isatty(), time_budget_s=time_budget)
    result = _run(train, task, opts)
    typer.echo(f"pose: {result.get('step')} steps; best val mean error "
               f"{result.get('best_val_score') or float('nan'):.2f} deg; checkpoints in {out}")
    if result.get("val_median_deg") is not None:
        typer.echo(f"last validation: median {result['val_median_deg']:.2f} deg, "
                   f"< 5 deg {result['val_pct_under_5']:.1f} %, < 10 deg {result['val_pct_under_10']:.1f} %, "
                   f"< 15 deg {result['val_pct_under_15']:.1f} %")


def label_marker_cmd(
    source: Path = typer.Argument(..., help="Folder of frames, one image, or a video file."),
    camera: Path = typer.Option(..., "--camera", help="Camera calibration (OpenCV FileStorage YAML)."),
    marker_size: float = typer.Option(..., "--marker-size", help="Marker side (outer black square), mm."),
    marker_to_trocar: Path = typer.Option(..., "--marker-to-trocar",
                                          help="FileStorage YAML with the 4x4 'T_marker_trocar' (mm)."),
    out: Path = typer.Option(..., "--out", help="Output dataset folder."),
    dictionary: str = typer.Option("DICT_4X4_50", "--dictionary", help="ArUco dictionary, e.g. DICT_5X5_100."),
    marker_id: int = typer.Option(None, "--marker-id", help="Use this marker id (default: the only one seen)."),
    transform_key: str = typer.Option("T_marker_trocar", "--transform-key", help="Key in the transform file."),
    no_tep: bool = typer.Option(False, "--no-tep",
                                help="The transform's translation is not measured: write axis labels only."),
    every: int = typer.Option(1, "--every", min=1, help="Use every N-th frame of a video / folder."),
    max_reproj: float = typer.Option(2.0, "--max-reproj-px", help="Reject marker poses above this RMS error."),
    resume: bool = typer.Option(False, "--resume", help="Continue labelling into an existing --out."),
) -> None:
    """Axis (and TEP) labels from an ArUco marker aligned with the trocar."""
    from colibri_core.camera import CameraModel
    from colibri_core.transforms import load_transform_yaml
    from colibri_train.marker import label_marker

    cam = _run(CameraModel.from_yaml, camera)
    T = _run(load_transform_yaml, marker_to_trocar, transform_key)

    def progress(frame_id, name, ok, reason):
        if not ok:
            typer.echo(f"  {name}: {reason}")

    report = _run(label_marker, source, cam, marker_size, T, out, dictionary=dictionary, marker_id=marker_id,
                  with_tep=not no_tep, every=every, max_reproj_px=max_reproj, resume=resume, progress=progress)
    med = report["reproj_rms_px_median"]
    typer.echo(f"label-marker: {report['labelled']} frames labelled in {out}, "
               f"{report['no_marker_count']} without a usable marker (listed in {out}/marker_report.json)"
               + (f"; median marker reprojection RMS {med:.2f} px" if med is not None else ""))


def eval_pose_cmd(
    ckpt: Path = typer.Option(None, "--ckpt", help="Pose checkpoint or export folder (default: the shipped "
                              "models)."),
    data: list[Path] = typer.Option(..., "--data", help="Dataset folder with axis labels (repeatable)."),
    json_out: Path = typer.Option(None, "--json", help="Write the metrics (and per-frame errors) here."),
    plots: Path = typer.Option(None, "--plots", help="Write the plots (PNG) into this folder."),
    device: str = typer.Option("cpu", "--device"),
    flip_check: bool = typer.Option(True, "--flip-check/--no-flip-check",
                                    help="Score each estimate with the mirrored crop (the confidence)."),
) -> None:
    """Axis error of the regressor on crops at the ground-truth TEP: median, % under 5/10/15 deg."""
    from colibri_infer.model_files import resolve_models_dir
    from colibri_train.pose.evaluate import evaluate_pose_checkpoint, write_pose_plots

    ckpt = _run(resolve_models_dir, ckpt)   # None / 'shipped': the shipped models
    result = _run(evaluate_pose_checkpoint, ckpt, [str(d) for d in data], device=device, flip_check=flip_check)
    print_summary_table(f"pose on {', '.join(map(str, data))} (crops at the ground-truth TEP)",
                        {"regressor": result["summary"]})
    if result.get("confidence_error_spearman") is not None:
        typer.echo(f"confidence vs error: Spearman {result['confidence_error_spearman']:.2f} "
                   "(negative: lower confidence, larger error)")
    if plots is not None:
        files = _run(write_pose_plots, result, plots)
        typer.echo(f"plots: {', '.join(str(f) for f in files)}")
    if json_out is not None:
        _write_json(json_out, result)


def _pipeline(tep: Path | None, pose: Path | None, data: list[Path] | None, json_out: Path | None,
              plots: Path | None, device: str, window: int, sequence_key: str | None,
              consecutive: bool = False) -> None:
    if not data:
        usage_error("the two-stage evaluation needs --data DIR (and --tep / --pose; default: the shipped models)")
    from colibri_infer.model_files import resolve_models_dir
    from colibri_train.pipeline_eval import evaluate_pipeline, write_pipeline_plots

    tep, pose = _run(resolve_models_dir, tep), _run(resolve_models_dir, pose)   # None: the shipped models

    result = _run(evaluate_pipeline, tep, pose, [str(d) for d in data], device=device, window=window,
                  sequence_key=sequence_key, consecutive=consecutive)
    t = result["tep"]
    typer.echo(f"\ntwo-stage on {', '.join(map(str, data))}: {result['n_frames']} frames in "
               f"{result['n_sequences']} sequence(s); detector found the TEP in {t['found']} "
               f"({t['found_pct']:.1f} %)")
    for name in ("single", "filtered"):
        s = t.get(name) or {}
        if s.get("n"):
            typer.echo(f"TEP {name}: median {s['median_px']:.2f} px, mean {s['mean_px']:.2f} px, "
                       f"> 20 px {s['pct_over_20px']:.1f} %")
    print_summary_table("axis error (deg)", result["axis"])
    if plots is not None:
        files = _run(write_pipeline_plots, result, plots)
        typer.echo(f"plots: {', '.join(str(f) for f in files)}")
    if json_out is not None:
        _write_json(json_out, result)


def eval_callback(
    ctx: typer.Context,
    tep: Path = typer.Option(None, "--tep", help="Two-stage evaluation: the TEP detector checkpoint or export "
                             "folder (default: the shipped models)."),
    pose: Path = typer.Option(None, "--pose", help="Two-stage evaluation: the pose checkpoint or export folder "
                              "(default: the shipped models)."),
    data: list[Path] = typer.Option(None, "--data", help="Dataset folder(s) with TEP and axis labels."),
    json_out: Path = typer.Option(None, "--json", help="Write the metrics here."),
    plots: Path = typer.Option(None, "--plots", help="Write the plots into this folder."),
    device: str = typer.Option("cpu", "--device"),
    window: int = typer.Option(7, "--window", min=1, help="Temporal filter length (frames)."),
    sequence_key: str = typer.Option(None, "--sequence-key",
                                     help="Label params key naming a frame's sequence (default: "
                                          "'sequence'); frames of no sequence are evaluated alone."),
    consecutive: bool = typer.Option(False, "--consecutive",
                                     help="Frames without a sequence key: consecutive ids form sequences."),
) -> None:
    """Evaluate checkpoints: `eval tep`, `eval pose`, or the full two-stage pipeline with
    `eval --tep CKPT --pose CKPT --data DIR` (detector -> crop -> regressor, single frames and
    with the 7-frame filters). Without --tep / --pose / --ckpt: the shipped models."""
    if ctx.invoked_subcommand is not None:
        if tep is not None or pose is not None:
            usage_error(f"--tep/--pose belong to the two-stage evaluation, not to 'eval {ctx.invoked_subcommand}'")
        return
    if tep is None and pose is None and not data:
        typer.echo(ctx.get_help())
        raise typer.Exit(0)
    _pipeline(tep, pose, data, json_out, plots, device, window, sequence_key, consecutive)


def eval_pipeline_cmd(
    tep: Path = typer.Option(None, "--tep", help="TEP detector checkpoint or export folder (default: shipped)."),
    pose: Path = typer.Option(None, "--pose", help="Pose checkpoint or export folder (default: shipped)."),
    data: list[Path] = typer.Option(..., "--data", help="Dataset folder(s) with TEP and axis labels."),
    json_out: Path = typer.Option(None, "--json"),
    plots: Path = typer.Option(None, "--plots"),
    device: str = typer.Option("cpu", "--device"),
    window: int = typer.Option(7, "--window", min=1),
    sequence_key: str = typer.Option(None, "--sequence-key"),
    consecutive: bool = typer.Option(False, "--consecutive"),
) -> None:
    """The two-stage evaluation (same as `eval --tep CKPT --pose CKPT --data DIR`; default: the shipped models)."""
    _pipeline(tep, pose, data, json_out, plots, device, window, sequence_key, consecutive)


def quantize_cmd(
    models: Path = typer.Argument(None, help="Export folder (default: the shipped models)."),
    data: list[Path] = typer.Option(..., "--data", help="Labelled frames (colibri-gen folders, repeatable): the "
                                    "calibration crops, and the check crops unless --check-data is given."),
    check_data: list[Path] = typer.Option(None, "--check-data", help="Held-out frames the int8 file is measured "
                                          "on against pose.onnx (default: every other frame of --data)."),
    frames: int = typer.Option(48, "--frames", min=4, help="Calibration crops (and at most as many check crops)."),
    max_axis_diff_deg: float = typer.Option(1.0, "--max-axis-diff-deg", min=0.0,
                                            help="Refuse when int8 moves the axis further on a check crop [deg]."),
    max_total_mb: float = typer.Option(None, "--max-total-mb", min=0.0,
                                       help="Refuse when the folder's model files would exceed this."),
) -> None:
    """Add an int8 axis regressor (pose_int8.onnx, the runtime's faster file) to an export folder."""
    from colibri_infer.model_files import resolve_models_dir

    def run():
        from colibri_train.quantize import QuantizeOptions, quantize_pose

        d = resolve_models_dir(models)
        opts = QuantizeOptions(models=d, data=list(data), check_data=list(check_data or []), frames=frames,
                               max_axis_diff_deg=max_axis_diff_deg, max_total_mb=max_total_mb)
        return d, quantize_pose(opts)

    d, sec = _run(run)
    m = sec["weights"]["int8_vs_reference"]
    typer.echo(f"wrote {d / sec['file']}: axis vs {sec['quantized_from']['file']} on {m['frames']} check crops "
               f"median {m['axis_deg_diff_median']:.3f} deg, max {m['axis_deg_diff_max']:.3f} deg; error against "
               f"the labels {m['reference_median_error_deg']:.2f} -> {m['int8_median_error_deg']:.2f} deg (median)")


def register(app: typer.Typer, eval_app: typer.Typer) -> None:
    """Add this module's commands to the colibri-train app."""
    app.command("pose")(pose_cmd)
    app.command("quantize")(quantize_cmd)
    app.command("label-marker")(label_marker_cmd)
    eval_app.command("pose")(eval_pose_cmd)
    eval_app.callback(invoke_without_command=True)(eval_callback)
    eval_app.command("pipeline")(eval_pipeline_cmd)


def _write_json(path: Path, obj: dict) -> None:
    from colibri_core.dataset import atomic_write_json

    _run(atomic_write_json, Path(path), json.loads(json.dumps(obj, default=json_default)))
    typer.echo(f"metrics: {path}")


