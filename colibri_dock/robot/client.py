"""Host side of protocol 1.0, shared by the serial driver and the in-process simulated robot.

:class:`ProtocolClient` does one request at a time over a :class:`Link` (write a frame, read
lines until the reply with the same SEQ or the timeout): stale replies (other SEQ) and garbage
are discarded, a timeout is retried up to ``retries`` times with the SAME SEQ (the device
answers a retry from its reply cache, so a command never executes twice), and
``link_loss_after`` consecutive failed attempts (default 3 = one request and its 2 retries)
declare the link lost: :class:`RobotError` ``LINK``, a best-effort ``STOP``, and the robot
reports FAULT until :meth:`ProtocolRobot.clear` (or ``connect``) succeeds.

:class:`ProtocolRobot` implements :class:`~colibri_dock.robot.base.Robot` on top of it.
"""

from __future__ import annotations

import random
import threading
from typing import Literal, Protocol

import numpy as np
from pydantic import Field, model_validator

from colibri_core.config import StrictModel
from colibri_core.kinematics import Kinematics
from colibri_core.schemas import RobotConfig
from colibri_dock.clock import Clock, WallClock
from colibri_dock.robot import protocol as P  # noqa: N812
from colibri_dock.robot.base import Robot, RobotError, RobotInfo, RobotState
from colibri_dock.robot.link_proxy import TxGapStats

E_LINK = "LINK"
E_TIMEOUT = "TIMEOUT"
E_PROTO = "PROTO"  # a reply that does not fit the request (wrong value count)
E_STOPPED = "STOPPED"  # a blocking call (homing) stopped on request


class LinkConfig(StrictModel):
    """The host's link to the robot (``robot_link:`` of the docking config).

    * ``watchdog_ms`` [50]: the device watchdog, set with ``WDG`` on every connect (20-5000).
    * ``heartbeat_ms`` [10]: a ``PING`` whenever no frame went out for this long (at most a
      third of the watchdog).
    * ``timeout_ms`` [20]: reply timeout per attempt (below the watchdog: a retry feeds it).
    * ``retries`` [6]: retries per request with the same SEQ (gives up after ~140 ms).
    * ``link_loss_after`` [7]: consecutive failed attempts that declare the link lost.
    * ``heartbeat`` [process]: who sends it: ``process`` (the link process,
      :mod:`colibri_dock.robot.link_proxy`, which owns the port: no GIL shared with perception
      and planner) or ``thread`` (a thread of the host process; delayed whenever a thread
      holding the GIL is preempted on busy cores).
    * ``host_silence_ms`` [5000]: the link process stops pinging when the host sent nothing
      for this long (a hung host: the device watchdog then latches; its velocity commands have
      expired long before); 0: never. Not shorter than the longest stall of a busy host (1.2 s
      measured with a pure-Python thread in the host on a loaded 2-core machine).
    * ``realtime_heartbeat`` [true]: ask for ``SCHED_FIFO`` for the heartbeat (needs
      CAP_SYS_NICE; without it the heartbeat runs at normal priority).
    """

    watchdog_ms: int = Field(50, ge=20, le=5000)
    heartbeat_ms: float = Field(10.0, gt=0.0, le=1000.0)
    timeout_ms: float = Field(20.0, gt=0.0, le=5000.0)
    retries: int = Field(6, ge=0, le=100)
    link_loss_after: int = Field(7, ge=1, le=1000)
    heartbeat: Literal["process", "thread"] = "process"
    host_silence_ms: float = Field(5000.0, ge=0.0, le=60000.0)
    realtime_heartbeat: bool = True

    @model_validator(mode="after")
    def _feeds_the_watchdog(self) -> LinkConfig:
        if self.heartbeat_ms * 3 > self.watchdog_ms:
            raise ValueError(f"heartbeat_ms ({self.heartbeat_ms:g}) must be at most a third of watchdog_ms "
                             f"({self.watchdog_ms}), or a late heartbeat trips the watchdog")
        if self.timeout_ms >= self.watchdog_ms:
            raise ValueError(f"timeout_ms ({self.timeout_ms:g}) must be below watchdog_ms ({self.watchdog_ms}): "
                             f"a retry must reach the device before its watchdog fires")
        return self


