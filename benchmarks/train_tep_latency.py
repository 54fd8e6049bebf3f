"""TEP inference latency at 1280x720 on CPU: naive full-resolution pass vs coarse-to-fine,
torch vs ONNX Runtime (same weights; random unless --ckpt).

    .venv/bin/python benchmarks/train_tep_latency.py [--ckpt CKPT] [--repeats 5] [--threads N]
        [--coarse-scale 0.25] [--crop 256x256]

Prints a markdown table (median ms over the repeats, and the speed-up of coarse-to-fine).
With random weights the coarse pass finds nothing, so the fine crop is forced at the frame
centre to time the full path (`--force-crop`, default on without --ckpt).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from colibri_infer.decode import DecoderSettings
from colibri_infer.tep_detector import TepDetector, _OnnxBackend, preprocess


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ckpt", type=Path, default=None)
    ap.add_argument("--encoder", default="resnet34")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--coarse-scale", type=float, default=0.25)
    ap.add_argument("--crop", default="256x256")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    crop = tuple(int(x) for x in args.crop.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="tep_latency_"))
    if args.ckpt is None:
        from colibri_train.checkpoint import save_checkpoint
        from colibri_train.tep.model import TepNet

        net = TepNet(args.encoder)
        args.ckpt = tmp / "random.pt"
        save_checkpoint(args.ckpt, task_name="tep", model=net, step=0, epoch=0,
                        config={"model": {"encoder": args.encoder}, "image_size": [1280, 720]}, metrics={})
    from colibri_train.export import export_tep

    export_tep(args.ckpt, tmp, check=False)
    torch_det = TepDetector.from_checkpoint(args.ckpt)
    # permissive decoding so that the fine pass always runs (timing, not accuracy)
    settings = DecoderSettings(min_peak=0.0)
    backends = {"torch": torch_det.backend, "onnxruntime": _OnnxBackend(tmp / "tep.onnx", threads=args.threads)}
    rgb = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
    rows = []
    for name, be in backends.items():
        res = {}
        for mode in ("naive", "coarse-to-fine"):
            det = TepDetector(be, settings, (1280, 720), coarse_to_fine=mode != "naive",
                              coarse_scale=args.coarse_scale, crop_size=crop, return_heatmap=True)
            det(rgb)  # warm-up
            ts = []
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                det(rgb)
                ts.append(time.perf_counter() - t0)
            res[mode] = float(np.median(ts)) * 1e3
        rows.append((name, res["naive"], res["coarse-to-fine"], res["naive"] / res["coarse-to-fine"]))
    pre_ms = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        preprocess(rgb)
        pre_ms.append((time.perf_counter() - t0) * 1e3)
    print(f"\nTEP detector latency at 1280x720, CPU, {torch.get_num_threads()} torch threads, coarse scale "
          f"{args.coarse_scale}, crop {crop[0]}x{crop[1]} (median of {args.repeats})\n")
    print("| backend | naive [ms] | coarse-to-fine [ms] | speed-up |")
    print("|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]:.0f} | {r[2]:.0f} | {r[3]:.1f}x |")
    print(f"\n(pre-processing alone: {np.median(pre_ms):.1f} ms; torch/ONNX naive ratio "
          f"{rows[0][1] / rows[1][1]:.2f})")


if __name__ == "__main__":
    main()
