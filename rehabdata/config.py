"""Typed configuration loaded from TOML and validated on load.

Every value is a field of a frozen dataclass with its unit and allowed range in the field
metadata (see :func:`spec`). :func:`load_config` reads a TOML file, rejects unknown keys,
wrong types and out-of-range values with a :class:`~rehabdata.errors.ConfigError` whose message
names the file, the dotted key, the value and the allowed range. The defaults reproduce the
five-bar prototype of ``shared/ROBOTS.md``.

Other layers add their own sections by declaring a dataclass here (one place, one schema).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rehabdata.errors import ConfigError, read_text_file


def spec(
    default: Any,
    *,
    lo: float | None = None,
    hi: float | None = None,
    unit: str = "",
    doc: str = "",
    choices: tuple | None = None,
) -> Any:
    """A dataclass field with its allowed range (inclusive), unit, choices and description."""
    meta = {"lo": lo, "hi": hi, "unit": unit, "doc": doc, "choices": choices}
    if isinstance(default, (list, dict, tuple)) and not isinstance(default, tuple):
        return field(default_factory=lambda: default, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RobotConfig:
    """Geometry, limits and mechanics of the robot (ROBOTS.md)."""

    model: str = spec("fivebar", choices=("fivebar", "serial2r"), doc="robot kind")
    l1: float = spec(0.300, lo=0.05, hi=1.0, unit="m", doc="proximal link length")
    l2: float = spec(0.300, lo=0.05, hi=1.0, unit="m", doc="distal link length")
    mount: str = spec(
        "tabletop",
        choices=("tabletop", "vertical"),
        doc="serial2r mounting plane; the five-bar is always table-top",
    )
    joint_min_deg: float = spec(-45.0, lo=-180.0, hi=180.0, unit="deg", doc="lower joint limit")
    joint_max_deg: float = spec(225.0, lo=0.0, hi=360.0, unit="deg", doc="upper joint limit")
    stop_min_deg: float = spec(
        30.0, lo=0.0, hi=90.0, unit="deg", doc="five-bar proximal-distal angle stop, lower"
    )
    stop_max_deg: float = spec(
        150.0, lo=90.0, hi=180.0, unit="deg", doc="five-bar proximal-distal angle stop, upper"
    )
    elbow: str = spec("up", choices=("up", "down"), doc="serial2r elbow branch (theta2 > 0: up)")
    gear_ratio: float = spec(11.0, lo=1.0, hi=200.0, doc="motor turns per joint turn")
    encoder_cpr: int = spec(
        8192,
        lo=64,
        hi=1 << 24,
        unit="counts/rev",
        doc="encoder counts per motor revolution (quadrature)",
    )
    imu_radius: float = spec(
        0.300,
        lo=0.0,
        hi=1.0,
        unit="m",
        doc="distance of each IMU from the base joint along the proximal link",
    )
    rotor_inertia: float = spec(
        5.0e-5,
        lo=0.0,
        hi=1e-2,
        unit="kg m^2",
        doc="motor rotor inertia (reflected by gear_ratio^2)",
    )
    link_mass: float = spec(0.25, lo=0.0, hi=10.0, unit="kg", doc="mass of each link")
    handle_mass: float = spec(0.20, lo=0.0, hi=5.0, unit="kg", doc="handle mass")
    viscous_friction: float = spec(
        0.05, lo=0.0, hi=10.0, unit="N m s/rad", doc="joint-side viscous friction"
    )
    coulomb_friction: float = spec(
        0.03, lo=0.0, hi=5.0, unit="N m", doc="joint-side Coulomb friction"
    )
    backlash_deg: float = spec(0.05, lo=0.0, hi=5.0, unit="deg", doc="gearbox backlash")
    motor_torque_max: float = spec(
        0.45, lo=0.0, hi=10.0, unit="N m", doc="peak motor torque before the gearbox"
    )
    has_force_sensor: bool = spec(False, doc="a handle force sensor is fitted (serial2r)")
    has_emg: bool = spec(False, doc="surface EMG channels are fitted (serial2r)")


@dataclass(frozen=True)
class SensorConfig:
    """Sensor noise specifications, the Kalman filter's noise parameters come from here."""

    accel_noise: float = spec(
        0.05,
        lo=0.0,
        hi=10.0,
        unit="m/s^2",
        doc="accelerometer white noise, standard deviation per sample",
    )
    accel_bias: float = spec(
        0.05, lo=0.0, hi=5.0, unit="m/s^2", doc="accelerometer bias, standard deviation at power-on"
    )
    accel_bias_walk: float = spec(
        1e-3, lo=0.0, hi=1.0, unit="m/s^2/sqrt(s)", doc="accelerometer bias random walk"
    )
    accel_range: float = spec(
        16 * 9.80665, lo=1.0, hi=1000.0, unit="m/s^2", doc="accelerometer full scale (saturation)"
    )
    gyro_noise: float = spec(0.01, lo=0.0, hi=10.0, unit="rad/s", doc="gyro white noise")
    force_noise: float = spec(0.2, lo=0.0, hi=10.0, unit="N", doc="handle force sensor noise")
    emg_rest_noise: float = spec(5.0, lo=0.0, hi=1000.0, unit="uV", doc="resting EMG noise")


