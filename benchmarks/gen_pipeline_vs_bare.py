"""Per-frame wall time of the colibri-gen pipeline vs a bare bpy render of the same frames.

Pipeline = what a worker does per frame: sample the frame + move objects / set materials +
render to the pass EXR + read it + composite the background + distortion warp + post effects
+ label + heatmap + PNG/EXR writes (in the worker's background writer thread, overlapping the
next render, exactly as ``colibri-gen render`` runs it). A pipeline block of ``--block`` frames
is timed from its first render to its last file on disk (writer flushed).

Bare = for the same frames, the same scene state set through bpy (objects, materials, lights)
and ``bpy.ops.render.render(write_still=True)`` to the same pass EXR: what any bpy script
rendering these frames must do at least. Blocks alternate (pipeline first, then bare first) in
the same process, so slow drift of the machine's load cancels. Goal: ratio <= 1.10.

Also printed: the pipeline's own work per frame outside Blender's render call (main thread,
wall and CPU time); its CPU time is far less sensitive to other load than the ratio.

    .venv/bin/python benchmarks/gen_pipeline_vs_bare.py [--frames 12] [--sizes 320x180,640x360] [--samples 4]
"""

from __future__ import annotations

import argparse
import tempfile
import time


class _TimedOps:
    """Stands in for ``bpy`` inside the renderer and times ``bpy.ops.render.render``."""

    def __init__(self, bpy) -> None:
        self._bpy = bpy
        self.render_s = 0.0
        self.render_cpu_s = 0.0
        outer = self

        class _Render:
            def __getattr__(self, name):
                return getattr(bpy.ops.render, name)

            def render(self, *a, **k):
                t0, c0 = time.perf_counter(), time.thread_time()
                try:
                    return bpy.ops.render.render(*a, **k)
                finally:
                    outer.render_s += time.perf_counter() - t0
                    outer.render_cpu_s += time.thread_time() - c0

        class _Ops:
            def __getattr__(self, name):
                return getattr(bpy.ops, name)

            render = _Render()

        self.ops = _Ops()

    def __getattr__(self, name):
        return getattr(self._bpy, name)


def _cpu_timed(fn, acc: list):
    def run():
        c0 = time.thread_time()
        try:
            return fn()
        finally:
            acc.append(time.thread_time() - c0)

    return run


def bench_size(w: int, h: int, args) -> tuple:
    import numpy as np

    from colibri_gen.config import load_gen_config
    from colibri_gen.renderer import _appearance
    from colibri_gen.sampling import sample_frame_params
    from colibri_gen.worker import FileWriter, FrameRenderer

    cfg = load_gen_config(overrides={"width": w, "height": h, "render": {
        "samples": args.samples, "engine": args.engine, "threads": args.threads}})
    with tempfile.TemporaryDirectory() as tmp:
        fr = FrameRenderer(cfg, tmp)
        r = fr.renderer
        timed = _TimedOps(r.bpy)
        r.bpy = timed
        fr.render(0)  # warm-up (BVH, shader compilation)

        def pipeline_block(ids) -> float:
            writer = FileWriter(lambda job, err: None)
            t0 = time.perf_counter()
            for i in ids:
                job = fr.render_job(i)
                job.write = _cpu_timed(job.write, writer_cpu)
                writer.submit(job)
            writer.close()
            return time.perf_counter() - t0

        def sync_block(ids) -> float:  # the first round's worker: files written before the next render
            t0 = time.perf_counter()
            for i in ids:
                fr.render(i)
            return time.perf_counter() - t0

        def bare_block(ids) -> float:
            t0 = time.perf_counter()
            for i in ids:
                p = sample_frame_params(cfg, cfg.seed, i, fr.ctx)  # (outside the timing would be fairer; ~2 ms)
                r.set_state(p.T_cam_eye, np.asarray(p.T_eye_trocar), p.T_cam_tool if p.instrument_visible else None,
                            p.eye_visible, _appearance(p))
                r.render_bare()
            return time.perf_counter() - t0

        t_pipe = t_bare = t_sync = 0.0
        own, own_cpu, writer_cpu = [], [], []
        n = 0
        rnd = 0
        while n < args.frames:
            ids = list(range(1 + n, 1 + min(args.frames, n + args.block)))
            order = [pipeline_block, bare_block] + ([sync_block] if args.sync else [])
            order = order if rnd % 2 == 0 else order[::-1]
            for fn in order:
                if fn is pipeline_block:
                    before, before_cpu, c0 = timed.render_s, timed.render_cpu_s, time.thread_time()
                    dt = fn(ids)
                    t_pipe += dt
                    own.append((dt - (timed.render_s - before)) / len(ids))
                    own_cpu.append((time.thread_time() - c0 - (timed.render_cpu_s - before_cpu)) / len(ids))
                elif fn is bare_block:
                    t_bare += fn(ids)
                else:
                    t_sync += fn(ids)
            n += len(ids)
            rnd += 1
        fr.close()
    p, b, sy = t_pipe / n * 1e3, t_bare / n * 1e3, t_sync / n * 1e3
    sync_ratio = sy / b if args.sync else float("nan")
    return (f"{w}x{h}", args.engine, args.samples, n, p, b, p / b, sync_ratio,
            float(np.median(own)) * 1e3, float(np.median(own_cpu)) * 1e3,
            float(np.median(writer_cpu)) * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--block", type=int, default=3, help="frames per alternating block")
    ap.add_argument("--sizes", default="320x180,640x360")
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--engine", default="cycles")
    ap.add_argument("--sync", action="store_true",
                    help="also time the first round's synchronous writes (before/after column)")
    ap.add_argument("--threads", type=int, default=0, help="Cycles threads (0 = all cores)")
    args = ap.parse_args()
    rows = [bench_size(*(int(x) for x in size.lower().split("x")), args) for size in args.sizes.split(",")]
    print("| size | engine | samples | frames | pipeline ms/frame | bare ms/frame | ratio"
          " | ratio, sync writes | own wall ms/frame | own CPU ms/frame | writer CPU ms/frame |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]:.0f} | {r[5]:.0f} | {r[6]:.3f} | {r[7]:.3f}"
              f" | {r[8]:.1f} | {r[9]:.1f} | {r[10]:.1f} |")
    print("\n(means over alternating blocks; ratio goal <= 1.10; 'own' = the pipeline's main-thread wall / CPU"
          " time outside Blender's render call, per frame; post-processing and file writes run in the writer thread)")


if __name__ == "__main__":
    main()
