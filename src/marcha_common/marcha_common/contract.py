"""The public contract of the marcha graph, as code (see the workspace README).

Segment names, frame ids, topic names, joint names and the joint angle definition
live here so every package, the simulator and the offline tools share one copy.
No rclpy or ``*_msgs`` import here.

Anatomical frames (REP-103 body axes): x anterior, y left, z up along the segment,
defined in the static calibration posture, in which every segment frame is parallel
to ``world`` (z up, x the subject's forward direction at calibration).

Joint angles (Grood & Suntay 1983, ISB): the rotation of the distal segment in the
proximal one, ``R = R_world_proximal⁻¹ · R_world_distal``, is decomposed as the
intrinsic Cardan sequence y-x'-z'': first about the proximal medio-lateral axis
(flexion/extension), then the floating antero-posterior axis (ab/adduction), last
the distal long axis (internal/external rotation)::

    R = Ry(a) · Rx(b) · Rz(c)

Clinical signs, all zero in the static calibration posture:

* ``hip_flexion = -a`` (knee forward), ``knee_flexion = +a`` (ankle backward),
  ``ankle_dorsiflexion = -a`` (toes up);
* adduction (distal segment towards the midline) and internal rotation are positive
  on both sides: ``adduction = s·b``, ``rotation = s·c`` with ``s = +1`` on the right
  and ``-1`` on the left.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

SEGMENTS = ("pelvis", "thigh_r", "shank_r", "foot_r", "thigh_l", "shank_l", "foot_l")
RIGHT_LEG_SEGMENTS = ("pelvis", "thigh_r", "shank_r", "foot_r")
WORLD_FRAME = "world"

# Joint: (proximal segment, distal segment) per side.
JOINTS = ("hip", "knee", "ankle")
_JOINT_SEGMENTS = {"hip": ("pelvis", "thigh"), "knee": ("thigh", "shank"), "ankle": ("shank", "foot")}
# Sign of the flexion angle relative to the Cardan 'a' angle about y.
_FLEXION_SIGN = {"hip": -1.0, "knee": 1.0, "ankle": -1.0}
_FLEXION_NAME = {"hip": "hip_flexion", "knee": "knee_flexion", "ankle": "ankle_dorsiflexion"}
SIDES = ("r", "l")

# Topics (relative; each segment's nodes run in namespace /<segment>).
TOPIC_IMU_RAW = "imu/data_raw"
TOPIC_IMU = "imu/data"
# std_msgs/Header per sample the board owed for a SYNC and did not send within the SYNC
# window (stamp = the stamp that sample would have had, frame_id the IMU frame): the
# joint-angle node stops waiting for it at once instead of at its deadline. Only the first
# of a run of misses. frame_id MISSED_NO_SYNC: the SYNC of that stamp did not come by its
# time, so no board sampled; nothing is owed (a late SYNC still brings the samples), but
# every joint's status is WARN until it comes.
TOPIC_IMU_MISSED = "imu/missed"
MISSED_NO_SYNC = "no_sync"
TOPIC_CALIBRATION = "calibration"
# sensor_msgs/JointState of the joint-angle node, header = the instant's sample time and
# the first present segment's frame_id; ``name`` in joint_names order per side (right
# first); ``position`` the angle (rad, joint_rotation_to_angles); ``velocity`` its rate
# (rad/s, joint_angle_rates from the segments' gyros); ``effort`` empty. NaN in position
# and velocity: not valid now (hold that joint).
TOPIC_JOINT_ANGLES = "joint_angles"
# The same names and header as TOPIC_JOINT_ANGLES, one message per instant; ``position``
# is the 1-sigma uncertainty (rad) of each angle (NaN where the angle is NaN), ``velocity``
# and ``effort`` empty.
TOPIC_JOINT_ANGLES_UNCERTAINTY = "joint_angles/uncertainty"
TOPIC_DIAGNOSTICS = "/diagnostics"
# The recorder's heartbeat for one segment's raw stream (std_msgs/String, JSON: bag,
# messages recorded), published while it records <seg>/imu/data_raw; its liveliness
# (RECORDING_HEARTBEAT_QOS) tells the bridge within a lease that the recorder is gone.
TOPIC_RECORDING = "imu/recording"
# Bags: rosbag2 metadata format version written by every tool (what Jazzy writes and its
# `ros2 bag info` reads), MCAP storage, CDR messages.
ROSBAG2_VERSION = 9


def check_side(side: str) -> None:
    """Raise ValueError unless ``side`` is ``'r'`` or ``'l'``.

    Parameters
    ----------
    side : {'r', 'l'}
        Body side (:data:`SIDES`).
    """
    if side not in SIDES:
        raise ValueError(f"side must be 'r' or 'l', got {side!r}")


def joint_names(side: str) -> tuple:
    """Published JointState names for one side, in publication order.

    Parameters
    ----------
    side : {'r', 'l'}
        Body side.

    Returns
    -------
    tuple of str
        Hip flexion, adduction, rotation, knee flexion, ankle dorsiflexion, each suffixed ``_<side>``.
    """
    check_side(side)
    return (f"hip_flexion_{side}", f"hip_adduction_{side}", f"hip_rotation_{side}",
            f"knee_flexion_{side}", f"ankle_dorsiflexion_{side}")


JOINT_NAMES = joint_names("r") + joint_names("l")
SAGITTAL_JOINT_NAMES = tuple(n for n in JOINT_NAMES if "flexion" in n)


def check_segment(segment: str) -> str:
    """Return ``segment`` if it is a contract segment name, else raise ValueError.

    Parameters
    ----------
    segment : str
        Candidate segment name.

    Returns
    -------
    str
        ``segment`` unchanged.

    Raises
    ------
    ValueError
        If ``segment`` is not one of :data:`SEGMENTS`.
    """
    if segment not in SEGMENTS:
        raise ValueError(f"unknown segment {segment!r}; expected one of {', '.join(SEGMENTS)}")
    return segment


def segment_from_namespace(namespace: str) -> str:
    """Return the segment a node serves, from its namespace (``/thigh_r`` → ``thigh_r``).

    Parameters
    ----------
    namespace : str
        Node namespace; the last path component is the segment.

    Returns
    -------
    str
        Segment name, or ``""`` for the root namespace (not checked against :data:`SEGMENTS`).
    """
    return namespace.strip("/").split("/")[-1] if namespace.strip("/") else ""


def imu_frame(segment: str) -> str:
    """Return the tf frame id of the sensor on ``segment`` (``thigh_r_imu``).

    Parameters
    ----------
    segment : str
        Segment name.

    Returns
    -------
    str
        ``<segment>_imu``.
    """
    return f"{segment}_imu"


def side_of(segment: str) -> str | None:
    """Return the body side of a segment.

    Parameters
    ----------
    segment : str
        As in :func:`imu_frame`.

    Returns
    -------
    {'r', 'l'} or None
        The side, or None for a segment without side (pelvis).
    """
    return segment[-1] if segment.endswith(("_r", "_l")) else None


def joint_segments(joint: str, side: str) -> tuple:
    """Return the (proximal, distal) segment names of a joint on one side.

    Parameters
    ----------
    joint : str
        ``'hip'``, ``'knee'`` or ``'ankle'``.
    side : str
        ``'r'`` or ``'l'``.

    Returns
    -------
    tuple of str
        ``(proximal, distal)``, e.g. ``('pelvis', 'thigh_r')`` for the right hip.
    """
    check_side(side)
    prox, dist = _JOINT_SEGMENTS[joint]
    prox = prox if prox == "pelvis" else f"{prox}_{side}"
    return prox, f"{dist}_{side}"


def _side_sign(side: str) -> float:
    check_side(side)
    return 1.0 if side == "r" else -1.0


def joint_rotation_to_angles(joint: str, side: str, proximal_from_distal: Rotation) -> np.ndarray:
    """Compute the clinical angles of a joint from the distal segment's rotation in the proximal one.

    Parameters
    ----------
    joint, side
        See :func:`joint_segments`.
    proximal_from_distal : Rotation, single or N
        Orientation of the distal anatomical frame in the proximal one.

    Returns
    -------
    ndarray, shape (3,) or (N, 3)
        Flexion (dorsiflexion at the ankle), adduction, internal rotation, rad, with the
        signs of the module docstring.
    """
    a, b, c = np.moveaxis(proximal_from_distal.as_euler("YXZ"), -1, 0)
    s = _side_sign(side)
    return np.stack([_FLEXION_SIGN[joint] * a, s * b, s * c], axis=-1)


def joint_angle_rates(joint: str, side: str, proximal_from_distal: Rotation, omega_rel) -> np.ndarray:
    """Compute the time derivatives of :func:`joint_rotation_to_angles`, same order and signs.

    From the y-x'-z'' kinematics ``omega = a'·y + b'·Ry(a)·x + c'·Ry(a)·Rx(b)·z``;
    singular (inf/NaN) at ``|b| = 90°``.

    Parameters
    ----------
    joint, side
        See :func:`joint_segments`.
    proximal_from_distal : Rotation, single or N
        Orientation ``R`` of the distal anatomical frame in the proximal one.
    omega_rel
        See :func:`joint_angle_rates_at` (``R·w_distal - w_proximal`` for body-frame gyro
        rates ``w``).

    Returns
    -------
    ndarray, shape (3,) or (N, 3)
        Rates of flexion, adduction and internal rotation, rad/s.
    """
    return joint_angle_rates_at(joint, side, joint_rotation_to_angles(joint, side, proximal_from_distal), omega_rel)


def joint_angle_rates_at(joint: str, side: str, angles, omega_rel) -> np.ndarray:
    """Compute :func:`joint_angle_rates` from the joint's clinical angles instead of its rotation.

    Parameters
    ----------
    joint, side
        See :func:`joint_segments`.
    angles : array_like, shape (3,) or (N, 3)
        Clinical angles from :func:`joint_rotation_to_angles`, rad.
    omega_rel : array_like, shape (3,) or (N, 3)
        Angular velocity of the distal segment relative to the proximal one, in the proximal
        frame, rad/s.

    Returns
    -------
    ndarray, shape (3,) or (N, 3)
        Rates of flexion, adduction and internal rotation, rad/s.
    """
    angles = np.asarray(angles, dtype=float)
    s = _side_sign(side)
    a, b = _FLEXION_SIGN[joint] * angles[..., 0], s * angles[..., 1]
    wx, wy, wz = np.moveaxis(np.asarray(omega_rel, dtype=float), -1, 0)
    ca, sa = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        dc = (wx * sa + wz * ca) / np.cos(b)
    db = wx * ca - wz * sa
    da = wy + dc * np.sin(b)
    return np.stack([_FLEXION_SIGN[joint] * da, s * db, s * dc], axis=-1)


def angles_to_joint_rotation(joint: str, side: str, angles: np.ndarray) -> Rotation:
    """Build the joint rotation from clinical angles (inverse of :func:`joint_rotation_to_angles`).

    Parameters
    ----------
    joint, side
        See :func:`joint_segments`.
    angles : ndarray, shape (3,) or (N, 3)
        Flexion, adduction, internal rotation, rad.

    Returns
    -------
    Rotation, single or N
        Orientation of the distal anatomical frame in the proximal one.
    """
    angles = np.asarray(angles, dtype=float)
    s = _side_sign(side)
    euler = np.stack([_FLEXION_SIGN[joint] * angles[..., 0], s * angles[..., 1], s * angles[..., 2]], axis=-1)
    return Rotation.from_euler("YXZ", euler)


def joint_angles_from_orientations(orientations: dict, sides=SIDES) -> dict:
    """Compute all contract joint angles from segment orientations in ``world``.

    Parameters
    ----------
    orientations : dict of str to Rotation
        Segment name → anatomical-frame orientation in ``world`` (single or N rotations).
    sides : sequence of str, optional
        Sides to compute, default both.

    Returns
    -------
    dict of str to ndarray
        Joint name (:data:`JOINT_NAMES`) → angle, rad, scalar or shape (N,), for every joint
        whose two segments are present.
    """
    out = {}
    for side in sides:
        for joint in JOINTS:
            prox, dist = joint_segments(joint, side)
            if prox not in orientations or dist not in orientations:
                continue
            ang = joint_rotation_to_angles(joint, side, orientations[prox].inv() * orientations[dist])
            out[f"{_FLEXION_NAME[joint]}_{side}"] = ang[..., 0]
            if joint == "hip":
                out[f"hip_adduction_{side}"] = ang[..., 1]
                out[f"hip_rotation_{side}"] = ang[..., 2]
    return out

# CAN board ids a Pyboard may have (its 4-bit id field; the firmware's marcha_codec holds the
# same bounds, checked equal by imu_driver's tests).
BOARD_ID_MIN = 1
BOARD_ID_MAX = 15
