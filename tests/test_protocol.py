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
addresses = st.sampled_from([P.HOST, *P.JOINTS])


def _values(cmd: P.Command) -> st.SearchStrategy[tuple[float | int, ...]]:
    return st.tuples(*(f32 if f.fmt == "f" else u32 for f in P.LAYOUTS[cmd].fields))


@st.composite
def messages(draw: st.DrawFn) -> tuple[P.Command, int, int, tuple[float | int, ...]]:
    cmd = draw(st.sampled_from(list(P.Command)))
    return cmd, draw(addresses), draw(addresses), draw(_values(cmd))


def _frames(cmd: P.Command, src: int, dst: int, vals: tuple[float | int, ...], fd: bool) -> list[can.Message]:
    """The frames of a message, built for configuration writes too (encode refuses those) from its packed bytes."""
    if cmd not in P.CONFIG_WRITES:
        return P.encode(cmd, src, dst, vals, fd=fd)
    data = P.pack(cmd, vals)
    if fd:
        return [P.rs485_frame(cmd, src, dst, data)]
    return [can.Message(arbitration_id=P.make_id(cmd, src, dst, p), data=data[8 * p:8 * p + 8]) for p in (0, 1)]


def test_codes_are_the_gen2_actuators() -> None:
    # research/kinova-gen2-sdk.md: the comm-layer header's codes
    assert {c.name: int(c) for c in P.Command if c in (
        P.Command.GET_POSITION, P.Command.POSITION, P.Command.POSITION_CMD_ALL, P.Command.ALL_VALUES_1,
        P.Command.ALL_VALUES_2, P.Command.ALL_VALUES_3, P.Command.REPORT_ERROR, P.Command.CLEAR_ERROR,
        P.Command.NACK, P.Command.ACK, P.Command.SWITCH_MODE, P.Command.SWITCH_MODE_REPLY)} == {
        "GET_POSITION": 0x01, "POSITION": 0x02, "POSITION_CMD_ALL": 0x14, "ALL_VALUES_1": 0x15,
        "ALL_VALUES_2": 0x16, "ALL_VALUES_3": 0x17, "REPORT_ERROR": 0x30, "CLEAR_ERROR": 0x33, "NACK": 0x3E,
        "ACK": 0x3F, "SWITCH_MODE": 0x203, "SWITCH_MODE_REPLY": 0x204}
    assert {int(c) for c in P.CONFIG_WRITES} >= {0x21, 0x24, 0x25, 0x40, 0x41, 0x42}
    assert P.MODE_ACCEPTED == {P.Mode.POSITION: 1, P.Mode.TORQUE: 257}
    assert all(lay.struct.size == P.MESSAGE_BYTES for lay in P.LAYOUTS.values())
    assert set(P.LAYOUTS) == set(P.Command)


@pytest.mark.parametrize("cmd", list(P.Command), ids=lambda c: c.name)
@given(data=st.data(), fd=st.booleans())
@settings(max_examples=15, deadline=None)
def test_every_code_round_trips_and_config_writes_are_refused(cmd: P.Command, data: st.DataObject,
                                                              fd: bool) -> None:
    src, dst = data.draw(addresses), data.draw(addresses)
    vals = data.draw(_values(cmd))
    if cmd in P.CONFIG_WRITES:
        with pytest.raises(ProtocolError, match="writes an actuator's configuration"):
            P.encode(cmd, src, dst, vals, fd=fd)
        with pytest.raises(ProtocolError, match="configuration"):
            P.fast_encoder(cmd, src, dst)
    frames = _frames(cmd, src, dst, vals, fd)
    assert len(frames) == (1 if fd else 2)
    assert all(len(f.data) == (16 if fd else 8) for f in frames)
    r = P.Reassembler()
    out = [r.feed(f) for f in frames]
    msg = out[-1]
    assert all(o is None for o in out[:-1])
    assert msg is not None
    assert (msg.command, msg.src, msg.dst) == (cmd, src, dst)
    assert msg.values == vals  # float32 inputs survive exactly
    if fd:
        assert P.rs485_fields(frames[0]) == (int(cmd), src, dst, P.pack(cmd, vals))


