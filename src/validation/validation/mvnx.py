"""Xsens MVN MVNX exports: joint angles as a reference system (reader and a writer).

No rclpy here. Layout read (MVNX 3/4, XML namespace ``http://www.xsens.com/mvn/mvnx``,
also accepted without a namespace)::

    <mvnx version="4">
      <subject label="..." frameRate="60" ...>
        <joints>
          <joint label="jL5S1">...</joint> ... <joint label="jRightHip">...</joint> ...
        </joints>
        <frames ...>
          <frame time="0" index="" tc="..." type="identity">...</frame>   calibration poses:
          <frame time="0" index="" tc="..." type="tpose">...</frame>      not data
          <frame time="0" index="0" tc="..." ms="..." type="normal">
            <jointAngle>x y z  x y z ...</jointAngle>                      3 values per joint,
          </frame>                                                        in <joints> order
        </frames>
      </subject>
    </mvnx>

``time`` is milliseconds since the start of the recording (the reference's own clock).
Only ``type="normal"`` frames are data; ``identity``, ``tpose``, ``tpose-isb``, ``npose``
and other calibration frames are skipped.

``jointAngle`` holds, per joint, the (x, y, z) components of the Euler sequence ZXY on
MVN's ISB-based joint axes (X forward, Y up, Z right), in degrees: for the lower-limb
joints x = abduction / adduction, y = internal / external rotation, z = flexion /
extension (dorsiflexion / plantar flexion at the ankle), read with the first-named
movement positive and the same clinical meaning on both sides (MVN's documentation
names the movements but gives no sign table: the frontal and transverse signs are an
assumption to check on one recording, see the package README). ZXY on those axes is the same sequence as the
contract's y-x'-z'' on x forward, y left, z up (MVN's Z is our −y), so each contract
angle is one MVN component with a sign (:data:`MVN_JOINT_MAP`):

=======================  ====================  =====
contract joint           MVN column            sign
=======================  ====================  =====
hip_flexion_<s>          j<Side>Hip:z          +1
hip_adduction_<s>        j<Side>Hip:x          −1   (MVN: abduction positive)
hip_rotation_<s>         j<Side>Hip:y          +1
knee_flexion_<s>         j<Side>Knee:z         +1
ankle_dorsiflexion_<s>   j<Side>Ankle:z        +1
=======================  ====================  =====

Any of them can be overridden with a ``--map joint=jRightHip:x:deg:1`` spec.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from marcha_common.contract import SIDES
from validation.references import ColumnMap, ReferenceFormatError, require_increasing

NAMESPACE = "http://www.xsens.com/mvn/mvnx"
DATA_FRAME_TYPE = "normal"
AXES = ("x", "y", "z")
_SIDE_WORD = {"r": "Right", "l": "Left"}
# contract joint (without side) -> (MVN joint without side, MVN component, sign)
_MAP = {"hip_flexion": ("Hip", "z", 1.0), "hip_adduction": ("Hip", "x", -1.0), "hip_rotation": ("Hip", "y", 1.0),
        "knee_flexion": ("Knee", "z", 1.0), "ankle_dorsiflexion": ("Ankle", "z", 1.0)}
MVN_JOINT_MAP = {f"{name}_{side}": (f"j{_SIDE_WORD[side]}{joint}", axis, sign)
                 for side in SIDES for name, (joint, axis, sign) in _MAP.items()}
MVN_JOINTS = sorted({j for j, _, _ in MVN_JOINT_MAP.values()})

__all__ = ["MvnxError", "MVN_JOINT_MAP", "MVN_JOINTS", "read_mvnx_joint_angles", "write_mvnx", "mvn_column",
           "mvn_map", "looks_like_mvnx"]


class MvnxError(ReferenceFormatError):
    """An MVNX file that cannot be read; the message names the file and the problem."""


def mvn_column(joint_label: str, axis: str) -> str:
    """The column name of one MVN joint-angle component (``jRightKnee:z``)."""
    return f"{joint_label}:{axis}"


def mvn_map() -> list:
    """The default mapping of :data:`MVN_JOINT_MAP` as ColumnMaps (degrees)."""
    return [ColumnMap(j, mvn_column(label, axis), "deg", sign) for j, (label, axis, sign) in MVN_JOINT_MAP.items()]


def looks_like_mvnx(path) -> bool:
    """Whether a file starts as an MVNX document (its first 4 kB name the ``mvnx`` element)."""
    try:
        with open(path, "rb") as fh:
            return b"<mvnx" in fh.read(4096)
    except OSError as exc:
        raise MvnxError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _local(tag: str) -> str:
    return tag.rpartition("}")[2]


def _frame_name(elem, n_seen: int) -> str:
    idx = elem.get("index")
    return f"frame {n_seen + 1} (index {idx}, time {elem.get('time')} ms)" if idx else f"frame {n_seen + 1}"


def _parse_values(text: str, where: str) -> np.ndarray:
    try:
        return np.array([float(v) for v in (text or "").split()], dtype=float)
    except ValueError:
        bad = next(v for v in text.split() if not _is_float(v))
        raise MvnxError(f"{where}: jointAngle value {bad[:20]!r} is not a number") from None


def _is_float(v: str) -> bool:
    try:
        float(v)
        return True
    except ValueError:
        return False


def read_mvnx_joint_angles(path) -> tuple:
    """Joint angles of every ``normal`` frame of an MVNX file.

    Returns ``(t, columns, labels, rate_hz)``: ``t`` (N,) s from the frames' ``time``
    (ms); ``columns``: ``'<joint label>:<x|y|z>'`` → (N,) degrees, MVN's signs, for every
    joint of ``<joints>``; ``labels``: the joint labels in file order; ``rate_hz`` the
    subject's ``frameRate`` (NaN when absent). Raises :class:`MvnxError` for a file that
    is not MVNX XML, has no joint list or no jointAngle, or frames whose value count or
    time is wrong.
    """
    path = Path(path)
    labels, times, rows, rate, n_normal = None, [], [], math.nan, 0
    try:
        for _, elem in ET.iterparse(path, events=("end",)):
            tag = _local(elem.tag)
            if tag == "joints" and labels is None:
                labels = [j.get("label", "") for j in elem if _local(j.tag) == "joint"]
                if not labels or not all(labels):
                    raise MvnxError(f"{path}: <joints> lists no joint labels")
            elif tag == "subject":
                rate = _float_attr(elem.get("frameRate"))
            elif tag == "frame":
                if elem.get("type", DATA_FRAME_TYPE) == DATA_FRAME_TYPE:
                    _read_frame(path, elem, labels, n_normal, times, rows)
                    n_normal += 1
                elem.clear()            # a long recording need not fit in memory as a tree
    except ET.ParseError as exc:
        raise MvnxError(f"{path}: not an MVNX (XML) file: {exc}") from None
    except OSError as exc:
        raise MvnxError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if labels is None:
        raise MvnxError(f"{path}: no <mvnx><subject><joints> element: not an MVNX file")
    if n_normal == 0:
        raise MvnxError(f"{path}: no frame of type 'normal' (only calibration poses?)")
    return _assemble(path, labels, times, rows, rate)


def _float_attr(text) -> float:
    try:
        return float(text)
    except (TypeError, ValueError):
        return math.nan


def _read_frame(path, elem, labels, n_seen, times, rows) -> None:
    where = f"{path}: {_frame_name(elem, n_seen)}"
    if labels is None:
        raise MvnxError(f"{where} comes before the <joints> list")
    t_ms = _float_attr(elem.get("time"))
    if not math.isfinite(t_ms):
        raise MvnxError(f"{where}: time {elem.get('time')!r} is not a number of milliseconds")
    ja = next((c for c in elem if _local(c.tag) == "jointAngle"), None)
    if ja is None:
        raise MvnxError(f"{where}: no <jointAngle> (export joint angles from MVN)")
    vals = _parse_values(ja.text, where)
    if vals.size != 3 * len(labels):
        raise MvnxError(f"{where}: jointAngle has {vals.size} values, expected 3 × {len(labels)} joints "
                        f"= {3 * len(labels)}")
    times.append(t_ms * 1e-3)
    rows.append(vals)


def _assemble(path, labels, times, rows, rate) -> tuple:
    t = np.asarray(times, dtype=float)
    if t.size < 2:
        raise MvnxError(f"{path}: only {t.size} normal frame; at least two are needed")
    require_increasing(t, lambda i: MvnxError(
        f"{path}: normal frame {i + 2}: time {t[i + 1] * 1e3:g} ms does not increase (previous {t[i] * 1e3:g} ms)"))
    known = [j for j in labels if j in MVN_JOINTS]
    if not known:
        raise MvnxError(f"{path}: none of the lower-limb joints {', '.join(MVN_JOINTS)} in <joints> "
                        f"(labels: {', '.join(labels[:12])}{' ...' if len(labels) > 12 else ''})")
    data = np.vstack(rows).reshape(len(rows), len(labels), 3)
    columns = {mvn_column(j, a): data[:, k, i] for k, j in enumerate(labels) for i, a in enumerate(AXES)}
    return t, columns, labels, rate


def write_mvnx(path, t_s, angles_deg: dict, labels=None, frame_rate: float | None = None,
               calibration_frames: bool = True) -> None:
    """Write joint angles in the MVNX layout :func:`read_mvnx_joint_angles` reads.

    ``t_s`` (N,) s from the start; ``angles_deg``: MVN joint label → (N, 3) degrees
    (x, y, z of ZXY, MVN's signs); ``labels``: the ``<joints>`` order (default: the
    dict's, joints absent from ``angles_deg`` written as 0); ``calibration_frames``:
    also write the ``identity`` and ``tpose`` frames MVN puts before the data.
    """
    t_s = np.asarray(t_s, dtype=float)
    labels = list(labels or angles_deg)
    rate = frame_rate if frame_rate else (1.0 / float(np.median(np.diff(t_s))) if t_s.size > 1 else 60.0)
    ET.register_namespace("", NAMESPACE)
    q = f"{{{NAMESPACE}}}"
    root = ET.Element(q + "mvnx", version="4")
    ET.SubElement(root, q + "mvn", version="2022.0.0", build="made by marcha")
    subject = ET.SubElement(root, q + "subject", label="subject", frameRate=f"{rate:g}",
                            segmentCount="0", recDate="", originalFilename="")
    joints = ET.SubElement(subject, q + "joints")
    for label in labels:
        ET.SubElement(joints, q + "joint", label=label)
    frames = ET.SubElement(subject, q + "frames", segmentCount="0", sensorCount="0", jointCount=str(len(labels)))
    if calibration_frames:
        for kind in ("identity", "tpose"):
            f = ET.SubElement(frames, q + "frame", time="0", index="", tc="", type=kind)
            ET.SubElement(f, q + "orientation").text = "1 0 0 0"
    zeros = np.zeros((t_s.size, 3))
    table = np.stack([np.asarray(angles_deg.get(j, zeros), dtype=float) for j in labels], axis=1)
    for k, t in enumerate(t_s):
        f = ET.SubElement(frames, q + "frame", time=f"{round(t * 1e3)}", index=str(k), tc="",
                          type=DATA_FRAME_TYPE)
        ET.SubElement(f, q + "jointAngle").text = " ".join(f"{v:.6f}" for v in table[k].ravel())
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)
