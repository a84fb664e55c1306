"""The Gen2 message set: round trips, refusals, and the DBC read by a third-party decoder (cantools)."""

from __future__ import annotations

import math
import struct

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from kinova_bcil.config import DATA_DIR
from kinova_bcil.drivers import dbc
from kinova_bcil.drivers import protocol as P
from kinova_bcil.errors import ProtocolError

f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
u32 = st.integers(0, 2**32 - 1)
addresses = st.sampled_from([P.HOST, P.BROADCAST, *P.JOINTS])


@st.composite
def messages(draw: st.DrawFn) -> tuple[P.Command, int, int, tuple[float | int, ...]]:
    cmd = draw(st.sampled_from(list(P.Command)))
    vals = tuple(draw(f32 if f.fmt == "f" else u32) for f in P.LAYOUTS[cmd].fields)
    return cmd, draw(addresses), draw(addresses), vals


@given(messages(), st.booleans())
@settings(max_examples=400, deadline=None)
def test_encode_then_decode_is_identity(m: tuple[P.Command, int, int, tuple[float | int, ...]], fd: bool) -> None:
    cmd, src, dst, vals = m
    if cmd in P.GROUP_COMMANDS and not fd:
        with pytest.raises(ProtocolError, match="needs CAN FD"):
            P.encode(cmd, src, dst, vals, fd=fd)
        return
    frames = P.encode(cmd, src, dst, vals, fd=fd)
    assert all(len(f.data) <= (P.FD_BYTES[cmd] if fd else 8) for f in frames)
    assert not fd or len(frames[0].data) == (32 if cmd in P.GROUP_COMMANDS else 16)
    r = P.Reassembler()
    out = [r.feed(f) for f in frames]
    msg = out[-1]
    assert all(o is None for o in out[:-1])
    assert msg is not None
    assert (msg.command, msg.src, msg.dst) == (cmd, src, dst)
    assert msg.values == vals  # float32 inputs survive exactly


@given(st.integers(0, 2**32 - 1), st.binary(max_size=64), st.booleans(), st.booleans())
@settings(max_examples=1500, deadline=None)
def test_random_frames_only_raise_protocol_error(arb: int, data: bytes, ext: bool, fd: bool) -> None:
    if not ext:
        arb &= 0x7FF
    elif arb >= 2**29 and not fd:
        arb &= 0x1FFFFFFF
    try:
        msg = can.Message(arbitration_id=arb, is_extended_id=ext, data=data, is_fd=fd or len(data) > 8)
    except ValueError:
        return
    r = P.Reassembler()
    for feed in (P.decode, r.feed):
        try:
            out = feed(msg)
        except ProtocolError:
            continue
        if out is not None:
            assert all(math.isfinite(v) for v in out.values)


def test_decode_refuses_each_fault_with_a_reason() -> None:
    [ok] = P.encode(P.Command.JOINT_STATE, 0x10, P.HOST, (1.0, 2.0, 3.0, 4.0))
    with pytest.raises(ProtocolError, match="unknown command"):
        P.decode(can.Message(arbitration_id=P.make_id(0x7FF, 0x10, 0), data=ok.data, is_fd=True))
    with pytest.raises(ProtocolError, match="standard identifier"):
        P.decode(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"12345678"))
    with pytest.raises(ProtocolError, match="expected 16"):
        P.decode(can.Message(arbitration_id=ok.arbitration_id, data=bytes(ok.data[:12]), is_fd=True))
    nan = struct.pack("<ffff", 1.0, float("nan"), 0.0, 0.0)
    with pytest.raises(ProtocolError, match="velocity is not finite"):
        P.decode(can.Message(arbitration_id=ok.arbitration_id, data=nan, is_fd=True))
    with pytest.raises(ProtocolError, match="unknown address"):
        P.decode(can.Message(arbitration_id=P.make_id(P.Command.JOINT_STATE, 0x33, 0), data=ok.data, is_fd=True))
    with pytest.raises(ProtocolError, match="not finite"):
        P.encode(P.Command.VELOCITY_CMD, P.HOST, 0x10, (float("inf"), 1))


