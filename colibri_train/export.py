"""``colibri-train export``: ONNX models + ``models.json`` for the docking runtime.

``models.json`` (format ``colibridoc-models``, version 1) has one section per model; the TEP
section says everything :class:`colibri_train.runtime_tep.TepDetector` needs: the ONNX file, the
input (NCHW float32 RGB in [0, 1]), where normalisation happens (inside the model), the input
size policy (edge-pad to a multiple of 32, crop the output back; the expected camera size), the
output (sigmoid heatmap), the decoder settings and the coarse-to-fine parameters. Sections
already in an existing ``models.json`` (e.g. ``pose``) are kept when only one model is exported.
"""

from __future__ import annotations

import hashlib
import json
import os
import warnings
from pathlib import Path

import numpy as np

from colibri_core.dataset import atomic_write_json
from colibri_train.runtime_tep import EXPORT_JSON, STRIDE

MODELS_FORMAT = "colibridoc-models"
MODELS_VERSION = 1


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def export_tep(ckpt_path: str | Path, out_dir: str | Path, opset: int = 17, coarse_to_fine: bool = False,
               crop_size: tuple[int, int] = (256, 256), check: bool = True, coarse_fallback: bool = False) -> dict:
    """Write ``out_dir/tep.onnx``; returns the ``tep`` section of ``models.json``. With ``check``,
    ONNX Runtime's output on a random input is compared with torch's (max abs diff recorded)."""
    import torch

    from colibri_train.checkpoint import load_checkpoint, load_model_weights
    from colibri_train.tep_model import IMAGENET_MEAN, IMAGENET_STD, TepProbabilities, build_tep_model

    ckpt_path = Path(ckpt_path).resolve()
    out_dir = Path(out_dir)
    ckpt = load_checkpoint(ckpt_path, expected_task="tep")
    cfg = ckpt["config"]
    net = build_tep_model(cfg)
    load_model_weights(net, ckpt["model"], ckpt_path)
    wrapper = TepProbabilities(net).eval()
    out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = out_dir / "tep.onnx"
    tmp = out_dir / f".tep.{os.getpid()}.tmp.onnx"
    dummy = torch.rand(1, 3, 64, 96)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # the TorchScript exporter (no onnxscript here)
        torch.onnx.export(wrapper, (dummy,), str(tmp), input_names=["image"], output_names=["heatmap"],
                          dynamic_axes={"image": {0: "batch", 2: "height", 3: "width"},
                                        "heatmap": {0: "batch", 2: "height", 3: "width"}},
                          opset_version=opset, dynamo=False)
    max_diff = None
    if check:
        import onnxruntime as ort

        x = np.random.default_rng(0).random((1, 3, 96, 128), dtype=np.float32)
        sess = ort.InferenceSession(str(tmp), providers=["CPUExecutionProvider"])
        y_onnx = sess.run(None, {"image": x})[0]
        with torch.no_grad():
            y_torch = wrapper(torch.from_numpy(x)).numpy()
        diff = np.abs(y_onnx - y_torch)
        max_diff = float(diff.max())
        # an export bug (wrong op, normalisation, layout) moves probabilities by >> 0.01 over the map;
        # float32 kernel differences on a barely trained net and noise input reach ~2e-3 at single pixels
        if not (max_diff < 1e-2 and float(diff.mean()) < 1e-4):
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"{ckpt_path}: ONNX output differs from torch by {max_diff:.3g} (max) / "
                               f"{float(diff.mean()):.3g} (mean); export refused")
    os.replace(tmp, onnx_path)
    aug = cfg.get("augment") or {}
    size = cfg.get("image_size")
    return {
        "file": onnx_path.name,
        "sha256": _sha256(onnx_path),
        "task": "tep",
        "source_checkpoint": str(ckpt_path),
        "step": int(ckpt.get("step", 0)),
        "model": cfg.get("model"),
        "input": {"name": "image", "layout": "NCHW", "dtype": "float32", "color": "RGB", "range": [0.0, 1.0],
                  "batch": "dynamic"},
        "normalization": {"inside_model": True, "mean": list(IMAGENET_MEAN), "std": list(IMAGENET_STD),
                          "formula": "(x - mean) / std per channel, on x in [0, 1]"},
        "output": {"name": "heatmap", "layout": "N1HW", "activation": "sigmoid (inside the model)"},
        "input_size_policy": {"mode": "pad_to_multiple", "multiple": STRIDE, "pad": "edge (bottom, right)",
                              "crop_output_to_input": True, "expected_image_size": size},
        "heatmap": cfg.get("target"),
        "decoder": cfg.get("decoder"),
        "coarse_to_fine": {"enabled": bool(coarse_to_fine), "coarse_scale": float(aug.get("coarse_scale", 0.25)),
                           "crop_size": [int(crop_size[0]), int(crop_size[1])], "fallback": bool(coarse_fallback)},
        "onnx_opset": opset,
        "onnx_vs_torch_max_abs_diff": max_diff,
    }


def write_models_json(out_dir: str | Path, sections: dict[str, dict]) -> Path:
    """Merge ``sections`` into ``out_dir/models.json`` (atomically); returns its path."""
    path = Path(out_dir) / EXPORT_JSON
    meta = {"format": MODELS_FORMAT, "format_version": MODELS_VERSION}
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
            if isinstance(old, dict) and old.get("format") == MODELS_FORMAT:
                meta.update(old)
        except json.JSONDecodeError:
            pass
    meta.update(sections)
    atomic_write_json(path, meta)
    return path
