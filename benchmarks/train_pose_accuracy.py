"""Axis accuracy on a held-out synthetic split after a fixed CPU budget: plain vs allocentric target.

Both targets get the same data, steps, batch, learning rate and seed (the same compute); the
held-out frames are never trained on. Without ``--data`` a synthetic set of analytic trocar
images (tests/pose_fixtures.py: exact perspective projection of the hub, collar and lumen) is
generated with a wide-angle camera, where off-centre crops see the trocar obliquely; with
``--data DIR`` (e.g. a ``colibri-gen render`` set) its frames are split by frame id.

    .venv/bin/python benchmarks/train_pose_accuracy.py --steps 400 --frames 400 --threads 2
    .venv/bin/python benchmarks/train_pose_accuracy.py --data out/demo/dataset --crop-size 256 --input-size 128

Prints a markdown table (median / mean / p90 error, % under 5 / 10 / 15 deg, wall time).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, action="append", help="dataset folder(s); default: generate")
    ap.add_argument("--frames", type=int, default=300, help="generated frames (train + held-out)")
    ap.add_argument("--held-out", type=float, default=0.2, help="held-out share of frame ids")
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--input-size", type=int, default=64)
    ap.add_argument("--crop-size", type=float, default=None, help="source px (default: 2.2x the hub at 20 mm)")
    ap.add_argument("--targets", default="plain,allocentric")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--device", default="cpu", help="cpu | cuda (training; evaluation runs on the same)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=None, help="keep runs here (default: a temp folder)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    from colibri_infer.axis_regressor import AxisRegressor
    from colibri_train.data import collect_frames, split_frames
    from colibri_train.engine import TrainOptions, train
    from colibri_train.pose.evaluate import evaluate_pose
    from colibri_train.pose.task import PoseTask, load_pose_config

    work = Path(args.out or tempfile.mkdtemp(prefix="pose_bench_"))
    work.mkdir(parents=True, exist_ok=True)
    if args.data:
        data = [str(d) for d in args.data]
        crop_size = args.crop_size or 256.0
        desc = ", ".join(data)
    else:
        from pose_fixtures import make_pose_dataset, tiny_camera

        # 256x192 with f = 200 px: a 65 x 51 deg field of view, so crops near the border see
        # the trocar up to ~40 deg off their optical axis
        cam = tiny_camera(256, 192, f=200.0)
        ds = work / "synthetic"
        if not (ds / "dataset.json").is_file():
            make_pose_dataset(ds, args.frames, seed=args.seed + 100, camera=cam, max_tilt_deg=50.0)
        data = [str(ds)]
        crop_size = args.crop_size or 48.0
        desc = f"generated: {args.frames} frames 256x192, f=200 px, tilt <= 50 deg from the view ray"
    records = collect_frames(data, require="axis")
    train_recs, test_recs = split_frames(records, args.held_out, seed=args.seed)
    rows = []
    for target in args.targets.split(","):
        cfg = load_pose_config(overrides={
            "data": {"train": data, "val_fraction": args.held_out, "split_seed": args.seed},
            "target": {"rotation": target}, "train": {"seed": args.seed},
            "crop": {"size_px": crop_size, "input_size": args.input_size, "reference_width": None}})
        run = work / f"run_{target}"
        if (run / "last.pt").is_file():
            import shutil

            shutil.rmtree(run)
        task = PoseTask(cfg)
        t0 = time.perf_counter()
        train(task, TrainOptions(out=run, steps=args.steps, batch=args.batch, lr=args.lr, seed=args.seed,
                                 val_every=args.steps, ckpt_every=args.steps, log_every=max(1, args.steps // 10),
                                 lr_schedule="cosine", progress=False, device=args.device))
        wall = time.perf_counter() - t0
        reg = AxisRegressor.from_checkpoint(run / "last.pt", device=args.device)
        res = evaluate_pose(reg, data, records=test_recs)
        s = res["summary"]
        rows.append((target, s, wall, res["confidence_error_spearman"]))
    print(f"\nheld-out axis error after {args.steps} steps x batch {args.batch} (same for both targets), "
          f"input {args.input_size} px, crop {crop_size:g} px, {args.device}, {args.threads} thread(s)")
    print(f"data: {desc}; train {len(train_recs)} / held-out {len(test_recs)} frames\n")
    print("| target | n | median deg | mean deg | p90 deg | < 5 deg % | < 10 deg % | < 15 deg % | "
          "conf-error Spearman | train wall s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for target, s, wall, rho in rows:
        print(f"| {target} | {s['n']} | {s['median_deg']:.2f} | {s['mean_deg']:.2f} | {s['p90_deg']:.2f} | "
              f"{s['pct_under_5']:.1f} | {s['pct_under_10']:.1f} | {s['pct_under_15']:.1f} | "
              f"{'-' if rho is None else f'{rho:.2f}'} | {wall:.0f} |")


if __name__ == "__main__":
    main()
