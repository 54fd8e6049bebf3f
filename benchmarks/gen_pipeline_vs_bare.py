"""Per-frame wall time of the colibri-gen pipeline vs a bare bpy render of the same scene.

Pipeline = sample the frame + move objects / set materials + render to the pass EXR + read it
+ composite the background + distortion warp + post effects + write PNG/EXR files + heatmap.
Bare = ``bpy.ops.render.render(write_still=True)`` of the same scene state, same engine,
samples and resolution, once to the same pass EXR the pipeline reads ("bare EXR", the ratio's
baseline) and once to a PNG ("bare PNG"). All run interleaved in the same process.
Goal: ratio <= 1.10.

    .venv/bin/python benchmarks/gen_pipeline_vs_bare.py [--frames 10] [--sizes 640x360,1280x720] [--samples 4]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--sizes", default="640x360,1280x720")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--engine", default="cycles")
    ap.add_argument("--threads", type=int, default=0, help="Cycles threads (0 = all cores)")
    args = ap.parse_args()

    from colibri_gen.config import load_gen_config
    from colibri_gen.worker import FrameRenderer

    rows = []
    for size in args.sizes.split(","):
        w, h = (int(x) for x in size.lower().split("x"))
        cfg = load_gen_config(overrides={"width": w, "height": h, "render": {
            "samples": args.samples, "engine": args.engine, "threads": args.threads}})
        with tempfile.TemporaryDirectory() as tmp:
            fr = FrameRenderer(cfg, tmp)
            fr.render(0)  # warm-up (BVH, shader compilation)
            t_pipe, t_bare, t_png = [], [], []
            for i in range(1, args.frames + 1):
                t0 = time.perf_counter()
                fr.render(i)  # leaves the scene in frame i's state
                t_pipe.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                fr.renderer.render_bare()
                t_bare.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                fr.renderer.render_bare(Path(tmp) / "bare.png")
                t_png.append(time.perf_counter() - t0)
            fr.close()
        p, b, g = (statistics.median(t) for t in (t_pipe, t_bare, t_png))
        rows.append((size, args.engine, args.samples, args.frames, p * 1e3, b * 1e3, g * 1e3, p / b))
    print("| size | engine | samples | frames | pipeline ms/frame | bare EXR ms/frame | bare PNG ms/frame | ratio |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.0f} | {r[5]:.0f} | {r[6]:.0f} | {r[7]:.3f} |")
    print("\n(medians; ratio goal <= 1.10)")


if __name__ == "__main__":
    main()
