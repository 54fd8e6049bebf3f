"""Axis-regressor latency per crop on CPU: torch vs ONNX Runtime, with and without the flip check.

Times the whole ``AxisRegressor.__call__`` on a 1280x720 frame (crop + resample + network +
post-processing) and the network alone, for an untrained model of the configured size (the
weights do not change the cost).

    .venv/bin/python benchmarks/train_pose_latency.py --input-size 128 --threads 2 --repeats 30

Prints a markdown table (median and p90 ms).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _time(fn, repeats: int, warmup: int = 3) -> tuple[float, float]:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)), 1e3 * float(np.percentile(ts, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--input-size", type=int, action="append", help="network input side(s); default 128 and 64")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    sizes = args.input_size or [128, 64]

    import torch

    torch.set_num_threads(args.threads)
    from colibri_core.camera import CameraModel
    from colibri_core.config import default_config_path
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_train.checkpoint import save_checkpoint
    from colibri_train.pose.export import export_pose
    from colibri_train.pose.model import AxisNet

    cam = CameraModel.from_yaml(default_config_path("camera.yaml"))
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, size=(cam.height, cam.width, 3), dtype=np.uint8)
    tep = np.array([700.3, 340.8])
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            cfg = {"task": "pose", "target": "plain", "crop": {"size_px": 256.0, "input_size": n,
                                                                "reference_width": 1280},
                   "model": {"hidden": 256, "dropout": 0.0}}
            ckpt = Path(tmp) / f"pose_{n}.pt"
            save_checkpoint(ckpt, task_name="pose", model=AxisNet(), step=0, epoch=0, config=cfg, metrics={})
            export_pose(ckpt, Path(tmp) / f"export_{n}", check=False)
            for backend in ("torch", "onnx"):
                for flip in (False, True):
                    if backend == "torch":
                        reg = AxisRegressor.from_checkpoint(ckpt, flip_check=flip)
                    else:
                        reg = AxisRegressor.from_export(Path(tmp) / f"export_{n}", flip_check=flip,
                                                        threads=args.threads)
                    x, _ = reg.prepare(frame, tep, cam)
                    net = _time(lambda reg=reg, x=x: reg.infer(x), args.repeats)
                    full = _time(lambda reg=reg: reg(frame, tep, cam), args.repeats)
                    rows.append((n, backend, "yes" if flip else "no", net, full))
    print(f"\naxis regressor latency on CPU, {args.threads} thread(s), 1280x720 frame, crop 256 px, "
          f"{args.repeats} repeats\n")
    print("| input | backend | flip check | network median ms | network p90 ms | call median ms | call p90 ms |")
    print("|---|---|---|---|---|---|---|")
    for n, backend, flip, net, full in rows:
        print(f"| {n} | {backend} | {flip} | {net[0]:.1f} | {net[1]:.1f} | {full[0]:.1f} | {full[1]:.1f} |")


if __name__ == "__main__":
    main()
