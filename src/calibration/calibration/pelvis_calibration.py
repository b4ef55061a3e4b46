"""The pelvis's heading from the trunk bow: its level hip line, and the bow's pitch axis. Plain numpy/scipy."""
from __future__ import annotations

import numpy as np

from .calibration_types import (PHASE_TRUNK_BOW, PHASE_SQUAT, CalibrationError)
from .heading_geometry import (_integrate_gyro, _wrap, _weighted_heading)


def pitch_axis_heading(t, gyro, q_g_sensor) -> tuple:
    """Compute the heading of a segment's x axis in ``G`` from a one-sided forward pitch (bow, squat).

    The orientation is integrated from the start; the rotation vector of each pose relative
    to the start, in ``G``, points along the segment's +y (bending forward is a positive
    rotation about y) with a length equal to the bend. Their sum's horizontal direction is
    the y axis: a twist about the vertical goes to the z component (to first order; the
    rotations' product leaves about half the twist in the axis) instead of leaking into the
    heading in full through the body-frame angular velocity.

    Parameters
    ----------
    t : ndarray, shape (M,)
        Sample times, s, over a window that starts upright.
    gyro : ndarray, shape (M, 3)
        Bias-corrected angular velocity in the sensor frame, rad/s.
    q_g_sensor : Rotation
        Orientation of the sensor in its gravity-aligned frame ``G``.

    Returns
    -------
    heading : float
        Heading of the segment's x axis in ``G``, rad.
    metrics : dict
        Peak bend (deg), resultant of the horizontal rotation vectors (1 = one axis, one
        side) and axis elevation (deg).
    """
    r = q_g_sensor.apply(_integrate_gyro(t, gyro).as_rotvec())
    total = r.sum(axis=0)
    horiz = float(np.hypot(total[0], total[1]))
    metrics = {"pitch_range_deg": float(np.degrees(np.max(np.linalg.norm(r, axis=1)))),
               "pitch_axis_consistency": horiz / max(float(np.sum(np.hypot(r[:, 0], r[:, 1]))), 1e-12),
               "pitch_axis_elevation_deg": float(np.degrees(np.arctan2(abs(total[2]), horiz)))}
    return float(np.arctan2(total[1], total[0]) - np.pi / 2.0), metrics


def _level_line(up):
    """Body axis that stays horizontal while ``up`` (M, 3) (world up in body coordinates) sweeps.

    The normal of the plane through the origin that the unit up vectors span (smallest
    eigenvector of their second moment), made horizontal in the rest pose, and the rms
    angle (deg) of the up vectors out of that plane.
    """
    vals, vecs = np.linalg.eigh(up.T @ up)
    y = vecs[:, 0].copy()
    y[2] = 0.0
    n = float(np.linalg.norm(y))
    tilt_rms = float(np.degrees(np.arcsin(min(1.0, np.sqrt(max(vals[0], 0.0) / up.shape[0])))))
    return (y / n if n > 0 else np.array([0.0, 1.0, 0.0])), tilt_rms


def hip_line_heading(t, gyro, accel, q_g_sensor) -> tuple:
    """Compute the heading of the pelvis x axis in ``G`` from a trunk bow: the hip line stays level.

    Bending at the hips with straight knees and the feet down turns the pelvis about the
    line through the hip centres (its y axis) while that line stays level; a twist of the
    trunk turns the pelvis about the vertical, which leaves the line level too (pelvic angles
    in the rotation-obliquity-tilt order, Baker 2001). So the pelvis y is the body axis
    perpendicular to every up direction the sensor sees: the normal of the plane that world
    up, in body coordinates, sweeps. Unlike the rotation axis (:func:`pitch_axis_heading`,
    which keeps about half of a twist ψ as a heading error ψ/2 through the rotations'
    product), this needs no order of the rotations; only obliquity (the hip line tilting)
    moves it, by about obliquity / bow angle. Up is taken twice: from the integrated gyro
    (start pose from gravity) and from the accelerometer (whose accelerations in a bow lie in
    the sagittal plane, i.e. in that plane); the heading is their mean as unit vectors. The
    sign: bending forward is a positive rotation about +y, so up moves towards the pelvis's -x.

    Parameters
    ----------
    t : ndarray, shape (M,)
        Sample times, s, over a bow that starts upright in the static pose.
    gyro : ndarray, shape (M, 3)
        Bias-corrected angular velocity in the sensor frame, rad/s.
    accel : ndarray, shape (M, 3)
        Specific force in the sensor frame, m/s².
    q_g_sensor : Rotation
        Orientation of the sensor in ``G``, from the static pose.

    Returns
    -------
    heading : float
        Heading of the pelvis x axis in ``G``, rad.
    metrics : dict
        Per-source headings and plane-fit figures.
    """
    z = np.array([0.0, 0.0, 1.0])
    f0 = q_g_sensor.inv().apply(z)
    up_gyro = q_g_sensor.apply(_integrate_gyro(t, gyro).inv().apply(f0))
    up_accel = q_g_sensor.apply(accel / np.maximum(np.linalg.norm(accel, axis=1, keepdims=True), 1e-9))
    headings, metrics = [], {}
    for name, up in (("gyro", up_gyro), ("accel", up_accel)):
        y, tilt_rms = _level_line(up)
        x = np.cross(y, z)
        if float(np.mean(up_gyro @ x)) > 0.0:   # the gyro's up: free of accelerations
            x = -x
        headings.append(float(np.arctan2(x[1], x[0])))
        metrics[f"hip_line_tilt_rms_{name}_deg"] = tilt_rms
        metrics[f"hip_line_heading_{name}_deg"] = float(np.degrees(headings[-1]))
    metrics["hip_line_gyro_accel_disagreement_deg"] = float(np.degrees(abs(_wrap(headings[0] - headings[1]))))
    return _weighted_heading(headings, [1.0, 1.0]), metrics


