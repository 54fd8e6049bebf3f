"""``SimRobot``: the simulated robot in-process, speaking protocol 1.0 through a lossy in-memory link.

Every command is encoded, CRC'd, (optionally) dropped / corrupted / delayed by
:class:`~colibri_dock.robot.faults.LossyChannel`, parsed and executed by the same
:class:`~colibri_dock.robot.device_model.DeviceModel` that the ``sim-robot`` process serves over
a pty or TCP, and answered the same way; the host side is the same
:class:`~colibri_dock.robot.client.ProtocolRobot` as the serial driver. So a simulation with
``SimRobot`` exercises the driver logic (retries, SEQ, reply cache, link loss, watchdog) at
in-process speed.

Time: with a :class:`~colibri_dock.clock.SimClock` the robot evolves with simulated time (the
device integrates lazily up to ``clock.now()`` on every call; reply timeouts and delays advance
the clock); with :class:`~colibri_dock.clock.WallClock` it runs in real time.

Heartbeat: the serial driver runs a heartbeat thread; here the heartbeat is emulated exactly
(lazily): before each frame, the PINGs the thread would have sent every ``heartbeat_s`` since
the last frame are delivered to the device at their times (through the lossy link), so the
watchdog fires only when a real host would have gone quiet (``heartbeat_s=None``: no heartbeat;
the device watchdog then fires whenever the planner does not call for ``WDG`` ms).
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable

import numpy as np

from colibri_core.schemas import RobotConfig
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import RobotError
from colibri_dock.robot.client import ProtocolClient, ProtocolRobot
from colibri_dock.robot.device_model import DeviceModel
from colibri_dock.robot.faults import FaultConfig, LossyChannel

MAX_EMULATED_HEARTBEATS = 200_000


class InProcessLink:
    """A :class:`~colibri_dock.robot.client.Link` to a :class:`DeviceModel` in this process."""

    def __init__(self, device: DeviceModel, channel: LossyChannel, clock: Clock,
                 heartbeat_s: float | None = None, wire_baud: int | None = None) -> None:
        self.device = device
        self.channel = channel
        self.clock = clock
        self.heartbeat_s = heartbeat_s
        self.wire_baud = wire_baud
        self.seq_source: Callable[[], int] | None = None
        self.last_frame_t: float | None = None
        self.heartbeats = 0
        self._rx: list[tuple[float, int, bytes]] = []
        self._n = itertools.count()
        self.closed = False
        self._last_data = b""

    def _wire_time(self, nbytes: int) -> float:
        return nbytes * 10.0 / self.wire_baud if self.wire_baud else 0.0

    def _deliver(self, data: bytes, t: float) -> None:
        req = self.channel.to_device(data, t)
        if req is None:
            return
        t_rx = t + self._wire_time(len(req))
        for line in req.split(b"\n"):
            if not line:
                continue
            reply = self.device.handle_line(line, t_rx)
            if reply is None:
                continue
            out, delay = self.channel.to_host(reply, t_rx)
            if out is not None:
                heapq.heappush(self._rx, (t_rx + self._wire_time(len(out)) + delay, next(self._n), out.rstrip(b"\n")))

    def _emulate_heartbeat(self, t: float) -> None:
        hb = self.heartbeat_s
        if not hb or self.last_frame_t is None or self.seq_source is None:
            return
        n = int((t - self.last_frame_t) / hb)
        if n <= 0:
            return
        start = max(1, n - MAX_EMULATED_HEARTBEATS + 1)
        for k in range(start, n + 1):
            tk = self.last_frame_t + k * hb
            if tk >= t:
                break
            seq = self.seq_source()
            frame = P.encode_request(seq, "PING")
            req = self.channel.to_device(frame, tk)
            if req is not None:
                self.device.handle_line(req.rstrip(b"\n"), tk)  # the heartbeat thread reads the reply
            self.heartbeats += 1

    def heartbeat_until(self, t: float) -> None:
        """Deliver the heartbeats due before ``t`` now (the host is quiet but alive)."""
        hb = self.heartbeat_s
        if self.closed or not hb or self.last_frame_t is None or t - self.last_frame_t < hb:
            return
        self._emulate_heartbeat(t)
        n = int((t - self.last_frame_t) / hb)
        if self.last_frame_t + n * hb >= t:  # _emulate_heartbeat sends only those before t
            n -= 1
        self.last_frame_t += n * hb
        self._last_data = b""

    def write(self, data: bytes) -> None:
        if self.closed:
            raise RobotError("LINK", "link closed")
        t = self.clock.now()
        if data != self._last_data:  # a retry (same frame) is never preceded by a heartbeat
            self._emulate_heartbeat(t)
        self._last_data = data
        self.last_frame_t = t
        self._deliver(data, t)

    def read_line(self, deadline: float) -> bytes | None:
        now = self.clock.now()
        if self._rx and self._rx[0][0] <= deadline:
            arrival, _, line = heapq.heappop(self._rx)
            if arrival > now:
                self.clock.sleep(arrival - now)
            return line
        if deadline > now:
            self.clock.sleep(deadline - now)
        return None

    def close(self) -> None:
        self.closed = True


class SimRobot(ProtocolRobot):
    """The simulated 5-DoF robot in-process (connects lazily on first use).

    ``SimRobot(config=None, clock=None, faults=None, *, initial_q=None, timeout_s=0.02,
    retries=6, heartbeat_s=0.01, wire_baud=None, link_loss_after=7)``: the defaults of the
    serial driver (:class:`~colibri_dock.robot.client.LinkConfig`); the device watchdog is its
    power-on 50 ms

    ``initial_q``: where the (unhomed) robot stands at power-on (default: the home position).
    ``wire_baud``: model the serial transfer time of every frame (e.g. 115200), default instant.
    ``device`` is the simulated controller (ground truth: ``true_q()``, counters, ``executed``).
    """

    def __init__(self, config: RobotConfig | None = None, clock: Clock | None = None,
                 faults: FaultConfig | None = None, *, initial_q: np.ndarray | None = None,
                 timeout_s: float = 0.02, retries: int = 6, heartbeat_s: float | None = 0.01,
                 wire_baud: int | None = None, link_loss_after: int = 7) -> None:
        super().__init__(config, clock or WallClock(), timeout_s, retries, link_loss_after)
        self.faults = faults or FaultConfig()
        self.device = DeviceModel(self.config, self.clock, self.faults, initial_q=initial_q)
        self.channel = LossyChannel(self.faults, t0=self.clock.now())
        self.heartbeat_s = heartbeat_s
        self.wire_baud = wire_baud
        self.link: InProcessLink | None = None

    def _open_link(self) -> InProcessLink:
        self.link = InProcessLink(self.device, self.channel, self.clock, self.heartbeat_s, self.wire_baud)
        return self.link

    def _client(self) -> ProtocolClient:
        if self.client is None:
            self.client = ProtocolClient(self._open_link(), self.clock, self.timeout_s, self.retries,
                                         self.link_loss_after)
            self.link.seq_source = self.client.next_seq
        return self.client

    def connect(self) -> None:
        self._client()
        super().connect()

    def true_q(self) -> np.ndarray:
        """The simulated robot's true joints now (unquantised; ground truth for simulations).
        The heartbeats a real host would have sent meanwhile are delivered first."""
        now = self.clock.now()
        if self.link is not None:
            self.link.heartbeat_until(now)
        self.device.advance(now)
        return self.device.actual_q()

    def true_tool_pose(self) -> np.ndarray:
        return self.kinematics.forward(self.true_q())

    def bring_up(self, q_start: np.ndarray | None = None, timeout_s: float = 60.0) -> None:
        """Enable, home and (optionally) move to ``q_start`` and wait until settled."""
        self.enable(True)
        self.home(timeout_s=timeout_s)
        if q_start is not None:
            self.move_to(np.asarray(q_start, float))
            st = self.wait_idle(timeout_s=timeout_s)
            if st.fault:
                raise RobotError("FAULT", f"bring-up move failed: {st.fault_reason}")

    def close(self) -> None:
        super().close()
        self.link = None
