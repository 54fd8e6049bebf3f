"""``SerialRobot``: the protocol 1.0 driver over any pyserial URL.

``/dev/ttyUSB0`` (the rig), a pty path such as ``/dev/pts/5`` (``colibri-dock sim-robot --pty``)
or ``socket://127.0.0.1:PORT`` (``sim-robot --tcp``), opened with ``serial.serial_for_url``.
Reply timeout ``timeout_s`` (50 ms), ``retries`` (2) with the same SEQ, link lost after
``link_loss_after`` (3) consecutive failed attempts -> ``RobotError("LINK")``, a best-effort
``STOP``, and ``state()`` reports FAULT (``fault_reason`` ``LINK: ...``) until ``clear()``
gets a ``CLR`` through. A heartbeat thread sends ``PING`` whenever no frame went out for
``heartbeat_s`` while connected, so the device watchdog (``WDG``, 200 ms) fires only when this
process stops talking; it shares the one-request-outstanding lock with every other call.
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque

from colibri_core.schemas import RobotConfig
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.client import ProtocolRobot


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


class SerialRobot(ProtocolRobot):
    """The robot over a serial link (protocol 1.0). ``with SerialRobot(url) as robot: ...``
    connects, and stops + closes on exit.

    ``SerialRobot(url, config=None, timeout_s=0.05, retries=2, heartbeat_s=0.05, *,
    baudrate=115200, link_loss_after=3, clock=None)``; ``heartbeat_s=None`` disables the
    heartbeat thread.
    """

    def __init__(self, url: str, config: RobotConfig | None = None, timeout_s: float = 0.05, retries: int = 2,
                 heartbeat_s: float | None = 0.05, *, baudrate: int = 115200, link_loss_after: int = 3,
                 clock: Clock | None = None) -> None:
        super().__init__(config, clock or WallClock(), timeout_s, retries, link_loss_after)
        self.url = url
        self.baudrate = baudrate
        self.heartbeat_s = heartbeat_s
        self._hb_thread: threading.Thread | None = None
        self._hb_stop = threading.Event()
        self.heartbeats = 0

    def _open_link(self) -> SerialLink:
        return SerialLink(self.url, self.baudrate, self.clock)

    def connect(self) -> None:
        super().connect()
        if self.heartbeat_s and self._hb_thread is None:
            self._hb_stop.clear()
            self._hb_thread = threading.Thread(target=self._heartbeat, name="robot-heartbeat", daemon=True)
            self._hb_thread.start()

    def _heartbeat(self) -> None:
        period = float(self.heartbeat_s)
        while not self._hb_stop.wait(period / 4):
            client = self.client
            if client is None:
                return
            if client.link_lost or self.clock.now() - client.last_tx < period:
                continue
            acquired = client.lock.acquire(timeout=period)
            if not acquired:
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
