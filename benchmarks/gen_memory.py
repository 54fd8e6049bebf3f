"""Resident memory of the colibri-gen workers over a long run (goal: flat within +-5 %).

Runs the real pipeline (worker processes, restart every K frames) and samples every worker's
RSS with psutil. Reports, per run, the RSS after the first frames and at the end, over all
worker processes; with ``--restart-every`` larger than ``--frames`` a single process renders
everything, which shows the raw growth the restarts guard against.

    .venv/bin/python benchmarks/gen_memory.py [--frames 200] [--restart-every 50] [--size 320x180] [--samples 1]
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path


def measure(frames: int, restart_every: int, w: int, h: int, samples: int) -> dict:
    import psutil

    from colibri_core.dataset import read_labels
    from colibri_gen.config import load_gen_config
    from colibri_gen.pipeline import run_render

    cfg = load_gen_config(overrides={"count": frames, "width": w, "height": h, "render": {"samples": samples},
                                     "workers": {"count": 1, "restart_every": restart_every}})
    samples_rss: list[tuple[int, int, float]] = []  # (frames done, pid, rss MB)
    stop = threading.Event()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "ds"

        def poll() -> None:
            me = psutil.Process()
            while not stop.is_set():
                done = len(read_labels(out)) if (out / "labels.jsonl").is_file() else 0
                for k in me.children(recursive=True):
                    try:
                        if "spawn_main" in " ".join(k.cmdline()):
                            samples_rss.append((done, k.pid, k.memory_info().rss / 2**20))
                    except psutil.Error:
                        pass
                time.sleep(0.5)

        th = threading.Thread(target=poll, daemon=True)
        th.start()
        t0 = time.perf_counter()
        run_render(cfg, out, list(range(frames)), progress=False)
        secs = time.perf_counter() - t0
        stop.set()
        th.join()
    import statistics

    med = statistics.median(r for _, _, r in samples_rss)
    samples_rss = [x for x in samples_rss if x[2] >= 0.5 * med]  # drop workers still starting (no bpy yet)
    warm = [r for d, _, r in samples_rss if d >= min(10, frames // 10)]
    first = [r for d, _, r in samples_rss if min(10, frames // 10) <= d <= min(10, frames // 10) + 5] or warm[:5]
    last = [r for d, _, r in samples_rss if d >= frames - 5] or warm[-5:]
    start, end = sum(first) / len(first), sum(last) / len(last)
    return {"frames": frames, "restart_every": restart_every, "start": start, "end": end, "min": min(warm),
            "max": max(warm), "drift": (end - start) / start * 100, "processes": len({p for _, p, _ in samples_rss}),
            "seconds": secs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--restart-every", type=int, default=50)
    ap.add_argument("--size", default="320x180")
    ap.add_argument("--samples", type=int, default=1)
    ap.add_argument("--no-single", action="store_true", help="skip the run without restarts")
    args = ap.parse_args()
    w, h = (int(x) for x in args.size.lower().split("x"))
    runs = [measure(args.frames, args.restart_every, w, h, args.samples)]
    if not args.no_single:
        runs.append(measure(args.frames, args.frames + 1, w, h, args.samples))
    print("| frames | restart every | worker processes | RSS start MB | RSS end MB | min..max MB | drift | s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['frames']} | {r['restart_every']} | {r['processes']} | {r['start']:.0f} | {r['end']:.0f} | "
              f"{r['min']:.0f}..{r['max']:.0f} | {r['drift']:+.1f} % | {r['seconds']:.0f} |")
    print(f"\n(size {args.size}, {args.samples} sample(s); goal: flat within +-5 %)")


if __name__ == "__main__":
    main()
