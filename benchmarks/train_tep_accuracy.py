"""TEP accuracy after a fixed CPU training budget on a held-out synthetic split, per loss and
per decoder.

    .venv/bin/python benchmarks/train_tep_accuracy.py [--data DIR] [--budget-s 120] [--losses bce,focal]
        [--sigmas 1] [--encoder resnet34] [--size 160x96] [--n-train 64] [--n-test 32] [--input-size WxH]

Without ``--data`` a small synthetic set (tests/train_fixtures.py: a drawn trocar-like ring at a
known sub-pixel TEP, ~10% negatives) is written to a temp folder; with ``--data`` (e.g. a
``colibri-gen`` dataset) its frames are split by frame id (``--val-fraction``). Each
(loss, sigma) trains for ``--budget-s`` seconds of wall time from scratch with the same seed,
then the best checkpoint is evaluated on the held-out split with every decoder. Prints a
markdown table.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", type=Path, action="append", default=None)
    ap.add_argument("--budget-s", type=float, default=120.0)
    ap.add_argument("--losses", default="bce,focal")
    ap.add_argument("--sigmas", default="1")
    ap.add_argument("--encoder", default="resnet34")
    ap.add_argument("--size", default="160x96")
    ap.add_argument("--n-train", type=int, default=64)
    ap.add_argument("--n-test", type=int, default=32)
    ap.add_argument("--input-size", default=None)
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--out", type=Path, default=None, help="Keep runs here (default: a temp folder).")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    from colibri_train.data import collect_frames, split_frames
    from colibri_train.engine import TrainOptions, train
    from colibri_train.tep.evaluate import evaluate_tep
    from colibri_train.tep.task import TepConfig, TepTask

    work = args.out or Path(tempfile.mkdtemp(prefix="tep_acc_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.data:
        train_dirs = [str(d) for d in args.data]
        recs = collect_frames(train_dirs)
        _, test_recs = split_frames(recs, args.val_fraction, seed=0)
        test_dirs = train_dirs
        split = {"val": [], "val_fraction": args.val_fraction}
        desc = f"{', '.join(train_dirs)} ({len(recs)} frames, {len(test_recs)} held out by frame id)"
    else:
        from train_fixtures import make_tep_dataset

        w, h = (int(x) for x in args.size.split("x"))
        tr = make_tep_dataset(work / "train", n=args.n_train, negatives=max(1, args.n_train // 10), size=(w, h),
                              seed=11)
        te = make_tep_dataset(work / "test", n=args.n_test, negatives=max(1, args.n_test // 10), size=(w, h),
                              seed=12)
        train_dirs, test_dirs = [str(tr)], [str(te)]
        split = {"val": [str(te)]}
        desc = f"synthetic rings {w}x{h}: {args.n_train} train, {args.n_test} held-out (+10% negatives)"
    rows = []
    for loss in args.losses.split(","):
        for sigma in (float(s) for s in args.sigmas.split(",")):
            run = work / f"run_{loss}_s{sigma:g}_{int(time.time())}"
            cfg = TepConfig.model_validate({
                "model": {"encoder": args.encoder}, "loss": loss, "target": {"sigma": sigma},
                "data": {"train": train_dirs, "input_size": None if not args.input_size else
                         [int(x) for x in args.input_size.split("x")], **split},
                "augment": {"p_coarse": 0.0}})
            t0 = time.perf_counter()
            res = train(TepTask(cfg), TrainOptions(out=run, steps=10**9, batch=args.batch, lr=args.lr,
                                                   device=args.device, time_budget_s=args.budget_s, val_every=10**9,
                                                   ckpt_every=10**9, log_every=10, progress=False))
            elapsed = time.perf_counter() - t0
            if args.data:
                ev = evaluate_tep(run / "best.pt", test_dirs, ("subpixel", "centroid", "paper"), device=args.device,
                                  max_frames=None)
                keep = {(str(r.dataset.root), r.frame_id) for r in test_recs}
                ev_frames = [f for f in ev["frames"] if (f["dataset"], f["frame_id"]) in keep]
                import numpy as np

                from colibri_train.tep.metrics import tep_metrics

                gts = [None if f["gt_px"] is None else np.array(f["gt_px"]) for f in ev_frames]
                ev["decoders"] = {d: tep_metrics([None if f[f"{d}_px"] is None else np.array(f[f"{d}_px"])
                                                  for f in ev_frames], gts, tuple(ev["image_size"]))
                                  for d in ("subpixel", "centroid", "paper")}
            else:
                ev = evaluate_tep(run / "best.pt", test_dirs, ("subpixel", "centroid", "paper"), device=args.device)
            for dec, m in ev["decoders"].items():
                rows.append((loss, sigma, res["step"], elapsed, dec, m))
    print(f"\nTEP accuracy after {args.budget_s:g} s of training ({args.device}, {args.encoder}, batch {args.batch}, "
          f"{torch.get_num_threads()} threads) on {desc}\n")
    print("| loss | sigma | steps | decoder | mean px | median px | PCK@2 | PCK@5 | fail (>20px/none) | FP |")
    print("|---|---|---|---|---|---|---|---|---|---|")

    def f(v, fmt="{:.2f}"):
        return "-" if v is None else fmt.format(v)

    for loss, sigma, steps, _, dec, m in rows:
        print(f"| {loss} | {sigma:g} | {steps} | {dec} | {f(m['mean_px'])} | {f(m['median_px'])} | "
              f"{f(m['pck_2px'], '{:.0%}')} | {f(m['pck_5px'], '{:.0%}')} | {f(m['failure_rate'], '{:.0%}')} | "
              f"{f(m['false_positive_rate'], '{:.0%}')} |")


if __name__ == "__main__":
    main()
