"""Watchdog soak: the host heartbeat against the simulated robot over a pty, drives enabled, while
both cores are busy (inference-like load in other processes and in the host process itself).

    .venv/bin/python benchmarks/robot_watchdog_soak.py --minutes 5 --load 2 [--models DIR]
        [--heartbeat process|thread] [--no-realtime] [--gil-threads 1] [--json out.json]

The sim-robot runs as its own process (like the controller, with its own CPU: SCHED_FIFO when
allowed, ``--device-normal`` to leave it at normal priority). The host enables and homes the
robot, then runs a 30 Hz "perception + planner" loop: inference (the learned perception on
1280x720 frames with ``--models``, else numpy work of similar size; the GIL is released), a
pure-Python planner-like step (the GIL held), ``state()`` and a zero ``VEL``. ``--load N`` starts
N busy processes (numpy matmul + pure Python); ``--gil-threads K`` adds K pure-Python threads to
the host process (the worst case for a heartbeat thread).

Reported: the gaps between frames on the wire (what the device watchdog sees: the link
process's own figures, or the host's for ``--heartbeat thread``) p50 / p99 / max and the count
over 50 ms; the host's own request gaps; watchdog trips (device count and STAT? seen by the
host); the device's longest gap while enabled. A trip is cleared (CLR keeps the homing) and the
soak goes on.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import re
import signal
import threading
import time
from pathlib import Path

import numpy as np


def busy_worker(stop_at: float) -> None:
    """A core's worth of inference-like work: matmuls (BLAS, 1 thread) and pure Python."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    rng = np.random.default_rng(os.getpid())
    a = rng.random((256, 256), dtype=np.float32)
    while time.monotonic() < stop_at:
        for _ in range(20):
            a = np.tanh(a @ a.T * 0.01)
        x = 0
        for i in range(20_000):
            x += i * i


def gil_hog(stop: threading.Event) -> None:
    while not stop.is_set():
        x = 0
        for i in range(10_000):
            x += i


def planner_like(ms: float) -> None:
    """Pure Python for ``ms`` milliseconds (holds the GIL like the planner's small-matrix math)."""
    t_end = time.perf_counter() + ms / 1000.0
    x = 0.0
    while time.perf_counter() < t_end:
        for i in range(200):
            x += (i * 0.5) ** 0.5


class Inference:
    """The learned perception on 1280x720 frames (``models``), or numpy work of similar size."""

    def __init__(self, models: str | None) -> None:
        self.percept = None
        self.rgb = np.random.default_rng(0).integers(0, 255, (720, 1280, 3), dtype=np.uint8)
        self.n = 0
        if models:
            from colibri_core.camera import CameraModel
            from colibri_core.config import default_config_path
            from colibri_core.schemas import load_trocar_config
            from colibri_dock.config import load_dock_config
            from colibri_dock.perception import make_perception

            cfg = load_dock_config()   # what `colibri-dock run` uses (configs/dock/default.yaml)
            cam = CameraModel.from_yaml(default_config_path("camera.yaml"))
            self.percept = make_perception("learned", cam, load_trocar_config(None).trocar, cfg.perception,
                                           models_dir=models)

    def __call__(self) -> None:
        self.n += 1
        if self.percept is not None:
            from colibri_dock.cameras.base import Frame

            self.percept.process(frame=Frame(self.rgb, time.monotonic(), self.n), now=time.monotonic())
            return
        small = self.rgb[::4, ::4, 0].astype(np.float32)
        np.fft.irfft2(np.fft.rfft2(small) * 0.5)


def device_summary(stderr_text: str) -> dict:
    m = re.search(r"watchdog (\d+) ms fired (\d+)x, longest gap while enabled ([\d.]+) ms", stderr_text)
    if not m:
        return {}
    return {"watchdog_ms": int(m.group(1)), "watchdog_fires": int(m.group(2)), "max_gap_ms": float(m.group(3))}


