"""The heartbeat as its own process: it owns the serial port, passes the host's frames through
unchanged, and sends ``PING`` whenever nothing went out for ``heartbeat_ms``.

Why a process: a heartbeat thread needs the host's GIL, and a thread holding it (perception,
planner, a live view) can be preempted by the OS for tens of milliseconds on busy cores, which
silences every thread of the process (measured: 110 ms gaps, watchdog trips at 50 ms). This
process is small, sleeps until the next heartbeat is due, asks for ``SCHED_FIFO`` (best effort)
and shares nothing with the host but a socket.

Rules that keep it invisible to the protocol (docs/protocol.md, 6 and 7):

* its PINGs use a SEQ half the ring away from the host's last request, and their replies are
  not passed back, so they never meet the host's SEQs;
* the device does not cache PING replies, so a PING between a request and its retry does not
  make the retry execute again;
* it stops pinging when the host sent nothing for ``host_silence_ms`` (a hung host: the device
  watchdog then stops the robot) and exits when the host closes the socket (a dead host).

Control lines between host and proxy start with ``#`` (``#READY``, ``#ERROR``, ``#STATS?``,
``#STATS {json}``); protocol frames start with ``>`` / ``<``.

Started by :class:`~colibri_dock.robot.serial_robot.ProxyLink` as
``python -m colibri_dock.robot.link_proxy --url URL --fd N ...``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import select
import socket
import time

from colibri_dock.robot import protocol as P  # noqa: N812

CONTROL_LINE = 4096  # longest line between host and link process (``#STATS`` JSON)
_REQ_SEQ = re.compile(rb">(\d{1,5}) ")
_REPLY_SEQ = re.compile(rb"<(\d{1,5}) ")


class TxGapStats:
    """Gaps between consecutive frames the host sent: what the device watchdog sees of this
    host. A histogram of ``bin_s`` bins up to ``max_bin_s`` (constant memory) and the maximum."""

    def __init__(self, bin_s: float = 0.0005, max_bin_s: float = 0.5) -> None:
        self.bin_s = bin_s
        self.counts = [0] * (int(round(max_bin_s / bin_s)) + 1)  # the last bin: everything above
        self.count = 0
        self.max_s = 0.0

    def add(self, gap_s: float) -> None:
        self.count += 1
        self.max_s = max(self.max_s, gap_s)
        self.counts[min(len(self.counts) - 1, max(0, int(gap_s / self.bin_s)))] += 1

    def percentile(self, p: float) -> float:
        """The ``p``-th percentile (upper edge of its bin), 0 if empty."""
        if not self.count:
            return 0.0
        need, seen = p / 100.0 * self.count, 0
        for i, n in enumerate(self.counts):
            seen += n
            if seen >= need:
                return min((i + 1) * self.bin_s, self.max_s)
        return self.max_s

    def over(self, threshold_s: float) -> int:
        """How many gaps were longer than ``threshold_s`` (bin resolution)."""
        return sum(self.counts[int(threshold_s / self.bin_s) + 1:])

    def summary(self) -> dict:
        """Count, p50 / p99 / max in ms."""
        return {"frames": self.count, "p50_ms": 1000 * self.percentile(50), "p99_ms": 1000 * self.percentile(99),
                "max_ms": 1000 * self.max_s}


def raise_thread_priority(priority: int = 10) -> str:
    """Ask for ``SCHED_FIFO`` at ``priority`` for the calling thread (Linux); what it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return f"SCHED_FIFO {priority}"
    except (AttributeError, OSError):  # not Linux, or no CAP_SYS_NICE
        return "normal"


