"""``SerialRobot``: the protocol 1.0 driver over any pyserial URL.

``/dev/ttyUSB0`` (the rig), a pty path such as ``/dev/pts/5`` (``colibri-dock sim-robot --pty``)
or ``socket://127.0.0.1:PORT`` (``sim-robot --tcp``), opened with ``serial.serial_for_url``.
The link settings are a :class:`LinkConfig` (``robot_link:`` in ``configs/dock/default.yaml``):
the device watchdog is set to ``watchdog_ms`` (50) on every ``connect()``; a reply timeout of
``timeout_ms`` (20) with ``retries`` (6) with the same SEQ keeps a frame going out at least
every 20 ms even while a reply is lost; the link is lost after ``link_loss_after`` (7)
consecutive failed attempts -> ``RobotError("LINK")``, a best-effort ``STOP``, and ``state()``
reports FAULT (``fault_reason`` ``LINK: ...``) until ``clear()`` gets a ``CLR`` through.

Heartbeat (``LinkConfig.heartbeat: thread``; the default ``process`` runs the link in a process
of its own, :mod:`colibri_dock.robot.client`): its own thread (independent of perception and
planner) sends ``PING`` whenever no frame went out for ``heartbeat_ms`` (10) while connected, so
the device watchdog fires only when this process stops talking. It sleeps until the next
heartbeat is due, asks for real-time scheduling (``SCHED_FIFO``; best effort,
``heartbeat_priority`` says what it got) so that busy cores do not delay it, and shares the
one-request-outstanding lock with every other call.
``client.tx_gaps`` records the gaps between frames sent (:class:`TxGapStats`).
"""

from __future__ import annotations

import contextlib
import json
import select
import socket
import subprocess
import sys
import threading
from collections import deque

from colibri_core.schemas import RobotConfig
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.client import LinkConfig, ProtocolRobot
from colibri_dock.robot.link_proxy import CONTROL_LINE, raise_thread_priority

__all__ = ["LinkConfig", "ProxyLink", "SerialLink", "SerialRobot"]


class SerialLink:
    """Line-oriented :class:`~colibri_dock.robot.client.Link` over a pyserial port."""

    read_chunk_s = 0.005  # pyserial read timeout; read_line loops until its deadline

    def __init__(self, url: str, baudrate: int = 115200, clock: Clock | None = None) -> None:
        self.url = url
        self.baudrate = baudrate
        self.clock = clock or WallClock()
        self.splitter = P.LineSplitter()
        self.lines: deque[bytes] = deque()
        self.port = None
        self.errors = 0
        self.last_error = ""
        self.open()

    def open(self) -> None:
        import serial  # pyserial, only needed for the real link

        try:
            self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=self.read_chunk_s,
                                              write_timeout=0.5)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RobotError("LINK", f"cannot open {self.url}: {exc}") from None
        with contextlib.suppress(Exception):
            self.port.reset_input_buffer()

    def _fail(self, exc: Exception) -> None:
        self.errors += 1
        self.last_error = f"{type(exc).__name__}: {exc}"
        with contextlib.suppress(Exception):
            self.port.close()
        self.port = None

    def write(self, data: bytes) -> None:
        if self.port is None:  # reopen after an I/O error (e.g. TCP peer restarted)
            try:
                self.open()
            except RobotError:
                return
        try:
            self.port.write(data)
            self.port.flush()
        except Exception as exc:  # noqa: BLE001 - any I/O error is a failed attempt
            self._fail(exc)

    def read_line(self, deadline: float) -> bytes | None:
        for _ in range(100_000):
            if self.lines:
                return self.lines.popleft()
            now = self.clock.now()
            if now >= deadline:
                return None
            if self.port is None:
                self.clock.sleep(deadline - now)
                return None
            try:
                n = self.port.in_waiting
                data = self.port.read(max(1, min(n, 4096)))
            except Exception as exc:  # noqa: BLE001
                self._fail(exc)
                continue
            if data:
                self.lines.extend(self.splitter.feed(data))
        return None

    def close(self) -> None:
        if self.port is not None:
            with contextlib.suppress(Exception):
                self.port.close()
            self.port = None