@dataclass(frozen=True)
class ControlConfig:
    """Control loop settings."""

    rate_hz: float = spec(
        250.0, lo=50.0, hi=2000.0, unit="Hz", doc="control loop rate (a whole number of Hz)"
    )
    spin_us: float = spec(
        3600.0,
        lo=0.0,
        hi=100_000.0,
        unit="us",
        doc="sleep until this long before each deadline, then spin (capped to leave a tenth "
        "of the period, 300 us at least, to sleep); a long spin keeps the tick's caches warm "
        "and costs most of one CPU core",
    )
    phase_lock: bool = spec(
        True,
        doc="shift the deadlines onto the phase of the board's state stream, so that each "
        "state arrives a margin before the tick that uses it (rehabdata.phaselock)",
    )
    serve_late: float = spec(
        0.5,
        lo=0.0,
        hi=0.9,
        unit="period",
        doc="a tick that ends past the next deadline: that deadline is still served, late, "
        "when it passed less than this share of a period ago (never twice in a row); 0 skips "
        "every deadline an overrun passed",
    )
    ramp_s: float = spec(0.5, lo=0.0, hi=10.0, unit="s", doc="torque ramp-in at start")
    stale_ms: float = spec(
        20.0, lo=1.0, hi=1000.0, unit="ms", doc="board state older than this is stale: zero torque"
    )
    realtime: bool = spec(True, doc="ask for SCHED_FIFO, affinity and mlockall when allowed")
    keep_awake: bool = spec(
        True,
        doc="with realtime and a CPU of its own: keep that CPU from going idle while the loop "
        "sleeps, by a SCHED_IDLE process on it (a halted virtual CPU wakes late on a busy "
        "host); costs the rest of that core",
    )
    warm: bool = spec(
        True,
        doc="at 250 Hz and slower: shortly before each deadline, while spinning, run the tick's "
        "code once more on the last tick's inputs, acting on nothing, so that the tick finds it "
        "in the CPU's caches (the host evicts it within a millisecond); takes no CPU time the "
        "spin would not burn",
    )
    warm_touch: bool = spec(
        True,
        doc="with warm: a last, shorter touch of the same code just before the deadline, in "
        "the stretch without polls, each piece only while it fits before the deadline (took "
        "7-16 % off the tick's p99 in A/B runs)",
    )
    ring_frames: int = spec(8192, lo=64, hi=1 << 22, doc="frames in the shared-memory ring")

    def validate(self, where: str = "") -> None:
        check_rate(self.rate_hz, f"{where}.rate_hz" if where else "rate_hz")