def test_group_command_is_one_fd_frame_and_refused_on_classic_can() -> None:
    vals = (1.5, -2.0, 3.25, 0.0, -0.5, 7.0, 42)
    [f] = P.encode(P.Command.GROUP_VELOCITY_CMD, P.HOST, P.BROADCAST, vals)
    assert f.is_fd and len(f.data) == 32
    assert struct.unpack_from("<6fI", bytes(f.data)) == vals  # joint 0 first, then the sequence number
    assert P.decode(f).values == vals
    fast = P.fast_encoder(P.Command.GROUP_VELOCITY_CMD, P.HOST, P.BROADCAST)(*vals)
    assert fast.equals(f, timestamp_delta=None)
    with pytest.raises(ProtocolError, match="expected 32"):
        P.decode(can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data[:16]), is_fd=True))
    classic = can.Message(arbitration_id=f.arbitration_id, data=bytes(f.data[:8]))
    with pytest.raises(ProtocolError, match="only on CAN FD"):
        P.Reassembler().feed(classic)
    with pytest.raises(ValueError, match="two classic frames"):
        P.fast_encoder(P.Command.GROUP_VELOCITY_CMD, P.HOST, P.BROADCAST, fd=False)


def test_fast_encoder_builds_the_same_frame_as_encode() -> None:
    for cmd, src, dst, vals in [
        (P.Command.VELOCITY_CMD, P.HOST, 0x12, (-12.5, 7)),
        (P.Command.STATE_REQUEST, P.HOST, P.BROADCAST, (99,)),
        (P.Command.JOINT_STATE, 0x15, P.HOST, (1.0, 2.0, 3.0, 4.0)),
    ]:
        for fd in (True, False):
            if not fd and P.LAYOUTS[cmd].struct.size > 8:
                continue
            [ref] = P.encode(cmd, src, dst, vals, fd=fd)
            got = P.fast_encoder(cmd, src, dst, fd)(*vals)
            assert got.equals(ref, timestamp_delta=None), (got, ref)
            assert (got.dlc, got.is_rx, got.channel, got.error_state_indicator) == (ref.dlc, ref.is_rx, None, False)


def test_classic_split_needs_both_halves() -> None:
    first, second = P.encode(P.Command.JOINT_STATE, 0x11, P.HOST, (1.0, 2.0, 3.0, 4.0), fd=False)
    r = P.Reassembler()
    with pytest.raises(ProtocolError, match="second half without its first"):
        r.feed(second)
    assert r.feed(first) is None
    out = r.feed(second)
    assert out is not None and out.values == (1.0, 2.0, 3.0, 4.0)


def test_shipped_dbc_is_generated_from_the_code() -> None:
    assert (DATA_DIR / "kinova_gen2.dbc").read_text() == dbc.dbc_text()


@given(messages())
@settings(max_examples=200, deadline=None)
def test_cantools_reads_what_we_encode(m: tuple[P.Command, int, int, tuple[float | int, ...]]) -> None:
    cmd, src, dst, vals = m
    known = {(c, s, d) for c, s, d in dbc.frames()}
    if (cmd, src, dst) not in known:
        return
    db = _db()
    [frame] = P.encode(cmd, src, dst, vals, fd=True)
    decoded = db.decode_message(frame.arbitration_id, bytes(frame.data))
    for f, v in zip(P.LAYOUTS[cmd].fields, vals, strict=True):
        assert decoded[f.name] == pytest.approx(v, rel=0, abs=0)


_DB: list[cantools.database.Database] = []


def _db() -> cantools.database.Database:
    if not _DB:
        _DB.append(cantools.database.load_file(str(DATA_DIR / "kinova_gen2.dbc")))
    return _DB[0]
