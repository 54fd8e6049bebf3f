"""Robot link benchmarks: codec speed, in-process SimRobot cycle rate, serial round trips over a
pty and TCP, and a fault-injection run. Prints markdown tables.

    .venv/bin/python benchmarks/robot_bench.py [--quick]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from colibri_dock.clock import SimClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.faults import FaultConfig
from colibri_dock.robot.serial_robot import SerialRobot
from colibri_dock.robot.sim_robot import SimRobot
from colibri_dock.robot.sim_server import start_sim_robot
from colibri_dock.safety import SafetyLayer


def pct(xs, p):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(p / 100 * (len(xs) - 1))))]


def bench_codec(n):
    frame = P.encode_request(1234, "MOVA", [1500000, -250000, 2000000, 17453, 0, 2000000])
    t0 = time.perf_counter()
    for i in range(n):
        P.encode_request(i % 65536, "MOVA", [1500000, -250000, 2000000, 17453, 0, 2000000])
    t_enc = (time.perf_counter() - t0) / n
    t0 = time.perf_counter()
    for _ in range(n):
        P.parse_request(frame)
    t_dec = (time.perf_counter() - t0) / n
    return t_enc, t_dec


def bench_sim_cycle(n):
    clock = SimClock()
    robot = SimRobot(clock=clock)
    robot.bring_up(np.array([0, 0, 2.0, 0, 0]))
    layer = SafetyLayer(robot, None, clock)
    t0 = time.perf_counter()
    for i in range(n):
        layer.state()
        v = 0.5 * np.sin(i / 50.0)
        layer.velocity(np.array([v, 0, 0, 0, 0]), 0.05, perception_time=clock.now())
        clock.advance(1 / 30)
    wall = time.perf_counter() - t0
    return wall / n, clock.now() / wall


def bench_serial(transport, n):
    with start_sim_robot(transport) as sim:
        robot = SerialRobot(sim.url, heartbeat_s=None)
        robot.connect()
        ping, state = [], []
        for _ in range(n):
            t0 = time.perf_counter()
            robot.ping()
            ping.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            robot.state()
            state.append(time.perf_counter() - t0)
        robot.close()
    return ping, state


def bench_faults(n):
    clock = SimClock()
    faults = FaultConfig(drop_p=0.05, corrupt_p=0.05, delay_ms=60.0, seed=3)
    robot = SimRobot(clock=clock, faults=faults, link_loss_after=10_000)
    robot.connect()
    robot.request("WDG", 5000)
    ok = err = 0
    t0 = time.perf_counter()
    for _ in range(n):
        try:
            robot.request("STAT?")
            ok += 1
        except RobotError:
            err += 1
    wall = time.perf_counter() - t0
    s = robot.client.stats
    return ok, err, s, wall


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    k = 0.2 if args.quick else 1.0
    enc, dec = bench_codec(int(20000 * k))
    cyc, rt = bench_sim_cycle(int(3000 * k))
    print("| measurement | value |\n|---|---|")
    print(f"| encode MOVA frame | {enc * 1e6:.1f} us |")
    print(f"| parse MOVA frame | {dec * 1e6:.1f} us |")
    print(f"| SimRobot + SafetyLayer cycle (state + velocity, SimClock) | {cyc * 1e3:.3f} ms "
          f"({rt:.0f}x real time at 30 Hz) |")
    print()
    print("| link | PING median | PING p95 | state() median | state() p95 |\n|---|---|---|---|---|")
    for tr in ("pty", "tcp"):
        ping, state = bench_serial(tr, int(300 * k))
        print(f"| {tr} (sim-robot thread) | {statistics.median(ping) * 1e3:.2f} ms | {pct(ping, 95) * 1e3:.2f} ms "
              f"| {statistics.median(state) * 1e3:.2f} ms | {pct(state, 95) * 1e3:.2f} ms |")
    print()
    ok, err, s, wall = bench_faults(int(10000 * k))
    print("| fault injection (drop 5 %, corrupt 5 %, delay 0-60 ms, in-process) | value |\n|---|---|")
    print(f"| requests ok / failed (TIMEOUT) | {ok} / {err} |")
    print(f"| attempts, retries, stale replies discarded | {s['attempts']}, {s['retries']}, {s['stale']} |")
    print(f"| wall time | {wall:.2f} s |")


if __name__ == "__main__":
    main()
