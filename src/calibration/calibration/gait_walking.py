"""Walking in a calibration recording: the walking blocks, turns, and one leg's strides.

Plain numpy/scipy, no ROS; the first step of the walking calibration
(:mod:`calibration.gait_calibration`). Samples that are NaN, saturated (heel strikes) or in a
turn are left out by rule.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_dilation, uniform_filter1d
from scipy.signal import find_peaks

from .anatomical import _integrate_gyro

__all__ = ["GaitThresholds", "WalkingData", "walking_data", "turning_rate", "principal_horizontal_axis",
           "find_strides"]

Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class GaitThresholds:
    """Walking-calibration thresholds (units in the names)."""

    min_strides: int = 3                 # straight strides per leg needed
    min_walking_s: float = 2.0           # a moving block shorter than this is not walking
    turn_window_s: float = 1.5           # moving mean of the long-axis (vertical) rate
    turn_rate_rad_s: float = 0.35        # ... above which the body is turning
    turn_margin_s: float = 0.5           # samples this close to a turn are left out too
    min_stride_s: float = 0.6            # swing peaks closer than this are one stride
    max_stride_s: float = 2.5            # ... farther apart: a pause, not one stride
    min_swing_rate_rad_s: float = 1.0    # a stride's swing peak of the sagittal rate
    stride_gate_deg: float = 12.0        # per-stride axis farther than this from the median: out
    min_plane_share: float = 0.6         # sagittal share of the horizontal rate's power
    min_sign_margin_deg: float = 4.0     # knee/foot one-sidedness needed to tell the sign
    min_leg_correlation: float = 0.2     # |correlation| of sagittal rates within a leg
    progression_max_s: float = 9.0           # pelvis: straight walking used after gait initiation
    min_progression_s: float = 1.5       # ... at least this much
    min_progression_speed_m_s: float = 0.3
    progression_drift_sd_m_s2: float = 0.1    # prior on the velocity's drift: 0.5° of tilt is 0.09 m/s²
    progression_sway_sd_m_s: float = 0.1      # the pelvis's lateral sway in gait, across the walking direction
    progression_sway_correlation_s: float = 0.5   # ... correlated over about a step
    obliquity_floor_deg: float = 2.5     # pelvis's list axis: model error, tilt in phase with the list
    heading_floor_deg: float = 2.5       # model error: gait's coupled axial rotations tilt the walking axes
    thigh_max_flexion_deg: float = 35.0  # thigh's axis at extension: fitted over the stance flexion (< 35°)
    extension_min_range_deg: float = 10.0   # a stride's flexion range needed for the fit
    extension_correction_share: float = 0.5  # of the extrapolation's correction, counted as model error
    baseline_s: float = 2.5              # running mean removed from integrated angles (drift)
    stance_rate_rad_s: float = 1.0       # foot flat: the stride's minimum rate below this ...
    stance_accel_tol_m_s2: float = 1.5   # ... and |a| within this of g ...
    min_stance_s: float = 0.05           # ... averaged over this long around it
    stance_search_s: float = 0.15        # |a| nearest g searched this close to the rate's minimum


@dataclass
class WalkingData:
    """Walking found after standing.

    Attributes
    ----------
    mask : ndarray of bool, shape (N,)
        Walking samples (not still, not a protocol movement).
    turn : ndarray of bool, shape (N,)
        Walking samples within a turn.
    blocks : list of (int, int)
        Walking blocks as index ranges ``(i0, i1)``.
    onset : int
        Index of the first walking sample.
    still_before : (int, int)
        The still run just before ``onset``, as an index range.
    """

    mask: np.ndarray
    turn: np.ndarray
    blocks: list
    onset: int
    still_before: tuple


def walking_data(t, gyro_g: dict, still: np.ndarray, after: int, exclude: list,
                 th: GaitThresholds = GaitThresholds()) -> WalkingData | None:
    """Find the walking blocks after index ``after`` and the turn mask.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro_g : dict of str to ndarray, shape (N, 3)
        Segment → bias-corrected angular velocity in that sensor's ``G``, rad/s (turning shows
        as a sustained rate about the long axis, ``G``'s z, on every segment).
    still : ndarray of bool, shape (N,)
        All sensors still.
    after : int
        Index from which walking is searched (the end of the standing).
    exclude : list of (int, int)
        Index ranges of protocol movements (abductions) that are not walking.
    th : GaitThresholds, optional

    Returns
    -------
    WalkingData or None
        None when there is no moving block of at least ``min_walking_s``.
    """
    dt = float(np.median(np.diff(t)))
    moving = ~still.copy()
    moving[:after] = False
    for i0, i1 in exclude:
        moving[i0:i1] = False
    edges = np.flatnonzero(np.diff(np.concatenate([[0], moving.astype(np.int8), [0]])))
    blocks = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if (b - a) * dt >= th.min_walking_s]
    if not blocks:
        return None
    mask = np.zeros(t.size, dtype=bool)
    for a, b in blocks:
        mask[a:b] = True
    yaw = np.median(np.stack([turning_rate(t, g, blocks, th) for g in gyro_g.values()]), axis=0)
    turn = binary_dilation(yaw > th.turn_rate_rad_s, iterations=max(1, int(round(th.turn_margin_s / dt))))
    onset = blocks[0][0]
    k = onset
    while k > after and still[k - 1]:
        k -= 1
    return WalkingData(mask, turn & mask, blocks, onset, (k, onset))


def turning_rate(t, omega_g: np.ndarray, blocks, th: GaitThresholds = GaitThresholds()) -> np.ndarray:
    """Compute the magnitude of the rate of turning about the vertical, averaged over ``turn_window_s``.

    The orientation is integrated over each block from the standing pose, and the angular
    velocity's vertical component in the world averaged: a leg's flexion and the pelvis's yaw
    swing average out over a stride, a turn does not. NaN/saturated samples count as zero.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    omega_g : ndarray, shape (N, 3)
        Bias-corrected angular velocity in the sensor's ``G`` (standing pose), rad/s.
    blocks : list of (int, int)
        Walking blocks as index ranges.
    th : GaitThresholds, optional

    Returns
    -------
    ndarray, shape (N,)
        ``|vertical rate|``, rad/s.
    """
    dt = float(np.median(np.diff(t)))
    w = max(3, int(round(th.turn_window_s / dt)))
    vz = np.zeros(t.size)
    for a, b in blocks:
        om = np.where(np.all(np.isfinite(omega_g[a:b]), axis=1)[:, None], omega_g[a:b], 0.0)
        vz[a:b] = _integrate_gyro(t[a:b], om, returns=False).apply(om)[:, 2]
    return np.abs(uniform_filter1d(vz, w, mode="nearest"))


def principal_horizontal_axis(omega_g: np.ndarray) -> tuple:
    """Find the principal axis of the horizontal part of an angular velocity.

    The eigenvector of the 2×2 second moment with the larger eigenvalue.

    Parameters
    ----------
    omega_g
        See :func:`calibration.heading_geometry.horizontal_axis`.

    Returns
    -------
    psi : float
        Heading of the axis in ``G``, rad, modulo π.
    share : float
        The larger eigenvalue's share of the horizontal power (1: a pure hinge, 0.5: no axis).
    """
    v = omega_g[:, :2]
    v = v[np.all(np.isfinite(v), axis=1)]
    if v.shape[0] < 3:
        return 0.0, 0.0
    m = v.T @ v
    vals, vecs = np.linalg.eigh(m)
    total = float(vals.sum())
    if total <= 0.0:
        return 0.0, 0.0
    a = vecs[:, -1]
    return float(np.arctan2(a[1], a[0])), float(vals[-1] / total)


def _axial_mean(angles, weights=None) -> tuple:
    """Mean (rad, modulo π) and circular SD (rad) of axis angles (doubled-angle statistics)."""
    angles = np.asarray(angles, dtype=float)
    w = np.ones_like(angles) if weights is None else np.asarray(weights, dtype=float)
    z = np.sum(w * np.exp(2j * angles)) / np.sum(w)
    r = min(1.0, float(np.abs(z)))
    sd = 0.5 * np.sqrt(-2.0 * np.log(max(r, 1e-12)))
    return float(np.angle(z) / 2.0), float(sd)


def _axial_diff(a, b):
    return np.angle(np.exp(2j * (np.asarray(a) - b))) / 2.0


def find_strides(t, sagittal_rate: np.ndarray, usable: np.ndarray, th: GaitThresholds = GaitThresholds()) -> list:
    """Find the strides of one leg from swing peaks of a segment's sagittal rate.

    The swing is the largest rate of a gait cycle (shank ~5 rad/s forward); its sign is
    taken as that of the larger tail. Strides are the spans between consecutive peaks no
    more than ``max_stride_s`` apart whose samples are all ``usable``.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    sagittal_rate : ndarray, shape (N,)
        Rate about the segment's (unsigned) medio-lateral axis, rad/s.
    usable : ndarray of bool, shape (N,)
        Walking and not turning.
    th : GaitThresholds, optional

    Returns
    -------
    list of (int, int)
        Strides as index ranges ``(i0, i1)`` from one swing peak to the next.
    """
    r = np.where(usable & np.isfinite(sagittal_rate), sagittal_rate, 0.0)
    if not np.any(r):
        return []
    lo, hi = np.percentile(r[usable], [1, 99]) if np.any(usable) else (0.0, 0.0)
    r = r if hi >= -lo else -r
    dt = float(np.median(np.diff(t)))
    peak = max(hi, -lo)
    idx, _ = find_peaks(r, height=max(th.min_swing_rate_rad_s, 0.5 * peak),
                        distance=max(1, int(th.min_stride_s / dt)))
    out = []
    for a, b in zip(idx[:-1], idx[1:]):
        if (t[b] - t[a]) <= th.max_stride_s and np.all(usable[a:b]):
            out.append((int(a), int(b)))
    return out
