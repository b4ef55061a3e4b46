"""Writers of joint angles and segment orientations for OpenSim, OpenSense, C3D tools and spreadsheets.

Plain numpy (and the ``c3d`` package for C3D); no rclpy. Inputs are the project's own
quantities: timestamps in s, contract joint angles (``marcha_common.contract``) in rad,
segment orientations as scalar-last quaternions (``x, y, z, w``, sensor frame in
``world``). Every writer writes the file it is given in full; :func:`atomic_output`
gives it a temporary name beside the target and renames it only once complete.

**OpenSim coordinates** (:data:`OPENSIM_COORDINATES`). The contract's angles (Grood &
Suntay, flexion, adduction and internal rotation positive on both sides, dorsiflexion
positive; see ``marcha_common.contract``) map to the coordinates of OpenSim's gait2392 and
Rajagopal 2015 full-body models as follows:

======================  ===================  =========  ==========
contract                OpenSim coordinate   gait2392   Rajagopal
======================  ===================  =========  ==========
hip_flexion_<s>         hip_flexion_<s>      +1         +1
hip_adduction_<s>       hip_adduction_<s>    +1         +1
hip_rotation_<s>        hip_rotation_<s>     +1         +1
knee_flexion_<s>        knee_angle_<s>       −1         +1
ankle_dorsiflexion_<s>  ankle_angle_<s>      +1         +1
======================  ===================  =========  ==========

Both models mirror the left hip's axes, so flexion, adduction and internal rotation are
positive on both sides, like the contract; ankle_angle is dorsiflexion positive. The
knee differs: in ``gait2392_simbody.osim`` the ``knee_angle_r`` coordinate's range is
−120°…10° (flexion negative), in ``Rajagopal2015.osim`` 0°…120° (flexion positive). The
hip is a three-axis joint flexion → adduction → rotation about the pelvis' medio-lateral,
then floating, then femoral axes,
the contract's own Cardan sequence; the models' knees and ankles are one-degree-of-freedom
joints (the knee with coupled translations, the ankle about an oblique talocrural axis),
so exported knee and ankle angles are what a clinician reads, a starting value for
inverse kinematics rather than the model's exact coordinate.

**OpenSim storage** (``.mot``, ``.sto`` of version 1): a name line, ``key=value``
lines (``version=1``, ``nRows``, ``nColumns`` counting the time column,
``inDegrees=yes``), ``endheader``, a tab-separated label row starting with ``time``, then
``nRows`` tab-separated rows of numbers; ``NaN`` marks a missing sample.

**OpenSense orientations** (``.sto``, ``version=3``): header ``DataRate=<Hz>``,
``DataType=Quaternion``, ``version=3``, ``OpenSimVersion=<x.y>``, ``endheader``; then
``time`` and one column per IMU named ``<body>_imu`` after the model body the IMU sits
on (:data:`OPENSENSE_BODIES`: pelvis, femur, tibia, calcn), each cell ``w,x,y,z``
comma-joined (scalar first), tab between cells. The quaternions are the sensors'
orientations in the project's ``world`` (z up, x forward at calibration); OpenSense's IMU
placer takes such a z-up world with ``sensor_to_opensim_rotations = -1.5707963 0 0`` (a
−90° turn about X brings z-up onto OpenSim's y-up).

**C3D** (with the ``c3d`` package): one POINT per joint with Plug-in Gait's labels and
axes (:data:`C3D_POINTS`: ``RHipAngles`` X flexion, Y adduction, Z internal rotation;
``RKneeAngles`` X flexion; ``RAnkleAngles`` X dorsiflexion; ``L…`` the same, already
mirrored), degrees, listed in ``POINT:ANGLES`` with ``POINT:ANGLE_UNITS = deg``; a knee's
or ankle's Y and Z are 0 (not estimated, said in ``POINT:DESCRIPTIONS``); a frame with a
missing angle has residual −1. Frame ``k`` (1-based) is at ``(k − 1)/POINT:RATE`` s. Gait
events go into the ``EVENT`` group (``USED``, ``CONTEXTS`` Right/Left, ``LABELS``,
``DESCRIPTIONS``, ``TIMES`` as (minutes, seconds) pairs on the same clock).

**CSV**: a header row ``stamp`` + contract names, a units row (``s``, ``deg``...), then
one row per sample; empty cells are missing samples.
"""
from __future__ import annotations

