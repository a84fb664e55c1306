"""Every parameter set a user may change, as pydantic models loaded from YAML.

Defaults are the paper's (Table I, Table II) or the Kinova Gen2 public figures (see DESIGN.md). Each field's
description carries its unit. `load_yaml` refuses a bad file with one line naming the file, the field and the problem.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args

import numpy as np
import numpy.typing as npt
import yaml
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, field_validator, model_validator

from kinova_bcil.errors import ConfigError
from kinova_bcil.fileio import FileKind
from kinova_bcil.types import N_JOINTS, Vec6

DATA_DIR = Path(__file__).resolve().parent.parent / "data"

DEG = math.pi / 180.0


def _six(v: Any) -> list[float]:
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, bool) or (isinstance(v, list | tuple) and any(isinstance(x, bool) for x in v)):
        raise ValueError("true/false is not a number")
    if isinstance(v, int | float):
        v = [float(v)] * N_JOINTS
    if not isinstance(v, list | tuple) or len(v) != N_JOINTS:
        raise ValueError(f"needs exactly {N_JOINTS} values, one per joint")
    try:
        out = [float(x) for x in v]
    except (TypeError, ValueError, OverflowError):
        raise ValueError("every value must be a number") from None
    if any(math.isnan(x) for x in out):
        raise ValueError("contains NaN")
    return out


Six = Annotated[list[float], BeforeValidator(_six)]
# a fit statistic: +inf is meaningful there (a joint not identified has an infinite standard error)
SixStat = Annotated[list[Annotated[float, Field(allow_inf_nan=True)]], BeforeValidator(_six)]


def _positive(name: str, v: list[float], ceiling: float | Sequence[float] = math.inf) -> list[float]:
    """Every value in (0, ceiling]; the ceiling per joint or one for all (the unit is the field's)."""
    top = [float(ceiling)] * len(v) if isinstance(ceiling, int | float) else list(ceiling)
    for x, c in zip(v, top, strict=True):
        if not 0 < x <= c:
            raise ValueError(f"{name} must be positive and at most {c:g} on every joint, got {x:g}")
    return v


def _within(name: str, v: list[float], lo: float, hi: float) -> list[float]:
    """Every value in [lo, hi]."""
    for x in v:
        if not lo <= x <= hi:
            raise ValueError(f"{name} must lie within {lo:g}..{hi:g} on every joint, got {x:g}")
    return v


# Ceilings of the safety-relevant fields: no config goes past them (docs/safety.md, "Bounds of the configs").
DEG_S = DEG  # rad/s per deg/s
VELOCITY_CEILING = [36 * DEG_S] * 3 + [48 * DEG_S] * 3  # rad/s: the Gen2's published joint speeds
TORQUE_CEILING = [40.0, 80.0, 40.0, 20.0, 20.0, 20.0]  # Nm: the Gen2's public torque figures (the defaults)
JOINT_MARGIN_CEILING = 0.2  # rad (11.5 deg)
# m, grasp point to pad: the handles the simulated mop may have (SimConfig.mop_length) and every command takes
MOP_LENGTH_RANGE = (0.3, 0.7)
# m: the paper's mop, every run's when none is given; SimConfig.mop_length's default, the one source of it
MOP_LENGTH = 0.48
KP_CEILING = 2500.0  # 1/s^2: a natural frequency of 50 rad/s, far below the 1 kHz loop's
KD_CEILING = 100.0  # 1/s
KF_CEILING = 2.0  # 1: force feedback beyond twice the reaction force drives the master against the operator
M_RANGE = (1e-3, 10.0)  # kg m^2: virtual mass of the admittance filter
CUTOFF_CEILING = 500.0  # rad/s: omega, g, g_dob; 0.16 of the 1 kHz loop's Nyquist
INERTIA_CEILING = 50.0  # kg m^2
FRICTION_CEILING = 50.0  # Nm s/rad (viscous), Nm (Coulomb)
REPLY_TIMEOUT_CEILING = 0.02  # s
MAX_MISSED_CEILING = 10  # cycles
STOP_LATENCY_CEILING = 0.1  # s: (max_missed_cycles + 1) * (control_period + 2 reply_timeout), a silent arm's stop


def periods_ratio(network_period: float, control_period: float) -> int:
    """Control periods per network period; ValueError unless the network period is a whole multiple."""
    ratio = network_period / control_period
    if ratio < 1 or abs(ratio - round(ratio)) > 1e-9:
        raise ValueError(
            f"network_period ({network_period} s) must be a whole multiple of control_period ({control_period} s)"
        )
    return round(ratio)


def _admits_bool(annotation: Any) -> bool:
    return annotation is bool or any(_admits_bool(a) for a in get_args(annotation))


class Model(BaseModel):
    # no NaN or infinity in any float field; a true/false only where the field is a switch
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_as_number(cls, v: Any, info: Any) -> Any:
        if isinstance(v, bool) and info.field_name and not _admits_bool(cls.model_fields[info.field_name].annotation):
            raise ValueError("true/false is not a number")
        return v

    def arr(self, name: str) -> Vec6:
        """A field of six values as a float64 (6,) array."""
        return np.asarray(getattr(self, name), dtype=np.float64)


class ArmConfig(Model):
    """Limits and geometry-independent facts of one Kinova Gen2 6-DOF arm (j2n6s300)."""

    name: str = Field("j2n6s300", description="arm model name")
    joint_lower: Six = Field(
        [-1e9, 47 * DEG, 19 * DEG, -1e9, -1e9, -1e9],
        description="lower joint limit per joint (rad); -1e9 marks a joint that turns continuously",
    )
    joint_upper: Six = Field(
        [1e9, 313 * DEG, 341 * DEG, 1e9, 1e9, 1e9],
        description="upper joint limit per joint (rad); 1e9 marks a joint that turns continuously",
    )
    joint_margin: float = Field(
        2 * DEG, description="distance kept from a joint limit (rad)", ge=0, le=JOINT_MARGIN_CEILING
    )
    velocity_limit: Six = Field(
        [36 * DEG] * 3 + [48 * DEG] * 3, description="joint speed limit (rad/s)"
    )
    torque_limit: Six = Field([40.0, 80.0, 40.0, 20.0, 20.0, 20.0], description="joint torque limit (Nm)")
    home: Six = Field(
        [180 * DEG, 195 * DEG, 115 * DEG, 315 * DEG, 125 * DEG, 220 * DEG],
        description="starting pose (rad), Kinova joint convention",
    )

    @field_validator("velocity_limit")
    @classmethod
    def _vel(cls, v: list[float]) -> list[float]:
        return _positive("velocity_limit", v, VELOCITY_CEILING)

    @field_validator("torque_limit")
    @classmethod
    def _torque(cls, v: list[float]) -> list[float]:
        return _positive("torque_limit", v, TORQUE_CEILING)

    @field_validator("joint_lower", "joint_upper", "home")
    @classmethod
    def _angles(cls, v: list[float], info: Any) -> list[float]:
        return _within(info.field_name, v, -1e9, 1e9)

    @model_validator(mode="after")
    def _order(self) -> ArmConfig:
        for i, (lo, hi, h) in enumerate(zip(self.joint_lower, self.joint_upper, self.home, strict=True)):
            if lo >= hi:
                raise ValueError(f"joint {i}: joint_lower must be below joint_upper")
            if not lo <= h <= hi:
                raise ValueError(f"joint {i}: home {h:.3f} rad lies outside [{lo:.3f}, {hi:.3f}]")
        return self


MASS_CEILING = 20.0  # kg: no link of a Gen2 comes near it
MOMENT_CEILING = 10.0  # kg m


class BaseParameter(Model):
    """One gravity base parameter: a combination of the links' mass moments that identification determines."""

    name: str = Field(description="the combination, e.g. 'm5 +1 m2 +1 m3 +1 m4' (kg, kg m)")
    value: float = Field(description="its identified value (kg or kg m)")
    stderr: float | None = Field(None, ge=0, description="its standard error (same unit)")


class GravityParams(Model):
    """The identified gravity model: tau_g = Y_g(theta) pi, with pi the links' mass moments `mass`, `first_moment`.

    kind "base-parameters" (`bcil identify` over static poses): `base` holds the identified base parameters
    pi_b = K pi, and mass / first_moment the link parameters closest to the nominal ones with exactly those base
    parameters (the same torque in every pose). kind "mass-moments": files written before, which stored a full pi.
    """

    kind: Literal["base-parameters", "mass-moments"] = Field(
        "mass-moments", description="what was identified; absent: mass-moments (files before the base parameters)"
    )
    mass: Six = Field(description="m_i, each link's mass (kg), the hand's with the tool it held (`tool`)")
    first_moment: list[tuple[float, float, float]] = Field(
        description="m_i c_i, each link's mass times its centre of mass in the link's own frame (kg m)"
    )
    base: list[BaseParameter] | None = Field(None, description="the identified base parameters (kind base-parameters)")
    tool: Literal["none", "mop"] = Field("none", description="what the hand held while the gravity was identified")
    mop_length: float | None = Field(None, gt=0, le=2.0, description="that mop's length (m), tool mop only")
    mass_stderr: SixStat | None = Field(None, description="standard error of m_i (kg)")
    first_moment_stderr: list[tuple[float, float, float]] | None = Field(
        None, description="standard error of m_i c_i (kg m)"
    )
    sensor_offset: Six | None = Field(None, description="torque sensor offsets fitted beside pi, not applied (Nm)")
    residual_rms: float | None = Field(None, ge=0, description="RMS of the fit's residual over all joints (Nm)")
    method: str = Field("least squares", description="how pi was fitted and regularised")

    @model_validator(mode="after")
    def _kind(self) -> GravityParams:
        if (self.kind == "base-parameters") != (self.base is not None):
            raise ValueError("gravity: kind base-parameters needs `base`, and only it has one")
        if (self.tool == "mop") != (self.mop_length is not None):
            raise ValueError("gravity: tool mop needs its mop_length (m), and only it has one")
        return self

    @field_validator("mass")
    @classmethod
    def _mass(cls, v: list[float]) -> list[float]:
        return _positive("gravity mass", v, MASS_CEILING)

    @field_validator("first_moment", "first_moment_stderr")
    @classmethod
    def _moment(cls, v: list[tuple[float, float, float]] | None, info: Any) -> list[tuple[float, float, float]] | None:
        if v is None:
            return v
        if len(v) != N_JOINTS:
            raise ValueError(f"{info.field_name} needs exactly {N_JOINTS} rows (x, y, z), one per link")
        if any(abs(x) > MOMENT_CEILING for row in v for x in row):
            raise ValueError(f"{info.field_name} must lie within +-{MOMENT_CEILING} kg m")
        return v

    def params(self) -> npt.NDArray[np.float64]:
        """pi (6, 4): (m, m c_x, m c_y, m c_z) per link."""
        return np.column_stack([np.asarray(self.mass), np.asarray(self.first_moment, dtype=np.float64)])


class CalibrationConfig(Model):
    """Per-joint dynamic parameters: the paper's Table I, or a user's own from `bcil identify`."""

    arm: str = Field("j2n6s300", description="arm the parameters belong to")
    source: str = Field("paper Table I", description="where the numbers come from")
    date: str | None = Field(None, description="ISO date of the identification run")
    inertia: Six = Field(
        [0.939, 1.32, 1.32, 0.363, 0.196, 0.246],
        description="J_i, inertia about each joint axis (kg m^2); Table I prints 'm Nm', read as N m s^2/rad",
    )
    viscous: Six = Field([0.0] * 6, description="viscous friction D_i (Nm s/rad)")
    coulomb: Six = Field([0.0] * 6, description="Coulomb friction Fc_i (Nm)")
    inertia_stderr: SixStat | None = Field(None, description="standard error of J_i (kg m^2)")
    viscous_stderr: SixStat | None = Field(None, description="standard error of D_i (Nm s/rad)")
    coulomb_stderr: SixStat | None = Field(None, description="standard error of Fc_i (Nm)")
    r2: Six | None = Field(None, description="coefficient of determination of each joint's fit (1)")
    residual_rms: SixStat | None = Field(None, description="RMS of each joint's fit residual (Nm)")
    excitation: dict[str, Any] | None = Field(None, description="the excitation used (amplitudes, frequencies, s)")
    gravity: GravityParams | None = Field(
        None, description="the identified gravity model's parameters; absent: the host uses the nominal model"
    )

    @field_validator("inertia")
    @classmethod
    def _pos(cls, v: list[float]) -> list[float]:
        return _positive("inertia", v, INERTIA_CEILING)

    @field_validator("viscous", "coulomb")
    @classmethod
    def _friction(cls, v: list[float], info: Any) -> list[float]:
        return _within(info.field_name, v, 0.0, FRICTION_CEILING)

    @field_validator("inertia_stderr", "viscous_stderr", "coulomb_stderr", "residual_rms")
    @classmethod
    def _stat(cls, v: list[float] | None, info: Any) -> list[float] | None:
        if v is not None and any(x < 0 for x in v):
            raise ValueError(f"{info.field_name} must be non-negative on every joint")
        return v

    @field_validator("r2")
    @classmethod
    def _r2(cls, v: list[float] | None) -> list[float] | None:
        return v if v is None else _within("r2", v, -math.inf, 1.0)


class GainsConfig(Model):
    """Controller gains of Table II."""

    kp: Six = Field([9, 16, 16, 4, 9, 16], description="position feedback gain K_p (1/s^2)")
    kd: Six = Field([6, 8, 8, 4, 6, 8], description="velocity feedback gain K_d (1/s)")
    kf: Six = Field([0.13, 0.05, 0.05, 0.10, 0.2, 0.2], description="force feedback gain K_f (1)")
    M: Six = Field([0.2, 0.5, 0.5, 0.3, 0.1, 0.1], description="virtual mass M of the admittance filter (kg m^2)")
    omega: float = Field(
        30.0, gt=0, le=CUTOFF_CEILING, description="cut-off of the admittance filter, D = omega M (rad/s)"
    )
    g: float = Field(20.0, gt=0, le=CUTOFF_CEILING, description="cut-off of the pseudo-derivative (rad/s)")
    g_dob: float = Field(10.0, gt=0, le=CUTOFF_CEILING, description="cut-off of the disturbance observer (rad/s)")
    mode: Literal["velocity", "torque", "position"] = Field(
        "velocity", description="what the arms take: velocity (this paper), torque (the original method), position"
    )

    @field_validator("kf")
    @classmethod
    def _kf(cls, v: list[float]) -> list[float]:
        return _within("kf", v, 0.0, KF_CEILING)

    @field_validator("kp", "kd")
    @classmethod
    def _pos(cls, v: list[float], info: Any) -> list[float]:
        return _positive(info.field_name, v, KP_CEILING if info.field_name == "kp" else KD_CEILING)

    @field_validator("M")
    @classmethod
    def _mass(cls, v: list[float]) -> list[float]:
        return _within("M", v, *M_RANGE)


class LoopConfig(Model):
    """Timing of the control loop and the network, and the host-side safety bounds."""

    control_period: float = Field(0.001, gt=0, le=0.1, description="control period (s)")
    network_period: float = Field(0.02, gt=0, le=1.0, description="network update period (s)")
    reply_timeout: float = Field(
        0.005, gt=0, le=REPLY_TIMEOUT_CEILING, description="longest wait for a joint's reply (s)"
    )
    max_missed_cycles: int = Field(
        3, ge=0, le=MAX_MISSED_CEILING,
        description="consecutive cycles without a fresh state ridden through before both arms stop (1)",
    )

    @model_validator(mode="after")
    def _multiple(self) -> LoopConfig:
        periods_ratio(self.network_period, self.control_period)
        if self.stop_latency > STOP_LATENCY_CEILING + 1e-12:
            raise ValueError(
                f"a silent arm would be stopped only after (max_missed_cycles + 1) x (control_period + 2 "
                f"reply_timeout) = {self.stop_latency * 1e3:.0f} ms; at most {STOP_LATENCY_CEILING * 1e3:.0f} ms"
            )
        return self

    @property
    def stop_latency(self) -> float:
        """Worst case from a joint falling silent to the stop (s): each missed cycle waits twice for its reply."""
        return (self.max_missed_cycles + 1) * (self.control_period + 2 * self.reply_timeout)

    @property
    def decimation(self) -> int:
        """Control periods per network period (20 in the paper)."""
        return periods_ratio(self.network_period, self.control_period)


class TransportConfig(Model):
    """Which python-can bus to open: any installed interface, or the simulator `kinova-sim`."""

    interface: str = Field("kinova-sim", description="python-can interface name (socketcan, pcan, kinova-sim, ...)")
    channel: str = Field("slave", description="interface channel (can0, PCAN_USBBUS1, or the simulated arm's name)")
    bitrate: int = Field(1_000_000, gt=0, le=10_000_000, description="nominal bitrate (bit/s)")
    fd: bool = Field(True, description="CAN FD frames (16-byte messages in one frame); off splits them in two")
    data_bitrate: int = Field(5_000_000, gt=0, le=20_000_000, description="CAN FD data-phase bitrate (bit/s)")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="extra keyword arguments for the interface")


