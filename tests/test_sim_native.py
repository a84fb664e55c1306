"""The simulator's compiled part (drivers/sim/_native.c) against the pure-Python paths it replaces: the reply
frames, the target commands and the actuators' position loop (one interface, `position_loop.PositionLoop`)."""

from __future__ import annotations

import math
from pathlib import Path

import can
import numpy as np
import pytest

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.sim import native
from kinova_bcil.drivers.sim.position_loop import python_loop

ADDRESSES = [(a, P.HOST) for a in P.JOINTS]
SCALES = (180.0 / math.pi, 180.0 / math.pi, 1.0)
needs_compiler = pytest.mark.skipif(native.find_compiler() is None, reason="no C compiler to build the native part")


def _columns(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    # strided views, as the arm's buffers are, with values from tiny to large and both zeros
    block = rng.standard_normal((3, 12)) * np.array([[1e-30], [3.0], [1e4]])
    block[0, 0], block[1, 2], block[2, 4] = -0.0, 0.0, np.nan
    return block[0, ::2], block[1, ::2], block[2, ::2]


@needs_compiler
@pytest.mark.parametrize("seed", range(5))
def test_the_compiled_frames_are_the_python_frames_to_the_bit(seed: int) -> None:
    compiled = native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES, native=True)
    python = native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES, native=False)
    assert native.status.startswith("compiled"), native.status
    assert type(compiled).__name__ == "ValueFrames"  # not the fallback
    cols = _columns(seed)
    got, want = compiled(2.5, *cols), python(2.5, *cols)
    assert len(got) == len(want) == P.N_JOINTS
    for g, w in zip(got, want, strict=True):
        assert type(g) is can.Message and g.equals(w, timestamp_delta=None)
        assert bytes(g.data) == bytes(w.data) and isinstance(g.data, bytearray)
        assert {s: getattr(g, s) for s in can.Message.__slots__ if s != "__weakref__" and s != "data"} == {
            s: getattr(w, s) for s in can.Message.__slots__ if s != "__weakref__" and s != "data"}
    # the words are the values scaled and rounded to float32, as struct does it (NaN stays NaN)
    words = np.array([P.LAYOUTS[P.Command.ALL_VALUES_1].struct.unpack(f.data) for f in got])
    want_words = np.stack([np.zeros(6), *(c * s for c, s in zip(cols, SCALES, strict=True))], axis=1)
    np.testing.assert_array_equal(words, want_words.astype(np.float32).astype(np.float64))
    got[0].data[0] ^= 1  # each frame owns its bytes
    assert bytes(got[1].data) == bytes(want[1].data)


@needs_compiler
def test_the_compiled_frames_refuse_what_struct_refuses() -> None:
    compiled = native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES, native=True)
    python = native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES, native=False)
    big = np.full(6, 1e300)
    for build in (compiled, python):
        with pytest.raises(OverflowError):
            build(0.0, np.zeros(6), np.zeros(6), big)
    with pytest.raises(ValueError, match="6 float64"):
        compiled(0.0, np.zeros(5), np.zeros(6), np.zeros(6))
    with pytest.raises(ValueError, match="6 float64"):
        compiled(0.0, np.zeros(6, dtype=np.float32), np.zeros(6), np.zeros(6))


def test_without_a_compiler_the_python_path_serves(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("KINOVA_BCIL_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    assert native.load() is None and "no C compiler" in native.status
    frames = native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES)
    cols = _columns(0)
    ref = P.fast_frames(P.Command.ALL_VALUES_1, ADDRESSES)([0.0] * 6, *((c * s).tolist() for c, s in
                                                                       zip(cols, SCALES, strict=True)), 1.0)
    assert all(g.equals(w, timestamp_delta=None) for g, w in zip(frames(1.0, *cols), ref, strict=True))
    assert not list(tmp_path.iterdir())  # nothing half-built left behind
    assert native.position_loop() is python_loop


def test_the_switch_turns_the_compiled_path_off(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "0")
    assert not native.enabled()
    assert type(native.value_frames(P.Command.ALL_VALUES_1, ADDRESSES, SCALES)).__name__ == "function"
    assert native.position_loop() is python_loop


def _capture(channel: str) -> list[tuple[int, bytes, float]]:
    from kinova_bcil.config import TransportConfig
    from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.config import SimConfig

    registry.create(channel, SimConfig(tool="mop"))
    cap: list[can.Message] = []
    with KinovaGen2(TransportConfig(channel=channel, kwargs={"capture": cap})) as d:
        d.enable()
        for k in range(50):
            d.read()
            d.command(np.full(6, 0.3 * math.sin(0.1 * k)))
        d.read()
    registry.release(channel)
    return [(f.arbitration_id, bytes(f.data), f.timestamp) for f in cap]


@pytest.mark.parametrize("path", ["python", pytest.param("compiled", marks=needs_compiler)])
def test_a_driven_arm_exchanges_the_same_frames_on_either_path(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "1" if path == "compiled" else "0")
    got = _capture("native-a")
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "0")
    ref = _capture("native-b")
    assert len(got) == len(ref) > 50 * 6 * 4
    assert got == ref
    assert sum(1 for aid, _, _ in got if P.split_id(aid)[0] == P.Command.ALL_VALUES_1) == 51 * 6