class Link(Protocol):
    """A byte channel to the device."""

    def write(self, data: bytes) -> None: ...

    def read_line(self, deadline: float) -> bytes | None:
        """The next received line (without ``\\n``), or ``None`` once ``clock.now() >= deadline``."""

    def close(self) -> None: ...


class ProtocolClient:
    """Request/response with retries, stale-reply rejection and link-loss detection."""

    def __init__(self, link: Link, clock: Clock, timeout_s: float = 0.05, retries: int = 2,
                 link_loss_after: int = 3, seq0: int | None = None) -> None:
        if timeout_s <= 0 or retries < 0 or link_loss_after < 1:
            raise ValueError("timeout_s must be > 0, retries >= 0, link_loss_after >= 1")
        self.link = link
        self.clock = clock
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.link_loss_after = int(link_loss_after)
        self.seq = random.randrange(P.SEQ_MOD) if seq0 is None else seq0 % P.SEQ_MOD
        self.lock = threading.RLock()
        self.consecutive_failures = 0
        self.link_lost = False
        self.link_lost_reason = ""
        self.last_tx = -float("inf")
        self.tx_gaps = TxGapStats()
        self.last_request_seq = -1
        self.stats = {"requests": 0, "attempts": 0, "retries": 0, "timeouts": 0, "stale": 0,
                      "garbage": 0, "errors": 0, "link_lost": 0}

    def next_seq(self) -> int:
        with self.lock:
            self.seq = P.next_seq(self.seq)
            return self.seq

    def _attempt(self, frame: bytes, seq: int) -> P.Reply | None:
        self.stats["attempts"] += 1
        self.link.write(frame)
        now = self.clock.now()
        if self.last_tx > -float("inf"):
            self.tx_gaps.add(now - self.last_tx)
        self.last_tx = now
        deadline = now + self.timeout_s
        for _ in range(10_000):  # bounded: each iteration consumes a line or ends at the deadline
            line = self.link.read_line(deadline)
            if line is None:
                return None
            reply = P.parse_reply(line)
            if reply is None:
                self.stats["garbage"] += 1
                continue
            if reply.seq != seq:
                self.stats["stale"] += 1
                continue
            return reply
        return None

    def request(self, verb: str, *args, retries: int | None = None, expect: int | None = None) -> tuple[str, ...]:
        """Send ``VERB ARGS``; the reply's values. Raises :class:`RobotError` with the device's
        error code, ``TIMEOUT`` (no reply after the retries) or ``LINK`` (link lost)."""
        with self.lock:
            if self.link_lost:
                raise RobotError(E_LINK, f"link lost ({self.link_lost_reason}); clear() or reconnect")
            seq = self.next_seq()
            frame = P.encode_request(seq, verb, args)
            self.last_request_seq = seq
            self.stats["requests"] += 1
            tries = 1 + (self.retries if retries is None else retries)
            for attempt in range(tries):
                if attempt:
                    self.stats["retries"] += 1
                reply = self._attempt(frame, seq)
                if reply is not None:
                    self.consecutive_failures = 0
                    if not reply.ok:
                        self.stats["errors"] += 1
                        raise RobotError(reply.code, reply.text or reply.code)
                    if expect is not None and len(reply.values) != expect:
                        raise RobotError(E_PROTO, f"{verb}: expected {expect} values, got {len(reply.values)}")
                    return reply.values
                self.stats["timeouts"] += 1
                self.consecutive_failures += 1
                if self.consecutive_failures >= self.link_loss_after:
                    self._declare_lost(f"{self.consecutive_failures} consecutive attempts without a reply ({verb})")
                    raise RobotError(E_LINK, f"link lost: no reply to {verb} after {attempt + 1} attempts")
            raise RobotError(E_TIMEOUT, f"no reply to {verb} within {self.timeout_s * 1000:.0f} ms x {tries}")

    def _declare_lost(self, reason: str) -> None:
        self.link_lost = True
        self.link_lost_reason = reason
        self.stats["link_lost"] += 1
        try:  # best-effort stop, one attempt
            seq = self.next_seq()
            self._attempt(P.encode_request(seq, "STOP"), seq)
        except Exception:  # noqa: BLE001 - the link is already broken
            pass

    def reset_link(self) -> None:
        with self.lock:
            self.link_lost = False
            self.link_lost_reason = ""
            self.consecutive_failures = 0


