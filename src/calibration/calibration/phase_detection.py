"""Calibration phases in a recording: stillness, movement classes, the protocol scan. Plain numpy/scipy."""
from __future__ import annotations

import numpy as np
from scipy.ndimage import uniform_filter1d

from marcha_common.contract import side_of

from .calibration_types import (GRAVITY_M_S2, PHASE_STATIC, PHASE_STATIC_END, PHASE_TRUNK_BOW, PHASE_SQUAT,
                                abduction_phase, CalibrationError, CalibrationThresholds, required_phases,
                                _as_inputs)


def _bad_samples(gyro, accel, th: CalibrationThresholds):
    """Boolean (N,) mask: NaN/inf or saturated in either sensor."""
    bad = ~np.all(np.isfinite(gyro), axis=1) | ~np.all(np.isfinite(accel), axis=1)
    with np.errstate(invalid="ignore"):
        bad |= np.any(np.abs(accel) >= th.accel_saturation_m_s2, axis=1)
        bad |= np.any(np.abs(gyro) >= th.gyro_saturation_rad_s, axis=1)
    return bad


# --- stillness and phase detection -------------------------------------------------------------

def stillness(t, gyro, accel, th: CalibrationThresholds = CalibrationThresholds()) -> np.ndarray:
    """Mark the samples around which one sensor is still (window ``th.window_s``).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity in the sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force in the sensor frame, m/s².
    th : CalibrationThresholds, optional

    Returns
    -------
    ndarray of bool, shape (N,)
        True where the sensor is still.
    """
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
    right, left = legs["r"], legs["l"]
    if pelvis is not None and pelvis > th.min_block_rate_rad_s and pelvis > max(right or 0.0, left or 0.0):
        return PHASE_TRUNK_BOW
    if _is_squat(activities, th):
        return PHASE_SQUAT
    lo, hi = th.classify_leg_ratio
    for side, own, other in (("r", right, left), ("l", left, right)):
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


def _is_squat(activities: dict, th: "CalibrationThresholds") -> bool:
    """Both legs bend together: thighs alike, shanks slower than the thighs, feet (nearly) still.

    Both legs moving alike already rules out an abduction; with one leg worn the still
    foot tells (in an abduction the leg turns as one piece), or without a foot a shank
    clearly slower than the thigh. Walking fails on the shank (1.5-2x the thigh) and feet.
    """
    thighs = {side: activities[f"thigh_{side}"] for side in ("r", "l") if f"thigh_{side}" in activities}
    if not thighs or min(thighs.values()) < th.min_block_rate_rad_s:
        return False
    if len(thighs) == 2 and not th.squat_leg_balance[0] <= thighs["r"] / thighs["l"] <= th.squat_leg_balance[1]:
        return False
    pelvis = activities.get("pelvis")
    if pelvis is not None and pelvis >= min(thighs.values()):
        return False
    told = len(thighs) == 2
    for side, thigh in thighs.items():
        shank, foot = activities.get(f"shank_{side}"), activities.get(f"foot_{side}")
        if shank is not None:
            if not th.squat_shank_ratio[0] <= shank / thigh <= th.squat_shank_ratio[1]:
                return False
            if foot is None and len(thighs) == 1 and shank / thigh > th.squat_single_leg_max_shank_ratio:
                return False
        if foot is not None:
            if foot / thigh > th.squat_max_foot_ratio:
                return False
            told = True
        told = told or shank is not None
    return told


def scan_protocol(t, gyro, accel, segments, thresholds: CalibrationThresholds = CalibrationThresholds()):
    """Find the protocol phases present so far (streaming-friendly, stateless).

    Functional phases may come in any order (a repeated one replaces the earlier);
    ``static`` must precede them and ``static_end`` follow them all. A movement that is none
    of them (or longer than ``max_movement_s``) restarts the search from a new static
    posture. A movement block still going on at the end of the data is not classified yet.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : dict of str to ndarray, shape (N, 3)
        Segment → angular velocity in the sensor frame, rad/s.
    accel : dict of str to ndarray, shape (N, 3)
        Segment → specific force in the sensor frame, m/s².
    segments : sequence of str
    thresholds : CalibrationThresholds, optional

    Returns
    -------
    phases : dict of str to (int, int)
        Phase name → ``(start_idx, end_idx_exclusive)`` for the phases found.
    next_phase : str or None
        The phase the protocol waits for; None when complete.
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
    """Detect the phases of the complete protocol in the data.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro, accel : dict of str to ndarray, shape (N, 3)
        Segment → angular velocity (rad/s) and specific force (m/s²) in the sensor frame.
    segments : sequence of str
    thresholds : CalibrationThresholds, optional

    Returns
    -------
    dict of str to (int, int)
        Phase name → ``(start_idx, end_idx_exclusive)``.

    Raises
    ------
    CalibrationError
        Naming the first phase not found.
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