def _run_arm(native_loop: bool, ff: bool) -> tuple[list[bytes], list[int]]:
    from kinova_bcil.drivers.sim.arm import SimArm
    from kinova_bcil.drivers.sim.config import SimConfig

    arm = SimArm(SimConfig(tool="mop", gravity_feedforward=ff))
    pos = arm.actuators.position
    pos.loop = native.position_loop(native=native_loop)
    assert (pos.loop is not python_loop) == native_loop
    arm.set_mode("position")
    targets = arm.position_targets
    start = list(targets)
    states = []
    for k in range(400):
        # steps large enough to saturate the wrist's torque, then a slow ramp back
        for j in range(6):
            targets[j] = start[j] + (0.8 if 50 <= k < 200 else 0.002 * (k % 50)) * (-1) ** j
        arm.step()
        d = arm.data
        states.append(np.concatenate([arm.qpos, arm.qvel, arm.drive_torque, d.ctrl, d.qfrc_applied,
                                      arm.sensor_arrays()[2], pos.integral, pos.prev]).tobytes())
    return states, arm.saturations.tolist()


@needs_compiler
@pytest.mark.parametrize("ff", [True, False])
def test_the_compiled_position_loop_is_the_python_loop_to_the_bit(ff: bool) -> None:
    got, sat = _run_arm(True, ff)
    want, sat_ref = _run_arm(False, ff)
    assert sum(sat_ref) > 0  # the saturation branch ran
    assert sat == sat_ref
    assert got == want


def _loop_args(seed: int) -> list[object]:
    """Arguments of one position-loop tick: strided (6,) views as the arm's MjData buffers are, torque limits low
    enough that some joints saturate each way, with and without the gravity feedforward."""
    rng = np.random.default_rng(seed)

    def col(scale: float) -> np.ndarray:
        return (rng.standard_normal(12) * scale)[::2]

    q, dq = col(1.0), col(0.5)
    pc = q + col(0.3)
    return [q, dq, col(5.0) if seed % 2 else None, pc.tolist(), (pc + col(0.003)).tolist(),
            col(2.0).tolist(), rng.uniform(10, 100, 6).tolist(), rng.uniform(1, 10, 6).tolist(),
            rng.uniform(0, 0.5, 6).tolist(), rng.uniform(5, 60, 6).tolist(), rng.uniform(0, 0.3, 6).tolist(),
            1000.0, 100.0, np.arange(6, dtype=np.int64), np.full(6, np.nan), np.zeros(12)[::2], np.zeros(6)]


def _outputs(args: list[object]) -> list[bytes]:
    """What a tick writes: prev, integral, saturations, drive, ctrl, friction, as bytes (bit for bit)."""
    return [np.asarray(args[i]).tobytes() for i in (4, 5, 13, 14, 15, 16)]


@pytest.mark.parametrize("seed", range(6))
def test_the_python_position_loop_is_the_loop_the_docstring_states(seed: int) -> None:
    args = _loop_args(seed)
    q, dq, g, pc, prev, integ, kp, kd, kit, tl, fc, inv_t, inv_vc = (np.array(a, dtype=np.float64) if a is not
                                                                     None else np.zeros(6) for a in args[:13])
    sat0 = np.array(args[13])
    python_loop(*args)
    e = pc - q
    u = kd * ((pc - prev) * inv_t - dq) + kp * e + integ + g
    over = np.abs(u) > tl
    np.testing.assert_allclose(args[14], np.clip(u, -tl, tl), rtol=1e-12)
    np.testing.assert_array_equal(args[14], args[15])  # ctrl carries the drive torque
    np.testing.assert_array_equal(args[13], sat0 + over)
    # the integral does not wind further into a saturation
    np.testing.assert_allclose(args[5], integ + kit * np.where(over & ((e > 0) == (u > 0)), 0.0, e), rtol=1e-12)
    np.testing.assert_allclose(args[16], -fc * np.tanh(dq * inv_vc), rtol=1e-12)
    assert args[4] == pc.tolist()


