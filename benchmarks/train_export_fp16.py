"""fp16-stored weights (``colibri-train export --weights-dtype fp16``) vs fp32: file size, ONNX
Runtime session start, run time, and that ONNX Runtime folds the casts (no Cast, no fp16 tensor
left in the optimised graph).

The paper's architectures at full size (U-Net(ResNet34) TEP detector, ResNet34 axis regressor),
untrained with randomised BatchNorm statistics (the run time and the folding do not depend on the
training; the accuracy difference on trained models is what the export itself measures on
``--check-data`` frames). Three graphs per model: ``fused`` (the previous export: torch's
Conv+BN fusion), ``fp32`` (what the export writes now: BatchNorm as its own node, fused by ONNX
Runtime at load) and ``fp16`` (the same with fp16 weight storage). Runs are interleaved, one
intra-op thread, the runtime's session options (no spinning).

    .venv/bin/python benchmarks/train_export_fp16.py [--reps 15] [--out benchmarks/results/train_export.md]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from colibri_infer.tep_detector import _session_options
from colibri_train.onnx_weights import export_graph, store_fp16
from colibri_train.pose.model import AxisNet
from colibri_train.tep.model import TepProbabilities, build_tep_model


def _randomise_bn(model: torch.nn.Module) -> None:
    gen = torch.Generator().manual_seed(0)
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            with torch.no_grad():
                m.weight.copy_(0.5 + torch.rand(m.weight.shape, generator=gen))
                m.bias.copy_(0.1 * torch.randn(m.bias.shape, generator=gen))
                m.running_mean.copy_(0.1 * torch.randn(m.running_mean.shape, generator=gen))
                m.running_var.copy_(0.5 + 1.5 * torch.rand(m.running_var.shape, generator=gen))


def _graphs(model, dummy, names, axes, tmp: Path, tag: str) -> dict[str, Path]:
    """``{"fused", "fp32", "fp16"}`` ONNX files of ``model``."""
    import warnings

    out = {}
    fused = tmp / f"{tag}_fused.onnx"
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(model.eval(), (dummy,), str(fused), input_names=[names[0]], output_names=[names[1]],
                          dynamic_axes=axes, opset_version=17, dynamo=False)
    out["fused"] = fused
    proto = export_graph(model, dummy, names[0], names[1], axes, 17)
    out["fp32"] = tmp / f"{tag}_fp32.onnx"
    out["fp32"].write_bytes(proto.SerializeToString())
    store_fp16(proto)
    out["fp16"] = tmp / f"{tag}_fp16.onnx"
    out["fp16"].write_bytes(proto.SerializeToString())
    return out


def _folded(path: Path, tmp: Path) -> bool:
    opts = ort.SessionOptions()
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    opts.optimized_model_filepath = str(tmp / f"{path.stem}_opt.onnx")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    g = onnx.load(opts.optimized_model_filepath).graph
    return not any(n.op_type in ("Cast", "BatchNormalization") and (n.op_type != "Cast" or n.input[0].endswith(
        "__fp16")) for n in g.node) and not any(t.data_type == onnx.TensorProto.FLOAT16 for t in g.initializer)


def _measure(files: dict[str, Path], inputs: dict[str, np.ndarray], reps: int, tmp: Path) -> list[dict]:
    sessions, rows = {}, []
    for k, p in files.items():
        t0 = time.perf_counter()
        sessions[k] = ort.InferenceSession(str(p), _session_options(ort, 1), providers=["CPUExecutionProvider"])
        rows.append({"graph": k, "size_mb": p.stat().st_size / 1e6, "session_start_s": time.perf_counter() - t0,
                     "folded": _folded(p, tmp) if k == "fp16" else None})
    name = next(iter(sessions.values())).get_inputs()[0].name
    for label, x in inputs.items():
        times: dict[str, list[float]] = {k: [] for k in sessions}
        outs = {k: s.run(None, {name: x})[0] for k, s in sessions.items()}
        for _ in range(reps):
            for k, s in sessions.items():
                t0 = time.perf_counter()
                s.run(None, {name: x})
                times[k].append(time.perf_counter() - t0)
        for row in rows:
            k = row["graph"]
            row[f"{label} ms"] = f"{1e3 * np.median(times[k]):.0f} (min {1e3 * min(times[k]):.0f})"
            row[f"{label} max|diff| vs fp32"] = float(np.abs(outs[k] - outs["fp32"]).max())
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.manual_seed(0)
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    net = build_tep_model({"model": {"encoder": "resnet34"}})
    _randomise_bn(net)
    pose = AxisNet(hidden=256)
    _randomise_bn(pose)
    lines = ["# fp16 weight storage vs fp32 (`colibri-train export --weights-dtype`)", "",
             f"onnxruntime {ort.__version__}, onnx {onnx.__version__}, torch {torch.__version__}; 1 intra-op thread, "
             f"median (min) of {args.reps} interleaved runs; `{Path(__file__).name}`.", ""]
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        models = (
            ("U-Net(ResNet34) TEP detector", TepProbabilities(net), torch.rand(1, 3, 64, 96), ("image", "heatmap"),
             {"image": {0: "b", 2: "h", 3: "w"}, "heatmap": {0: "b", 2: "h", 3: "w"}},
             {"ROI 256x256": rng.random((1, 3, 256, 256), dtype=np.float32),
              "coarse 320x192": rng.random((1, 3, 192, 320), dtype=np.float32)}),
            ("ResNet34 axis regressor", pose, torch.rand(2, 3, 128, 128), ("crops", "rot6d"),
             {"crops": {0: "b"}, "rot6d": {0: "b"}}, {"2x128x128": rng.random((2, 3, 128, 128), dtype=np.float32)}),
        )
        for title, model, dummy, names, axes, inputs in models:
            files = _graphs(model, dummy, names, axes, tmp, names[0])
            rows = _measure(files, inputs, args.reps, tmp)
            cols = list(rows[0])
            lines += [f"## {title}", "", "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
            for r in rows:
                lines.append("| " + " | ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in r.values())
                             + " |")
            lines.append("")
    text = "\n".join(lines)
    print(text)
    if args.out:
        args.out.write_text(text + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
