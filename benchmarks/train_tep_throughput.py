"""Training throughput of the TEP detector on CPU (frames/s), per input size.

    .venv/bin/python benchmarks/train_tep_throughput.py [--encoder resnet34] [--sizes 320x320,1280x720]
        [--batch 4] [--steps 5] [--threads N]

One optimizer step = forward + BCE + backward + Adam on random frames (data loading excluded;
the loader's augmentation cost is reported separately per frame). Prints a markdown table.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from colibri_train.augment import AugmentConfig, TepAugment
from colibri_train.tep.losses import heatmap_loss
from colibri_train.tep.model import TepNet


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--encoder", default="resnet34")
    ap.add_argument("--sizes", default="320x320,640x360,1280x720")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--loss", default="bce")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    model = TepNet(args.encoder)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    rows = []
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.split("x"))
        x = torch.rand(args.batch, 3, h, w)
        y = torch.zeros(args.batch, 1, h, w)
        y[:, :, h // 2, w // 2] = 1.0
        times = []
        for i in range(args.warmup + args.steps):
            t0 = time.perf_counter()
            loss = heatmap_loss(args.loss, model(x), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            if i >= args.warmup:
                times.append(time.perf_counter() - t0)
        step_s = float(np.median(times))
        aug = TepAugment(AugmentConfig(), (w, h))
        rgb = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
        rng = np.random.default_rng(1)
        t0 = time.perf_counter()
        for _ in range(5):
            aug(rgb, np.array([640.0, 360.0]), rng)
        aug_ms = (time.perf_counter() - t0) / 5 * 1e3
        rows.append((f"{w}x{h}", args.batch, step_s * 1e3, args.batch / step_s, aug_ms))
    print(f"\nTEP training throughput, CPU, {args.encoder} U-Net, {torch.get_num_threads()} threads, "
          f"loss {args.loss}\n")
    print("| input | batch | step [ms] | frames/s | augmentation [ms/frame] |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.0f} | {r[3]:.2f} | {r[4]:.1f} |")


if __name__ == "__main__":
    main()
