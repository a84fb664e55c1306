"""Fuzzing the three places bad input enters: CAN frames, configuration files, episode files.

Each may fail, but only with its own typed error (ProtocolError, ConfigError, RecordingError): never a traceback
from deeper down, never a hang. Each test stays well under 20 s.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from kinova_bcil import config as C
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.sim.faults import FaultConfig
from kinova_bcil.errors import ConfigError, ProtocolError, RecordingError
from kinova_bcil.recording.reader import file_attrs, list_episodes, read_episodes
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.types import ArmSample, ArmState, CycleSample

FAST = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

# ------------------------------------------------------------------------------------------------ the decoder
ids = st.one_of(
    st.integers(0, 2**29 - 1),
    st.sampled_from([P.make_id(c, s, d, p) for c in P.Command for s in (P.HOST, *P.JOINTS) for d in (P.HOST, 0x12)
                     for p in (0, 1)]),
)


@FAST
@given(ids, st.binary(max_size=64), st.booleans(), st.booleans(), st.booleans())
def test_decoder_and_reassembler_raise_only_protocol_error(aid: int, data: bytes, fd: bool, ext: bool,
                                                           err: bool) -> None:
    msg = can.Message(arbitration_id=aid if ext else aid & 0x7FF, is_extended_id=ext, is_fd=fd,
                      data=data[: 64 if fd else 8], is_error_frame=err, check=False)
    r = P.Reassembler()
    for feed in (P.decode, r.feed, r.feed):
        try:
            m = feed(msg)
        except ProtocolError:
            continue
        if m is not None:
            # whatever decodes is a valid message: known command, finite floats
            assert isinstance(m.command, P.Command)
            assert all(math.isfinite(v) for v in m.values)


# ------------------------------------------------------------------------------------------- the config loader
MODELS: list[type[C.Model]] = [C.ArmConfig, C.CalibrationConfig, C.GainsConfig, C.LoopConfig, C.TransportConfig,
                               C.ModelConfig, C.DataConfig, C.TrainConfig, FaultConfig]
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12), st.floats(allow_nan=True),
                    st.text(max_size=12))
values = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=8),
                                                       st.dictionaries(st.text(max_size=8), inner, max_size=4)),
                      max_leaves=20)


def _field_names(model: type[C.Model]) -> list[str]:
    return sorted(model.model_fields)


@pytest.mark.slow
@FAST
@given(st.sampled_from(MODELS), st.data())
def test_validate_raises_only_config_error(model: type[C.Model], data: st.DataObject) -> None:
    names = _field_names(model)
    keys = st.one_of(st.sampled_from(names), st.text(max_size=10))
    mapping = data.draw(st.one_of(values, st.dictionaries(keys, values, max_size=6)))
    try:
        C.validate(model, mapping, "fuzz")
    except ConfigError as e:
        assert str(e).startswith("fuzz")


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(model=st.sampled_from(MODELS), text=st.one_of(st.text(max_size=200), st.binary(max_size=200)))
def test_load_yaml_raises_only_config_error(model: type[C.Model], text: str | bytes, tmp_path: Path) -> None:
    p = tmp_path / "c.yaml"
    p.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "surrogatepass"))
    try:
        C.load_yaml(p, model)
    except ConfigError:
        pass


# ------------------------------------------------------------------------------------------------ the reader
def _good_file(path: Path) -> None:
    z = np.zeros(6)
    with RecordingFile(path, writer="thread", min_free_bytes=0) as rec:
        ep = rec.begin_episode({"control_period": 0.001}, extras=["f"])
        for k in range(150):
            a = ArmSample(ArmState(z + k, z, z, z, 0.0), z, z)
            ep(CycleSample(k, k * 0.001, a, a, {"f": float(k)}))
        ep.end(attrs={"faults": {"missed_cycles": 0}})


class Good:
    """The bytes of a valid episode file (a class, so hypothesis does not print 2 MB when a case fails)."""

    def __init__(self, data: bytes) -> None:
        self.data = data

    def __repr__(self) -> str:
        return f"Good({len(self.data)} bytes)"


@pytest.fixture(scope="module")
def good_bytes(tmp_path_factory: pytest.TempPathFactory) -> Good:
    p = tmp_path_factory.mktemp("fz") / "good.h5"
    _good_file(p)
    return Good(p.read_bytes())


def _read_all(p: Path) -> None:
    for fn in (file_attrs, list_episodes, lambda q: read_episodes(q, include_incomplete=True)):
        try:
            fn(p)
        except RecordingError:
            pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255)), min_size=1, max_size=12),
       keep=st.floats(0.05, 1.0))
def test_reader_on_corrupted_files_raises_only_recording_error(flips: list[tuple[float, int]], keep: float,
                                                                good_bytes: Good, tmp_path: Path) -> None:
    data = bytearray(good_bytes.data)
    for where, byte in flips:
        data[min(int(where * len(data)), len(data) - 1)] = byte
    p = tmp_path / "bad.h5"
    p.write_bytes(bytes(data[: max(1, int(keep * len(data)))]) if keep < 0.999 else bytes(data))
    _read_all(p)


# Text an HDF5 attribute can hold: h5py refuses surrogates (not UTF-8) and NUL (variable-length strings end there)
# when the test writes the attribute, before the reader under test ever runs.
_H5_TEXT = st.text(alphabet=st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), max_size=10)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(attrs=st.dictionaries(st.sampled_from(["control_period", "n_samples", "completed", "json_attrs", "gains",
                                        "duration", "mop_length"]),
                       st.one_of(st.integers(-5, 10**6), st.floats(allow_nan=True), _H5_TEXT, st.booleans()),
                       max_size=4),
       drop=st.sampled_from(["time", "master/theta", "slave/tau", "extras/f", None]), shape=st.integers(0, 3))
# valid JSON that is not a list of names (found by this test in CI): one RecordingError line, not a TypeError
@example(attrs={"json_attrs": "Infinity"}, drop=None, shape=0)
@example(attrs={"json_attrs": '["gains", 3]'}, drop=None, shape=0)
def test_reader_on_well_formed_hdf5_with_wrong_contents(attrs: dict[str, Any], drop: str | None, shape: int,
                                                        good_bytes: Good, tmp_path: Path) -> None:
    p = tmp_path / "odd.h5"
    p.write_bytes(good_bytes.data)
    with h5py.File(p, "a") as f:
        g = f["episodes/ep_0000"]
        for k, v in attrs.items():
            g.attrs[k] = v
        if drop is not None and drop in g:
            del g[drop]
            if shape:
                g.create_dataset(drop, data=np.zeros((shape * 7,) * min(shape, 2)))
    _read_all(p)
