"""Anatomical (sensor-to-segment) calibration for one session. Plain numpy/scipy.

Inputs are per-segment arrays in the **sensor frame**: ``gyro[seg]`` ``(N, 3)`` rad/s
and ``accel[seg]`` ``(N, 3)`` m/s² (specific force: a still sensor reads +g along
*up*), on one common time base ``t`` ``(N,)`` s (strictly increasing). The result
is, per segment, ``q_segment_sensor``: the sensor's orientation in the anatomical
segment frame (x anterior, y left, z up, :mod:`marcha_common.contract`).

Method (thesis section 4.1.4-4.1.5, slips corrected, extended; the package README's
"Method (anatomical)" gives each step in full):

1. ``static``: gravity alignment to a frame ``G`` of unknown heading (eq. 13).
2. Abduction (leg segments): the horizontal axis of the rate in ``G`` (eq. 15's weight,
   an axis mean of doubled angles), its sign from the accelerometer's lateral tilt.
3. Within a leg: each distal sensor's heading relative to the thigh (eqs. 14-15,
   :func:`relative_heading` on :func:`spatial_rates`, :func:`leg_relative_headings`).
4. ``squat``: the knee flexion axis (:func:`knee_axis_heading`), combined with the
   abduction axis by weighted least squares; shank and foot follow by 3.
5. Pelvis: the ``trunk_bow``'s level hip line (:func:`hip_line_heading`), checked by the
   rotation axes of bow and squat (:func:`pitch_axis_heading`).
6. ``q_segment_sensor = Rz(-h) · q_G_sensor`` with ``h`` the heading of the segment's
   x axis in ``G``.
"""
from __future__ import annotations

import numpy as np

from marcha_common.contract import side_of
from marcha_common.rotations import Rotation

from .calibration_types import (GRAVITY_M_S2, PHASE_STATIC, PHASE_STATIC_END, PHASE_TRUNK_BOW, PHASE_SQUAT,
                                abduction_phase, CalibrationError, CalibrationThresholds,
                                AnatomicalCalibration, required_phases, squat_sides, functional_phase_of,
                                _as_inputs)  # noqa: F401 (re-exported)
from .heading_geometry import (gravity_alignment, horizontal_axis, _axis_elevation_deg, relative_heading,
                               spatial_rates, _integrate_gyro, _wrap, _weighted_heading)  # noqa: F401 (re-exported)
from .phase_detection import (  # noqa: F401 (re-exported)
    _bad_samples, stillness, _runs, _activity, _classify_movement, _is_squat, scan_protocol, detect_phases,
    _check_window, _longest_still_run)
from .pelvis_calibration import (pitch_axis_heading, _level_line, hip_line_heading, _pelvis_heading)  # noqa: F401 (re-exported)


def _gravity_part(seg, gyro, accel, static, th):
    """Gravity alignment (eq. 13) and gyro bias of one segment over the static window (i0, i1)."""
    i0, i1 = static
    a_static, g_static = accel[i0:i1], gyro[i0:i1]
    bias = g_static.mean(axis=0)
    gyro_rms = float(np.sqrt(np.mean(np.sum((g_static - bias) ** 2, axis=1))))
    a_norm = np.linalg.norm(a_static, axis=1)
    quality = {"static_gyro_rms_rad_s": gyro_rms, "static_accel_norm_m_s2": float(a_norm.mean()),
               "gyro_bias_rad_s": [float(b) for b in bias]}
    if gyro_rms > th.still_gyro_std_rad_s or abs(a_norm.mean() - GRAVITY_M_S2) > th.still_accel_norm_tol_m_s2:
        raise CalibrationError(
            f"segment {seg} moved during 'static' (gyro {gyro_rms:.3f} rad/s rms, limit "
            f"{th.still_gyro_std_rad_s}; |a| {a_norm.mean():.2f} m/s², limit g±{th.still_accel_norm_tol_m_s2})",
            redo=[PHASE_STATIC])
    q_g_sensor, _ = gravity_alignment(a_static)
    return q_g_sensor, bias, quality