M_ = TypeVar("M_", bound=BaseModel)


def describe_validation(err: ValidationError) -> str:
    """One line for a pydantic error: "field 'loc': what is wrong", without pydantic's links or input echo."""
    first = err.errors()[0]
    # one line whatever the input: a field name or a value from the file may itself hold line breaks
    loc = " ".join(".".join(str(x) for x in first["loc"]).split()) or "(top level)"
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    msg = " ".join(str(first["msg"]).split())
    msg = msg.removeprefix("Value error, ")
    return f"field '{loc}': {msg}{more}"


def _format_error(path: Path | str, err: ValidationError) -> str:
    return f"{path}: {describe_validation(err)}"


def validate(model: type[M_], data: Any, source: str = "<config>") -> M_:
    """Validate a mapping into `model`, raising ConfigError with one readable line."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of fields, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_error(source, e)) from None


# a config is a few kB; parsing a file of tens of MB takes PyYAML tens of seconds before any field is checked
MAX_CONFIG_BYTES = 2**20


class DuplicateKeyError(yaml.YAMLError):
    """A mapping names one key twice: YAML would keep the last silently, so a typo'd edit would never show."""

    def __init__(self, key: Any, first: int, second: int) -> None:
        super().__init__(f"key {key!r} given twice (lines {first} and {second})")
        self.key, self.first, self.second = key, first, second


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load's loader, refusing a key given twice in one mapping (merge keys `<<` may still be overridden)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, int] = {}  # key -> line of its first appearance
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            line = key_node.start_mark.line + 1
            try:
                if key in seen:
                    raise DuplicateKeyError(key, seen[key], line)
                seen[key] = line
            except TypeError:  # an unhashable key: the base constructor refuses it with its own message
                continue
        return super().construct_mapping(node, deep=deep)