class LinkProxy:
    """The loop: host socket <-> serial port, PING when the line is quiet."""

    def __init__(self, url: str, host: socket.socket, heartbeat_s: float, host_silence_s: float = 5.0,
                 baudrate: int = 115200) -> None:
        self.url, self.baudrate = url, baudrate
        self.host = host
        self.heartbeat_s = heartbeat_s
        self.host_silence_s = host_silence_s
        self.port = None
        self.from_host, self.from_device = P.LineSplitter(CONTROL_LINE), P.LineSplitter()
        self.last_tx = self.last_host_rx = time.monotonic()
        self.host_seq = 0
        self.ping_seqs: list[int] = []
        self.heartbeats = self.port_errors = self.host_silences = 0
        self._gap_open = False
        self.wire_gaps = TxGapStats()
        self.priority = "normal"

    def open_port(self) -> None:
        import serial

        self.port = serial.serial_for_url(self.url, baudrate=self.baudrate, timeout=0, write_timeout=0.5)

    def _write_port(self, frame: bytes) -> None:
        if self.port is None:
            try:
                self.open_port()
            except Exception:  # noqa: BLE001 - still gone: the host times out and declares the link lost
                return
        try:
            self.port.write(frame)
            self.port.flush()
        except Exception:  # noqa: BLE001 - an I/O error is a lost frame; reopen on the next one
            self.port_errors += 1
            self.port = None
            return
        now = time.monotonic()
        if self._gap_open:  # not the first frame, nor the first after a host silence (no heartbeat meant)
            self.wire_gaps.add(now - self.last_tx)
        self._gap_open = True
        self.last_tx = now

    def _send_host(self, line: bytes) -> None:
        self.host.sendall(line + b"\n")

    def _on_host(self, data: bytes) -> None:
        for line in self.from_host.feed(data):
            if line.startswith(b"#"):
                if line.strip() == b"#STATS?":
                    self._send_host(b"#STATS " + json.dumps(self.stats()).encode())
                continue
            m = _REQ_SEQ.match(line)
            if m:
                self.host_seq = int(m.group(1))
            self.last_host_rx = time.monotonic()
            self._write_port(line + b"\n")

    def _on_device(self, data: bytes) -> None:
        for line in self.from_device.feed(data):
            m = _REPLY_SEQ.match(line)
            if m and int(m.group(1)) in self.ping_seqs:
                continue  # the reply to our own heartbeat
            self._send_host(line)

    def _heartbeat(self) -> None:
        seq = (self.host_seq + P.SEQ_MOD // 2) % P.SEQ_MOD
        if seq not in self.ping_seqs:
            self.ping_seqs = (self.ping_seqs + [seq])[-8:]
        self._write_port(P.encode_request(seq, "PING"))
        self.heartbeats += 1

    def stats(self) -> dict:
        return {"heartbeats": self.heartbeats, "priority": self.priority, "port_errors": self.port_errors,
                "host_silences": self.host_silences, "wire_gaps": self.wire_gaps.summary(),
                "wire_gaps_over_50ms": self.wire_gaps.over(0.05)}

    def run(self) -> None:
        """Until the host closes its end."""
        while True:
            now = time.monotonic()
            alive = self.host_silence_s <= 0 or now - self.last_host_rx < self.host_silence_s
            wait = max(0.0, self.last_tx + self.heartbeat_s - now) if alive and self.port is not None else 0.05
            fds = [self.host] + ([self.port.fileno()] if self.port is not None else [])
            ready, _, _ = select.select(fds, [], [], wait)
            if self.host in ready:
                data = self.host.recv(65536)
                if not data:
                    return  # the host is gone: no more heartbeats, the device watchdog stops the robot
                self._on_host(data)
            if self.port is not None and self.port.fileno() in ready:
                try:
                    data = self.port.read(max(1, self.port.in_waiting))
                except Exception:  # noqa: BLE001
                    self.port_errors += 1
                    self.port = None
                    data = b""
                if data:
                    self._on_device(data)
            now = time.monotonic()
            alive = self.host_silence_s <= 0 or now - self.last_host_rx < self.host_silence_s
            if alive and now - self.last_tx >= self.heartbeat_s and self.port is not None:
                self._heartbeat()
            elif not alive and self._gap_open:  # stopped on purpose: that gap is not a late heartbeat
                self._gap_open = False
                self.host_silences += 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--fd", type=int, required=True, help="the host's end of a socketpair")
    ap.add_argument("--baud", type=int, default=115200)
    ap.add_argument("--heartbeat-ms", type=float, default=10.0)
    ap.add_argument("--host-silence-ms", type=float, default=5000.0)
    ap.add_argument("--realtime", action="store_true")
    args = ap.parse_args(argv)
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):  # only the host ends it (closing the socket): its drives-off
        signal.signal(sig, signal.SIG_IGN)      # after a Ctrl-C still needs this process
    host = socket.socket(fileno=args.fd)
    proxy = LinkProxy(args.url, host, args.heartbeat_ms / 1000.0, args.host_silence_ms / 1000.0, args.baud)
    try:
        proxy.priority = raise_thread_priority() if args.realtime else "normal"
        try:
            proxy.open_port()
        except Exception as exc:  # noqa: BLE001 - reported to the host as one line
            proxy._send_host(f"#ERROR cannot open {args.url}: {exc}".encode())
            return 1
        proxy._send_host(f"#READY {proxy.priority}".encode())
        proxy.run()
    except (BrokenPipeError, ConnectionResetError):
        return 0
    finally:
        if proxy.port is not None:
            proxy.port.close()
        host.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
