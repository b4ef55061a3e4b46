"""Joint-angle series and column maps, shared by every reader of :mod:`validation.references`.

An :class:`AngleSeries` holds timestamps (s, the recording's own clock) and contract
joint angles (rad, NaN = missing). A :class:`ColumnMap` says where one contract joint
comes from in a table: ``joint=column[:unit[:sign]]`` (``knee_flexion_r=RKneeFlex:deg:-1``),
unit ``deg`` or ``rad``, sign ±1; a YAML mapping file holds
``{time: {column: Time, unit: s}, joints: {knee_flexion_r: "RKneeFlex:deg:-1", ...}}``
(a joint may also be ``{column: ..., unit: ..., sign: ...}``). No rclpy here.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from marcha_common.contract import JOINT_NAMES, SIDES

_ANGLE_UNITS = {"deg": "deg", "degree": "deg", "degrees": "deg", "°": "deg", "rad": "rad", "radian": "rad",
                "radians": "rad"}
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "seconds": 1.0, "ms": 1e-3}

__all__ = ["AngleSeries", "ReferenceFormatError", "ColumnMap", "parse_map_spec", "load_map_file", "plug_in_gait_map"]


class ReferenceFormatError(ValueError):
    """A reference (or angle) file that cannot be read as asked; the message names the file."""


@dataclass
class ColumnMap:
    """Where one contract joint comes from: column name, unit (deg/rad or None) and sign."""

    joint: str
    column: str
    unit: str | None = None
    sign: float = 1.0

    def describe(self) -> str:
        return f"{self.column} [{self.unit}] × {self.sign:+g}"


@dataclass
class AngleSeries:
    """Joint angles on one clock.

    ``t``: (N,) s, strictly increasing, the recording's own clock. ``angles``:
    contract joint name → (N,) rad, NaN = missing. ``columns``: joint name → the
    source column it came from (for messages). ``warnings``: findings worth a
    reader's attention (sign, units, gaps) that did not stop the reading.
    """

    t: np.ndarray
    angles: dict
    source: str
    fmt: str
    columns: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    gyro: dict = field(default_factory=dict)  # segment -> (t (K,), gyro (K,3) rad/s), bags only

    @property
    def rate_hz(self) -> float:
        from validation.alignment import median_rate_hz
        return median_rate_hz(self.t)


def _check_joint(joint: str, where: str) -> str:
    if joint not in JOINT_NAMES:
        raise ReferenceFormatError(f"{where}: unknown joint {joint!r}; expected one of {', '.join(JOINT_NAMES)}")
    return joint


def _unit(text: str, where: str) -> str:
    u = _ANGLE_UNITS.get(text.strip().lower())
    if u is None:
        raise ReferenceFormatError(f"{where}: unit {text!r} is not an angle unit (deg or rad)")
    return u


def parse_map_spec(spec: str) -> ColumnMap:
    """``joint=column[:unit[:sign]]`` → :class:`ColumnMap` (see the module docstring)."""
    where = f"--map {spec!r}"
    if "=" not in spec:
        raise ReferenceFormatError(f"{where}: expected joint=column[:unit[:sign]]")
    joint, rest = (s.strip() for s in spec.split("=", 1))
    _check_joint(joint, where)
    parts = rest.split(":")
    unit, sign = None, 1.0
    # Parse from the right so a column name may itself hold ':' (Nexus 'RKneeAngles:X').
    if len(parts) >= 3 and re.fullmatch(r"[+-]?\d+(\.\d*)?", parts[-1].strip()):
        sign = float(parts[-1])
        parts = parts[:-1]
        if parts[-1].strip().lower() not in _ANGLE_UNITS:
            raise ReferenceFormatError(f"{where}: {parts[-1]!r} is not an angle unit (deg or rad)")
    if len(parts) >= 2 and parts[-1].strip().lower() in _ANGLE_UNITS:
        unit = _unit(parts[-1], where)
        parts = parts[:-1]
    if abs(abs(sign) - 1.0) > 1e-12:
        raise ReferenceFormatError(f"{where}: sign must be +1 or -1, got {sign:g}")
    column = ":".join(parts).strip()
    if not column:
        raise ReferenceFormatError(f"{where}: empty column name")
    return ColumnMap(joint, column, unit, sign)


def load_map_file(path) -> tuple:
    """YAML mapping file → ``(list of ColumnMap, time column or None, time scale s/unit)``."""
    import yaml

    from marcha_common.cli_args import CliError, read_text_file
    path = Path(path)
    try:
        doc = yaml.safe_load(read_text_file(path, "mapping file"))
    except CliError as exc:
        raise ReferenceFormatError(str(exc)) from None
    except yaml.YAMLError as exc:
        raise ReferenceFormatError(f"{path}: cannot read the mapping file ({exc.__class__.__name__}: {exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("joints"), dict):
        raise ReferenceFormatError(f"{path}: a mapping file needs a 'joints:' mapping of joint → column")
    maps = []
    for joint, val in doc["joints"].items():
        if isinstance(val, str):
            maps.append(parse_map_spec(f"{joint}={val}"))
        elif isinstance(val, dict) and "column" in val:
            where = f"{path}: joint {joint}"
            unit = _unit(str(val["unit"]), where) if val.get("unit") is not None else None
            sign = float(val.get("sign", 1.0))
            if abs(abs(sign) - 1.0) > 1e-12:
                raise ReferenceFormatError(f"{where}: sign must be +1 or -1, got {sign:g}")
            maps.append(ColumnMap(_check_joint(str(joint), where), str(val["column"]), unit, sign))
        else:
            raise ReferenceFormatError(f"{path}: joint {joint}: expected 'column[:unit[:sign]]' "
                                       "or a mapping with 'column'")
    time_col, time_scale = None, 1.0
    t = doc.get("time")
    if isinstance(t, str):
        time_col = t
    elif isinstance(t, dict):
        time_col = t.get("column")
        unit = str(t.get("unit", "s")).lower()
        if unit not in _TIME_UNITS:
            raise ReferenceFormatError(f"{path}: time unit {unit!r} not one of {', '.join(_TIME_UNITS)}")
        time_scale = _TIME_UNITS[unit]
    return maps, time_col, time_scale


def plug_in_gait_map() -> list:
    """Default Plug-in Gait mapping (labels ``<S><Joint>Angles:<axis>``, deg, sign +1)."""
    maps = []
    for side in SIDES:
        s = side.upper()
        maps += [ColumnMap(f"hip_flexion_{side}", f"{s}HipAngles:X", None, 1.0),
                 ColumnMap(f"hip_adduction_{side}", f"{s}HipAngles:Y", None, 1.0),
                 ColumnMap(f"hip_rotation_{side}", f"{s}HipAngles:Z", None, 1.0),
                 ColumnMap(f"knee_flexion_{side}", f"{s}KneeAngles:X", None, 1.0),
                 ColumnMap(f"ankle_dorsiflexion_{side}", f"{s}AnkleAngles:X", None, 1.0)]
    return maps