def _ints(values, n: int, verb: str) -> list[int]:
    out = []
    for v in values:
        iv = P.parse_int(v)
        if iv is None:
            raise RobotError(E_PROTO, f"{verb}: non-integer value {v!r}")
        out.append(iv)
    if len(out) != n:
        raise RobotError(E_PROTO, f"{verb}: expected {n} values, got {len(out)}")
    return out


def state_from_wire(bits: int, reason: str, q: np.ndarray, timestamp: float) -> RobotState:
    """A :class:`RobotState` from ``STAT?`` (bits, fault reason) and ``POS?``."""
    return RobotState(
        q=q,
        enabled=bool(bits >> P.BIT_ENABLED & 1),
        homed=bool(bits >> P.BIT_HOMED & 1),
        moving=bool(bits >> P.BIT_MOVING & 1),
        fault=bool(bits >> P.BIT_FAULT & 1),
        estop=bool(bits >> P.BIT_ESTOP & 1),
        watchdog=bool(bits >> P.BIT_WATCHDOG & 1),
        limits=tuple(bool(bits >> (P.BIT_LIMIT0 + i) & 1) for i in range(5)),
        timestamp=timestamp,
        fault_reason="" if reason == "NONE" else reason,
        extra={"homing": bool(bits >> P.BIT_HOMING & 1), "status_bits": bits},
    )


