"""Wire protocol 1.0 of the ColibriDoc robot: framing, CRC, error codes, unit conversion.

The contract is ``docs/protocol.md``. Summary::

    request  >SEQ VERB ARG...*CRC\\n
    reply    <SEQ OK VAL...*CRC\\n    or    <SEQ ERR CODE text*CRC\\n

SEQ is decimal 0..65535 (wraps), CRC is CRC-16/CCITT-FALSE over the bytes between the start
character and ``*`` as 4 upper-case hex digits. Every function here is total: garbage is
dropped (``None``) or reported (a :class:`CommandError` with a stable code), never raised.
"""

from __future__ import annotations

import binascii
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

PROTOCOL_VERSION = "1.0"
MAX_LINE = 200  # bytes per frame without the newline; longer lines are dropped
SEQ_MOD = 65536
MAX_TTL_MS = 100
HOMING_SPEED_FRACTION = 0.5  # HOME moves every axis at this fraction of its maximum speed (docs/protocol.md)
MAX_ABS_INT = 2_000_000_000  # every integer on the wire fits a signed 32-bit int

# Stable error codes (docs/protocol.md, "Errors").
E_BADARG = "BADARG"  # well-formed frame, wrong argument count / type / range
E_UNKNOWN = "UNKNOWN"  # unknown verb
E_LIMIT = "LIMIT"  # target / predicted position or speed outside the limits
E_NOTENA = "NOTENA"  # drives not enabled
E_NOTHOMED = "NOTHOMED"  # not homed
E_FAULT = "FAULT"  # a fault (e-stop, watchdog, stall, limit switch) is latched
E_BUSY = "BUSY"  # a move or homing is in progress
ERROR_CODES = (E_BADARG, E_UNKNOWN, E_LIMIT, E_NOTENA, E_NOTHOMED, E_FAULT, E_BUSY)

# STAT? bit positions.
BIT_ENABLED = 0
BIT_HOMED = 1
BIT_MOVING = 2
BIT_FAULT = 3
BIT_ESTOP = 4
BIT_WATCHDOG = 5
BIT_HOMING = 6
BIT_LIMIT0 = 8  # bits 8..12: limit switch / travel limit of X, Y, Z, A, B

# Verbs: name -> (argument count, description). Arguments are canonical decimal integers.
VERBS: dict[str, int] = {
    "ID?": 0, "PING": 0, "HOME": 0, "ENA": 1, "POS?": 0, "STAT?": 0, "LIM?": 0,
    "MOVA": 6, "VEL": 6, "STOP": 0, "ESTOP": 0, "CLR": 0, "WDG": 1, "WDG?": 0,
}

