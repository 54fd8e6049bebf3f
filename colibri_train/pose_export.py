"""ONNX export of the axis regressor; the JSON section it returns is merged into ``models.json``
by ``colibri-train export`` (and also written alone as ``pose.json``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from colibri_train.crops import IMAGENET_MEAN, IMAGENET_STD

ONNX_NAME = "pose.onnx"
OPSET = 17


def export_pose(ckpt_path: str | Path, out_dir: str | Path, check: bool = True) -> dict:
    """Write ``out_dir/pose.onnx`` (+ ``pose.json``) from a pose checkpoint; return the section.

    The ONNX model takes ``crops`` float32 (B, 3, N, N) RGB in [0, 1] (the ImageNet mean / std
    are inside the graph) and gives ``rot6d`` (B, 6), the raw ``[R_Z | R_Y]``; the axis is the
    normalised first three values. ``check`` compares ONNX Runtime with torch on a random batch
    (max abs difference recorded in the section)."""
    import torch

    from colibri_core.dataset import atomic_write_json
    from colibri_train.checkpoint import load_checkpoint, load_model_weights
    from colibri_train.pose_model import AxisNet
    from colibri_train.pose_runtime import POSE_JSON

    ckpt_path = Path(ckpt_path)
    ckpt = load_checkpoint(ckpt_path, expected_task="pose")
    cfg = ckpt["config"]
    m = cfg.get("model") or {}
    model = AxisNet(hidden=int(m.get("hidden", 256)), dropout=float(m.get("dropout", 0.0)))
    load_model_weights(model, ckpt["model"], ckpt_path)
    model.eval()
    crop = cfg.get("crop") or {}
    n = int(crop.get("input_size", 128))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    onnx_path = out / ONNX_NAME
    tmp = out / f".{ONNX_NAME}.tmp"
    dummy = torch.rand(2, 3, n, n)
    import warnings

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter (no onnxscript here)
        torch.onnx.export(model, (dummy,), str(tmp), input_names=["crops"], output_names=["rot6d"],
                          dynamic_axes={"crops": {0: "batch"}, "rot6d": {0: "batch"}}, opset_version=OPSET,
                          dynamo=False)
    tmp.replace(onnx_path)
    import hashlib

    section = {
        "file": ONNX_NAME,
        "sha256": hashlib.sha256(onnx_path.read_bytes()).hexdigest(),
        "task": "pose",
        "input": {"name": "crops", "shape": ["batch", 3, n, n], "dtype": "float32", "layout": "NCHW",
                  "channels": "RGB", "range": [0.0, 1.0]},
        "output": {"name": "rot6d", "shape": ["batch", 6],
                   "representation": "[R_Z | R_Y] raw; axis = a1/|a1|; Gram-Schmidt z=N(a1), x=N(a2 x z), y=z x x"},
        "normalization": {"scale": 1.0 / 255.0, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                          "inside_model": True},
        "crop": {"size_px": float(crop.get("size_px", 256.0)), "input_size": n,
                 "reference_width": crop.get("reference_width"), "centre": "TEP",
                 "resample": "bilinear (area pre-shrink above 3x), outside image = 0"},
        "allocentric": cfg.get("target", "plain") == "allocentric",
        "frame": "allocentric: relative to the crop-centre ray, rotate back with R_cam_view" if
                 cfg.get("target") == "allocentric" else "camera (R_cam_trocar)",
        "flip_check": True,
        "opset": OPSET,
        "checkpoint": str(ckpt_path.resolve()),
        "source_checkpoint": str(ckpt_path.resolve()),
        "step": int(ckpt.get("step", 0)),
        "metrics": {k: v for k, v in (ckpt.get("metrics") or {}).items() if isinstance(v, int | float)},
    }
    if check:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
        x = torch.rand(3, 3, n, n)
        with torch.no_grad():
            ref = model(x).numpy()
        got = sess.run(["rot6d"], {"crops": x.numpy()})[0]
        section["onnx_max_abs_diff"] = float(np.max(np.abs(ref - got)))
    atomic_write_json(out / POSE_JSON, section)
    return section