@dataclass(frozen=True)
class EstimatorConfig:
    """Kalman fusion per joint (rehabdata.estimation; tuning in docs/realtime.md)."""

    jerk_psd: float = spec(
        20000.0,
        lo=1e-6,
        hi=1e9,
        unit="rad^2/s^5",
        doc="spectral density of the white-jerk process noise (how fast a hand can change)",
    )
    gate_probability: float = spec(
        0.9999,
        lo=0.5,
        hi=0.999999999,
        doc="innovation gate: reject a measurement whose NIS exceeds this chi-square quantile",
    )
    dt_tolerance: float = spec(
        0.10,
        lo=0.0,
        hi=1.0,
        doc="a sample interval further than this fraction from nominal takes the full filter",
    )
    steady_state: bool = spec(True, doc="use the fixed Riccati gain when the period is nominal")
    full_filter: str = spec(
        "floats",
        choices=("floats", "filterpy"),
        doc="engine of the full filter: plain floats (fast) or filterpy's KalmanFilter (reference)",
    )
    imu_axis: int = spec(
        1, lo=0, hi=2, doc="index (x, y, z) of the tangential axis in each IMU triplet"
    )


@dataclass(frozen=True)
class SafetyConfig:
    """Hard limits the safety limiter enforces last, before torques leave."""

    max_joint_torque: float = spec(4.0, lo=0.0, hi=50.0, unit="N m", doc="per-joint torque limit")
    max_handle_force: float = spec(30.0, lo=0.0, hi=200.0, unit="N", doc="handle force limit")
    max_speed: float = spec(1.0, lo=0.05, hi=5.0, unit="m/s", doc="handle speed limit")
    joint_margin_deg: float = spec(
        5.0,
        lo=0.0,
        hi=45.0,
        unit="deg",
        doc="soft wall starts this far inside the joint limits/stops",
    )
    soft_wall_stiffness: float = spec(
        20.0, lo=0.0, hi=500.0, unit="N m/rad", doc="joint-space soft wall stiffness"
    )
    workspace_margin: float = spec(
        0.02, lo=0.0, hi=0.2, unit="m", doc="workspace boundary wall thickness"
    )
    min_dexterity: float = spec(
        0.2, lo=0.0, hi=1.0, doc="below this dexterity the singularity guard acts"
    )
    max_stiffness: float = spec(
        2000.0,
        lo=0.0,
        hi=20000.0,
        unit="N/m",
        doc="largest virtual stiffness accepted (also passivity bound)",
    )
    device_damping: float = spec(
        2.0,
        lo=0.0,
        hi=100.0,
        unit="N s/m",
        doc="identified physical damping b of the device at the handle",
    )


@dataclass(frozen=True)
class PatientConfig:
    """Patient prescription (pseudonymous)."""

    patient_id: str = spec("P000", doc="pseudonymous patient id, e.g. P001")
    sessions_per_week: int = spec(3, lo=0, hi=21, doc="prescribed sessions per week")
    minutes_per_session: float = spec(
        30.0, lo=1.0, hi=240.0, unit="min", doc="prescribed active minutes per session"
    )
    side: str = spec("right", choices=("right", "left"), doc="affected arm")


#: Keys a specialist may override per exercise and level in ``[impedance.overrides.<ex>.<lvl>]``.
IMPEDANCE_OVERRIDE_KEYS = (
    "stiffness",
    "damping",
    "channel_width",
    "perturbation_amplitude",
    "perturbation_duration",
    "perturbation_rate",
)

#: the preset whose range an override keeps, where it depends on the level: a level 3-4
#: damping override is the transparent damping (at most 50 N s/m), not the attractor's
_OVERRIDE_FIELD = {
    ("stiffness", "1"): "attractor_stiffness",
    ("stiffness", "2"): "channel_stiffness",
    ("damping", "1"): "attractor_damping",
    ("damping", "2"): "channel_damping",
    ("damping", "3"): "transparent_damping",
    ("damping", "4"): "transparent_damping",
}