def _functional_heading(seg, phase_name, q_g_sensor, bias, gyro, accel, window, th):
    """Heading (rad) of the segment's x axis in G from one functional movement, and its metrics.

    ``trunk_bow`` and ``squat`` (pelvis) turn the segment about its y axis, forward;
    an abduction turns a leg segment about its x axis, outward. Eq. 14-15 axis (eq. 15
    weights, doubled angles), sign from anatomy (see the module docstring).
    """
    j0, j1 = window
    omega_g = q_g_sensor.apply(gyro[j0:j1] - bias)
    psi, consistency = horizontal_axis(omega_g)
    rate_xy = np.linalg.norm(omega_g[:, :2], axis=1)
    rate_p90 = float(np.percentile(rate_xy, 90))
    elevation = _axis_elevation_deg(omega_g)
    quality = {"functional_rate_p90_rad_s": rate_p90, "axis_consistency": consistency,
               "axis_elevation_deg": elevation}
    sagittal = phase_name in (PHASE_TRUNK_BOW, PHASE_SQUAT)
    what = {PHASE_TRUNK_BOW: "trunk bow", PHASE_SQUAT: "squat"}.get(phase_name, "hip abduction/adduction")
    if rate_p90 < th.min_functional_rate_rad_s:
        raise CalibrationError(f"segment {seg}: too little motion in '{phase_name}' ({rate_p90:.2f} rad/s, "
                               f"need {th.min_functional_rate_rad_s}); do the {what} faster or wider",
                               redo=[phase_name])
    if consistency < th.min_axis_consistency:
        raise CalibrationError(f"segment {seg}: rotation axis not consistent in '{phase_name}' "
                               f"({consistency:.2f} < {th.min_axis_consistency}); keep the movement in one plane",
                               redo=[phase_name])
    if elevation > th.max_axis_elevation_deg:
        raise CalibrationError(f"segment {seg}: rotation axis {elevation:.1f}° off horizontal in "
                               f"'{phase_name}' (limit {th.max_axis_elevation_deg}°); avoid twisting the leg/trunk",
                               redo=[phase_name])
    axis = np.array([np.cos(psi), np.sin(psi), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    a_g = q_g_sensor.apply(accel[j0:j1])
    if sagittal:
        # Candidate y = axis; bending forward tilts the pelvis so that gravity's
        # reaction ("up") has a negative component along the pelvis x.
        y_c = axis
        x_c = np.cross(y_c, up)
        tilt = -float(np.mean(a_g @ x_c)) / GRAVITY_M_S2  # > 0 if the candidate is right
    else:
        # Candidate x = axis; right abduction (negative about +x) puts "up" towards -y.
        x_c = axis
        y_c = np.cross(up, x_c)
        sgn = -1.0 if side_of(seg) == "r" else 1.0
        tilt = sgn * float(np.mean(a_g @ y_c)) / GRAVITY_M_S2
    tilt_deg = float(np.degrees(np.arcsin(np.clip(abs(tilt), 0.0, 1.0))))
    quality["mean_tilt_deg"] = tilt_deg
    if tilt_deg < th.min_tilt_deg:
        raise CalibrationError(f"segment {seg}: movement in '{phase_name}' too symmetric or small to tell "
                               f"its direction (mean tilt {tilt_deg:.1f}° < {th.min_tilt_deg}°); start from "
                               f"the neutral posture and move outward/forward", redo=[phase_name])
    if tilt < 0:
        x_c = -x_c
    # Range of the movement (for leg agreement): tilt of the segment's up vector.
    u = a_g / np.maximum(np.linalg.norm(a_g, axis=1, keepdims=True), 1e-9)
    quality["functional_range_deg"] = float(np.degrees(np.arccos(np.clip(np.percentile(u[:, 2], 5), -1, 1))))
    quality["functional_rate_rms_rad_s"] = float(np.sqrt(np.mean(rate_xy ** 2)))
    return float(np.arctan2(x_c[1], x_c[0])), quality


def knee_axis_heading(t, gyro_thigh, gyro_shank, q_g_thigh, q_g_shank, delta_ts) -> tuple:
    """Compute the heading of the thigh's x axis in its ``G`` frame from the knee flexion axis in a squat.

    The two sensors' orientations are integrated over the window from the standing start,
    whose relative orientation is the static one (gravity for inclination, ``delta_ts`` for
    heading). The knee axis is the normal of the plane of the two long axes,
    ``z_thigh × z_shank`` in the thigh frame: unlike the angular velocity it ignores the
    tibia's rotation about its own axis (coupled to flexion) and any hip motion; positive
    towards the left (knee flexion is a positive rotation about the thigh's +y).

    Parameters
    ----------
    t : ndarray, shape (M,)
        Sample times over the squat window, s; the window starts standing (knee straight).
    gyro_thigh, gyro_shank : ndarray, shape (M, 3)
        Bias-corrected angular velocity in each sensor frame, rad/s.
    q_g_thigh, q_g_shank : Rotation
        Each sensor's orientation in its gravity-aligned frame ``G``.
    delta_ts : float
        Shank heading minus thigh heading, rad (:func:`relative_heading` over the abduction).

    Returns
    -------
    heading : float
        Heading of the thigh's x axis in its ``G``, rad.
    metrics : dict
        Fit figures, e.g. ``knee_axis_elevation_deg``.
    """
    up = np.array([0.0, 0.0, 1.0])
    m0 = q_g_thigh.inv() * Rotation.from_euler("z", -delta_ts) * q_g_shank
    r_t, r_s = _integrate_gyro(t, gyro_thigh), _integrate_gyro(t, gyro_shank)
    u_t = q_g_thigh.inv().apply(up)
    u_s_in_t = (r_t.inv() * m0 * r_s).apply(q_g_shank.inv().apply(up))
    n = np.cross(u_t, u_s_in_t)
    total = n.sum(axis=0)
    size = float(np.linalg.norm(total))
    knee_deg = np.degrees(np.arccos(np.clip(u_s_in_t @ u_t, -1.0, 1.0)))
    metrics = {"squat_knee_flexion_deg": float(np.max(knee_deg)),
               "knee_axis_consistency": size / max(float(np.sum(np.linalg.norm(n, axis=1))), 1e-12)}
    if size <= 0.0:
        metrics["knee_axis_elevation_deg"] = 90.0
        return 0.0, metrics
    j_g = q_g_thigh.apply(total / size)
    metrics["knee_axis_elevation_deg"] = float(np.degrees(np.arcsin(min(1.0, abs(j_g[2])))))
    return float(np.arctan2(j_g[1], j_g[0]) - np.pi / 2.0), metrics


def _static_end_check(seg, q_segment_sensor, accel, static_end, quality, th):
    if static_end is None:
        return
    k0, k1 = static_end
    f_end = accel[k0:k1].mean(axis=0)
    z_end = q_segment_sensor.apply(f_end / np.linalg.norm(f_end))
    tilt_end = float(np.degrees(np.arccos(np.clip(z_end[2], -1.0, 1.0))))
    quality["static_end_tilt_deg"] = tilt_end
    if tilt_end > th.max_static_end_tilt_deg:
        raise CalibrationError(f"segment {seg}: at 'static_end' the segment is {tilt_end:.1f}° from the "
                               f"calibration posture (limit {th.max_static_end_tilt_deg}°): sensor slipped "
                               f"or posture changed; check the strap", redo=required_phases([seg]))


def leg_relative_headings(t, gyro, g_frames, proximal, phase_name, quality=None,
                          thresholds: CalibrationThresholds = CalibrationThresholds()) -> dict:
    """Compute the heading of each distal segment relative to ``proximal`` from a movement they make together.

    Eqs. 14-15 (:func:`relative_heading`) on the rates in the frame each sensor had at the
    start (:func:`spatial_rates`), so that a knee bent or an ankle turned since the static
    posture does not tilt one segment's rates against the other's.

    Parameters
    ----------
    t : ndarray, shape (M,)
        Sample times over the movement, s (the abduction: knee straight, the leg turning as
        one piece, starting and ending in the static pose).
    gyro : dict of str to ndarray, shape (M, 3)
        Segment → bias-corrected angular velocity in the sensor frame, rad/s.
    g_frames : dict of str to Rotation
        Segment → ``q_G_sensor``.
    proximal : str
        The reference segment.
    phase_name : str
        Name of the movement, for the error message.
    quality : dict, optional
        If given, segment → metrics is written into it.
    thresholds : CalibrationThresholds, optional

    Returns
    -------
    dict of str to float
        Distal segment → ``delta``, rad, with ``h_distal = h_proximal + delta``.

    Raises
    ------
    CalibrationError
        Naming ``phase_name`` if the segments did not turn together.
    """
    th = thresholds
    rates = {s: g_frames[s].apply(spatial_rates(t, gyro[s])[0]) for s in gyro}
    out = {}
    for s in gyro:
        if s == proximal:
            continue
        d, consistency = relative_heading(rates[proximal], rates[s])
        if quality is not None:
            quality.setdefault(s, {}).update({"relative_heading_to_thigh_deg": float(np.degrees(d)),
                                              "relative_heading_consistency": consistency})
        if consistency < th.min_relative_consistency:
            raise CalibrationError(f"{s} and {proximal} did not turn together in '{phase_name}' (consistency "
                                   f"{consistency:.2f} < {th.min_relative_consistency}): keep the knee straight "
                                   f"and the ankle relaxed", redo=[phase_name])
        out[s] = d
    return out


def _leg_headings(side, segs, t, gyro, g_frames, bias, headings, quality, phases, th):
    """Headings of one leg's segments from the abduction (shape) anchored by the squat's knee axis.

    The abduction turns the straight leg as one piece, so eqs. 14-15 between the thigh
    and each distal sensor give their relative headings; whatever the subject mixes into
    the abduction (hip flexion, rotation) is common to all three and cancels there. The
    leg's absolute heading is the weighted least-squares combination (gravity already
    fixed) of the knee flexion axis from the squat (thigh +y, weight 1/σ_knee²) and the
    thigh's abduction axis (thigh +x, eq. 15 mean, weight 1/σ_abduction²).
    """
    thigh, shank = f"thigh_{side}", f"shank_{side}"
    abd = abduction_phase(side)
    a0, a1 = phases[abd]
    delta = {thigh: 0.0}
    delta.update(leg_relative_headings(t[a0:a1], {s: gyro[s][a0:a1] - bias[s] for s in segs}, g_frames, thigh,
                                       abd, quality, th))
    q0, q1 = phases[PHASE_SQUAT]
    h_knee, km = knee_axis_heading(t[q0:q1], gyro[thigh][q0:q1] - bias[thigh], gyro[shank][q0:q1] - bias[shank],
                                   g_frames[thigh], g_frames[shank], delta[shank])
    disagreement = float(np.degrees(abs(_wrap(h_knee - headings[thigh]))))
    km["knee_abduction_disagreement_deg"] = disagreement
    quality[thigh].update(km)
    if km["squat_knee_flexion_deg"] < th.min_squat_knee_deg:
        raise CalibrationError(f"{thigh}/{shank}: knees bent only {km['squat_knee_flexion_deg']:.0f}° in "
                               f"'{PHASE_SQUAT}' (need {th.min_squat_knee_deg:.0f}°): squat deeper, heels down",
                               redo=[PHASE_SQUAT])
    if km["knee_axis_consistency"] < th.min_knee_axis_consistency:
        raise CalibrationError(f"{thigh}/{shank}: knee axis not consistent in '{PHASE_SQUAT}' "
                               f"({km['knee_axis_consistency']:.2f} < {th.min_knee_axis_consistency}); squat "
                               f"smoothly, knees over the toes", redo=[PHASE_SQUAT])
    if km["knee_axis_elevation_deg"] > th.max_knee_axis_elevation_deg:
        raise CalibrationError(f"{thigh}/{shank}: knee axis {km['knee_axis_elevation_deg']:.1f}° off horizontal "
                               f"in '{PHASE_SQUAT}' (limit {th.max_knee_axis_elevation_deg}°): sensor loose, or "
                               f"the knee was not straight at the start", redo=[PHASE_SQUAT])
    if disagreement > th.max_knee_abduction_disagreement_deg:
        raise CalibrationError(f"{thigh}: forward direction from '{PHASE_SQUAT}' and '{abd}' differ by "
                               f"{disagreement:.1f}° (limit {th.max_knee_abduction_disagreement_deg}°): abduct "
                               f"sideways with the toes forward, squat with the knees over the toes",
                               redo=[abd, PHASE_SQUAT])
    h_thigh = _weighted_heading([h_knee, headings[thigh]],
                                [th.knee_axis_sd_deg ** -2, th.abduction_axis_sd_deg ** -2])
    quality[thigh]["heading_from"] = "squat knee axis + abduction (WLS)"
    return {s: _wrap(h_thigh + delta[s]) for s in segs}


def calibrate(t, gyro, accel, segments, phases=None,
              thresholds: CalibrationThresholds = CalibrationThresholds()) -> AnatomicalCalibration:
    """Compute the sensor-to-segment rotation of every segment from one calibration protocol.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s, strictly increasing.
    gyro : dict of str to ndarray, shape (N, 3)
        Segment → angular velocity in the sensor frame, rad/s.
    accel : dict of str to ndarray, shape (N, 3)
        Segment → specific force in the sensor frame, m/s².
    segments : sequence of str
        Segments to calibrate.
    phases : dict of str to (int, int), optional
        Phase name → ``(start_idx, end_idx_exclusive)``; None to detect them.
    thresholds : CalibrationThresholds, optional

    Returns
    -------
    AnatomicalCalibration
        ``q_segment_sensor`` per segment, gyro biases, phases and quality metrics.

    Raises
    ------
    CalibrationError
        With the reason and the phases to redo.
    """
    th = thresholds
    t, gyro, accel, segments = _as_inputs(t, gyro, accel, segments)
    if phases is None:
        phases = detect_phases(t, gyro, accel, segments, th)
    phases = {k: (int(v[0]), int(v[1])) for k, v in phases.items()}
    for name in required_phases(segments):
        if name == PHASE_STATIC_END:
            continue
        if name not in phases:
            raise CalibrationError(f"phase '{name}' missing", redo=[name])
    for name, (i0, i1) in phases.items():
        if not 0 <= i0 < i1 <= t.size:
            raise CalibrationError(f"phase '{name}' window [{i0}, {i1}) outside the data (N={t.size})",
                                   redo=[name])
    dt = float(np.median(np.diff(t)))
    # Static window: the longest stretch where every sensor is still.
    s0, s1 = phases[PHASE_STATIC]
    still = np.ones(t.size, dtype=bool)
    bad = {}
    for seg in segments:
        bad[seg] = _bad_samples(gyro[seg], accel[seg], th)
        _check_window(seg, PHASE_STATIC, bad[seg], s0, s1)
        still &= stillness(t, gyro[seg], accel[seg], th)
    s0, s1 = _longest_still_run(still, s0, s1)
    if (s1 - s0) * dt < th.min_static_s:
        moving = [seg for seg in segments
                  if np.mean(stillness(t, gyro[seg], accel[seg], th)[phases[PHASE_STATIC][0]:
                                                                    phases[PHASE_STATIC][1]]) < 0.9]
        raise CalibrationError(f"'static' still for only {(s1 - s0) * dt:.1f} s (need {th.min_static_s} s)"
                               + (f"; moving: {', '.join(moving)}" if moving else ""), redo=[PHASE_STATIC])
    static_end = phases.get(PHASE_STATIC_END)
    result = AnatomicalCalibration(segment_from_sensor={}, reference_time=0.0)
    g_frames, headings = {}, {}
    legs_with_squat = squat_sides(segments) if PHASE_SQUAT in phases else []
    for seg in segments:
        used = [functional_phase_of(seg)]
        if PHASE_SQUAT in phases and (side_of(seg) in legs_with_squat or seg == "pelvis"):
            used.append(PHASE_SQUAT)
        for name in used:
            _check_window(seg, name, bad[seg], *phases[name])
        if static_end is not None:
            _check_window(seg, PHASE_STATIC_END, bad[seg], *static_end)
        g_frames[seg], result.gyro_bias[seg], result.quality[seg] = _gravity_part(
            seg, gyro[seg], accel[seg], (s0, s1), th)
        headings[seg], q = _functional_heading(seg, used[0], g_frames[seg], result.gyro_bias[seg],
                                               gyro[seg], accel[seg], phases[used[0]], th)
        result.quality[seg].update(q)
    _check_leg_agreement(result.quality, segments, th)
    for side in legs_with_squat:
        segs = [s for s in segments if side_of(s) == side]
        headings.update(_leg_headings(side, segs, t, gyro, g_frames, result.gyro_bias, headings,
                                      result.quality, phases, th))
    if "pelvis" in segments:
        headings["pelvis"] = _pelvis_heading(t, gyro, accel, g_frames, result.gyro_bias, result.quality, phases, th)
    for seg in segments:
        rot = _message_stable(Rotation.from_euler("z", -headings[seg]) * g_frames[seg])
        _static_end_check(seg, rot, accel[seg], static_end, result.quality[seg], th)
        result.segment_from_sensor[seg] = rot
    ref = (s0 + s1 - 1) // 2
    result.reference_index = int(ref)
    result.reference_time = float(t[ref])
    result.phases = {k: (float(t[i0]), float(t[i1 - 1])) for k, (i0, i1) in phases.items()}
    result.phases[PHASE_STATIC] = (float(t[s0]), float(t[s1 - 1]))
    return result


def _message_stable(rot):
    """``rot`` with a quaternion that survives ``Rotation.from_quat(rot.as_quat())`` bit for bit.

    The result goes out as a message (four doubles) and comes back through ``from_quat``,
    which renormalises: a result used directly and the same result read back from a bag
    must be the same rotation, to the last bit (reprocessing reproduces the live run).
    """
    for _ in range(4):
        q = rot.as_quat()
        back = Rotation.from_quat(q)
        if np.array_equal(back.as_quat(), q):
            return back
        rot = back
    return rot


def _check_leg_agreement(quality, segments, th):
    """Knee straight in abduction (segments of one leg rotate together); both legs moved alike."""
    lo, hi = th.leg_rate_ratio
    ranges = {}
    for side in ("r", "l"):
        thigh = f"thigh_{side}"
        if thigh not in quality:
            continue
        ranges[side] = quality[thigh]["functional_range_deg"]
        ref = quality[thigh]["functional_rate_rms_rad_s"]
        for distal in (f"shank_{side}", f"foot_{side}"):
            if distal in quality:
                ratio = quality[distal]["functional_rate_rms_rad_s"] / ref
                quality[distal]["rate_ratio_to_thigh"] = ratio
                if not lo <= ratio <= hi:
                    raise CalibrationError(
                        f"{distal} rotated {ratio:.2f}x as fast as {thigh} in '{abduction_phase(side)}' "
                        f"(allowed {lo}-{hi}): keep the knee straight and the ankle relaxed",
                        redo=[abduction_phase(side)])
    if len(ranges) == 2 and ranges["l"] > 0:
        lo, hi = th.leg_range_ratio
        ratio = ranges["r"] / ranges["l"]
        if not lo <= ratio <= hi:
            raise CalibrationError(f"right and left abduction ranges disagree ({ranges['r']:.0f}° vs "
                                   f"{ranges['l']:.0f}°, ratio {ratio:.2f} outside {lo}-{hi})",
                                   redo=[abduction_phase("r"), abduction_phase("l")])
