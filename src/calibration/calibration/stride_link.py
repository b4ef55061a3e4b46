"""A foot's heading from the direction of its strides, against the pelvis's turn since standing.

Plain numpy/scipy, no ROS; a step of the standing + walking calibration
(:mod:`calibration.gait_ties`). Standing, every segment faces one way (the calibration's
neutral pose: every joint angle zero). Each sensor's filter world keeps its yaw from the
standing instant on, so in the foot's own standing frame ``G`` the direction of a stride
(mid-stance to mid-stance, zero-velocity update) is the direction of travel; the pelvis's
yaw over the same stride, from its own standing frame, is how far the body has turned
since then. Their difference is the foot's standing heading:

    h_foot = θ_stride − Δψ_pelvis

The foot's own walking estimates measure its axis *in gait*, which carries the leg's mean
axial rotations in gait (hip and tibial rotation, toe-out) against standing; this one
assumes only that the pelvis faces where it walks, on average over a stride (its mean
rotation in gait, a degree or two), so it sees what they cannot.

Each turn the filters pass through adds a yaw error (gyro scale, coning), so strides
before the first turn weigh most.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid

from .gait_walking import Z

__all__ = ["StrideLinkThresholds", "StrideLink", "foot_heading_from_strides", "yaw_of_g"]


@dataclass(frozen=True)
class StrideLinkThresholds:
    """Settings of the stride link (units in the names)."""

    min_strides: int = 2                # strides needed
    min_length_share: float = 0.6       # of the median stride length: shorter (gait initiation) is out
    stride_sd_deg: float = 2.0          # one stride's direction scatter, before the data say
    turn_sd_deg: float = 2.5            # yaw error each turn adds between foot and pelvis filters
    floor_deg: float = 2.0              # model error: the pelvis's mean rotation in gait against travel
    min_stride_s: float = 0.6
    max_stride_s: float = 2.5


@dataclass
class StrideLink:
    """A foot's standing heading from its strides (rad in its ``G``), with its 1 σ (deg)."""

    heading: float
    uncertainty_deg: float
    strides_used: int
    strides_before_turn: int
    spread_deg: float


def yaw_of_g(r_world_sensor, q_g_sensor):
    """Yaw (rad) of ``G``'s x axis in the filter world: ``R_W_sensor · q_G_sensor⁻¹`` is a yaw.

    ``r_world_sensor`` (3, 3) or (M, 3, 3); returns a float array of shape () or (M,)."""
    m = r_world_sensor @ q_g_sensor.inv().as_matrix()
    return np.arctan2(m[..., 1, 0], m[..., 0, 0])


def _stride_displacement(t, accel, world, a0, a1, i, j):
    """The sensor's displacement (m, filter world) from mid-stance ``i`` to ``j`` (zero-velocity update)."""
    sl = slice(i, j + 1)
    g_local = float(np.linalg.norm(np.mean(accel[a0:a1], axis=0)))
    a_w = np.einsum("nij,nj->ni", world[sl], accel[sl]) - g_local * Z
    v = cumulative_trapezoid(a_w, t[sl], axis=0, initial=0.0)
    v -= np.outer((t[sl] - t[i]) / (t[j] - t[i]), v[-1])   # still at both stances (Foxlin 2005)
    return np.trapezoid(v, t[sl], axis=0)


def foot_heading_from_strides(t, accel_foot, world_foot, world_pelvis, g_foot, g_pelvis, reference_index,
                              stances, usable, turn, th: StrideLinkThresholds = StrideLinkThresholds()):
    """Compute a foot's standing heading from its strides and the pelvis's yaw.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    accel_foot : ndarray, shape (N, 3)
        The foot sensor's specific force, sensor frame, m/s².
    world_foot, world_pelvis : ndarray, shape (N, 3, 3)
        ``R_world_sensor`` of each sensor in its own filter world
        (:func:`calibration.gait_ties.sensor_worlds`), NaN where none.
    g_foot, g_pelvis : Rotation
        ``q_G_sensor`` of each, from standing still.
    reference_index : int
        The standing instant.
    stances : list of (int, int)
        The foot's mid-stance windows (:func:`calibration.gait_progression.foot_stances`).
    usable : ndarray of bool, shape (N,)
        Straight walking.
    turn : ndarray of bool, shape (N,)
        Samples in a turn.
    th : StrideLinkThresholds, optional

    Returns
    -------
    StrideLink or None
        None with fewer than ``min_strides`` usable strides, or no filter at the standing instant.
    """
    alpha_f = yaw_of_g(world_foot[reference_index], g_foot)
    alpha_p = yaw_of_g(world_pelvis[reference_index], g_pelvis)
    if not (np.isfinite(alpha_f) and np.isfinite(alpha_p)):
        return None
    starts = np.flatnonzero(np.diff(turn.astype(np.int8)) == 1) + 1    # each turn's first sample
    rows = []                                                          # (direction, length, turns passed)
    for (a0, a1), (b0, b1) in zip(stances[:-1], stances[1:]):
        i, j = (a0 + a1) // 2, (b0 + b1) // 2
        if i < reference_index or not (th.min_stride_s <= t[j] - t[i] <= th.max_stride_s):
            continue
        if not np.all(usable[i:j + 1]):
            continue
        sl = slice(i, j + 1)
        if not (np.all(np.isfinite(world_foot[sl])) and np.all(np.isfinite(world_pelvis[sl]))
                and np.all(np.isfinite(accel_foot[sl]))):
            continue
        d = _stride_displacement(t, accel_foot, world_foot, a0, a1, i, j)
        theta = np.arctan2(d[1], d[0]) - alpha_f
        turned = np.angle(np.mean(np.exp(1j * (yaw_of_g(world_pelvis[sl], g_pelvis) - alpha_p))))
        passed = int(np.count_nonzero((starts > reference_index) & (starts < i)))
        rows.append((float(np.angle(np.exp(1j * (theta - turned)))), float(np.hypot(d[0], d[1])), passed))
    if not rows:
        return None
    h, length, passed = (np.array(c, float) for c in zip(*rows))
    keep = length >= th.min_length_share * np.median(length)
    if np.count_nonzero(keep) < th.min_strides:
        return None
    h, passed = h[keep], passed[keep]
    var = np.radians(th.stride_sd_deg) ** 2 + (passed * np.radians(th.turn_sd_deg)) ** 2
    w = 1.0 / var
    heading = float(np.angle(np.sum(w * np.exp(1j * h))))
    d = np.angle(np.exp(1j * (h - heading)))
    spread = float(np.degrees(np.sqrt(np.sum(w * d ** 2) / np.sum(w))))
    n_eff = float(np.sum(w) ** 2 / np.sum(w ** 2))
    # The turns' yaw error is common to the strides after them: it does not average out.
    turn_part = float(np.sum(w * passed) / np.sum(w)) * th.turn_sd_deg
    unc = float(np.sqrt(spread ** 2 / n_eff + turn_part ** 2 + th.floor_deg ** 2))
    return StrideLink(heading, unc, int(h.size), int(np.count_nonzero(passed == 0)), spread)