def parse_yaml(text: str, source: str) -> Any:
    """YAML text to Python data as yaml.safe_load does, but a key given twice is refused; ConfigError naming
    `source`, the line and (for a duplicate) the key."""
    try:
        return yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader: no Python object is ever built
    except DuplicateKeyError as e:
        key = " ".join(repr(e.key).split())
        key = key if len(key) <= 60 else key[:57] + "..."
        where = f"lines {e.first} and {e.second}" if e.first != e.second else f"line {e.first}"
        raise ConfigError(f"{source}: key {key} given twice ({where}); keep one") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{source}: not valid YAML{where}") from None


def load_yaml(path: Path | str, model: type[M_]) -> M_:
    """Load and validate a YAML file; every failure is a ConfigError naming the file."""
    p = Path(path)
    if p.exists() and not p.is_file():  # a folder, or a FIFO whose read would wait for a writer forever
        raise ConfigError(f"{p}: not a regular file")
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)  # never more: a file that grows while read is refused the same
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(
                f"{p}: larger than {MAX_CONFIG_BYTES // 2**20} MiB; a config file is a few kB: is it the right file?"
            )
        text = raw.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{p}: cannot read: {e}") from None
    return validate(model, parse_yaml(text, str(p)), str(p))


def dump_yaml(model: BaseModel) -> str:
    return yaml.safe_dump(model.model_dump(mode="json"), sort_keys=False)


