"""ONNX export of the axis regressor; the JSON section it returns is merged into ``models.json``
by ``colibri-train export`` (and, for a lone export, also written as ``pose.json``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colibri_infer.crops import IMAGENET_MEAN, IMAGENET_STD

ONNX_NAME = "pose.onnx"
OPSET = 17


def export_pose(ckpt_path: str | Path, out_dir: str | Path, check: bool = True, weights_dtype: str = "fp32",
                check_records: list | None = None, tolerance=None, standalone_json: bool = True) -> dict:
    """Write ``out_dir/pose.onnx`` (+ ``pose.json`` with ``standalone_json``) from a pose
    checkpoint; return the section.

    The ONNX model takes ``crops`` float32 (B, 3, N, N) RGB in [0, 1] (the ImageNet mean / std
    are inside the graph) and gives ``rot6d`` (B, 6), the raw ``[R_Z | R_Y]``; the axis is the
    normalised first three values. ``check`` compares ONNX Runtime with torch on a random batch
    (max abs difference recorded in the section). ``weights_dtype="fp16"`` stores the weights as
    fp16 (fp32 compute) after measuring the axis difference to fp32 on ``check_records``
    (:func:`colibri_train.export.store_weights`)."""
    import torch

    from colibri_core.dataset import atomic_write_json
    from colibri_infer.axis_regressor import POSE_JSON, PoseSpec
    from colibri_train.checkpoint import load_checkpoint, load_model_weights
    from colibri_train.export import ExportError, PrecisionTolerance, provenance, store_weights, write_model
    from colibri_train.onnx_weights import attach_state_dict, export_graph
    from colibri_train.pose.model import AxisNet

    if weights_dtype == "fp16" and not check_records:
        raise ExportError("--weights-dtype fp16 needs --check-data DIR (frames to measure it against fp32 on)")
    ckpt_path = Path(ckpt_path).resolve()
    ckpt = load_checkpoint(ckpt_path, expected_task="pose")
    cfg = ckpt["config"]
    m = cfg.get("model") or {}
    model = AxisNet(hidden=int(m.get("hidden", 256)), dropout=float(m.get("dropout", 0.0)))
    load_model_weights(model, ckpt["model"], ckpt_path)
    model.eval()
    n = PoseSpec.from_config(cfg).input_size
    axes = {"crops": {0: "batch"}, "rot6d": {0: "batch"}}
    proto = export_graph(model, torch.rand(2, 3, n, n), "crops", "rot6d", axes, OPSET)
    attach_state_dict(proto, "", model.state_dict())
    fp32 = proto.SerializeToString()
    section = _pose_section(cfg, ckpt, ckpt_path)
    section.update(provenance(ckpt_path, ckpt))
    if check:
        x = torch.rand(3, 3, n, n)
        with torch.no_grad():
            ref = model(x).numpy()
        got = _session(fp32).run(["rot6d"], {"crops": x.numpy()})[0]
        section["onnx_max_abs_diff"] = float(np.max(np.abs(ref - got)))
    spec = PoseSpec.from_json(section)
    data = store_weights(proto, fp32, weights_dtype, section,
                         lambda fp16: compare_pose_precision(spec, fp32, fp16, check_records or [],
                                                             tolerance or PrecisionTolerance()))
    write_model(Path(out_dir), ONNX_NAME, data, section)
    if standalone_json:
        atomic_write_json(Path(out_dir) / POSE_JSON, section)
    return section


def _session(data: bytes):
    from colibri_train.export import onnx_session

    return onnx_session(data)


def _pose_section(cfg: dict, ckpt: dict, ckpt_path: Path) -> dict:
    from colibri_infer.axis_regressor import PoseSpec

    spec = PoseSpec.from_config(cfg)
    n, allocentric = spec.input_size, spec.allocentric
    return {
        "file": ONNX_NAME,
        "task": "pose",
        "input": {"name": "crops", "shape": ["batch", 3, n, n], "dtype": "float32", "layout": "NCHW",
                  "channels": "RGB", "range": [0.0, 1.0]},
        "output": {"name": "rot6d", "shape": ["batch", 6],
                   "representation": "[R_Z | R_Y] raw; axis = a1/|a1|; Gram-Schmidt z=N(a1), x=N(a2 x z), y=z x x"},
        "normalization": {"scale": 1.0 / 255.0, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                          "inside_model": True},
        "crop": {"size_px": spec.crop_size_px, "input_size": n, "reference_width": spec.reference_width,
                 "centre": "TEP",
                 "resample": "bilinear (area pre-shrink above 3x), outside image = 0"},
        "allocentric": allocentric,
        "frame": "allocentric: relative to the crop-centre ray, rotate back with R_cam_view" if allocentric
                 else "camera (R_cam_trocar)",
        "flip_check": True,
        "opset": OPSET,
        "checkpoint": str(ckpt_path),
        "metrics": {k: v for k, v in (ckpt.get("metrics") or {}).items() if isinstance(v, int | float)},
    }


def compare_pose_precision(spec, fp32: bytes, fp16: bytes, records: list, tolerance, what: str = "fp16") -> dict:
    """fp16-stored (or ``what``: another lower-precision) vs fp32 regressor (ONNX Runtime, the
    runtime's crops and mirrored-crop check): the axis difference on ``records`` (crops at the
    labelled TEP); refused beyond ``tolerance``."""
    from colibri_core.rotations import angle_between_axes
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_train.data import read_rgb
    from colibri_train.export import ExportError

    r32 = AxisRegressor.from_onnx(fp32, spec, flip_check=True, source="pose fp32")
    r16 = AxisRegressor.from_onnx(fp16, spec, flip_check=True, source=f"pose {what}")
    x = np.random.default_rng(1).random((4, 3, spec.input_size, spec.input_size), dtype=np.float32)
    deg, conf = [], []
    for rec in records:
        img = read_rgb(rec)
        tep = np.asarray(rec.label.tep_px, float)
        a, b = r32(img, tep, rec.dataset.camera), r16(img, tep, rec.dataset.camera)
        deg.append(float(np.degrees(angle_between_axes(a.axis_cam, b.axis_cam))))
        conf.append(abs(a.confidence - b.confidence))
    measured = {"random_input_max_abs_rot6d_diff": float(np.abs(r32.infer(x) - r16.infer(x)).max()),
                "frames": len(records), "data": sorted({str(r.dataset.root) for r in records}),
                "axis_deg_diff_max": max(deg, default=0.0),
                "axis_deg_diff_median": float(np.median(deg)) if deg else 0.0,
                "confidence_diff_max": max(conf, default=0.0), "tolerance_deg": tolerance.axis_deg}
    if measured["axis_deg_diff_max"] > tolerance.axis_deg:
        advice = "export refused: keep --weights-dtype fp32" if what == "fp16" else "nothing written"
        raise ExportError(f"pose: {what} weights move the axis by up to {measured['axis_deg_diff_max']:.3f} deg on "
                          f"{len(records)} check frames (tolerance {tolerance.axis_deg} deg); {advice}")
    return measured
