"""The simulated robot as a serial endpoint: a pty (``os.openpty``) or a TCP server.

``colibri-dock sim-robot --pty`` / ``--tcp HOST:PORT`` runs :class:`SimRobotServer` in the
foreground; tests and ``colibri-dock sim --robot serial`` use :func:`start_sim_robot`::

    with start_sim_robot("pty") as sim:          # in a thread of this process (fast)
        robot = SerialRobot(sim.url); robot.connect(); ...
        sim.device                                # the DeviceModel (thread mode only)
    sim = start_sim_robot("tcp", in_thread=False)  # a `colibri-dock sim-robot` subprocess
    sim.url; sim.stop()

The device runs on the wall clock (the host on the other end does). Replies are delayed /
dropped / corrupted per :class:`~colibri_dock.robot.faults.FaultConfig`. TCP binds
127.0.0.1 by default and serves one client at a time (a new connection replaces the old one).
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import os
import select
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tty
from pathlib import Path

import numpy as np

from colibri_core.config import save_config
from colibri_core.schemas import RobotConfig
from colibri_dock.clock import WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.device_model import DeviceModel
from colibri_dock.robot.faults import FaultConfig, LossyChannel


class SimRobotServer:
    """Serves a :class:`DeviceModel` over a pty or a TCP socket until :meth:`stop`."""

    def __init__(self, transport: str = "pty", host: str = "127.0.0.1", port: int = 0,
                 config: RobotConfig | None = None, faults: FaultConfig | None = None,
                 initial_q: np.ndarray | None = None) -> None:
        if transport not in ("pty", "tcp"):
            raise ValueError(f"transport must be 'pty' or 'tcp', got {transport!r}")
        self.transport = transport
        self.clock = WallClock()
        self.faults = faults or FaultConfig()
        self.device = DeviceModel(config, self.clock, self.faults, initial_q=initial_q)
        self.channel = LossyChannel(self.faults, t0=self.clock.now())
        self._stop = threading.Event()
        self._pending: list[tuple[float, int, int, bytes]] = []  # (due, n, connection id, bytes)
        self._n = itertools.count()
        self._conn: socket.socket | None = None
        self._conn_id = 0
        self._splitter = P.LineSplitter()
        self.frames_in = 0
        self._master = self._slave = -1
        if transport == "pty":
            self._master, self._slave = os.openpty()
            tty.setraw(self._slave)  # no echo, no line discipline
            os.set_blocking(self._master, False)
            self.url = os.ttyname(self._slave)
            self._listener = None
        else:
            self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(1)
            h, p = self._listener.getsockname()[:2]
            self.url = f"socket://{h}:{p}"

    # ---- I/O ---------------------------------------------------------------------------------
    def _on_bytes(self, data: bytes) -> None:
        """Frames found since the device was last advanced arrived in between: when this
        process was not scheduled (a loaded machine) they are stamped evenly over that window,
        as a controller's UART would have seen them, so the simulator's own lateness does not
        trip the device watchdog (a host that really went quiet still does)."""
        lines = self._splitter.feed(data)
        now = self.clock.now()
        t_seen = min(self.device.t, now)
        for k, line in enumerate(lines):
            self.frames_in += 1
            t = t_seen + (now - t_seen) * (k + 1) / len(lines)
            req = self.channel.to_device(line + b"\n", t)
            if req is None:
                continue
            for part in req.split(b"\n"):
                if not part:
                    continue
                reply = self.device.handle_line(part, t)
                if reply is None:
                    continue
                out, delay = self.channel.to_host(reply, t)
                if out is not None:
                    heapq.heappush(self._pending, (t + delay, next(self._n), self._conn_id, out))

    def _send(self, data: bytes) -> None:
        try:
            if self.transport == "pty":
                os.write(self._master, data)
            elif self._conn is not None:
                self._conn.sendall(data)
        except OSError:
            pass  # the host is gone; it will time out

    def _flush_due(self) -> float:
        now = self.clock.now()
        while self._pending and self._pending[0][0] <= now:
            _, _, cid, data = heapq.heappop(self._pending)
            if cid == self._conn_id:
                self._send(data)
        return self._pending[0][0] - now if self._pending else 0.01

    def serve_forever(self, max_seconds: float | None = None) -> None:
        t_end = None if max_seconds is None else time.monotonic() + max_seconds
        while not self._stop.is_set():
            if t_end is not None and time.monotonic() >= t_end:
                break
            wait = max(0.0, min(0.01, self._flush_due()))
            fds = []
            if self.transport == "pty":
                fds = [self._master]
            else:
                fds = [self._listener] + ([self._conn] if self._conn is not None else [])
            t_call = self.clock.now()
            try:
                ready, _, _ = select.select(fds, [], [], wait)
            except (OSError, ValueError):
                break
            for fd in ready:
                if fd is self._listener:
                    conn, _ = self._listener.accept()
                    conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                    if self._conn is not None:
                        with contextlib.suppress(OSError):
                            self._conn.close()
                    self._conn = conn
                    self._conn_id += 1
                    self._splitter = P.LineSplitter()
                    continue
                try:
                    data = os.read(self._master, 4096) if fd is not self._conn else self._conn.recv(4096)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    data = b""
                if not data:
                    if self.transport == "tcp" and self._conn is not None:
                        with contextlib.suppress(OSError):
                            self._conn.close()
                        self._conn = None
                    continue
                self._on_bytes(data)
            if not ready:  # known quiet until t_call + wait (later: maybe only this thread was not running)
                self.device.advance(min(self.clock.now(), t_call + wait))
        self.close()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        if self.transport == "pty":
            for fd in (self._master, self._slave):
                with contextlib.suppress(OSError):
                    os.close(fd)
            self._master = self._slave = -1
        else:
            for s in (self._conn, self._listener):
                if s is not None:
                    with contextlib.suppress(OSError):
                        s.close()
            self._conn = None


class SimRobotHandle:
    """A running simulated robot: ``url`` to connect to, ``stop()``; ``device`` in thread mode."""

    def __init__(self, url: str, server: SimRobotServer | None = None, thread: threading.Thread | None = None,
                 process: subprocess.Popen | None = None, tmpdir: tempfile.TemporaryDirectory | None = None) -> None:
        self.url = url
        self.server = server
        self.device = server.device if server is not None else None
        self._thread = thread
        self.process = process
        self._tmpdir = tmpdir

    def stop(self, timeout_s: float = 5.0) -> None:
        if self.server is not None:
            self.server.stop()
            if self._thread is not None:
                self._thread.join(timeout=timeout_s)
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=timeout_s)
        if self.process is not None and self.process.stdout is not None:
            self.process.stdout.close()
        if self._tmpdir is not None:
            self._tmpdir.cleanup()
            self._tmpdir = None

    def __enter__(self) -> SimRobotHandle:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def fault_flags(faults: FaultConfig) -> list[str]:
    """``sim-robot`` command-line flags reproducing ``faults``."""
    f, out = faults, []
    pairs = [("--drop", f.drop_p, 0.0), ("--corrupt", f.corrupt_p, 0.0), ("--delay-ms", f.delay_ms, 0.0),
             ("--link-down-after-s", f.link_down_after_s, None), ("--link-down-for-s", f.link_down_for_s, None),
             ("--stall-axis", f.stall_axis, None),
             ("--stall-after-s", f.stall_after_s, 0.0), ("--fault-at-s", f.fault_at_s, None),
             ("--limit-axis", f.limit_axis, None), ("--limit-at-s", f.limit_at_s, 0.0), ("--seed", f.seed, 0)]
    for flag, value, default in pairs:
        if value != default:
            out += [flag, str(value)]
    for verb in f.fail_verbs:
        out += ["--fail-verb", verb]
    if f.fail_verbs:
        out += ["--fail-p", str(f.fail_p), "--fail-code", f.fail_code]
    return out


def start_sim_robot(transport: str = "pty", config: RobotConfig | None = None, faults: FaultConfig | None = None,
                    in_thread: bool = True, *, host: str = "127.0.0.1", port: int = 0,
                    initial_q: np.ndarray | None = None, start_timeout_s: float = 20.0) -> SimRobotHandle:
    """Start the simulated robot; returns a handle with ``.url`` and ``.stop()`` (also a context
    manager). ``in_thread=True``: a server thread in this process (``handle.device`` is the
    DeviceModel); ``False``: the ``colibri-dock sim-robot`` process (its first stdout line is the
    address)."""
    if in_thread:
        server = SimRobotServer(transport, host, port, config, faults, initial_q)
        thread = threading.Thread(target=server.serve_forever, name="sim-robot", daemon=True)
        thread.start()
        return SimRobotHandle(server.url, server=server, thread=thread)
    if initial_q is not None:
        raise ValueError("initial_q is only supported with in_thread=True")
    args = ["--pty"] if transport == "pty" else ["--tcp", f"{host}:{port}"]
    tmpdir = tempfile.TemporaryDirectory(prefix="colibri-sim-robot-")
    if config is not None:
        cfg_path = Path(tmpdir.name) / "robot.yaml"
        save_config(config, cfg_path)
        args += ["--config", str(cfg_path)]
    args += fault_flags(faults or FaultConfig())
    cmd = [sys.executable, "-c", "from colibri_dock.cli import app; app()", "sim-robot", *args]
    err_path = Path(tmpdir.name) / "stderr.txt"
    with err_path.open("w") as err_file:
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err_file, text=True)
    ready, _, _ = select.select([proc.stdout], [], [], start_timeout_s)
    line = proc.stdout.readline().strip() if ready else ""
    if not line:
        proc.kill()
        proc.wait(timeout=5)
        proc.stdout.close()
        err = err_path.read_text(errors="replace").strip().splitlines()
        tmpdir.cleanup()
        raise RuntimeError(f"sim-robot did not start: {err[-1] if err else 'no output'}")
    return SimRobotHandle(line, process=proc, tmpdir=tmpdir)