def yaml_kind(model: type[BaseModel], what: str) -> FileKind:
    """The kind of a YAML file of `model` for fileio.check_output: a mapping whose keys are all fields of `model`
    (an earlier run's file, edited or not, is of the kind; another config, a recording or a text is not)."""

    def test(path: Path, head: bytes) -> bool:
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return False
        return isinstance(data, dict) and bool(data) and set(data) <= set(model.model_fields)

    return FileKind(what, test)


def save_yaml(model: BaseModel, path: Path | str) -> None:
    """Write atomically: a temporary file beside the target, then a rename."""
    from kinova_bcil.fileio import atomic_write_text

    atomic_write_text(Path(path), dump_yaml(model))


def default_path(name: str) -> Path:
    return DATA_DIR / name


def paper_gains() -> GainsConfig:
    return load_yaml(default_path("gains_paper.yaml"), GainsConfig)


def paper_calibration() -> CalibrationConfig:
    """The paper's Table I (data/calibration_paper.yaml): the calibration to use before `bcil identify` made one."""
    return load_yaml(default_path("calibration_paper.yaml"), CalibrationConfig)


def default_arm() -> ArmConfig:
    return load_yaml(default_path("arm_gen2.yaml"), ArmConfig)


def default_loop() -> LoopConfig:
    return load_yaml(default_path("loop.yaml"), LoopConfig)