import contextlib
import csv
import math
import os
import warnings
from pathlib import Path

import numpy as np

from marcha_common.contract import JOINT_NAMES, SIDES

MODELS = ("rajagopal", "gait2392")
OPENSIM_VERSION = "4.5"
OPENSENSE_BODIES = {"pelvis": "pelvis", "thigh_r": "femur_r", "shank_r": "tibia_r", "foot_r": "calcn_r",
                    "thigh_l": "femur_l", "shank_l": "tibia_l", "foot_l": "calcn_l"}
_COORDINATE_STEM = {"hip_flexion": "hip_flexion", "hip_adduction": "hip_adduction", "hip_rotation": "hip_rotation",
                    "knee_flexion": "knee_angle", "ankle_dorsiflexion": "ankle_angle"}
_KNEE_SIGN = {"rajagopal": 1.0, "gait2392": -1.0}
# Plug-in Gait point label -> contract joint per axis (X, Y, Z); None: not estimated (0).
C3D_POINTS = {f"{s.upper()}{j}Angles": axes for s in SIDES for j, axes in (
    ("Hip", (f"hip_flexion_{s}", f"hip_adduction_{s}", f"hip_rotation_{s}")),
    ("Knee", (f"knee_flexion_{s}", None, None)),
    ("Ankle", (f"ankle_dorsiflexion_{s}", None, None)))}
EVENT_LABELS = {"initial_contact": "Foot Strike", "toe_off": "Foot Off"}

__all__ = ["MODELS", "OPENSENSE_BODIES", "C3D_POINTS", "EVENT_LABELS", "ExportError", "opensim_coordinates",
           "atomic_output", "write_mot", "write_orientation_sto", "write_c3d", "write_degrees_csv"]


class ExportError(ValueError):
    """An export that cannot be made as asked; the message names the file or the data."""


def opensim_coordinates(model: str = "rajagopal") -> dict:
    """Contract joint name → (OpenSim coordinate name, sign) for ``model`` (see the module docstring)."""
    if model not in MODELS:
        raise ExportError(f"model {model!r}: expected one of {', '.join(MODELS)}")
    out = {}
    for name in JOINT_NAMES:
        stem, side = name[:-2], name[-1]
        sign = _KNEE_SIGN[model] if stem == "knee_flexion" else 1.0
        out[name] = (f"{_COORDINATE_STEM[stem]}_{side}", sign)
    return out


OPENSIM_COORDINATES = {m: opensim_coordinates(m) for m in MODELS}