class ProxyLink:
    """A :class:`~colibri_dock.robot.client.Link` through the link process
    (:mod:`colibri_dock.robot.link_proxy`), which owns the port and sends the heartbeat."""

    def __init__(self, url: str, baudrate: int, clock: Clock, heartbeat_s: float, host_silence_s: float,
                 realtime: bool, start_timeout_s: float = 20.0) -> None:
        self.url = url
        self.clock = clock
        self.splitter = P.LineSplitter(CONTROL_LINE)
        self.lines: deque[bytes] = deque()
        self.control: deque[bytes] = deque()
        self.broken = False
        ours, theirs = socket.socketpair()
        cmd = [sys.executable, "-m", "colibri_dock.robot.link_proxy", "--url", url, "--fd", str(theirs.fileno()),
               "--baud", str(baudrate), "--heartbeat-ms", f"{heartbeat_s * 1000:g}",
               "--host-silence-ms", f"{host_silence_s * 1000:g}"] + (["--realtime"] if realtime else [])
        self.proc = subprocess.Popen(cmd, pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        theirs.close()
        self.sock = ours
        first = self._control_line(start_timeout_s)
        if first is None or not first.startswith(b"#READY"):
            why = first[len(b"#ERROR "):].decode(errors="replace") if first else "the link process did not start"
            self.close()
            raise RobotError("LINK", why)
        self.priority = first[len(b"#READY "):].decode(errors="replace")

    def _fill(self, timeout: float) -> bool:
        """Read what arrives within ``timeout``; False once the link process is gone."""
        if self.broken:
            return False
        ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout))
        if not ready:
            return True
        try:
            data = self.sock.recv(65536)
        except OSError:
            data = b""
        if not data:
            self.broken = True
            return False
        for line in self.splitter.feed(data):
            (self.control if line.startswith(b"#") else self.lines).append(line)
        return True

    def _control_line(self, timeout_s: float) -> bytes | None:
        t_end = self.clock.now() + timeout_s
        while not self.control:
            if not self._fill(t_end - self.clock.now()) or self.clock.now() >= t_end:
                return self.control.popleft() if self.control else None
        return self.control.popleft()

    def write(self, data: bytes) -> None:
        if self.broken:
            return
        try:
            self.sock.sendall(data)
        except OSError:
            self.broken = True

    def read_line(self, deadline: float) -> bytes | None:
        for _ in range(100_000):
            if self.lines:
                return self.lines.popleft()
            now = self.clock.now()
            if now >= deadline:
                return None
            if not self._fill(deadline - now):
                self.clock.sleep(max(0.0, deadline - self.clock.now()))
                return None
        return None

    def stats(self, timeout_s: float = 0.5) -> dict:
        """The link process's figures: heartbeats, gaps between frames on the wire, priority."""
        self.control.clear()
        self.write(b"#STATS?\n")
        line = self._control_line(timeout_s)
        if line is None or not line.startswith(b"#STATS "):
            return {}
        return json.loads(line[len(b"#STATS "):])

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.sock.close()
        try:
            self.proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=2.0)


class SerialRobot(ProtocolRobot):
    """The robot over a serial link (protocol 1.0). ``with SerialRobot(url) as robot: ...``
    connects, and stops + closes on exit.

    ``SerialRobot(url, config=None, link=None, *, baudrate=115200, clock=None)`` with the
    link settings of ``link`` (a :class:`LinkConfig`, default its defaults); ``timeout_s``,
    ``retries``, ``heartbeat_s``, ``link_loss_after``, ``watchdog_s`` override single ones
    (``heartbeat_s=None`` / ``watchdog_s=None``: no heartbeat thread / leave ``WDG`` as it is).
    """

    _UNSET = object()

    def __init__(self, url: str, config: RobotConfig | None = None, link: LinkConfig | None = None, *,
                 timeout_s: float | None = None, retries: int | None = None, heartbeat_s=_UNSET,
                 watchdog_s=_UNSET, link_loss_after: int | None = None, baudrate: int = 115200,
                 clock: Clock | None = None) -> None:
        link = link or LinkConfig()
        super().__init__(config, clock or WallClock(),
                         link.timeout_ms / 1000.0 if timeout_s is None else timeout_s,
                         link.retries if retries is None else retries,
                         link.link_loss_after if link_loss_after is None else link_loss_after)
        self.url = url
        self.baudrate = baudrate
        self.link_config = link
        self.heartbeat_s = link.heartbeat_ms / 1000.0 if heartbeat_s is self._UNSET else heartbeat_s
        self.watchdog_s = link.watchdog_ms / 1000.0 if watchdog_s is self._UNSET else watchdog_s
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self.heartbeats = 0
        self.heartbeat_priority = "not started"

    @property
    def heartbeat_mode(self) -> str:
        """``process`` | ``thread`` | ``off``."""
        return self.link_config.heartbeat if self.heartbeat_s else "off"

    def _open_link(self):
        if self.heartbeat_mode == "process":
            link = ProxyLink(self.url, self.baudrate, self.clock, self.heartbeat_s,
                             self.link_config.host_silence_ms / 1000.0, self.link_config.realtime_heartbeat)
            self.heartbeat_priority = link.priority
            return link
        return SerialLink(self.url, self.baudrate, self.clock)

    def link_stats(self) -> dict:
        """Heartbeat figures: for the link process its own (heartbeats, wire gaps, priority)."""
        client = self.client
        if client is None:
            return {}
        if isinstance(client.link, ProxyLink):
            with client.lock:
                return {"heartbeat": "process", **client.link.stats()}
        return {"heartbeat": self.heartbeat_mode, "heartbeats": self.heartbeats, "priority": self.heartbeat_priority}

    def connect(self) -> None:
        """Open the port (through the link process by default), check ``ID?``, set the device
        watchdog, start the heartbeat thread (``heartbeat: thread``)."""
        super().connect()
        if self.watchdog_s is not None:
            self.set_watchdog(self.watchdog_s)
        if self.heartbeat_mode == "thread" and self._hb_thread is None:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat, name="robot-heartbeat", daemon=True)
            self._hb_thread.start()

    def _heartbeat(self) -> None:
        self.heartbeat_priority = raise_thread_priority() if self.link_config.realtime_heartbeat else "normal"
        period = float(self.heartbeat_s)
        wait = period
        while not self._hb_stop.wait(wait):
            client = self.client
            if client is None:
                return
            due = client.last_tx + period - self.clock.now()
            if client.link_lost or due > 0:  # sleep until the next heartbeat is due
                wait = min(period, max(due, period / 20))
                continue
            wait = period
            if not client.lock.acquire(timeout=period):
                continue
            try:
                if self.clock.now() - client.last_tx >= period and not client.link_lost:
                    client.request("PING")
                    self.heartbeats += 1
            except RobotError:
                pass  # counted by the client; link loss is latched there
            finally:
                client.lock.release()

    def close(self) -> None:
        self._hb_stop.set()
        if self._hb_thread is not None:
            self._hb_thread.join(timeout=1.0)
            self._hb_thread = None
        super().close()