# --- learning ---
class ModelConfig(Model):
    """Size of the network of the training phase (Sec. III-B): LSTM layers, then one fully connected layer."""

    input_size: int = Field(default=18, gt=0, description="inputs: slave theta, dtheta, tau of 6 joints (1)")
    hidden_size: int = Field(default=200, gt=0, description="units per LSTM layer (1)")
    num_layers: int = Field(default=4, gt=0, description="stacked LSTM layers (1)")
    output_size: int = Field(default=18, gt=0, description="outputs: predicted master theta, dtheta, tau (1)")


class DataConfig(Model):
    """How episodes become training series: the 20 ms grid, phase-shift augmentation, windows, the split."""

    network_period: float = Field(default=0.02, gt=0, le=1.0, description="network update period, series step (s)")
    control_period: float = Field(default=0.001, gt=0, le=0.1, description="sample period of the episodes (s)")
    window: int = Field(default=200, gt=0, description="window cut from a series for a mini-batch (network steps)")
    stride: int = Field(default=50, gt=0, description="distance between window starts (network steps)")
    val_fraction: float = Field(
        default=0.2, ge=0, lt=1, description="fraction of episodes held out for validation, >= 1 when > 0 (1)"
    )
    val_episodes: int | None = Field(
        default=None, ge=0, description="episodes held out for validation; overrides val_fraction (1)"
    )
    norm_range: Literal["-1..1", "0..1"] = Field(default="-1..1", description="range of the min-max normaliser (1)")
    stateful: bool = Field(
        default=False,
        description="train on whole series from t=0 by truncated backpropagation: a batch row is one series, its "
        "consecutive windows are fed in order and the LSTM state is carried between them, as in play (on/off)",
    )
    seed: int = Field(default=0, description="seed of the train/validation episode split (1)")
    target: Literal["absolute", "offset"] = Field(
        default="absolute",
        description="what the network predicts of the master's response 20 ms ahead: absolute (the paper), or "
        "offset: the angle and velocity as differences from the slave's present ones (the torque stays absolute), "
        "which the policy adds back; the slave's law acts on theta_m - theta_s, which the coupling holds within "
        "about 1 mrad, far below an absolute prediction's error",
    )

    @model_validator(mode="after")
    def _multiple(self) -> DataConfig:
        periods_ratio(self.network_period, self.control_period)
        return self

    @property
    def factor(self) -> int:
        """Augmentation factor: phase offsets per network period (20 in the paper)."""
        return periods_ratio(self.network_period, self.control_period)


