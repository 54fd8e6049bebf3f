"""Protocol 1.0 codec: CRC, framing, round trips, and a parser that never crashes on garbage."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from colibri_dock.robot import protocol as P  # noqa: N812


def test_crc_known_value():
    assert P.crc16(b"123456789") == 0x29B1
    assert P.crc_hex(b"123456789") == "29B1"


def test_request_frame_layout():
    line = P.encode_request(7, "MOVA", [1000, -2, 0, 5, -6, 4000000])
    body = b"7 MOVA 1000 -2 0 5 -6 4000000"
    assert line == b">" + body + b"*" + P.crc_hex(body).encode() + b"\n"
    cmd = P.parse_request(line)
    assert cmd == P.Command(7, "MOVA", (1000, -2, 0, 5, -6, 4000000))


def test_reply_round_trips():
    ok = P.parse_reply(P.encode_ok(65535, [1, -2, "NONE"]))
    assert ok == P.Reply(65535, True, ("1", "-2", "NONE"))
    err = P.parse_reply(P.encode_err(3, P.E_LIMIT, "target x outside the travel limits"))
    assert err.seq == 3 and not err.ok and err.code == "LIMIT" and err.text == "target x outside the travel limits"
    # a '*' in an error text cannot break the frame
    err2 = P.parse_reply(P.encode_err(4, P.E_BADARG, "a*b"))
    assert err2.code == "BADARG" and "*" not in err2.text


@given(seq=st.integers(0, 65535), verb=st.sampled_from(sorted(P.VERBS)),
       args=st.lists(st.integers(-P.MAX_ABS_INT, P.MAX_ABS_INT), max_size=6))
def test_request_round_trip(seq, verb, args):
    args = args[: P.VERBS[verb]] + [0] * max(0, P.VERBS[verb] - len(args))
    cmd = P.parse_request(P.encode_request(seq, verb, args))
    assert cmd == P.Command(seq, verb, tuple(args))


def test_verb_level_errors_are_reported_not_raised():
    assert P.parse_request(P.encode_request(1, "FLY")).code == P.E_UNKNOWN
    assert P.parse_request(P.encode_request(1, "ENA")).code == P.E_BADARG  # missing argument
    assert P.parse_request(P.encode_request(1, "WDG", ["007"])).code == P.E_BADARG  # not canonical
    assert P.parse_request(P.encode_request(1, "WDG", ["1e3"])).code == P.E_BADARG
    assert P.parse_request(P.encode_request(1, "WDG", ["99999999999"])).code == P.E_BADARG
    # replies are not requests
    assert P.parse_request(P.encode_ok(1)) is None


def test_bad_crc_and_bad_framing_are_dropped():
    good = P.encode_request(12, "PING")
    assert P.parse_request(good) is not None
    assert P.parse_request(good.replace(b"PING", b"PINH")) is None  # CRC no longer matches
    assert P.parse_request(good.lower()) is None  # lower-case CRC digits are not allowed
    assert P.parse_request(b">12 PING\n") is None  # no CRC
    assert P.parse_request(b"") is None
    assert P.parse_request(b">70000 PING*" + P.crc_hex(b"70000 PING").encode()) is None  # SEQ > 65535
    body = b"12  PING"  # double space
    assert P.parse_request(b">" + body + b"*" + P.crc_hex(body).encode()) is None
    assert P.parse_request(b">" + b"1" * 300 + b"*0000") is None  # overlong


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=260))
def test_parser_never_crashes_and_only_accepts_exact_frames(data):
    """Garbage never becomes a command: whatever is accepted re-encodes to the same bytes."""
    for line in [data, *data.split(b"\n")]:
        cmd = P.parse_request(line)
        reply = P.parse_reply(line)
        stripped = line[:-1] if line.endswith(b"\n") else line
        stripped = stripped[:-1] if stripped.endswith(b"\r") else stripped
        if isinstance(cmd, P.Command):
            assert P.encode_request(cmd.seq, cmd.verb, cmd.args).rstrip(b"\n") == stripped
        if reply is not None:
            assert reply.seq < 65536


@settings(max_examples=300, deadline=None)
@given(seq=st.integers(0, 65535), verb=st.sampled_from(["MOVA", "VEL", "ENA", "HOME", "ESTOP"]),
       pos=st.integers(0, 60), byte=st.integers(0, 255))
def test_any_single_byte_corruption_is_never_accepted(seq, verb, pos, byte):
    args = [1, 2, 3, 4, 5, 6][: P.VERBS[verb]]
    frame = P.encode_request(seq, verb, args).rstrip(b"\n")
    i = pos % len(frame)
    if frame[i] == byte or (i == len(frame) - 1 and byte == 13):
        return
    mutated = frame[:i] + bytes([byte]) + frame[i + 1:]
    for part in mutated.split(b"\n"):
        parsed = P.parse_request(part)
        assert not isinstance(parsed, P.Command), (frame, mutated)
        assert parsed is None or P.decode_frame(part).body == frame[1:-5]  # only a CommandError of the same body


@given(st.lists(st.binary(max_size=80), max_size=20))
def test_line_splitter_bounded(chunks):
    sp = P.LineSplitter()
    for ch in chunks:
        for line in sp.feed(ch):
            assert b"\n" not in line and len(line) <= sp.max_line


def test_line_splitter_reassembles_and_discards_overlong():
    sp = P.LineSplitter()
    f1, f2 = P.encode_request(1, "PING"), P.encode_request(2, "STOP")
    out = sp.feed(f1[:5]) + sp.feed(f1[5:] + f2[:3]) + sp.feed(b"x" * 500) + sp.feed(f2[3:])
    assert out == [f1.rstrip(b"\n")]  # f2 was glued to an overlong line: discarded
    assert sp.feed(f2) == [f2.rstrip(b"\n")]


def test_units_round_trip():
    q = np.array([1.23456789, -14.9999, 0.00005, 0.4999999, -0.000001])
    wire = P.q_to_wire(q)
    assert wire == [1234568, -14999900, 50, 500000, -1]
    assert np.allclose(P.q_from_wire(wire), q, atol=1e-6)
