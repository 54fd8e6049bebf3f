"""Throughput of ``colibri-gen render`` (frames/s) at 1 and 2 workers, worker start-up included.

    .venv/bin/python benchmarks/gen_throughput.py [--frames 24] [--size 640x360] [--samples 4] [--workers 1,2]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--size", default="640x360")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--workers", default="1,2")
    ap.add_argument("--threads", type=int, default=1, help="Cycles threads per worker")
    args = ap.parse_args()
    from colibri_gen.config import load_gen_config
    from colibri_gen.pipeline import run_render

    w, h = (int(x) for x in args.size.lower().split("x"))
    rows = []
    for n in (int(x) for x in args.workers.split(",")):
        cfg = load_gen_config(overrides={"count": args.frames, "width": w, "height": h,
                                         "render": {"samples": args.samples, "threads": args.threads},
                                         "workers": {"count": n}})
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            s = run_render(cfg, Path(tmp) / "ds", list(range(args.frames)), progress=False)
            secs = time.perf_counter() - t0
        rows.append((n, s.written, secs, s.written / secs))
    print("| workers | frames | size | samples | wall s | frames/s | speed-up |")
    print("|---|---|---|---|---|---|---|")
    for n, f, secs, fps in rows:
        print(f"| {n} | {f} | {args.size} | {args.samples} | {secs:.1f} | {fps:.2f} | {fps / rows[0][3]:.2f} |")


if __name__ == "__main__":
    main()