NoiseScale = Annotated[float, Field(ge=0, le=10)]


class TrainConfig(Model):
    """Optimiser and stopping rule. The paper gives the batch of 100 series; the rest are common choices."""

    batch_size: int = Field(default=100, gt=0, description="series (windows) per mini-batch (1)")
    lr: float = Field(
        default=1e-3, gt=0, le=1.0, description="Adam learning rate, not given in the paper (1); above 1 the weights "
        "diverge at once"
    )
    max_epochs: int = Field(default=100, gt=0, description="upper bound on passes over the training windows (1)")
    patience: int = Field(default=10, ge=1, description="epochs without a better validation MSE before stopping (1)")
    min_delta: float = Field(default=0.0, ge=0, description="smallest decrease of the validation MSE that counts (1)")
    seed: int = Field(default=0, description="seed of weight initialisation and batch order (1)")
    device: Literal["auto", "cpu", "cuda"] = Field(default="auto", description="auto: cuda when available, else cpu")
    threads: int | None = Field(default=None, gt=0, description="CPU threads; None keeps torch's default (1)")
    precision: Literal["auto", "float32", "bf16"] = Field(
        default="auto",
        description="arithmetic of forward/backward: auto (bf16 where a probe at start shows the device runs a bf16 "
        "LSTM, else float32), float32, or bf16 autocast (about 2x faster on CPUs with AMX; weights and the optimiser "
        "stay float32)",
    )
    clip_grad: float | None = Field(
        default=None, gt=0, description="clip the gradient's global norm to this (1); None: no clipping"
    )
    snapshot_epochs: list[int] = Field(
        default=[], description="also keep these epochs' checkpoints as epoch_NNN.pt, e.g. to choose one by a "
        "closed-loop run: the validation MSE of 20 ms predictions does not rank policies by how they act"
    )
    input_noise: float = Field(
        default=0.0, ge=0, description="std of Gaussian noise added to the normalised training inputs, fresh every "
        "epoch, targets unchanged: the network must not just copy its input, which in play is its own last output "
        "(1); 0: none"
    )
    input_noise_scale: tuple[NoiseScale, NoiseScale, NoiseScale] = Field(
        default=(1.0, 1.0, 1.0), description="input_noise's multiplier on the theta, dtheta and tau channels (1): "
        "noise on an input the target depends on linearly shrinks its prediction by var / (var + noise^2) "
        "(regression dilution), and a policy whose predicted velocity is 13% short strokes 13% slow"
    )
    lr_schedule: Literal["constant", "cosine"] = Field(
        default="constant", description="learning rate over the epochs: constant, or cosine decay to lr/20"
    )
