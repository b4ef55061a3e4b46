"""The session calibration file: write an :class:`AnatomicalCalibration` to YAML and read it back.

Schema (``format: marcha_anatomical_calibration``, ``version: 1``)::

    format: marcha_anatomical_calibration
    version: 1
    created_utc: '2026-12-14T18:40:00Z'
    reference_stamp_ns: 1765737600123456789   # header.stamp of the calibration messages
    reference_time_s: 12.34                   # same instant on the calibration's own time base
    segments:
      thigh_r:
        q_segment_sensor_wxyz: [w, x, y, z]   # sensor orientation in the segment frame
        gyro_bias_rad_s: [bx, by, bz]         # static-window gyro mean (information)
        method: standing_walking              # full | standing_walking | thesis (optional)
        heading_uncertainty_deg: 1.2          # from the data, 1 SD (optional)
        quality: {metric: value, ...}
    phases: {static: [start_s, end_s], ...}

Anything else (another format tag, a version this code does not know, an unknown
segment, a quaternion that is not 4 finite numbers of unit norm, a missing key) is
rejected with :class:`SessionFileError` naming the file and the key. No rclpy here.
"""
from __future__ import annotations

import datetime as _dt
import math

import numpy as np

from marcha_common.contract import SEGMENTS
from marcha_common.rotations import rotation_from_wxyz, rotation_to_wxyz

from .anatomical import AnatomicalCalibration
from .recording_calibration import METHODS
from .yaml_file import write_yaml_atomically

FORMAT = "marcha_anatomical_calibration"
VERSION = 1
_UNIT_TOL = 1e-3


class SessionFileError(ValueError):
    """A session file that cannot be used; the message names the file and what is wrong."""


def _plain(value):
    """numpy scalars/arrays → plain YAML types."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.floating, float)):
        return float(value)
    if isinstance(value, (np.integer, int)) and not isinstance(value, bool):
        return int(value)
    return value


def to_dict(cal: AnatomicalCalibration, reference_stamp_ns: int | None = None) -> dict:
    segs = {}
    for seg, rot in cal.segment_from_sensor.items():
        entry = {"q_segment_sensor_wxyz": [float(v) for v in rotation_to_wxyz(rot)]}
        if seg in cal.gyro_bias:
            entry["gyro_bias_rad_s"] = [float(v) for v in cal.gyro_bias[seg]]
        if seg in cal.method:
            entry["method"] = str(cal.method[seg])
        if seg in cal.uncertainty_deg:
            entry["heading_uncertainty_deg"] = float(cal.uncertainty_deg[seg])
        if seg in cal.quality:
            entry["quality"] = _plain(cal.quality[seg])
        segs[seg] = entry
    out = {"format": FORMAT, "version": VERSION,
           "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
           "reference_time_s": float(cal.reference_time),
           "segments": segs,
           "phases": {k: [float(a), float(b)] for k, (a, b) in cal.phases.items()}}
    if reference_stamp_ns is not None:
        out["reference_stamp_ns"] = int(reference_stamp_ns)
    return out


def save(path: str, cal: AnatomicalCalibration, reference_stamp_ns: int | None = None) -> None:
    """Write atomically (temp file + rename) so a crash never leaves half a file."""
    data = to_dict(cal, reference_stamp_ns)
    write_yaml_atomically(path, data)


def _number(path, key, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SessionFileError(f"{path}: '{key}' must be a finite number, got {value!r}")
    return float(value)


def from_dict(data, path: str = "<session>") -> tuple:
    """Validate a parsed session file → ``(AnatomicalCalibration, reference_stamp_ns or None)``."""
    if not isinstance(data, dict):
        raise SessionFileError(f"{path}: not a calibration session file (top level is {type(data).__name__})")
    if data.get("format") != FORMAT:
        raise SessionFileError(f"{path}: 'format' is {data.get('format')!r}, expected {FORMAT!r} "
                               f"(a foreign YAML file?)")
    if data.get("version") != VERSION:
        raise SessionFileError(f"{path}: 'version' {data.get('version')!r} not supported (this code reads {VERSION})")
    segs = data.get("segments")
    if not isinstance(segs, dict) or not segs:
        raise SessionFileError(f"{path}: 'segments' must be a non-empty mapping")
    cal = AnatomicalCalibration(segment_from_sensor={},
                                reference_time=_number(path, "reference_time_s", data.get("reference_time_s")))
    for seg, entry in segs.items():
        if seg not in SEGMENTS:
            raise SessionFileError(f"{path}: unknown segment {seg!r}")
        key = f"segments.{seg}.q_segment_sensor_wxyz"
        q = entry.get("q_segment_sensor_wxyz") if isinstance(entry, dict) else None
        if not isinstance(q, list) or len(q) != 4:
            raise SessionFileError(f"{path}: '{key}' must be a list of 4 numbers")
        q = np.array([_number(path, key, v) for v in q])
        if abs(np.linalg.norm(q) - 1.0) > _UNIT_TOL:
            raise SessionFileError(f"{path}: '{key}' has norm {np.linalg.norm(q):.4f}, expected 1")
        cal.segment_from_sensor[seg] = rotation_from_wxyz(q)
        bias = entry.get("gyro_bias_rad_s")
        if bias is not None:
            if not isinstance(bias, list) or len(bias) != 3:
                raise SessionFileError(f"{path}: 'segments.{seg}.gyro_bias_rad_s' must be 3 numbers")
            cal.gyro_bias[seg] = np.array([_number(path, f"segments.{seg}.gyro_bias_rad_s", v) for v in bias])
        if entry.get("method") is not None:
            if entry["method"] not in METHODS:
                raise SessionFileError(f"{path}: 'segments.{seg}.method' is {entry['method']!r}, expected one of "
                                       f"{', '.join(METHODS)}")
            cal.method[seg] = entry["method"]
        if entry.get("heading_uncertainty_deg") is not None:
            cal.uncertainty_deg[seg] = _number(path, f"segments.{seg}.heading_uncertainty_deg",
                                               entry["heading_uncertainty_deg"])
        if isinstance(entry.get("quality"), dict):
            cal.quality[seg] = entry["quality"]
    phases = data.get("phases", {})
    if isinstance(phases, dict):
        for name, span in phases.items():
            if isinstance(span, list) and len(span) == 2:
                cal.phases[name] = (_number(path, f"phases.{name}", span[0]),
                                    _number(path, f"phases.{name}", span[1]))
    stamp = data.get("reference_stamp_ns")
    if stamp is not None and (isinstance(stamp, bool) or not isinstance(stamp, int) or stamp < 0):
        raise SessionFileError(f"{path}: 'reference_stamp_ns' must be a non-negative integer, got {stamp!r}")
    return cal, stamp


MAX_FILE_BYTES = 1024 * 1024     # a session file is a few kB


def load(path: str) -> tuple:
    """Read and validate ``path`` → ``(AnatomicalCalibration, reference_stamp_ns or None)``."""
    from marcha_common.cli_args import CliError, read_yaml_file
    try:
        data = read_yaml_file(path, "session file", MAX_FILE_BYTES)
    except CliError as exc:
        raise SessionFileError(str(exc)) from None
    return from_dict(data, path)
