"""Does the live view slow the control loop? The docking loop's rate with no view, and with the
view served to 0, 1 and 3 viewers (separate processes polling state + frames like the page).

* unpaced: the in-process simulation as fast as it goes (cycles per wall second): any work
  the view puts on the loop's thread (or its GIL) shows here first.
* real time: the same loop kept at 1x real time (30 Hz), the spread of its cycle periods and
  the cycles later than 1.5 periods.

Configurations are interleaved round by round (the machine may be shared). Usage:
``python benchmarks/dock_view_rate.py [--rounds 3] [--trials 3] [--out benchmarks/results/dock_view.md]``
and ``--screenshot docs/img/live_view.png`` for the documentation's picture of the page.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import statistics
import time
import urllib.request
from pathlib import Path

import numpy as np

from colibri_dock.config import DockConfig
from colibri_dock.sim.trial import run_simulation
from colibri_dock.view import LiveView


def _viewer(url: str, stop, counts, slot: int) -> None:
    """A page's traffic: frames as soon as the server has a newer one, states at 10 Hz."""
    import threading

    def loop(path: str, index: int) -> None:
        seq = 0
        while not stop.is_set():
            try:
                with urllib.request.urlopen(f"{url}{path}?after={seq}", timeout=5) as r:
                    body = r.read()
                    if path == "frame.jpg":
                        seq = int(r.headers.get("X-Seq") or seq)
                    else:
                        seq = json.loads(body).get("seq", seq)
                counts[2 * slot + index] += 1
                if path == "state.json":
                    time.sleep(0.1)  # the page reads the numbers at 10 Hz
            except OSError:
                time.sleep(0.1)

    threads = [threading.Thread(target=loop, args=(p, i), daemon=True) for i, p in enumerate(("frame.jpg",
                                                                                               "state.json"))]
    for t in threads:
        t.start()
    stop.wait()


def _external_view(url_out, stop) -> None:
    """The view's server in a process of its own, re-publishing one docking snapshot at 30 Hz:
    the same encoding and serving work, none of it in the loop's process (a control for what the
    CPU load alone does to the loop)."""
    from colibri_dock.view import ViewPublisher, ViewServer

    pub = ViewPublisher(max_rate_hz=0)
    run_simulation(DockConfig(), 1, 7, perception="noisy", observer=pub)
    snap = pub.slot.get()[1]
    with ViewServer(pub.slot, "127.0.0.1", 0) as server:
        url_out.put(server.url)
        while not stop.is_set():
            pub.slot.put(snap)
            time.sleep(1 / 30)


class _Periods:
    """An observer wrapper that records the wall time of each cycle."""

    def __init__(self, inner) -> None:
        self.inner, self.walls, self.cpu_s = inner, [], 0.0

    def __call__(self, **cycle) -> None:
        self.walls.append(time.perf_counter())
        if self.inner is not None:
            c0 = time.thread_time()
            self.inner(**cycle)
            self.cpu_s += time.thread_time() - c0


def measure(viewers: int | None, trials: int, pace: float, external: bool = False) -> dict:
    """One configuration: ``viewers`` None = no view at all; ``external``: no view in the loop's
    process, the viewers load a server in another process (:func:`_external_view`)."""
    cfg = DockConfig()
    view = LiveView("127.0.0.1:0", pace=pace) if viewers is not None and not external else None
    stop = mp.Event()
    url = view.url if view else None
    procs = []
    if external:
        q = mp.Queue()
        procs.append(mp.Process(target=_external_view, args=(q, stop), daemon=True))
        procs[0].start()
        url = q.get(timeout=120)
    counts = mp.Array("i", 2 * max(viewers or 0, 1))
    procs += [mp.Process(target=_viewer, args=(url, stop, counts, i), daemon=True) for i in range(viewers or 0)]
    for p in procs:
        if not p.is_alive() and p.exitcode is None:
            p.start()
    periods = _Periods(view.publisher if view else None)
    if pace > 0 and view is None:
        from colibri_dock.view import ViewPublisher

        periods.inner = ViewPublisher(pace=pace, max_rate_hz=1e-9)  # pacing only, nothing published
    try:
        if procs:
            time.sleep(1.0)  # the viewers are connected and polling
        t0 = time.perf_counter()
        results = run_simulation(cfg, trials, 7, perception="noisy", observer=periods)
        wall = time.perf_counter() - t0
    finally:
        stop.set()
        for p in procs:
            p.join(5)
        if view is not None:
            view.close()
    cycles = sum(r.cycles for r in results)
    dt = np.diff(periods.walls) * 1000.0
    dt = dt[dt < 500.0]  # leave out the gaps between trials (set-up of the next one)
    nominal = 1000.0 / cfg.control.rate_hz
    frames = sum(counts[2 * i] for i in range(viewers or 0))
    return {"viewers": viewers, "cycles": cycles, "wall_s": wall, "rate_hz": cycles / wall,
            "p50_ms": float(np.percentile(dt, 50)), "p99_ms": float(np.percentile(dt, 99)),
            "late": int(np.sum(dt > 1.5 * nominal)), "docked": sum(r.success for r in results), "trials": trials,
            "frames_per_viewer_s": frames / max(viewers or 1, 1) / wall if viewers else 0.0,
            "encoded": view.server.cache.encoded if view else 0,
            "observer_us": 1e6 * periods.cpu_s / max(cycles, 1) if view else 0.0,
            "load": os.getloadavg()[0]}