def test_rs485_mapping_is_the_sdk_message_and_back() -> None:
    data = struct.pack("<fffI", 10.5, 10.5, 0.0, 0)
    f = P.rs485_frame(0x14, P.HOST, 0x13, data)
    assert (f.arbitration_id, f.is_extended_id, f.is_fd, bytes(f.data)) == (0x00140013, True, True, data)
    assert P.rs485_fields(f) == (0x14, 0x00, 0x13, data)
    with pytest.raises(ProtocolError, match="16 data bytes"):
        P.rs485_frame(0x14, 0, 0x13, data[:8])
    with pytest.raises(ProtocolError, match="not one whole"):
        P.rs485_fields(can.Message(arbitration_id=P.make_id(0x14, 0, 0x13, 1), data=data, is_fd=True))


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
    [ok] = P.encode(P.Command.ALL_VALUES_1, 0x10, P.HOST, (1.0, 2.0, 3.0, 4.0))
    with pytest.raises(ProtocolError, match="unknown command"):
        P.decode(can.Message(arbitration_id=P.make_id(0x7FF, 0x10, 0), data=ok.data, is_fd=True))
    with pytest.raises(ProtocolError, match="standard identifier"):
        P.decode(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"12345678"))
    with pytest.raises(ProtocolError, match="needs 16"):
        P.decode(can.Message(arbitration_id=ok.arbitration_id, data=bytes(ok.data[:12]), is_fd=True))
    nan = struct.pack("<ffff", 1.0, 2.0, float("nan"), 0.0)
    with pytest.raises(ProtocolError, match="speed is not finite"):
        P.decode(can.Message(arbitration_id=ok.arbitration_id, data=nan, is_fd=True))
    with pytest.raises(ProtocolError, match="unknown address"):
        P.decode(can.Message(arbitration_id=P.make_id(P.Command.ALL_VALUES_1, 0x33, 0), data=ok.data, is_fd=True))
    with pytest.raises(ProtocolError, match="not finite"):
        P.encode(P.Command.POSITION_CMD_ALL, P.HOST, 0x10, (float("inf"), 0.0, 0.0, 0))
    with pytest.raises(ProtocolError, match="classic frame holds half"):
        P.decode(can.Message(arbitration_id=ok.arbitration_id, data=bytes(ok.data[:8])))


def test_fast_encoder_builds_the_same_frame_as_encode() -> None:
    for cmd, src, dst, vals in [
        (P.Command.POSITION_CMD_ALL, P.HOST, 0x12, (-12.5, -12.5, 0.25, 0)),
        (P.Command.GET_POSITION, P.HOST, 0x10, (0, 0, 0, 0)),
        (P.Command.ALL_VALUES_1, 0x15, P.HOST, (1.0, 2.0, 3.0, 4.0)),
    ]:
        [ref] = P.encode(cmd, src, dst, vals)
        got = P.fast_encoder(cmd, src, dst)(*vals)
        assert got.equals(ref, timestamp_delta=None), (got, ref)
        assert (got.dlc, got.channel, got.error_state_indicator) == (ref.dlc, None, False)


def test_fast_frames_builds_a_period_of_frames_as_encode_does() -> None:
    cols = ([0.0, 1.5, -2.25], [10.0, -20.5, 30.25], [0.5, 0.0, -0.125], [1.0, 2.0, 3.0])
    pairs = [(0x10, P.HOST), (0x13, P.HOST), (0x15, P.HOST)]
    got = P.fast_frames(P.Command.ALL_VALUES_1, pairs)(*cols, 4.5)
    assert len(got) == 3
    for i, ((src, dst), frame) in enumerate(zip(pairs, got, strict=True)):
        [ref] = P.encode(P.Command.ALL_VALUES_1, src, dst, tuple(c[i] for c in cols))
        assert frame.equals(ref, timestamp_delta=None), (frame, ref)
        assert frame.timestamp == 4.5 and isinstance(frame.data, bytearray)
        assert P.decode(frame).values == tuple(c[i] for c in cols)
    assert len({id(f) for f in got}) == 3 and len({id(f.data) for f in got}) == 3  # each frame its own
    with pytest.raises(ValueError):  # a column shorter than the addresses is an error, not a short period
        P.fast_frames(P.Command.ALL_VALUES_1, pairs)([0.0] * 2, *cols[1:])
    with pytest.raises(ProtocolError, match="configuration"):
        P.fast_frames(P.Command.KP_GAIN, pairs)


def test_classic_split_needs_both_halves() -> None:
    first, second = P.encode(P.Command.ALL_VALUES_1, 0x11, P.HOST, (1.0, 2.0, 3.0, 4.0), fd=False)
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
    [frame] = _frames(cmd, src, dst, vals, fd=True)
    decoded = db.decode_message(frame.arbitration_id, bytes(frame.data))
    for f, v in zip(P.LAYOUTS[cmd].fields, vals, strict=True):
        assert decoded[f.name] == pytest.approx(v, rel=0, abs=0)


_DB: list[cantools.database.Database] = []


def _db() -> cantools.database.Database:
    if not _DB:
        _DB.append(cantools.database.load_file(str(DATA_DIR / "kinova_gen2.dbc")))
    return _DB[0]