def override_meta(key: str, level: int | str) -> dict[str, Any]:
    """Range, unit and description of override ``key`` at ``level``: those of the preset it
    replaces (:data:`IMPEDANCE_OVERRIDE_KEYS`)."""
    name = _OVERRIDE_FIELD.get((key, str(level)))
    fields = dataclasses.fields(ImpedanceConfig)
    f = next(f for f in fields if (f.name == name if name else f.name.endswith(key)))
    return dict(f.metadata)


@dataclass(frozen=True)
class ImpedanceConfig:
    """Impedance presets of the four assistance levels (rehabdata.control, docs/control.md).

    Level 1: moving minimum-jerk attractor (``attractor_*``); level 2: virtual channel
    (``channel_*``); level 3: transparent (``transparent_damping``); level 4: level 3 plus
    random force pulses (``perturbation_*``). A specialist overrides any of
    :data:`IMPEDANCE_OVERRIDE_KEYS` per exercise and level in ``overrides``, e.g.
    ``[impedance.overrides.square.1] stiffness = 400.0``.
    """

    attractor_stiffness: float = spec(
        800.0, lo=0.0, hi=20000.0, unit="N/m", doc="level 1 attractor stiffness"
    )
    attractor_damping: float = spec(
        30.0, lo=0.0, hi=200.0, unit="N s/m", doc="level 1 attractor damping"
    )
    channel_stiffness: float = spec(
        2000.0, lo=0.0, hi=20000.0, unit="N/m", doc="level 2 wall stiffness normal to the path"
    )
    channel_damping: float = spec(
        20.0, lo=0.0, hi=200.0, unit="N s/m", doc="level 2 damping normal to the path"
    )
    channel_width: float = spec(
        0.02, lo=0.0, hi=0.2, unit="m", doc="level 2 full channel width (walls at +-width/2)"
    )
    transparent_damping: float = spec(
        0.0, lo=0.0, hi=50.0, unit="N s/m", doc="levels 3-4 residual virtual damping"
    )
    perturbation_amplitude: float = spec(
        4.0, lo=0.0, hi=30.0, unit="N", doc="level 4 force pulse amplitude"
    )
    perturbation_duration: float = spec(
        0.15, lo=0.004, hi=2.0, unit="s", doc="level 4 force pulse duration"
    )
    perturbation_rate: float = spec(
        0.5, lo=0.0, hi=10.0, unit="1/s", doc="level 4 mean pulse rate (Poisson)"
    )
    perturbation_seed: int = spec(0, lo=0, hi=2**31 - 1, doc="level 4 pulse generator seed")
    spasm_damping: bool = spec(False, doc="damp involuntary bursts at levels 1-3")
    spasm_speed: float = spec(
        0.35, lo=0.01, hi=5.0, unit="m/s", doc="spasm when the speed exceeds max(this, 2 v_ref)"
    )
    spasm_jerk: float = spec(
        150.0, lo=1.0, hi=1e5, unit="m/s^3", doc="or when the handle jerk exceeds this"
    )
    spasm_accel: float = spec(
        2.5, lo=0.1, hi=100.0, unit="m/s^2", doc="or the acceleration exceeds max(this, 2 a_ref)"
    )
    spasm_extra_damping: float = spec(
        60.0, lo=0.0, hi=200.0, unit="N s/m", doc="damping added while a spasm lasts"
    )
    spasm_hold: float = spec(
        0.3, lo=0.0, hi=5.0, unit="s", doc="keep damping this long after the burst subsides"
    )
    gravity_compensation: bool = spec(True, doc="compensate link gravity (vertical 2R mount)")
    arm_support_mass: float = spec(
        0.0, lo=0.0, hi=5.0, unit="kg", doc="patient arm weight supported at the handle (vertical)"
    )
    friction_compensation: float = spec(
        0.0, lo=0.0, hi=1.0, doc="fraction of the modelled joint friction to compensate"
    )
    inertia_compensation: float = spec(
        0.0, lo=0.0, hi=0.8, doc="fraction of the reflected rotor inertia to compensate"
    )
    wall_stiffness: float = spec(
        1500.0, lo=0.0, hi=20000.0, unit="N/m", doc="workspace boundary wall stiffness"
    )
    wall_damping: float = spec(
        25.0, lo=0.0, hi=200.0, unit="N s/m", doc="workspace boundary wall damping"
    )
    overrides: dict[str, Any] = spec(
        {}, doc="specialist overrides: overrides.<exercise>.<level>.<key> = value"
    )

    def validate(self, where: str = "") -> None:
        from rehabdata.exercises.library import EXERCISES  # (lazy: it imports more)

        pre = f"{where}.overrides" if where else "overrides"
        names = [e for e in EXERCISES if e != "none"]
        for ex, levels in self.overrides.items():
            if ex not in names:  # a misspelt exercise would be an override that does nothing
                raise ConfigError(f"{pre}.{ex}: unknown exercise; known: {', '.join(names)}")
            if not isinstance(levels, dict):
                raise ConfigError(f"{pre}.{ex} must be a table of levels 1-4")
            for lvl, table in levels.items():
                if str(lvl) not in ("1", "2", "3", "4") or not isinstance(table, dict):
                    raise ConfigError(f"{pre}.{ex}.{lvl}: expected a table for level 1, 2, 3 or 4")
                for key, value in table.items():
                    if key not in IMPEDANCE_OVERRIDE_KEYS:
                        known = ", ".join(IMPEDANCE_OVERRIDE_KEYS)
                        raise ConfigError(f"{pre}.{ex}.{lvl}.{key}: unknown key; known: {known}")
                    _coerce(value, float, f"{pre}.{ex}.{lvl}.{key}", override_meta(key, lvl))


