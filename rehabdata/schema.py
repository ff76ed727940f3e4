"""The one definition of what is recorded on every control tick, and of the event stream.

Everything else is derived from :data:`FRAME_FIELDS`: the NumPy structured dtype of the
shared-memory ring (:data:`FRAME_DTYPE`), the MCAP schema, the LeRobot feature dict
(:func:`lerobot_features`), the pandas columns (:func:`column_names`) and the Rerun entity paths
(:func:`rerun_path`). Nothing writes these names out again by hand.

Readers call :func:`check_schema_version` and reject versions they do not know.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import Any

import numpy as np

from rehabdata.errors import UserError

SCHEMA_NAME = "rehabdata.Frame"
SCHEMA_VERSION = 1
EVENT_SCHEMA_NAME = "rehabdata.Event"


class SchemaVersionError(UserError):
    """A file was written with a schema version this software does not know."""


@dataclass(frozen=True)
class FieldSpec:
    """One recorded quantity: name, dtype, shape, unit, description, element names."""

    name: str
    dtype: str
    shape: tuple[int, ...]
    unit: str
    description: str
    names: tuple[str, ...] | None = None
    group: str = "state"

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1

    @property
    def element_names(self) -> list[str]:
        if self.names:
            return list(self.names)
        if self.shape == (1,) or self.shape == ():
            return [self.name]
        return [f"{self.name}_{i}" for i in range(self.size)]


J = ("joint1", "joint2")
XY = ("x", "y")
IMU = ("imu1_x", "imu1_y", "imu1_z", "imu2_x", "imu2_y", "imu2_z")


def _f(name, dtype, shape, unit, description, names=None, group="state") -> FieldSpec:
    return FieldSpec(name, dtype, tuple(shape), unit, description, names, group)


FRAME_FIELDS: tuple[FieldSpec, ...] = (
    # time
    _f("t_ns", "int64", (1,), "ns", "monotonic host time of the tick", group="time"),
    _f("tick", "int64", (1,), "", "tick index since the session started", group="time"),
    _f("board_time_us", "int64", (1,), "us", "board clock of the state used", group="time"),
    # raw sensors
    _f(
        "encoder_counts", "int32", (2,), "counts", "raw joint encoder counts (motor side)", J, "raw"
    ),
    _f(
        "imu_accel",
        "float32",
        (6,),
        "m/s^2",
        "raw accelerometers at the proximal link ends",
        IMU,
        "raw",
    ),
    _f(
        "imu_gyro", "float32", (6,), "rad/s", "raw gyroscopes at the proximal link ends", IMU, "raw"
    ),
    _f(
        "motor_current",
        "float32",
        (2,),
        "A",
        "motor currents reported by the FOC drivers",
        J,
        "raw",
    ),
    _f(
        "force_sensor",
        "float32",
        (2,),
        "N",
        "handle force sensor (serial2r; 0 if absent)",
        XY,
        "raw",
    ),
    _f(
        "emg",
        "float32",
        (2,),
        "uV",
        "surface EMG envelope (serial2r; 0 if absent)",
        ("emg1", "emg2"),
        "raw",
    ),
    # estimates
    _f("joint_angle", "float64", (2,), "rad", "estimated joint angle (Kalman)", J, "estimate"),
    _f(
        "joint_velocity",
        "float64",
        (2,),
        "rad/s",
        "estimated joint velocity (Kalman)",
        J,
        "estimate",
    ),
    _f(
        "joint_acceleration",
        "float64",
        (2,),
        "rad/s^2",
        "estimated joint acceleration",
        J,
        "estimate",
    ),
    _f(
        "accel_bias",
        "float32",
        (2,),
        "m/s^2",
        "estimated tangential accelerometer bias",
        J,
        "estimate",
    ),
    _f(
        "kf_innovation",
        "float32",
        (2,),
        "",
        "normalised innovation squared per joint",
        J,
        "estimate",
    ),
    _f("hand_pos", "float64", (2,), "m", "handle position", XY, "estimate"),
    _f("hand_vel", "float64", (2,), "m/s", "handle velocity", XY, "estimate"),
    _f("hand_acc", "float64", (2,), "m/s^2", "handle acceleration", XY, "estimate"),
    # task
    _f("target_pos", "float64", (2,), "m", "target (desired) handle position", XY, "task"),
    _f("target_vel", "float64", (2,), "m/s", "target (desired) handle velocity", XY, "task"),
    _f(
        "exercise_id",
        "int16",
        (1,),
        "",
        "exercise code (rehabdata.exercises.EXERCISES)",
        group="task",
    ),
    _f(
        "trial_index",
        "int32",
        (1,),
        "",
        "trial number in the session, -1 between trials",
        group="task",
    ),
    _f("phase", "int8", (1,), "", "trial phase (schema.Phase)", group="task"),
    # control
    _f("joint_torque_cmd", "float32", (2,), "N m", "joint torques sent to the board", J, "control"),
    _f(
        "handle_force_cmd",
        "float32",
        (2,),
        "N",
        "handle force commanded by the controller",
        XY,
        "control",
    ),
    _f(
        "interaction_force",
        "float32",
        (2,),
        "N",
        "estimated or measured patient force",
        XY,
        "control",
    ),
    _f("assist_level", "int8", (1,), "", "assistance level 0 (off) .. 4", group="control"),
    _f("stiffness", "float32", (1,), "N/m", "virtual stiffness in force", group="control"),
    _f("damping", "float32", (1,), "N s/m", "virtual damping in force", group="control"),
    # safety
    _f(
        "safety_flags",
        "uint32",
        (1,),
        "",
        "safety interventions this tick (schema.Safety)",
        group="safety",
    ),
    _f("fault_flags", "uint32", (1,), "", "board and driver faults (schema.Fault)", group="safety"),
    # timing
    _f("period_us", "float32", (1,), "us", "measured time since the previous tick", group="timing"),
    _f("compute_us", "float32", (1,), "us", "compute time of this tick", group="timing"),
    _f("overrun", "uint8", (1,), "", "1 if this tick missed its deadline", group="timing"),
)

FIELD_BY_NAME = {f.name: f for f in FRAME_FIELDS}


def _np_field(f: FieldSpec) -> tuple:
    return (f.name, np.dtype(f.dtype)) if f.shape == (1,) else (f.name, np.dtype(f.dtype), f.shape)


#: Structured dtype of one frame (scalars as plain fields, vectors as sub-arrays).
FRAME_DTYPE = np.dtype([_np_field(f) for f in FRAME_FIELDS])


def empty_frames(n: int) -> np.ndarray:
    """A zeroed array of ``n`` frames."""
    return np.zeros(n, dtype=FRAME_DTYPE)


class Phase(IntEnum):
    """Trial phase (METRICS.md segmentation)."""

    IDLE = 0
    REACTION = 1
    MOVEMENT = 2
    CORRECTION = 3
    HOLD = 4
    RETURN = 5
    REST = 6


class Safety(IntFlag):
    """Safety limiter interventions (bits of ``safety_flags``)."""

    NONE = 0
    TORQUE_LIMIT = 1 << 0
    FORCE_LIMIT = 1 << 1
    SPEED_LIMIT = 1 << 2
    JOINT_WALL = 1 << 3
    STOP_WALL = 1 << 4
    WORKSPACE_WALL = 1 << 5
    SINGULARITY_GUARD = 1 << 6
    ESTOP = 1 << 7
    PASSIVITY = 1 << 8
    SPASM_DAMPING = 1 << 9
    RAMP = 1 << 10
    ZERO_TORQUE = 1 << 11


class Fault(IntFlag):
    """Board and driver faults (bits of ``fault_flags``)."""

    NONE = 0
    STALE_STATE = 1 << 0
    BAD_FRAMES = 1 << 1
    BOARD_FAULT = 1 << 2
    WATCHDOG = 1 << 3
    ESTIMATE_OUT_OF_BOUNDS = 1 << 4
    OVERCURRENT = 1 << 5
    ENCODER_STUCK = 1 << 6
    IMU_SATURATED = 1 << 7
    DISCONNECTED = 1 << 8
    CONTROLLER_EXCEPTION = 1 << 9


class EventKind(IntEnum):
    """Sparse event stream kinds."""

    SESSION_START = 0
    SESSION_END = 1
    BLOCK_START = 2
    BLOCK_END = 3
    TRIAL_START = 4
    TRIAL_END = 5
    SUCCESS = 6
    LEVEL_CHANGE = 7
    FAULT = 8
    PAUSE = 9
    RESUME = 10
    SAFETY = 11
    SPASM = 12
    PARAMETER_CHANGE = 13
    ESTOP = 14
    NOTE = 15


#: Fields of an event record (JSON on the MCAP events channel and in the catalog).
EVENT_FIELDS: dict[str, str] = {
    "t_ns": "monotonic host time (ns), same clock as frames",
    "tick": "tick index at which it happened",
    "kind": "EventKind name",
    "trial_index": "trial number or -1",
    "message": "plain-language description",
    "data": "JSON object with details",
}


def column_names() -> list[str]:
    """Flat pandas column names with units, e.g. ``hand_pos_x_m`` (one per element)."""
    cols = []
    for f in FRAME_FIELDS:
        unit = f"_{_unit_token(f.unit)}" if f.unit else ""
        if f.shape == (1,):
            cols.append(f"{f.name}{unit}")
        else:
            cols += [f"{f.name}_{n}{unit}" for n in f.element_names]
    return cols


def _unit_token(unit: str) -> str:
    return unit.replace("/", "_per_").replace("^2", "2").replace(" ", "").replace("rad", "rad")


def frames_to_columns(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Structured frames -> ordered dict of flat columns named by :func:`column_names`."""
    out: dict[str, np.ndarray] = {}
    names = iter(column_names())
    for f in FRAME_FIELDS:
        a = frames[f.name]
        if f.shape == (1,):
            out[next(names)] = a
        else:
            for i in range(f.size):
                out[next(names)] = a[:, i]
    return out