_INT_RE = re.compile(rb"-?(0|[1-9][0-9]{0,9})\Z")
_TOKEN_RE = re.compile(rb"[!-)+-~]+\Z")  # printable ASCII without space and '*'


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor)."""
    return binascii.crc_hqx(data, 0xFFFF)


def crc_hex(data: bytes) -> str:
    return f"{crc16(data):04X}"


@dataclass(frozen=True)
class Frame:
    """A frame whose CRC and syntax are valid: ``start`` is ``>`` (request) or ``<`` (reply)."""

    start: str
    seq: int
    tokens: tuple[str, ...]
    body: bytes  # the CRC-covered bytes (between the start character and '*')


@dataclass(frozen=True)
class Command:
    """A request that passed the verb-level check: integer arguments."""

    seq: int
    verb: str
    args: tuple[int, ...]


@dataclass(frozen=True)
class CommandError:
    """A valid frame that is not a valid command: answered with ``ERR code``."""

    seq: int
    code: str
    text: str


@dataclass(frozen=True)
class Reply:
    seq: int
    ok: bool
    values: tuple[str, ...] = ()
    code: str = ""
    text: str = ""


def _frame_bytes(start: str, body: str) -> bytes:
    raw = body.encode("ascii")
    return start.encode("ascii") + raw + b"*" + crc_hex(raw).encode("ascii") + b"\n"


def _check_token(tok: str) -> str:
    if not _TOKEN_RE.match(tok.encode("ascii", "replace")):
        raise ValueError(f"invalid protocol token {tok!r}")
    return tok


def encode_request(seq: int, verb: str, args: tuple | list = ()) -> bytes:
    """``>SEQ VERB ARG...*CRC\\n``; ``args`` are ints (or protocol tokens)."""
    if not 0 <= seq < SEQ_MOD:
        raise ValueError(f"SEQ {seq} outside 0..65535")
    parts = [str(seq), _check_token(verb)] + [str(int(a)) if not isinstance(a, str) else _check_token(a) for a in args]
    return _frame_bytes(">", " ".join(parts))


def encode_ok(seq: int, values: tuple | list = ()) -> bytes:
    parts = [str(seq), "OK"] + [str(int(v)) if not isinstance(v, str) else _check_token(v) for v in values]
    return _frame_bytes("<", " ".join(parts))


def encode_err(seq: int, code: str, text: str = "") -> bytes:
    clean = "".join(c if " " <= c <= "~" and c != "*" else "?" for c in text)[:120].strip()
    body = f"{seq} ERR {_check_token(code)}" + (f" {clean}" if clean else "")
    return _frame_bytes("<", body)


_REQ_FRAME_RE = re.compile(rb">((?:0|[1-9][0-9]{0,4})(?: [!-)+-~]+)+)\*([0-9A-F]{4})\r?\n?\Z")
_REP_FRAME_RE = re.compile(rb"<((?:0|[1-9][0-9]{0,4}) [!-)+-~]+(?: [ -)+-~]*)?)\*([0-9A-F]{4})\r?\n?\Z")


def decode_frame(line: bytes) -> Frame | None:
    """Check framing and CRC of one line (without or with its ``\\n``). ``None``: drop it.

    Requests: ``>SEQ TOKEN...`` with single spaces; replies: ``<SEQ KIND`` then free text
    (printable ASCII without ``*``). A trailing ``\\r`` is tolerated."""
    try:
        if not isinstance(line, bytes | bytearray) or len(line) > MAX_LINE + 2:
            return None
        line = bytes(line)
        m = _REQ_FRAME_RE.match(line) if line[:1] == b">" else _REP_FRAME_RE.match(line)
        if m is None:
            return None
        body = m.group(1)
        if len(body) + 6 > MAX_LINE or int(m.group(2), 16) != crc16(body):
            return None
        tokens = body.decode("ascii").split(" ")
        seq = int(tokens[0])
        if seq >= SEQ_MOD:
            return None
        return Frame(chr(line[0]), seq, tuple(tokens[1:]), body)
    except Exception:  # noqa: BLE001 - total by contract
        return None


def parse_int(tok: str) -> int | None:
    """A canonical decimal integer within +-MAX_ABS_INT, else ``None``."""
    b = tok.encode("ascii", "replace")
    if not _INT_RE.match(b):
        return None
    v = int(b)
    return v if abs(v) <= MAX_ABS_INT else None


def parse_command(frame: Frame) -> Command | CommandError | None:
    """Verb-level check of a request frame (``None`` for a reply frame)."""
    if frame.start != ">":
        return None
    verb, raw = frame.tokens[0], frame.tokens[1:]
    if verb not in VERBS:
        return CommandError(frame.seq, E_UNKNOWN, f"unknown verb {verb[:16]}")
    n = VERBS[verb]
    if len(raw) != n:
        return CommandError(frame.seq, E_BADARG, f"{verb} takes {n} arguments, got {len(raw)}")
    args = []
    for i, tok in enumerate(raw):
        v = parse_int(tok)
        if v is None:
            return CommandError(frame.seq, E_BADARG, f"{verb} argument {i + 1} is not a canonical integer")
        args.append(v)
    return Command(frame.seq, verb, tuple(args))


def parse_request(line: bytes) -> Command | CommandError | None:
    """Framing + verb check; ``None`` means drop silently (bad CRC, garbage, a reply)."""
    frame = decode_frame(line)
    return None if frame is None else parse_command(frame)


def parse_reply(line: bytes) -> Reply | None:
    """A reply frame, or ``None`` (garbage / bad CRC / a request / malformed reply)."""
    frame = decode_frame(line)
    if frame is None or frame.start != "<":
        return None
    kind, rest = frame.tokens[0], frame.tokens[1:]
    if kind == "OK":
        if any(not t for t in rest):
            return None
        return Reply(frame.seq, True, tuple(rest))
    if kind == "ERR" and rest and rest[0]:
        return Reply(frame.seq, False, (), rest[0], " ".join(rest[1:]).strip())
    return None


class LineSplitter:
    """Splits a byte stream into lines; overlong lines are discarded up to the next newline."""

    def __init__(self, max_line: int = MAX_LINE + 2) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._discarding = False
        self.discarded = 0

    def feed(self, data: bytes) -> list[bytes]:
        out: list[bytes] = []
        self._buf.extend(data)
        while True:
            i = self._buf.find(b"\n")
            if i < 0:
                if len(self._buf) > self.max_line:
                    self._buf.clear()
                    self._discarding = True
                    self.discarded += 1
                break
            line = bytes(self._buf[:i])
            del self._buf[: i + 1]
            if self._discarding:
                self._discarding = False
                continue
            if len(line) <= self.max_line:
                out.append(line)
            else:
                self.discarded += 1
        return out


# ---- unit conversion (code: mm, rad, s; wire: nm, urad, ms) ---------------------------------

_SCALE = 1e6  # mm -> nm and rad -> urad are both 1e6 (numpy is imported by these two only: the link
#              process, colibri_dock.robot.link_proxy, starts without it)


def q_to_wire(q) -> list[int]:
    """Joints (mm, mm, mm, rad, rad) -> (nm, nm, nm, urad, urad) as ints. Also for rates."""
    import numpy as np

    q = np.asarray(q, dtype=float).reshape(5)
    if not np.all(np.isfinite(q)):
        raise ValueError("non-finite joint value")
    return [int(v) for v in np.rint(q * _SCALE)]


def q_from_wire(vals) -> np.ndarray:
    """(nm, nm, nm, urad, urad) -> (mm, mm, mm, rad, rad); accepts ints or strings."""
    import numpy as np

    return np.array([int(v) for v in vals], dtype=float).reshape(5) / _SCALE


def mm_to_nm(mm: float) -> int:
    return int(round(float(mm) * 1e6))


def nm_to_mm(nm: int) -> float:
    return int(nm) * 1e-6


def seconds_to_ms(s: float) -> int:
    return int(round(float(s) * 1000.0))


def next_seq(seq: int) -> int:
    return (seq + 1) % SEQ_MOD