@dataclass(frozen=True)
class AANConfig:
    """Assist-as-needed adaptation of the level 1/2 stiffness per block (rehabdata.aan)."""

    mode: str = spec("off", choices=("off", "error", "success"), doc="adaptation rule")
    forgetting: float = spec(
        0.9, lo=0.0, hi=1.0, doc="forgetting factor f (Emken & Reinkensmeyer 2007)"
    )
    gain: float = spec(
        20000.0, lo=0.0, hi=1e7, unit="N/m per m", doc="error gain g of the error-based rule"
    )
    deadband: float = spec(
        0.003, lo=0.0, hi=0.1, unit="m", doc="error deadband e_dead (healthy variability)"
    )
    k_min: float = spec(50.0, lo=0.0, hi=20000.0, unit="N/m", doc="lowest adapted stiffness")
    k_max: float = spec(1500.0, lo=0.0, hi=20000.0, unit="N/m", doc="highest adapted stiffness")
    success_target: float = spec(
        0.7, lo=0.05, hi=0.95, doc="success-rate targeting set point (Metzger 2014)"
    )
    success_step: float = spec(
        0.5, lo=0.0, hi=5.0, doc="relative stiffness change per unit success-rate error"
    )

    def validate(self, where: str = "") -> None:
        if self.k_min > self.k_max:
            pre = f"{where}." if where else ""
            raise ConfigError(
                f"{pre}k_min = {self.k_min} must not exceed {pre}k_max = {self.k_max}"
            )