@contextlib.contextmanager
def atomic_output(path, force: bool = False):
    """Yield a temporary path beside ``path``; rename it to ``path`` when the block ends.

    An existing ``path`` is refused unless ``force``; on any error (or Ctrl-C) the
    temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    if path.is_dir():
        raise ExportError(f"{path}: is a directory")
    if (path.exists() or path.is_symlink()) and not force:
        raise ExportError(f"{path}: already exists (give --force to replace it)")
    if not path.parent.is_dir():
        raise ExportError(f"{path}: folder {path.parent} does not exist")
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


def _num(x: float, digits: int = 6) -> str:
    return "NaN" if not math.isfinite(x) else f"{x:.{digits}f}"


def write_mot(path, t, angles: dict, model: str = "rajagopal", name: str = "marcha_joint_angles") -> list:
    """Write an OpenSim motion file (``.mot``, storage version 1, degrees).

    Parameters
    ----------
    path : path-like
        File to write.
    t : array_like, shape (N,)
        Time (s) of each row, increasing.
    angles : dict
        Contract joint name → (N,) rad; NaN written as ``NaN``.
    model : {'rajagopal', 'gait2392'}
        Which model's coordinate signs (:data:`OPENSIM_COORDINATES`).
    name : str
        The storage's name (first header line).

    Returns
    -------
    list of str
        The column labels written, ``time`` first.
    """
    coords = opensim_coordinates(model)
    joints = [j for j in JOINT_NAMES if j in angles]
    labels = ["time"] + [coords[j][0] for j in joints]
    t = np.asarray(t, dtype=float)
    deg = [np.degrees(np.asarray(angles[j], dtype=float)) * coords[j][1] for j in joints]
    with open(path, "w", newline="\n") as f:
        f.write(f"{name}\nversion=1\nnRows={t.size}\nnColumns={len(labels)}\ninDegrees=yes\nendheader\n")
        f.write("\t".join(labels) + "\n")
        for i in range(t.size):
            f.write("\t".join([_num(t[i])] + [_num(d[i]) for d in deg]) + "\n")
    return labels


def write_orientation_sto(path, t, quats_xyzw: dict, rate_hz: float) -> list:
    """Write an OpenSense orientation file (``.sto``, version 3, quaternions ``w,x,y,z``).

    Parameters
    ----------
    path : path-like
        File to write.
    t : array_like, shape (N,)
        Time (s) of each row.
    quats_xyzw : dict
        Contract segment name → (N, 4) scalar-last unit quaternions (sensor in ``world``).
    rate_hz : float
        ``DataRate`` of the header (Hz).

    Returns
    -------
    list of str
        The column labels written, ``time`` first (``<body>_imu``, :data:`OPENSENSE_BODIES`).
    """
    segs = [s for s in OPENSENSE_BODIES if s in quats_xyzw]
    labels = ["time"] + [f"{OPENSENSE_BODIES[s]}_imu" for s in segs]
    t = np.asarray(t, dtype=float)
    wxyz = [np.asarray(quats_xyzw[s], dtype=float)[:, [3, 0, 1, 2]] for s in segs]
    with open(path, "w", newline="\n") as f:
        f.write(f"DataRate={rate_hz:.6f}\nDataType=Quaternion\nversion=3\nOpenSimVersion={OPENSIM_VERSION}\n"
                "endheader\n")
        f.write("\t".join(labels) + "\n")
        for i in range(t.size):
            cells = [_num(t[i])] + [",".join(f"{v:.9f}" for v in q[i]) for q in wxyz]
            f.write("\t".join(cells) + "\n")
    return labels


def _c3d_frames(angles: dict, labels: list, n: int) -> np.ndarray:
    """(n, points, 5) float32 POINT data: X, Y, Z in degrees, residual (0 valid, −1 missing), camera mask."""
    pts = np.zeros((n, len(labels), 5), np.float32)
    for p, label in enumerate(labels):
        valid = np.ones(n, bool)
        for axis, joint in enumerate(C3D_POINTS[label]):
            if joint is None:
                continue
            x = np.degrees(np.asarray(angles[joint], dtype=float)) if joint in angles else np.full(n, np.nan)
            valid &= np.isfinite(x)
            pts[:, p, axis] = np.where(np.isfinite(x), x, 0.0)
        pts[~valid, p, :3] = 0.0
        pts[~valid, p, 3] = -1.0
    return pts


def _add_events(writer, events: list) -> None:
    """``events``: (time s, context 'Right'/'Left', label) → the C3D EVENT group."""
    group = writer.get_create("EVENT")
    n = len(events)
    group.add("USED", "Number of events", 2, "<h", n)
    if not n:
        return
    width = max(len(e[2]) for e in events)
    group.add_str("CONTEXTS", "Event context", "".join(e[1].ljust(5) for e in events), 5, n)
    group.add_str("LABELS", "Event label", "".join(e[2].ljust(width) for e in events), width, n)
    desc = {"Foot Strike": "initial contact (gyroscope)", "Foot Off": "toe off"}
    texts = [desc.get(e[2], e[2]) for e in events]
    dw = max(len(d) for d in texts)
    group.add_str("DESCRIPTIONS", "Event description", "".join(d.ljust(dw) for d in texts), dw, n)
    times = np.array([[math.floor(e[0] / 60.0), e[0] - 60.0 * math.floor(e[0] / 60.0)] for e in events], "<f4")
    group.add_param("TIMES", desc="Event time (minutes, seconds)", bytes_per_element=4, bytes=times.tobytes(),
                    dimensions=[2, n])


def write_c3d(path, angles: dict, rate_hz: float, n_frames: int, events=()) -> list:
    """Write a C3D file of joint angles as Plug-in Gait-style model outputs (degrees).

    Parameters
    ----------
    path : path-like
        File to write.
    angles : dict
        Contract joint name → (n_frames,) rad on the uniform grid ``(k − 1)/rate_hz``; NaN missing.
    rate_hz : float
        ``POINT:RATE`` (Hz).
    n_frames : int
        Frames to write.
    events : sequence of (float, str, str)
        (time s on the same clock, context ``'Right'``/``'Left'``, label such as ``'Foot Strike'``).

    Returns
    -------
    list of str
        POINT labels written (the joints present, :data:`C3D_POINTS`).
    """
    import c3d
    labels = [lbl for lbl, axes in C3D_POINTS.items() if axes[0] in angles]
    if not labels:
        raise ExportError("no joint angle to write as a C3D point (needs hip, knee or ankle flexion)")
    w = c3d.Writer(point_rate=float(rate_hz), point_units="deg ")
    pts = _c3d_frames(angles, labels, n_frames)
    empty = np.zeros((0, 0), np.float32)
    w.add_frames([(pts[k], empty) for k in range(n_frames)])
    w.set_point_labels(labels)
    width = max(len(lb) for lb in labels)
    w.point_group.add_str("ANGLES", "Angle outputs", "".join(lb.ljust(width) for lb in labels), width, len(labels))
    w.point_group.add_str("ANGLE_UNITS", "Angle unit", "deg", 3)
    descs = [("X flexion, Y adduction, Z internal rotation" if "Hip" in lb else
              "X " + ("flexion" if "Knee" in lb else "dorsiflexion") + "; Y, Z not estimated (0)") for lb in labels]
    dw = max(len(d) for d in descs)
    w.point_group.add_str("DESCRIPTIONS", "Point descriptions", "".join(d.ljust(dw) for d in descs), dw, len(labels))
    _add_events(w, list(events))
    with open(path, "wb") as h, warnings.catch_warnings():
        warnings.simplefilter("ignore")   # the c3d package warns about defaults it fills in
        w.write(h)
    return labels


def write_degrees_csv(path, t, angles: dict) -> list:
    """Write a CSV of joint angles in degrees with a units row.

    Parameters
    ----------
    path : path-like
        File to write.
    t : array_like, shape (N,)
        ``stamp`` of each row (s, the recording's clock).
    angles : dict
        Contract joint name → (N,) rad; a missing sample is an empty cell.

    Returns
    -------
    list of str
        The header row.
    """
    joints = [j for j in JOINT_NAMES if j in angles]
    t = np.asarray(t, dtype=float)
    deg = [np.degrees(np.asarray(angles[j], dtype=float)) for j in joints]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp"] + joints)
        w.writerow(["s"] + ["deg"] * len(joints))
        for i in range(t.size):
            w.writerow([f"{t[i]:.9f}"] + ["" if not math.isfinite(d[i]) else f"{d[i]:.6f}" for d in deg])
    return ["stamp"] + joints