def _pelvis_heading(t, gyro, accel, g_frames, bias, quality, phases, th):
    """Pelvis heading from the bow's level hip line (:func:`hip_line_heading`); the squat checks it.

    The squat also tilts the pelvis forward, but with bent knees the hip line is free to
    tilt (obliquity of a degree or two over a pelvis tilt of ~15°, against a fraction of
    a degree over ~40° in a straight-knee bow), so it only serves as a plausibility
    check (rotation axes of bow and squat within ``max_pelvis_axes_disagreement_deg``).
    The bow's checks (one-sided about one axis, hip line level, gyro and accelerometer
    agreeing) apply.
    """
    seg = "pelvis"
    b0, b1 = phases[PHASE_TRUNK_BOW]
    w_bow = gyro[seg][b0:b1] - bias[seg]
    h_axis, mb = pitch_axis_heading(t[b0:b1], w_bow, g_frames[seg])
    quality[seg].update({f"bow_{k}": v for k, v in mb.items()})
    if mb["pitch_axis_consistency"] < th.min_axis_consistency:
        raise CalibrationError(f"pelvis: bow not one-sided about one axis (consistency "
                               f"{mb['pitch_axis_consistency']:.2f} < {th.min_axis_consistency}); bow forward "
                               f"from upright and come back, without leaning back", redo=[PHASE_TRUNK_BOW])
    h_bow, ml = hip_line_heading(t[b0:b1], w_bow, accel[seg][b0:b1], g_frames[seg])
    quality[seg].update({f"bow_{k}": v for k, v in ml.items()})
    tilt = max(ml["hip_line_tilt_rms_gyro_deg"], ml["hip_line_tilt_rms_accel_deg"])
    if tilt > th.max_hip_line_tilt_rms_deg:
        raise CalibrationError(f"pelvis: bow not in one plane (up {tilt:.1f}° rms out of it in "
                               f"'{PHASE_TRUNK_BOW}', limit {th.max_hip_line_tilt_rms_deg}°): bow with both knees "
                               f"straight and both feet flat, without leaning or swaying sideways",
                               redo=[PHASE_TRUNK_BOW])
    if ml["hip_line_gyro_accel_disagreement_deg"] > th.max_pelvis_gyro_accel_disagreement_deg:
        raise CalibrationError(f"pelvis: forward direction in '{PHASE_TRUNK_BOW}' differs by "
                               f"{ml['hip_line_gyro_accel_disagreement_deg']:.1f}° between gyro and accelerometer "
                               f"(limit {th.max_pelvis_gyro_accel_disagreement_deg}°): sensor loose or faulty; "
                               f"check the strap and redo", redo=[PHASE_TRUNK_BOW])
    quality[seg]["heading_from"] = "trunk_bow (level hip line)"
    if PHASE_SQUAT not in phases:
        return h_bow
    q0, q1 = phases[PHASE_SQUAT]
    h_sq, ms = pitch_axis_heading(t[q0:q1], gyro[seg][q0:q1] - bias[seg], g_frames[seg])
    quality[seg].update({f"squat_{k}": v for k, v in ms.items()})
    if (ms["pitch_axis_consistency"] < th.min_axis_consistency or ms["pitch_range_deg"] < th.min_pelvis_squat_deg):
        return h_bow
    disagreement = float(np.degrees(abs(_wrap(h_sq - h_axis))))
    quality[seg]["bow_squat_disagreement_deg"] = disagreement
    if disagreement > th.max_pelvis_axes_disagreement_deg:
        raise CalibrationError(f"pelvis: forward direction from '{PHASE_TRUNK_BOW}' and '{PHASE_SQUAT}' differ by "
                               f"{disagreement:.1f}° (limit {th.max_pelvis_axes_disagreement_deg}°): bow and "
                               f"squat without twisting or leaning sideways", redo=[PHASE_TRUNK_BOW, PHASE_SQUAT])
    return h_bow