@dataclass(frozen=True)
class SimConfig:
    """Physics simulator constants that are not robot design values (drivers/physics.py)."""

    stop_stiffness: float = spec(
        1000.0,
        lo=1.0,
        hi=1e5,
        unit="N m/rad",
        doc="hard-stop contact stiffness (joint limits, angle stops)",
    )
    stop_damping: float = spec(
        2.0, lo=0.0, hi=100.0, unit="N m s/rad", doc="hard-stop contact damping"
    )
    coulomb_velocity: float = spec(
        0.005, lo=1e-5, hi=1.0, unit="rad/s", doc="smooth Coulomb friction: tanh(qd / this)"
    )
    motor_kt: float = spec(
        0.056,
        lo=1e-3,
        hi=1.0,
        unit="N m/A",
        doc="motor torque constant (MN5008 KV170: 60/(2 pi KV))",
    )
    current_noise: float = spec(0.02, lo=0.0, hi=5.0, unit="A", doc="motor current sensing noise")


@dataclass(frozen=True)
class LinkConfig:
    """Serial link and board driver settings (docs/protocol.md, docs/hardware.md)."""

    port: str = spec("/dev/ttyACM0", doc="board port: a device path, pty, socket://H:P or loop://")
    baudrate: int = spec(1_000_000, lo=9600, hi=12_000_000, unit="baud", doc="serial baud rate")
    handshake_timeout_s: float = spec(
        1.0, lo=0.05, hi=30.0, unit="s", doc="wait this long for the handshake reply"
    )
    heartbeat_ms: float = spec(
        100.0, lo=1.0, hi=10000.0, unit="ms", doc="heartbeat period (round-trip time)"
    )
    bad_frame_burst: int = spec(
        5, lo=1, hi=1000, doc="this many bad frames in a row is a fault: zero torque"
    )
    reconnect_ms: float = spec(
        50.0, lo=1.0, hi=10000.0, unit="ms", doc="retry opening a vanished port this often"
    )
    watchdog_ms: float = spec(
        20.0, lo=1.0, hi=1000.0, unit="ms", doc="board watchdog: no valid command -> zero torque"
    )

    def validate(self, where: str = "") -> None:
        if not self.port.strip():
            pre = f"{where}." if where else ""
            raise ConfigError(f"{pre}port is empty: give the board's port, e.g. /dev/ttyACM0")


@dataclass(frozen=True)
class AppConfig:
    """The session app (``rehab app``, rehabdata.app, docs/app.md)."""

    pin: str = spec("2468", doc="PIN that unlocks the specialist tab (change it per home)")
    state_rate_hz: float = spec(
        50.0, lo=30.0, hi=60.0, unit="Hz", doc="live state messages sent to the page"
    )


@dataclass(frozen=True)
class Config:
    """The whole effective configuration."""

    robot: RobotConfig = field(default_factory=RobotConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    patient: PatientConfig = field(default_factory=PatientConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    aan: AANConfig = field(default_factory=AANConfig)
    app: AppConfig = field(default_factory=AppConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """A short stable hash of the effective configuration (for manifests)."""
        blob = json.dumps(self.to_dict(), sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:16]


def _type_of(cls: type, name: str) -> Any:
    return typing.get_type_hints(cls)[name]


def _range_text(meta: dict[str, Any]) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi, unit = meta.get("lo"), meta.get("hi"), meta.get("unit", "")
    unit = f" {unit}" if unit else ""
    if lo is not None and hi is not None:
        return f"[{lo:g}, {hi:g}]{unit}"
    if lo is not None:
        return f">= {lo:g}{unit}"
    if hi is not None:
        return f"<= {hi:g}{unit}"
    return "any"


def _coerce(value: Any, typ: Any, where: str, meta: dict[str, Any]) -> Any:
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} = {value!r} must be true or false")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} = {value!r} must be an integer in {_range_text(meta)}")
    elif typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where} = {value!r} must be a number in {_range_text(meta)}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where} = {value!r} must be finite")
    elif typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} = {value!r} must be a string")
    lo, hi, choices = meta.get("lo"), meta.get("hi"), meta.get("choices")
    if choices and value not in choices:
        raise ConfigError(f"{where} = {value!r} is not allowed; expected {_range_text(meta)}")
    if lo is not None and value < lo or hi is not None and value > hi:
        raise ConfigError(f"{where} = {value!r} is out of range {_range_text(meta)}")
    return value


