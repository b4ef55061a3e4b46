"""Anatomical (sensor-to-segment) calibration for one session. Plain numpy/scipy.

Inputs are per-segment arrays in the **sensor frame**: ``gyro[seg]`` ``(N, 3)`` rad/s
and ``accel[seg]`` ``(N, 3)`` m/s² (specific force: a still sensor reads +g along
*up*), on one common time base ``t`` ``(N,)`` s (strictly increasing). The result
is, per segment, ``q_segment_sensor``: the sensor's orientation in the anatomical
segment frame (x anterior, y left, z up, :mod:`imu_driver.contract`).

Method (thesis section 4.1.4-4.1.5, slips corrected, see the package README):

1. ``static``: the mean accelerometer direction ``f`` (mean of unit vectors over
   the still window) must map to segment +z. The minimal rotation taking ``f`` to
   z (eq. 13, axis ``f × z``, angle ``acos(f·z)``) gives a gravity-aligned frame
   ``G`` of the sensor whose heading is still unknown.
2. Functional movement: the angular velocity (minus the static gyro bias) in
   ``G``, projected on the horizontal plane, points along the movement's axis:
   the segment's x (antero-posterior) in hip abduction/adduction for the leg
   segments, its y (medio-lateral) in ``trunk_bow`` for the pelvis. Its direction
   is the average of unit vectors weighted with eq. 15's weight ``‖ω_xy‖``; the
   back-and-forth movement flips ``ω``, so angles are doubled before averaging
   (an axis, not a vector) and halved after: never a weighted mean of signed
   angles.
3. The sign of that axis is ambiguous (``±x`` give the same gyro/accelerometer
   story). Anatomy fixes it: abduction of the right leg moves the foot to the
   right, a rotation about +x by a *negative* angle, so the segment's up vector
   seen from the segment tilts towards -y: the accelerometer's mean lateral
   component during the movement is negative along the segment's y. Left leg:
   positive. ``trunk_bow`` bends forward, a positive rotation about +y, so the
   accelerometer's mean component along the pelvis x is negative. The sign of
   the axis is chosen so that this holds.
4. ``q_segment_sensor = Rz(-h) · q_G_sensor`` with ``h`` the heading of the
   segment's x axis in ``G``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import uniform_filter1d

from imu_driver.contract import check_segment, side_of
from imu_driver.rotations import Rotation, align_vectors

GRAVITY_M_S2 = 9.80665

PHASE_STATIC = "static"
PHASE_STATIC_END = "static_end"
PHASE_TRUNK_BOW = "trunk_bow"


def abduction_phase(side: str) -> str:
    return f"abduction_{side}"


class CalibrationError(Exception):
    """A calibration refused: ``reason`` says what is wrong, ``redo`` which phases to repeat."""

    def __init__(self, reason: str, redo=()):
        self.reason = reason
        self.redo = tuple(redo)
        super().__init__(f"{reason}" + (f" (redo: {', '.join(self.redo)})" if self.redo else ""))


@dataclass(frozen=True)
class CalibrationThresholds:
    """Quality thresholds (stated in the README). Units in the names."""

    window_s: float = 0.5                 # moving window for stillness statistics
    still_gyro_std_rad_s: float = 0.06    # per-axis-summed moving std of the gyro
    still_gyro_norm_rad_s: float = 0.35   # moving mean of |gyro| (tolerates an uncalibrated bias)
    still_accel_std_m_s2: float = 0.25    # moving std of |accel|
    still_accel_norm_tol_m_s2: float = 0.8  # | |accel| - g |
    min_static_s: float = 3.0             # static posture, protocol asks for 5 s
    min_static_end_s: float = 1.5         # protocol asks for 2 s
    min_movement_s: float = 1.0           # shorter motion is a fidget, ignored by detection
    merge_gap_s: float = 0.8              # pauses shorter than this inside one movement are merged
    min_functional_rate_rad_s: float = 0.3  # 90th percentile of the horizontal angular rate
    min_axis_consistency: float = 0.75    # resultant length of doubled axis angles (1 = one axis)
    max_axis_elevation_deg: float = 25.0  # the functional axis must be horizontal
    min_tilt_deg: float = 2.0             # mean one-sided tilt that resolves the axis sign
    max_static_end_tilt_deg: float = 8.0  # segment z vs gravity at static_end (sensor slipped?)
    leg_rate_ratio: tuple = (0.6, 1.6)    # shank/thigh and foot/thigh rate in abduction (knee straight)
    leg_range_ratio: tuple = (0.4, 2.5)   # right/left abduction range
    # Phase detection (which movement a block is): see _classify_movement.
    min_block_rate_rad_s: float = 0.15    # mean rate of the moving group
    max_pelvis_share_in_abduction: float = 0.25
    classify_leg_ratio: tuple = (0.4, 1.6)  # shank/thigh and foot/thigh rate in an abduction block
    max_movement_s: float = 20.0          # a longer movement is not a protocol phase (e.g. walking)
    accel_saturation_m_s2: float = 0.98 * 8 * GRAVITY_M_S2
    gyro_saturation_rad_s: float = 0.98 * np.radians(1000.0)


@dataclass
class AnatomicalCalibration:
    """Result of :func:`calibrate`.

    ``segment_from_sensor``: seg → Rotation ``q_segment_sensor``; ``reference_time``:
    mid time of the static window (s, the input time base) and ``reference_index``
    its sample index; ``gyro_bias``: seg → (3,) rad/s over the static window;
    ``phases``: name → (start_s, end_s); ``quality``: seg → metrics.
    """

    segment_from_sensor: dict
    reference_time: float
    reference_index: int = -1
    gyro_bias: dict = field(default_factory=dict)
    phases: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)


def required_phases(segments) -> list:
    """Protocol phases needed for ``segments``, in protocol order."""
    segs = [check_segment(s) for s in segments]
    out = [PHASE_STATIC]
    for side in ("r", "l"):
        if any(side_of(s) == side for s in segs):
            out.append(abduction_phase(side))
    if "pelvis" in segs:
        out.append(PHASE_TRUNK_BOW)
    out.append(PHASE_STATIC_END)
    return out


def functional_phase_of(segment: str) -> str:
    side = side_of(segment)
    return PHASE_TRUNK_BOW if side is None else abduction_phase(side)


# --- input checks ---------------------------------------------------------------------------

def _as_inputs(t, gyro, accel, segments):
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise CalibrationError(f"time base must be (N,) with N >= 2, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise CalibrationError("time base must be finite and strictly increasing")
    segments = tuple(segments)
    if not segments:
        raise CalibrationError("no segments given")
    g, a = {}, {}
    for seg in segments:
        try:
            check_segment(seg)
        except ValueError as exc:
            raise CalibrationError(str(exc)) from None
        for name, src, dst in (("gyro", gyro, g), ("accel", accel, a)):
            if seg not in src:
                raise CalibrationError(f"segment {seg}: no {name} data (sensor missing)",
                                       redo=required_phases(segments))
            arr = np.asarray(src[seg], dtype=float)
            if arr.shape != (t.size, 3):
                raise CalibrationError(f"segment {seg}: {name} shape {arr.shape}, expected ({t.size}, 3)")
            dst[seg] = arr
    return t, g, a, segments


def _bad_samples(gyro, accel, th: CalibrationThresholds):
    """Boolean (N,) mask: NaN/inf or saturated in either sensor."""
    bad = ~np.all(np.isfinite(gyro), axis=1) | ~np.all(np.isfinite(accel), axis=1)
    with np.errstate(invalid="ignore"):
        bad |= np.any(np.abs(accel) >= th.accel_saturation_m_s2, axis=1)
        bad |= np.any(np.abs(gyro) >= th.gyro_saturation_rad_s, axis=1)
    return bad


# --- stillness and phase detection -------------------------------------------------------------

def stillness(t, gyro, accel, th: CalibrationThresholds = CalibrationThresholds()) -> np.ndarray:
    """Boolean (N,) mask: this one sensor is still around each sample (window ``th.window_s``)."""
    dt = float(np.median(np.diff(t)))
    w = max(3, int(round(th.window_s / dt)))
    bad = _bad_samples(gyro, accel, th)
    g = np.where(bad[:, None], 0.0, gyro)
    a = np.where(bad[:, None], 0.0, accel)
    g_mean = uniform_filter1d(g, w, axis=0, mode="nearest")
    g_var = uniform_filter1d(g * g, w, axis=0, mode="nearest") - g_mean ** 2
    g_std = np.sqrt(np.maximum(g_var, 0.0).sum(axis=1))
    g_norm = uniform_filter1d(np.linalg.norm(g, axis=1), w, mode="nearest")
    an = np.linalg.norm(a, axis=1)
    an_mean = uniform_filter1d(an, w, mode="nearest")
    an_std = np.sqrt(np.maximum(uniform_filter1d(an * an, w, mode="nearest") - an_mean ** 2, 0.0))
    bad_near = uniform_filter1d(bad.astype(float), w, mode="nearest") > 0
    return ((g_std < th.still_gyro_std_rad_s) & (g_norm < th.still_gyro_norm_rad_s)
            & (an_std < th.still_accel_std_m_s2)
            & (np.abs(an_mean - GRAVITY_M_S2) < th.still_accel_norm_tol_m_s2) & ~bad_near)


def _runs(mask):
    """[(start, end_exclusive, value)] of equal consecutive values."""
    if mask.size == 0:
        return []
    edges = np.flatnonzero(np.diff(mask.astype(np.int8))) + 1
    starts = np.concatenate([[0], edges])
    ends = np.concatenate([edges, [mask.size]])
    return [(int(s), int(e), bool(mask[s])) for s, e in zip(starts, ends)]


def _activity(t, gyro, bias, i0, i1):
    """Mean bias-corrected angular rate (rad/s) of one sensor over [i0, i1)."""
    w = gyro[i0:i1] - bias
    n = np.linalg.norm(w, axis=1)
    n = n[np.isfinite(n)]
    return float(np.mean(n)) if n.size else 0.0


def _classify_movement(activities: dict, th: "CalibrationThresholds") -> str | None:
    """Which protocol movement a block is, from mean angular rates (rad/s) per segment.

    Abduction: one leg moves, the pelvis (nearly) not, the other leg much less, and the
    leg moves as one piece (walking fails this: the shank and foot turn 1.5-2x faster
    than the thigh, and the pelvis moves at a third of the thigh's rate). Trunk bow:
    the pelvis moves more than either leg (the thighs stay near vertical).
    """
    pelvis = activities.get("pelvis")
    legs = {side: max([v for s, v in activities.items() if side_of(s) == side], default=None)
            for side in ("r", "l")}
    r, l = legs["r"], legs["l"]
    if pelvis is not None and pelvis > th.min_block_rate_rad_s and pelvis > max(r or 0.0, l or 0.0):
        return PHASE_TRUNK_BOW
    lo, hi = th.classify_leg_ratio
    for side, own, other in (("r", r, l), ("l", l, r)):
        if own is None or own < th.min_block_rate_rad_s:
            continue
        if other is not None and own < 2.0 * other:
            continue
        if pelvis is not None and pelvis > th.max_pelvis_share_in_abduction * own:
            continue
        thigh = activities.get(f"thigh_{side}")
        distal = [activities[s] for s in (f"shank_{side}", f"foot_{side}") if s in activities]
        if thigh and distal and not all(lo <= d / thigh <= hi for d in distal):
            continue
        return abduction_phase(side)
    return None


def scan_protocol(t, gyro, accel, segments, thresholds: CalibrationThresholds = CalibrationThresholds()):
    """Find the protocol phases present so far (streaming-friendly, stateless).

    Returns ``(phases, next_phase)``: ``phases`` name → (start_idx, end_idx_exclusive)
    for the phases found, and the name of the next phase the protocol waits for
    (None when complete). Functional phases may come in any order (a repeated one
    replaces the earlier); ``static`` must precede them and ``static_end`` follow
    them all. A movement that is none of them (or longer than ``max_movement_s``)
    restarts the search from a new static posture. A movement block still going on
    at the end of the data is not classified yet.
    """
    th = thresholds
    t, gyro, accel, segments = _as_inputs(t, gyro, accel, segments)
    needed = required_phases(segments)
    dt = float(np.median(np.diff(t)))
    still = np.ones(t.size, dtype=bool)
    for seg in segments:
        still &= stillness(t, gyro[seg], accel[seg], th)
    runs = _runs(still)
    # Merge pauses shorter than merge_gap_s into the surrounding movement.
    merged = []
    for s, e, v in runs:
        if v and (e - s) * dt < th.merge_gap_s and merged and e < t.size:
            v = False
        if merged and merged[-1][2] == v:
            merged[-1] = (merged[-1][0], e, v)
        else:
            merged.append((s, e, v))
    phases = {}
    bias = None
    functional_needed = [p for p in needed if p not in (PHASE_STATIC, PHASE_STATIC_END)]
    for k, (s, e, v) in enumerate(merged):
        is_last = k == len(merged) - 1
        dur = (e - s) * dt
        if PHASE_STATIC not in phases:
            if v and dur >= th.min_static_s:
                phases[PHASE_STATIC] = (s, e)
                bias = {seg: np.nanmean(gyro[seg][s:e], axis=0) for seg in segments}
            continue
        complete = all(p in phases for p in functional_needed)
        if v:
            if complete and dur >= th.min_static_end_s:
                phases[PHASE_STATIC_END] = (s, e)
                break
            continue
        if is_last or dur < th.min_movement_s:
            continue          # still going on, or a fidget
        kind = None
        if dur <= th.max_movement_s:
            act = {seg: _activity(t, gyro[seg], bias[seg], s, e) for seg in segments}
            kind = _classify_movement(act, th)
        if kind in functional_needed:
            phases[kind] = (s, e)      # a repeated movement replaces the earlier one
        elif kind is None:
            # Something else (walking, adjusting a strap): the protocol starts again from
            # a new static posture, so phases never straddle unrelated activity.
            phases, bias = {}, None
    next_phase = next((p for p in needed if p not in phases), None)
    return phases, next_phase


def detect_phases(t, gyro, accel, segments, thresholds: CalibrationThresholds = CalibrationThresholds()) -> dict:
    """Phase name → (start_idx, end_idx_exclusive) of the complete protocol, detected from the data.

    Raises :class:`CalibrationError` naming the first phase not found.
    """
    phases, next_phase = scan_protocol(t, gyro, accel, segments, thresholds)
    if next_phase is not None:
        found = ", ".join(phases) or "none"
        raise CalibrationError(f"protocol incomplete: phase '{next_phase}' not detected (found: {found})",
                               redo=[p for p in required_phases(segments) if p not in phases])
    return phases


# --- the calibration --------------------------------------------------------------------------

def _check_window(seg, name, bad, i0, i1):
    n_bad = int(np.count_nonzero(bad[i0:i1]))
    if n_bad:
        raise CalibrationError(f"segment {seg}: {n_bad} NaN or saturated samples in phase '{name}'",
                               redo=[name])


def _longest_still_run(still, i0, i1):
    best = (i0, i0)
    for s, e, v in _runs(still[i0:i1]):
        if v and e - s > best[1] - best[0]:
            best = (i0 + s, i0 + e)
    return best


def gravity_alignment(accel_window: np.ndarray) -> tuple:
    """``(q_G_sensor, f)``: minimal rotation (eq. 13) taking the mean accelerometer direction to z.

    ``accel_window`` ``(M, 3)`` m/s² of a still sensor; ``f`` is the mean of the
    unit vectors (sensor frame). The heading of ``G`` is that of the sensor.
    """
    u = accel_window / np.linalg.norm(accel_window, axis=1, keepdims=True)
    f = u.mean(axis=0)
    f /= np.linalg.norm(f)
    return align_vectors(np.array([0.0, 0.0, 1.0]), f), f


def horizontal_axis(omega_g: np.ndarray) -> tuple:
    """Axis of a back-and-forth rotation from angular velocity in a gravity-aligned frame.

    ``omega_g`` ``(M, 3)`` rad/s. Projects on xy, weights each sample with
    ``‖ω_xy‖`` (eq. 15) and averages the doubled angles as unit vectors (the axis
    sign flips with the direction of motion). Returns ``(psi, consistency)``:
    axis angle (rad, modulo π) from the G x axis and the weighted resultant
    length in [0, 1].
    """
    v = omega_g[:, :2]
    w = np.linalg.norm(v, axis=1)
    theta = np.arctan2(v[:, 1], v[:, 0])
    z = np.sum(w * np.exp(2j * theta))
    total = float(np.sum(w))
    if total <= 0.0:
        return 0.0, 0.0
    return float(np.angle(z) / 2.0), float(np.abs(z) / total)


def _axis_elevation_deg(omega_g):
    """Elevation (deg) above the horizontal of the principal axis of ω (weighted by |ω|²)."""
    s = omega_g.T @ omega_g
    vals, vecs = np.linalg.eigh(s)
    axis = vecs[:, -1]
    return float(np.degrees(np.arcsin(min(1.0, abs(axis[2])))))


def _segment_calibration(seg, t, gyro, accel, static, functional, static_end, th):
    """Calibrate one segment. Windows are (i0, i1). Returns (Rotation, bias, quality dict)."""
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
    q_g_sensor, f = gravity_alignment(a_static)

    phase_name = functional_phase_of(seg)
    j0, j1 = functional
    omega_g = q_g_sensor.apply(gyro[j0:j1] - bias)
    psi, consistency = horizontal_axis(omega_g)
    rate_xy = np.linalg.norm(omega_g[:, :2], axis=1)
    rate_p90 = float(np.percentile(rate_xy, 90))
    elevation = _axis_elevation_deg(omega_g)
    quality.update(functional_rate_p90_rad_s=rate_p90, axis_consistency=consistency,
                   axis_elevation_deg=elevation)
    what = "hip abduction/adduction" if phase_name != PHASE_TRUNK_BOW else "trunk bow"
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
    if phase_name == PHASE_TRUNK_BOW:
        # Candidate y = axis; bowing forward tilts the pelvis so that gravity's
        # reaction ("up") has a negative component along the pelvis x.
        y_c = axis
        x_c = np.cross(y_c, up)
        tilt = -float(np.mean(a_g @ x_c)) / GRAVITY_M_S2  # > 0 if the candidate is right
    else:
        # Candidate x = axis; right abduction (negative about +x) puts "up" towards -y.
        x_c = axis
        y_c = np.cross(up, x_c)
        s = -1.0 if side_of(seg) == "r" else 1.0
        tilt = s * float(np.mean(a_g @ y_c)) / GRAVITY_M_S2
    tilt_deg = float(np.degrees(np.arcsin(np.clip(abs(tilt), 0.0, 1.0))))
    quality["mean_tilt_deg"] = tilt_deg
    if tilt_deg < th.min_tilt_deg:
        raise CalibrationError(f"segment {seg}: movement in '{phase_name}' too symmetric or small to tell "
                               f"its direction (mean tilt {tilt_deg:.1f}° < {th.min_tilt_deg}°); start from "
                               f"the neutral posture and move outward/forward", redo=[phase_name])
    if tilt < 0:
        x_c = -x_c
    heading = float(np.arctan2(x_c[1], x_c[0]))
    q_segment_sensor = Rotation.from_euler("z", -heading) * q_g_sensor
    # Range of the movement (for leg agreement): tilt of the segment's up vector.
    u = a_g / np.maximum(np.linalg.norm(a_g, axis=1, keepdims=True), 1e-9)
    quality["functional_range_deg"] = float(np.degrees(np.arccos(np.clip(np.percentile(u[:, 2], 5), -1, 1))))
    quality["functional_rate_rms_rad_s"] = float(np.sqrt(np.mean(rate_xy ** 2)))

    if static_end is not None:
        k0, k1 = static_end
        f_end = accel[k0:k1].mean(axis=0)
        z_end = q_segment_sensor.apply(f_end / np.linalg.norm(f_end))
        tilt_end = float(np.degrees(np.arccos(np.clip(z_end[2], -1.0, 1.0))))
        quality["static_end_tilt_deg"] = tilt_end
        if tilt_end > th.max_static_end_tilt_deg:
            raise CalibrationError(f"segment {seg}: at 'static_end' the segment is {tilt_end:.1f}° from the "
                                   f"calibration posture (limit {th.max_static_end_tilt_deg}°): sensor slipped "
                                   f"or posture changed; check the strap", redo=required_phases([seg]))
    return q_segment_sensor, bias, quality


def calibrate(t, gyro, accel, segments, phases=None,
              thresholds: CalibrationThresholds = CalibrationThresholds()) -> AnatomicalCalibration:
    """Sensor-to-segment rotation of every segment from one calibration protocol.

    ``t`` (N,) s; ``gyro``/``accel``: seg → (N, 3) rad/s, m/s² (sensor frame);
    ``phases``: name → (start_idx, end_idx_exclusive) or None to detect them.
    Raises :class:`CalibrationError` with the reason and the phases to redo.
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
    for seg in segments:
        fname = functional_phase_of(seg)
        f0, f1 = phases[fname]
        _check_window(seg, fname, bad[seg], f0, f1)
        end = None
        if static_end is not None:
            _check_window(seg, PHASE_STATIC_END, bad[seg], *static_end)
            end = static_end
        rot, bias, quality = _segment_calibration(seg, t, gyro[seg], accel[seg], (s0, s1), (f0, f1), end, th)
        result.segment_from_sensor[seg] = rot
        result.gyro_bias[seg] = bias
        result.quality[seg] = quality
    _check_leg_agreement(result.quality, segments, th)
    ref = (s0 + s1 - 1) // 2
    result.reference_index = int(ref)
    result.reference_time = float(t[ref])
    result.phases = {k: (float(t[i0]), float(t[i1 - 1])) for k, (i0, i1) in phases.items()}
    result.phases[PHASE_STATIC] = (float(t[s0]), float(t[s1 - 1]))
    return result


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