def soak(args) -> dict:  # noqa: C901 - one measurement, top to bottom
    from colibri_dock.robot.client import LinkConfig
    from colibri_dock.robot.serial_robot import SerialRobot
    from colibri_dock.robot.sim_server import start_sim_robot

    sim = start_sim_robot("pty", in_thread=False)
    device_priority = "normal"
    if not args.device_normal:
        try:
            os.sched_setscheduler(sim.process.pid, os.SCHED_FIFO, os.sched_param(20))
            device_priority = "SCHED_FIFO 20"
        except (AttributeError, OSError):
            pass
    link = LinkConfig(heartbeat=args.heartbeat, realtime_heartbeat=not args.no_realtime)
    robot = SerialRobot(sim.url, link=link)
    infer = Inference(args.models)
    stop_at = time.monotonic() + args.minutes * 60.0 + 5.0
    workers = [mp.get_context("spawn").Process(target=busy_worker, args=(stop_at,), daemon=True)
               for _ in range(args.load)]
    hog_stop = threading.Event()
    hogs = [threading.Thread(target=gil_hog, args=(hog_stop,), daemon=True) for _ in range(args.gil_threads)]
    load0 = os.getloadavg()
    trips_seen = cycles = 0
    loop_periods = []
    try:
        robot.connect()
        robot.enable(True)
        robot.home(timeout_s=30)
        for w in workers:
            w.start()
        for h in hogs:
            h.start()
        time.sleep(1.0)
        t0 = time.monotonic()
        t_end = t0 + args.minutes * 60.0
        last = time.monotonic()
        while time.monotonic() < t_end:
            infer()
            planner_like(args.planner_ms)
            st = robot.state()
            if st.watchdog or st.fault:
                trips_seen += 1
                robot.clear()  # a watchdog stop keeps the homing
                robot.enable(True)
            else:
                robot.velocity(np.zeros(5), 0.07)
            cycles += 1
            now = time.monotonic()
            loop_periods.append(now - last)
            last = now
            delay = 1 / 30 - (time.monotonic() - now)
            if delay > 0:
                time.sleep(delay)
        elapsed = time.monotonic() - t0
        stats = robot.link_stats()
        host = robot.client.tx_gaps.summary()
        host_over = robot.client.tx_gaps.over(0.05)
        if args.heartbeat == "thread":
            stats["wire_gaps"], stats["wire_gaps_over_50ms"] = host, host_over
        robot.enable(False)
    finally:
        hog_stop.set()
        for w in workers:
            w.terminate()
        robot.close()
        err_path = Path(sim._tmpdir.name) / "stderr.txt"
        sim.process.send_signal(signal.SIGTERM)
        sim.process.wait(timeout=20)
        device = device_summary(err_path.read_text(errors="replace"))
        sim.stop()
    lp = np.array(loop_periods) * 1000
    return {"date": time.strftime("%Y-%m-%d %H:%M"), "minutes": round(elapsed / 60, 2), "heartbeat": args.heartbeat,
            "heartbeat_priority": stats.get("priority", robot.heartbeat_priority), "device_priority": device_priority,
            "load_processes": args.load, "gil_threads": args.gil_threads,
            "inference": "learned" if args.models else "numpy", "loadavg_before": load0,
            "loadavg_after": os.getloadavg(),
            "wire_gaps": stats.get("wire_gaps"), "wire_gaps_over_50ms": stats.get("wire_gaps_over_50ms"),
            "heartbeats": stats.get("heartbeats"), "host_request_gaps": host, "host_request_gaps_over_50ms": host_over,
            "trips_seen_by_host": trips_seen, "device": device, "host_cycles": cycles,
            "host_loop_ms_p50_p99_max": [float(np.percentile(lp, 50)), float(np.percentile(lp, 99)), float(lp.max())]}


def markdown_row(r: dict) -> str:
    w, h, d = r["wire_gaps"] or {}, r["host_request_gaps"], r["device"]
    la = r["loadavg_before"][0], r["loadavg_after"][0]
    return (f"| {r['heartbeat']} ({r['heartbeat_priority']}) | {r['minutes']:.1f} | {r['load_processes']} + "
            f"{r['gil_threads']} GIL, {r['inference']}; load avg {la[0]:.1f} -> {la[1]:.1f} | "
            f"{w.get('p50_ms', 0):.1f} / {w.get('p99_ms', 0):.1f} / {w.get('max_ms', 0):.1f} | "
            f"{r['wire_gaps_over_50ms']} | {h['p50_ms']:.1f} / {h['p99_ms']:.1f} / {h['max_ms']:.1f} | "
            f"{d.get('watchdog_fires', '?')} ({r['trips_seen_by_host']} seen) | "
            f"{d.get('max_gap_ms', float('nan')):.1f} |")


HEADER = ("| heartbeat | minutes | load | wire gaps ms p50 / p99 / max | wire gaps > 50 ms | host request gaps ms "
          "p50 / p99 / max | watchdog trips | device's longest gap ms |\n|---|---|---|---|---|---|---|---|")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--load", type=int, default=2, help="busy processes (inference-like)")
    ap.add_argument("--gil-threads", type=int, default=0, help="pure-Python threads in the host process")
    ap.add_argument("--models", default=None, help="exported models: the learned perception in the host loop")
    ap.add_argument("--heartbeat", choices=("process", "thread"), default="process")
    ap.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO for the heartbeat")
    ap.add_argument("--device-normal", action="store_true", help="the sim-robot at normal priority")
    ap.add_argument("--planner-ms", type=float, default=8.0, help="pure-Python work per host cycle")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args()
    r = soak(args)
    print(HEADER)
    print(markdown_row(r))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=2))


if __name__ == "__main__":
    main()