def build(cls: type, data: dict[str, Any], where: str = "") -> Any:
    """Build dataclass ``cls`` from a TOML table, validating every key (recursively)."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where or 'config'} must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{where}.{key}" if where else key
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"{dotted}: unknown key; known keys here: {known}")
        typ = _type_of(cls, key)
        if dataclasses.is_dataclass(typ):
            kwargs[key] = build(typ, value, dotted)
        elif typing.get_origin(typ) in (dict, types.GenericAlias) or typ is dict:
            if not isinstance(value, dict):
                raise ConfigError(f"{dotted} must be a table")
            kwargs[key] = value
        else:
            kwargs[key] = _coerce(value, typ, dotted, dict(fields[key].metadata))
    obj = cls(**kwargs)
    check = getattr(obj, "validate", None)
    if check is not None:
        check(where)
    return obj


def check_rate(rate_hz: float, what: str) -> None:
    """A control rate must be a whole number of Hz: the LeRobot dataset's fps is an integer,
    and a rate of 333.3 Hz recorded as 333 fps put its timestamps 3.9 ms off in 4.3 s."""
    if rate_hz != int(rate_hz):
        raise ConfigError(f"{what} = {rate_hz:g}: must be a whole number of Hz")


def _cross_check(cfg: Config) -> None:
    r = cfg.robot
    if r.joint_min_deg >= r.joint_max_deg:
        raise ConfigError(
            f"robot.joint_min_deg = {r.joint_min_deg} must be below robot.joint_max_deg = "
            f"{r.joint_max_deg}"
        )
    if r.stop_min_deg >= r.stop_max_deg:
        raise ConfigError(
            f"robot.stop_min_deg = {r.stop_min_deg} must be below robot.stop_max_deg = "
            f"{r.stop_max_deg}"
        )
    if r.model == "fivebar" and r.mount != "tabletop":
        raise ConfigError(f"robot.mount = {r.mount!r}: the five-bar is only table-top")
    pin = cfg.app.pin
    if len(pin) < 4 or pin != pin.strip() or any(c.isspace() for c in pin):
        raise ConfigError(
            f"app.pin = {pin!r}: give 4 or more characters without spaces (it guards the "
            "specialist tab)"
        )


def config_from_dict(data: dict[str, Any]) -> Config:
    cfg = build(Config, data)
    _cross_check(cfg)
    return cfg


def load_config(path: str | Path | None = None) -> Config:
    """Load and validate a TOML config; ``None`` gives the defaults (the five-bar prototype).

    Raises :class:`ConfigError` with the file name, dotted key, value and allowed range.
    """
    if path is None:
        return Config()
    path = Path(path)
    text = read_text_file(path, "config file", ConfigError)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    try:
        return config_from_dict(data)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None


def serial2r_config(mount: str = "tabletop") -> Config:
    """Defaults for the serial 2R arm (ROBOTS.md section 2)."""
    return config_from_dict(
        {
            "robot": {
                "model": "serial2r",
                "l1": 0.20,
                "l2": 0.20,
                "mount": mount,
                "joint_min_deg": 0.0,
                "joint_max_deg": 180.0,
                "imu_radius": 0.20,
                "has_force_sensor": True,
                "has_emg": True,
            }
        }
    )


def describe(cls: type = Config, prefix: str = "") -> list[dict[str, Any]]:
    """Every key with its default, unit, range and description (for docs and `config show`)."""
    rows: list[dict[str, Any]] = []
    for f in dataclasses.fields(cls):
        typ = _type_of(cls, f.name)
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(typ):
            rows += describe(typ, key + ".")
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        meta = dict(f.metadata)
        rows.append(
            {
                "key": key,
                "default": default,
                "unit": meta.get("unit", ""),
                "range": _range_text(meta),
                "doc": meta.get("doc", ""),
            }
        )
    return rows