def _table(rows: dict, title: str, paced: bool) -> list[str]:
    out = [f"### {title}", ""]
    if paced:
        out += ["| view | cycles | period p50 (ms) | period p99 (ms) | cycles late > 1.5 periods "
                "| frames/s per viewer | load average |", "|---|---|---|---|---|---|---|"]
    else:
        out += ["| view | cycles/s median (min-max over rounds) | docked | frames/s per viewer | JPEGs encoded "
                "| view's CPU on the loop thread (us/cycle) | load average |", "|---|---|---|---|---|---|---|"]
    for name, runs in rows.items():
        rate = [r["rate_hz"] for r in runs]
        if paced:
            p50 = statistics.median(r["p50_ms"] for r in runs)
            out.append(f"| {name} | {sum(r['cycles'] for r in runs)} | {p50:.1f}"
                       f" | {statistics.median(r['p99_ms'] for r in runs):.1f} | {sum(r['late'] for r in runs)} | "
                       f"{statistics.median(r['frames_per_viewer_s'] for r in runs):.1f} | "
                       f"{min(r['load'] for r in runs):.1f}-{max(r['load'] for r in runs):.1f} |")
        else:
            out.append(f"| {name} | {statistics.median(rate):.0f} ({min(rate):.0f}-{max(rate):.0f}) | "
                       f"{sum(r['docked'] for r in runs)}/{sum(r['trials'] for r in runs)} | "
                       f"{statistics.median(r['frames_per_viewer_s'] for r in runs):.1f} | "
                       f"{sum(r['encoded'] for r in runs)} | {statistics.median(r['observer_us'] for r in runs):.0f} | "
                       f"{min(r['load'] for r in runs):.1f}-{max(r['load'] for r in runs):.1f} |")
    return out + [""]


def screenshot(path: Path, seed: int = 2, at_stage: str = "approach", width: int = 1200, height: int = 680) -> Path:
    """A PNG of the page during a simulated docking (1x real time, noisy perception)."""
    import threading

    from colibri_dock.view.browser import HeadlessChromium

    with LiveView("127.0.0.1:0", pace=1.0, label="simulated docking") as view, \
            HeadlessChromium(width, height) as browser:
        run = threading.Thread(target=run_simulation, args=(DockConfig(), 1, seed),
                               kwargs={"perception": "noisy", "observer": view.publisher}, daemon=True)
        run.start()
        browser.goto(view.url)
        browser.wait_for(f"document.body.dataset.stage === '{at_stage}' && "
                         "document.getElementById('dist').textContent.startsWith('4')", timeout_s=60, poll_s=0.02)
        time.sleep(0.15)
        browser.screenshot(path)
        run.join(60)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--trials", type=int, default=3, help="Trials per unpaced measurement.")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--screenshot", type=Path, default=None)
    a = ap.parse_args()
    if a.screenshot is not None:
        print(f"wrote {screenshot(a.screenshot)}")
        return
    configs = {"no view": (None, False), "view, 0 viewers": (0, False), "view, 1 viewer": (1, False),
               "view, 3 viewers": (3, False), "no view; 3 viewers of a server in another process": (3, True)}
    unpaced: dict = {k: [] for k in configs}
    paced: dict = {k: [] for k in configs}
    for rnd in range(a.rounds):
        for name, (v, ext) in configs.items():
            unpaced[name].append(measure(v, a.trials, pace=0.0, external=ext))
            print(f"round {rnd} unpaced {name}: {unpaced[name][-1]['rate_hz']:.0f} cycles/s", flush=True)
        for name, (v, ext) in configs.items():
            paced[name].append(measure(v, 1, pace=1.0, external=ext))
            r = paced[name][-1]
            print(f"round {rnd} real time {name}: p99 {r['p99_ms']:.1f} ms, late {r['late']}, "
                  f"{r['frames_per_viewer_s']:.1f} frames/s per viewer", flush=True)
    lines = ["# Live view vs the control loop (issue 16)", "",
             f"`python benchmarks/dock_view_rate.py --rounds {a.rounds} --trials {a.trials}`, "
             f"{time.strftime('%Y-%m-%d')}, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
             "noisy perception, in-process robot, seed 7; viewers are separate processes fetching frames as "
             "fast as the server gives them and states at 10 Hz (the page's traffic); the server encodes at most 15 "
             "JPEGs/s whatever the number of viewers.", ""]
    lines += _table(unpaced, f"Unpaced loop ({a.trials} trials per round)", paced=False)
    lines += _table(paced, "Real-time loop (1 trial per round, 30 Hz)", paced=True)
    text = "\n".join(lines)
    print(text)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