def lerobot_features() -> dict[str, dict[str, Any]]:
    """LeRobot v3.0 feature dict: ``observation.<group>.<name>`` style names without '/'.

    Units go into ``names`` alongside element names (``["x [m]", "y [m]"]``).
    """
    feats = {}
    for f in FRAME_FIELDS:
        unit = f" [{f.unit}]" if f.unit else ""
        feats[lerobot_key(f)] = {
            "dtype": f.dtype,
            "shape": list(f.shape),
            "names": [f"{n}{unit}" for n in f.element_names],
        }
    return feats


def lerobot_key(f: FieldSpec) -> str:
    """Feature key of a frame field in a LeRobot dataset."""
    if f.name == "joint_torque_cmd":
        return "action"
    return f"rehab.{f.name}"


def rerun_path(f: FieldSpec) -> str:
    """Rerun entity path of a frame field's time series."""
    return f"series/{f.group}/{f.name}"


def json_schema() -> dict[str, Any]:
    """JSON Schema of one frame message (MCAP ``jsonschema`` encoding)."""
    props: dict[str, Any] = {}
    for f in FRAME_FIELDS:
        base = {"type": "integer"} if f.dtype.startswith(("int", "uint")) else {"type": "number"}
        if f.shape == (1,):
            props[f.name] = {**base, "description": f"{f.description} [{f.unit}]"}
        else:
            props[f.name] = {
                "type": "array",
                "items": base,
                "minItems": f.size,
                "maxItems": f.size,
                "description": f"{f.description} [{f.unit}] ({', '.join(f.element_names)})",
            }
    return {
        "title": SCHEMA_NAME,
        "description": f"rehabdata frame, schema version {SCHEMA_VERSION}",
        "type": "object",
        "properties": props,
        "required": [f.name for f in FRAME_FIELDS],
    }


def check_schema_version(version: Any, source: str) -> None:
    """Raise :class:`SchemaVersionError` unless ``version`` is one this software reads."""
    try:
        v = int(version)
    except (TypeError, ValueError):
        raise SchemaVersionError(f"{source}: schema version {version!r} is not a number") from None
    if v != SCHEMA_VERSION:
        raise SchemaVersionError(
            f"{source}: written with frame schema version {v}; this software reads version "
            f"{SCHEMA_VERSION} (upgrade rehabdata)"
        )