class ProtocolRobot(Robot):
    """:class:`Robot` over protocol 1.0; subclasses provide the link (``_open_link``)."""

    poll_s = 0.02  # polling period of blocking calls (home, wait_idle)

    def __init__(self, config: RobotConfig | None = None, clock: Clock | None = None,
                 timeout_s: float = 0.05, retries: int = 2, link_loss_after: int = 3) -> None:
        self.config = config or RobotConfig()
        self.kinematics = Kinematics(self.config)
        self.clock = clock or WallClock()
        self.timeout_s = timeout_s
        self.retries = retries
        self.link_loss_after = link_loss_after
        self.client: ProtocolClient | None = None
        self.info: RobotInfo | None = None
        self._last_state: RobotState | None = None

    # -- subclass hooks
    def _open_link(self) -> Link:
        raise NotImplementedError

    def _client(self) -> ProtocolClient:
        if self.client is None:
            raise RobotError("NOTCONNECTED", "robot not connected (call connect())")
        return self.client

    def request(self, verb: str, *args, expect: int | None = None) -> tuple[str, ...]:
        """A raw protocol request (bench tools); raises :class:`RobotError`."""
        return self._client().request(verb, *args, expect=expect)

    # -- Robot
    def connect(self) -> None:
        if self.client is None:
            self.client = ProtocolClient(self._open_link(), self.clock, self.timeout_s, self.retries,
                                         self.link_loss_after)
        else:
            self.client.reset_link()
        info = self.identify()
        major = info.protocol.split(".")[0]
        if major != P.PROTOCOL_VERSION.split(".")[0]:
            raise RobotError(E_PROTO, f"device speaks protocol {info.protocol}, this driver {P.PROTOCOL_VERSION}")

    def identify(self) -> RobotInfo:
        vals = self.request("ID?", expect=3)
        self.info = RobotInfo(model=vals[0], firmware=vals[1], protocol=vals[2])
        return self.info

    def ping(self) -> None:
        self.request("PING")

    def enable(self, on: bool = True) -> None:
        self.request("ENA", 1 if on else 0)

    def home(self, timeout_s: float = 30.0, should_stop=None) -> None:
        """``HOME`` and poll until homed. ``should_stop()`` true while homing: ``STOP`` and
        ``RobotError("STOPPED")`` (the robot is then not homed)."""
        self.request("HOME")
        t_end = self.clock.now() + timeout_s
        for _ in range(int(timeout_s / self.poll_s) + 10):
            st = self.state()
            if st.fault:
                raise RobotError(P.E_FAULT, f"homing failed: {st.fault_reason}")
            if st.homed and not st.moving:
                return
            if should_stop is not None and should_stop():
                self.stop()
                raise RobotError(E_STOPPED, "homing stopped (not homed)")
            if self.clock.now() >= t_end:
                break
            self.clock.sleep(self.poll_s)
        raise RobotError(E_TIMEOUT, f"homing did not finish within {timeout_s:.1f} s")

    def status_bits(self) -> tuple[int, str]:
        vals = self.request("STAT?", expect=2)
        bits = P.parse_int(vals[0])
        if bits is None or bits < 0:
            raise RobotError(E_PROTO, f"STAT?: bad bit field {vals[0]!r}")
        return bits, vals[1]

    def position(self) -> np.ndarray:
        """Encoder position q (mm, rad)."""
        return P.q_from_wire(_ints(self.request("POS?", expect=5), 5, "POS?"))

    def state(self) -> RobotState:
        client = self._client()
        if client.link_lost:
            return self._link_fault_state(client)
        try:
            bits, reason = self.status_bits()
            q = self.position()
        except RobotError as exc:
            if exc.code == E_LINK:
                return self._link_fault_state(client)
            raise
        st = state_from_wire(bits, reason, q, self.clock.now())
        self._last_state = st
        return st

    def _link_fault_state(self, client: ProtocolClient) -> RobotState:
        q = self._last_state.q.copy() if self._last_state is not None else np.full(5, np.nan)
        return RobotState(q=q, fault=True, timestamp=self.clock.now(),
                          fault_reason=f"LINK: {client.link_lost_reason}", extra={"link_lost": True})

    def limits(self) -> dict:
        """The device's ``LIM?``: travel limits (mm, rad) and max speeds / accelerations."""
        v = _ints(self.request("LIM?", expect=14), 14, "LIM?")
        lo = P.q_from_wire(v[0:10:2])
        hi = P.q_from_wire(v[1:10:2])
        return {"q_min": lo, "q_max": hi, "v_translation": v[10] * 1e-6, "v_tilt": v[11] * 1e-6,
                "a_translation": v[12] * 1e-6, "a_tilt": v[13] * 1e-6}

    def set_watchdog(self, timeout_s: float) -> None:
        self.request("WDG", P.seconds_to_ms(timeout_s))

    def move_to(self, q: np.ndarray, v_max: float | None = None) -> None:
        """``MOVA``. ``v_max`` (mm/s) caps the translation axes; the tilts move at the same
        fraction of their maximum; ``None``: full speed."""
        if v_max is not None and not float(v_max) > 0:
            raise RobotError(P.E_BADARG, f"v_max must be > 0 mm/s, got {v_max}")
        vmax_nm_s = 0 if v_max is None else max(1, P.mm_to_nm(min(float(v_max), self.kinematics.v_max[0])))
        try:
            target = P.q_to_wire(q)
        except ValueError as exc:
            raise RobotError(P.E_BADARG, str(exc)) from None
        self.request("MOVA", *target, vmax_nm_s)

    def velocity(self, qdot: np.ndarray, ttl_s: float) -> None:
        ttl_ms = P.seconds_to_ms(ttl_s)
        if not 1 <= ttl_ms <= P.MAX_TTL_MS:
            raise RobotError(P.E_BADARG, f"ttl_s {ttl_s} outside 0.001..{P.MAX_TTL_MS / 1000} s")
        try:
            rates = P.q_to_wire(qdot)
        except ValueError as exc:
            raise RobotError(P.E_BADARG, str(exc)) from None
        self.request("VEL", *rates, ttl_ms)

    def stop(self) -> None:
        self.request("STOP")

    def estop(self) -> None:
        self.request("ESTOP")

    def clear(self) -> None:
        """``CLR``; also re-arms a link declared lost (when CLR gets through)."""
        client = self._client()
        was_lost = client.link_lost
        client.reset_link()
        try:
            self.request("CLR")
        except RobotError:
            if was_lost and not client.link_lost:
                client.link_lost = True
            raise

    def wait_idle(self, timeout_s: float = 30.0) -> RobotState:
        """Poll until not moving (or a fault); the final state. Raises ``TIMEOUT``."""
        t_end = self.clock.now() + timeout_s
        for _ in range(int(timeout_s / self.poll_s) + 10):
            st = self.state()
            if not st.moving or st.fault:
                return st
            if self.clock.now() >= t_end:
                break
            self.clock.sleep(self.poll_s)
        raise RobotError(E_TIMEOUT, f"still moving after {timeout_s:.1f} s")

    def close(self) -> None:
        if self.client is not None:
            try:
                self.client.link.close()
            finally:
                self.client = None