@needs_compiler
@pytest.mark.parametrize("seed", range(6))
def test_both_position_loops_write_the_same_bits(seed: int) -> None:
    compiled = native.position_loop(native=True)
    assert compiled is not python_loop
    got, want = _loop_args(seed), _loop_args(seed)
    compiled(*got)
    python_loop(*want)
    assert _outputs(got) == _outputs(want)
    assert isinstance(got[5], list) and all(type(x) is float for x in got[5])


def test_the_loops_saturate_both_ways_in_these_cases() -> None:
    """The cases above reach both saturations and the unsaturated branch (or they would prove little)."""
    seen = set()
    for seed in range(6):
        args = _loop_args(seed)
        sat0 = np.array(args[13])
        python_loop(*args)
        hit = np.array(args[13]) > sat0
        u = np.asarray(args[14])
        seen |= {"up" if x > 0 else "down" for x in u[hit]} | ({"free"} if not hit.all() else set())
    assert seen == {"up", "down", "free"}


@needs_compiler
def test_the_compiled_position_loop_refuses_wrong_arguments() -> None:
    loop = native.position_loop(native=True)
    assert loop is not None
    z = np.zeros(6)
    lists = [[0.0] * 6 for _ in range(8)]
    args = [z, z, None, *lists, 1000.0, 1.0, np.zeros(6, dtype=np.int64), np.zeros(6), np.zeros(6), np.zeros(6)]
    loop(*args)  # well-formed: runs
    with pytest.raises(ValueError, match=r"\(6,\)"):
        loop(*args[:14], np.zeros(5), *args[15:])
    with pytest.raises(TypeError, match="list of 6"):
        loop(*args[:3], (0.0,) * 6, *args[4:])
    with pytest.raises(TypeError, match="17 arguments"):
        loop(*args[:16])


def _bus_story(channel: str) -> tuple[list[object], bool]:
    """Odd and ordinary host frames into a simulated arm's bus: what it did with each."""
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.bus import KinovaSimBus
    from kinova_bcil.drivers.sim.config import SimConfig

    arm = registry.create(channel, SimConfig(tool="none"))
    bus = KinovaSimBus(channel=channel, fd=True)
    cmd = P.fast_frames(P.Command.POSITION_CMD_ALL, [(P.HOST, a) for a in P.JOINTS])

    def period(deg: float, torque: float = 0.0) -> list[can.Message]:
        return cmd([deg] * 6, [deg] * 6, [torque] * 6, [0] * 6)

    odd = period(1.0)
    nan = P.rs485_frame(P.Command.POSITION_CMD_ALL, P.HOST, 0x12, P.pack(P.Command.POSITION_CMD_ALL,
                                                                           (0.0, 0.0, 0.0, 0))[:16])
    nan.data[0:4] = b"\x00\x00\xc0\x7f"  # NaN angle
    short = can.Message(arbitration_id=odd[0].arbitration_id, is_extended_id=True, is_fd=True, data=bytes(12))
    frames = [*period(2.0), *period(3.0)[:3], odd[1], *period(4.0), nan, short, odd[3], odd[3],  # a lost period
              *P.encode(P.Command.SWITCH_MODE, P.HOST, 0x10, (int(P.Mode.TORQUE), 0, 0, 0)), *period(5.0, 0.5),
              *P.encode(P.Command.POSITION_CMD_ALL, P.HOST, 0x11, (6.0, 6.0, 0.0, 0), fd=False), *period(7.0)]
    story: list[object] = []
    for f in frames:
        try:
            bus.send(f)
        except Exception as e:  # the same refusal either way
            story.append(repr(e))
        replies = []
        while (r := bus.recv(0.0)) is not None:
            replies.append((r.arbitration_id, bytes(r.data)))
        story.append((list(arm.position_targets), arm.step_count, bus.protocol_errors, bus.lost_periods,
                      list(bus._have), bus._missing, arm.mode, replies))
    compiled = bus._take is not None
    bus.shutdown()
    registry.release(channel)
    return story, compiled


@pytest.mark.parametrize("path", ["python", pytest.param("compiled", marks=needs_compiler)])
def test_odd_commands_meet_the_same_answers_on_either_path(path: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "1" if path == "compiled" else "0")
    got, compiled = _bus_story("story-a")
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "0")
    want, python = _bus_story("story-b")
    assert compiled == (path == "compiled") and not python
    assert got == want
    last = want[-1]
    assert isinstance(last, tuple) and last[2] >= 2 and last[3] >= 1  # NaN and short frames refused, a period lost
