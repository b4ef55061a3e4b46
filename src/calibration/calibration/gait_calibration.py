"""Segment headings from walking: the leg segments' medio-lateral axes and the pelvis's progression.

Plain numpy/scipy, no ROS. Inputs as :mod:`calibration.anatomical`: per segment ``gyro``
``(N, 3)`` rad/s and ``accel`` ``(N, 3)`` m/s² in the sensor frame on one time base ``t``
``(N,)`` s; each segment's gravity-aligned frame ``G`` (``q_G_sensor``, from standing
still) and gyro bias. Every heading is that of the segment's x axis in its own ``G``
(rad), so ``q_segment_sensor = Rz(-h) · q_G_sensor``.

Leg segments take the principal axis of their rate in gait (per stride, gated, pooled,
regressed to zero knee flexion by :func:`axis_at_extension`), signed from anatomy
(:func:`leg_signs`); the pelvis and, without a knee angle, the foot take the direction of
progression (:func:`progression_heading`, :func:`foot_progression_heading`). The method is
described step by step in the package README (section C of the lab protocol).

Samples that are NaN, saturated (heel strikes) or in a turn are left out by rule; a window
is refused only when too few strides remain, with a message that names the segment and
what to record.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import binary_dilation, uniform_filter1d
from scipy.signal import find_peaks

from marcha_common.contract import side_of

from .anatomical import CalibrationError, _integrate_gyro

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
    omega_g : ndarray, shape (M, 3)
        Angular velocity in ``G``, rad/s.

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


@dataclass
class AxisEstimate:
    """One leg segment's medio-lateral axis in ``G`` (unsigned until :func:`leg_signs`)."""

    psi: float                 # rad, heading of the (unsigned) medio-lateral axis in G
    strides_used: int
    strides_found: int
    spread_deg: float          # circular SD of the per-stride axes
    plane_share: float         # sagittal share of the horizontal rate power
    uncertainty_deg: float


def segment_axis(seg, omega_g, strides, th: GaitThresholds = GaitThresholds()) -> AxisEstimate:
    """Estimate the medio-lateral axis of a leg segment from its strides (per-stride axes, gated, pooled).

    Parameters
    ----------
    seg : str
        Segment name, for the error message.
    omega_g : ndarray, shape (N, 3)
        Bias-corrected angular velocity in the segment sensor's ``G``, rad/s.
    strides : list of (int, int)
        Strides as index ranges (:func:`find_strides`).
    th : GaitThresholds, optional

    Returns
    -------
    AxisEstimate
        The unsigned axis in ``G`` with its spread and uncertainty.

    Raises
    ------
    CalibrationError
        Naming ``seg`` when fewer than ``min_strides`` strides agree, or the rotation has no
        dominant horizontal axis.
    """
    per = [principal_horizontal_axis(omega_g[a:b]) for a, b in strides]
    if len(per) < th.min_strides:
        raise CalibrationError(f"segment {seg}: only {len(per)} strides of walking found "
                               f"(need {th.min_strides}): walk a few more strides", redo=["walking"])
    psis = np.array([p for p, _ in per])
    med, _ = _axial_mean(psis)
    for _ in range(2):   # a robust centre: re-centre on the strides near it
        near = np.abs(_axial_diff(psis, med)) <= np.radians(th.stride_gate_deg)
        if not np.any(near):
            break
        med, _ = _axial_mean(psis[near])
    keep = np.abs(_axial_diff(psis, med)) <= np.radians(th.stride_gate_deg)
    if np.count_nonzero(keep) < th.min_strides:
        raise CalibrationError(f"segment {seg}: strides disagree on the walking axis (only "
                               f"{int(np.count_nonzero(keep))} of {len(per)} within {th.stride_gate_deg:.0f}°): "
                               f"sensor loose? check the strap and walk a few more strides", redo=["walking"])
    samples = np.concatenate([omega_g[a:b] for (a, b), k in zip(strides, keep) if k])
    psi, share = principal_horizontal_axis(samples)
    if share < th.min_plane_share:
        raise CalibrationError(f"segment {seg}: no dominant walking axis (sagittal share {share:.2f} < "
                               f"{th.min_plane_share}): sensor loose, or not walking", redo=["walking"])
    _, sd = _axial_mean(psis[keep])
    n = int(np.count_nonzero(keep))
    unc = float(np.hypot(np.degrees(sd) / np.sqrt(n), th.heading_floor_deg))
    return AxisEstimate(psi, n, len(per), float(np.degrees(sd)), share, unc)


def _angle_from_rate(t, rate, blocks):
    """Integrated angle (rad) of ``rate`` (N,) over each block (0 at each block start), NaN outside."""
    out = np.full(t.size, np.nan)
    for a, b in blocks:
        r = np.where(np.isfinite(rate[a:b]), rate[a:b], 0.0)
        out[a:b] = cumulative_trapezoid(r, t[a:b], initial=0.0)
    return out


def _one_sidedness_deg(t, angle, use, th):
    """p95 + p5 (deg) of an angle minus its running mean: > 0 when positive peaks dominate."""
    dt = float(np.median(np.diff(t)))
    ok = np.isfinite(angle)
    a = np.where(ok, angle, 0.0)
    w = max(3, int(round(th.baseline_s / dt)))
    base = uniform_filter1d(a, w, mode="nearest")
    d = (a - base)[use & ok]
    if d.size < 10:
        return 0.0
    p5, p95 = np.percentile(d, [5, 95])
    return float(np.degrees(p95 + p5))


def leg_signs(t, omega_g: dict, axes: dict, walking: WalkingData, th: GaitThresholds = GaitThresholds()) -> tuple:
    """Decide which end of each leg segment's axis is +y (left).

    Thigh and shank together: the pair of signs whose knee angle (shank relative to thigh
    about +y, integrated from standing) is most one-sided towards flexion; the other three
    pairs give a mirrored knee or the sum of two pitches, which swings both ways. The foot
    follows the shank (their sagittal rates correlate, ~0.9: the foot swings with the shank
    and rises with it at push-off), or on its own the heel rise at push-off (positive about
    +y) outweighs the toe-up at contact. A segment alone uses its own one-sidedness (weaker:
    the thigh's flexion in swing).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    omega_g : dict of str to ndarray, shape (N, 3)
        Segment → bias-corrected angular velocity in its sensor's ``G``, rad/s (one leg's segments).
    axes : dict of str to AxisEstimate
        The same segments' unsigned axes (:func:`segment_axis`).
    walking : WalkingData
    th : GaitThresholds, optional

    Returns
    -------
    sign : dict of str to float
        Segment → +1 or -1.
    evidence : dict
        What decided each sign (one-sidedness in degrees, correlations).
    """
    segs = list(axes)
    side = side_of(segs[0])
    thigh, shank, foot = f"thigh_{side}", f"shank_{side}", f"foot_{side}"
    rate = {s: omega_g[s][:, :2] @ np.array([np.cos(axes[s].psi), np.sin(axes[s].psi)]) for s in segs}
    use = walking.mask & ~walking.turn

    def one_sided(r):
        return _one_sidedness_deg(t, _angle_from_rate(t, r, walking.blocks), use, th)

    sign, evidence = {}, {}
    if thigh in segs and shank in segs:
        combos = {(st, ss): one_sided(ss * rate[shank] - st * rate[thigh]) for st in (1.0, -1.0) for ss in (1.0, -1.0)}
        ranked = sorted(combos.items(), key=lambda kv: -kv[1])
        (best, margin), (_, second) = ranked[0], ranked[1]
        evidence["knee_one_sidedness_deg"] = margin
        evidence["knee_next_one_sidedness_deg"] = second
        sign[thigh], sign[shank] = best
        if margin - second < th.min_sign_margin_deg:
            raise CalibrationError(f"{thigh}/{shank}: the knee's flexion in walking too small or symmetric to tell "
                                   f"forward ({margin:.1f}° vs {second:.1f}°): walk a few more strides at a normal "
                                   f"pace", redo=["walking"])
    anchor = shank if shank in sign else None
    if foot in segs and anchor is None:
        margin = one_sided(rate[foot])
        evidence["foot_push_off_one_sidedness_deg"] = margin
        if abs(margin) < th.min_sign_margin_deg:
            raise CalibrationError(f"{foot}: push-off too small in walking to tell forward ({margin:.1f}°): walk a "
                                   f"few more strides at a normal pace", redo=["walking"])
        sign[foot] = float(np.sign(margin))
        anchor = foot
    for s in segs:
        if s in sign:
            continue
        if anchor is not None and {s, anchor} == {shank, foot}:
            ok = use & np.isfinite(rate[s]) & np.isfinite(rate[anchor])
            c = float(np.corrcoef(rate[s][ok], rate[anchor][ok])[0, 1]) if np.count_nonzero(ok) > 10 else 0.0
            evidence[f"{s}_{anchor}_rate_correlation"] = c
            if abs(c) < th.min_leg_correlation:
                raise CalibrationError(f"segment {s}: its walking rotation does not follow {anchor} (correlation "
                                       f"{c:.2f}): sensor loose? check the strap", redo=["walking"])
            sign[s] = float(np.sign(c)) * sign[anchor]
            continue
        margin = one_sided(rate[s])
        evidence[f"{s}_one_sidedness_deg"] = margin
        if abs(margin) < th.min_sign_margin_deg:
            raise CalibrationError(f"segment {s}: which way is forward cannot be told from its walking alone "
                                   f"({margin:.1f}°): wear the {side} shank or foot too, or do the full protocol",
                                   redo=["walking"])
        sign[s] = float(np.sign(margin))
    return sign, evidence


def leg_heading(axis: AxisEstimate, sign: float) -> float:
    """Compute the heading of the segment's x axis in ``G`` from its signed medio-lateral (+y) axis.

    Parameters
    ----------
    axis : AxisEstimate
        Unsigned medio-lateral axis in ``G``.
    sign : float
        +1 or -1 (:func:`leg_signs`).

    Returns
    -------
    float
        Heading of the segment's x axis in ``G``, rad, in (-π, π].
    """
    psi_y = axis.psi + (0.0 if sign > 0 else np.pi)
    return float(np.angle(np.exp(1j * (psi_y - np.pi / 2.0))))


def progression_heading(t, gyro, accel, bias, q_g_sensor, walking: WalkingData, strides=(),
                        th: GaitThresholds = GaitThresholds(), seg: str = "pelvis") -> tuple:
    """Compute the heading of a segment's x axis in ``G`` from the direction of progression.

    From the still pose before walking (gravity gives the tilt), the bias-corrected gyro
    is integrated and the specific force, rotated to that frame minus gravity, integrated
    to velocity (zero at the start), over the walking after gait initiation (at most
    ``progression_max_s``; turns stay in the integral but out of the fit). In the sensor
    frame, rotated by ``q_G_sensor``, the velocity is the forward speed along the
    segment's forward direction plus the integration's drift: an accelerometer bias or a
    tilt error, constant in the integration frame, grows the velocity linearly in time
    (:func:`drift_free_direction`). A jackknife over strides (or seconds) gives the
    uncertainty.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity in the sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force in the sensor frame, m/s².
    bias : ndarray, shape (3,)
        Gyro bias in the sensor frame, rad/s.
    q_g_sensor : Rotation
        Orientation of the sensor in its gravity-aligned frame ``G``.
    walking : WalkingData
    strides : sequence of (int, int), optional
        Strides for the jackknife; without them it runs over seconds.
    th : GaitThresholds, optional
    seg : str, optional
        Segment name, for messages.

    Returns
    -------
    heading : float
        Heading of the segment's x axis in ``G``, rad, in (-π, π].
    uncertainty_deg : float
        1 SD, degrees.
    metrics : dict
        Duration used, straight walking, speed and fit figures.
    """
    k0, k1 = walking.still_before
    if k1 - k0 < 3:
        k0 = max(0, walking.onset - 3)
        k1 = walking.onset
    f0 = np.nanmean(accel[k0:k1], axis=0)
    g_local = float(np.linalg.norm(f0))
    start = walking.onset
    limit = min(t.size, int(np.searchsorted(t, t[start] + th.progression_max_s)))
    stop = start
    while stop < limit and walking.mask[stop]:
        stop += 1
    sl = slice(k1 - 1, stop)
    fit = ~walking.turn[sl]
    fit[0] = False
    straight_s = float(np.count_nonzero(fit) * np.median(np.diff(t)))
    if straight_s < th.min_progression_s:
        raise CalibrationError(f"segment {seg}: only {straight_s:.1f} s of walking outside turns in the first "
                               f"{th.progression_max_s:g} s from standing (need {th.min_progression_s} s): stand "
                               f"still, then walk straight a few strides before turning", redo=["walking"])
    w = np.where(np.isfinite(gyro[sl]), gyro[sl], 0.0) - bias
    a = np.where(np.isfinite(accel[sl]), accel[sl], np.nan)
    a = np.where(np.isnan(a), np.nanmean(a, axis=0), a)
    r = _tilt_only(f0) * _integrate_gyro(t[sl], w, returns=False)
    v_w = cumulative_trapezoid(r.apply(a) - g_local * Z, t[sl], axis=0, initial=0.0)
    to_g = (q_g_sensor * r.inv()).as_matrix()          # integration frame -> G, per sample
    v_g = np.einsum("nij,nj->ni", to_g, v_w)
    tau = t[sl] - t[sl][0]
    heading, drift = drift_free_direction(v_g[fit], to_g[fit], tau[fit])
    speed = np.abs(v_g[fit, :2] @ np.array([np.cos(heading), np.sin(heading)]))
    mean_speed = float(np.mean(speed))
    if mean_speed < th.min_progression_speed_m_s:
        raise CalibrationError(f"segment {seg}: too slow to tell the walking direction ({mean_speed:.2f} m/s): "
                               f"walk straight at a normal pace after standing", redo=["walking"])
    # Jackknife over strides (or seconds): the fit again without each in turn.
    lo = k1 - 1
    chunks = [(a0 - lo, b0 - lo) for a0, b0 in strides if a0 >= lo and b0 <= stop]
    if len(chunks) < 3:
        n = max(1, int(round(1.0 / float(np.median(np.diff(t))))))
        chunks = [(i, min(i + n, tau.size)) for i in range(0, tau.size - n // 2, n)]
    loo = []
    for i, j in chunks:
        keep = fit.copy()
        keep[i:j] = False
        if np.count_nonzero(keep) < 0.5 * np.count_nonzero(fit):
            continue
        loo.append(drift_free_direction(v_g[keep], to_g[keep], tau[keep], centre=heading, search_deg=10.0)[0])
    d = np.angle(np.exp(1j * (np.asarray(loo) - heading)))
    sd = float(np.degrees(np.sqrt(np.mean(d ** 2)) * np.sqrt(max(1, d.size - 1)))) if d.size else 0.0
    unc = float(np.hypot(sd, th.heading_floor_deg))
    metrics = {"progression_s": float(t[stop - 1] - t[start]), "progression_straight_s": straight_s,
               "progression_speed_m_s": mean_speed, "progression_drift_m_s2": float(np.linalg.norm(drift)),
               "jackknife_sd_deg": sd, "strides_used": len(loo)}
    return float(np.angle(np.exp(1j * heading))), unc, metrics


def drift_free_direction(v_g, to_g, tau, centre=None, search_deg: float = 30.0) -> tuple:
    """Find the forward direction of velocities that carry a linear drift.

    Model: ``v_g(τ) = V(τ)·f + to_g(τ)·b·τ``: a forward speed ``V`` ≥ 0 of any profile along
    the fixed horizontal direction ``f`` (the segment's forward, in its own frame), plus a
    drift ``b`` constant in the integration frame, brought to ``G`` by ``to_g`` (the segment
    turns under it). For a trial ``f`` the velocity across ``f`` must be the drift alone:
    linear least squares in ``b``; the direction whose residual is smallest (a grid then its
    parabola) is returned with its ``b``.

    Parameters
    ----------
    v_g : ndarray, shape (M, 3)
        Velocity in ``G``, m/s.
    to_g : ndarray, shape (M, 3, 3)
        Rotation matrices from the integration frame to ``G``.
    tau : ndarray, shape (M,)
        Time from the start of the integration, s.
    centre : float, optional
        Centre of the search, rad in ``G``; by default the speed-weighted mean direction
        (drift ignored).
    search_deg : float, optional
        Half-width of the search, degrees.

    Returns
    -------
    heading : float
        Forward direction in ``G``, rad.
    drift : ndarray, shape (3,)
        Drift ``b`` in the integration frame, m/s².
    """
    c = float(np.angle(np.sum(v_g[:, 0] + 1j * v_g[:, 1]))) if centre is None else float(centre)

    def residual(h):
        n = np.array([-np.sin(h), np.cos(h), 0.0])
        y = v_g @ n
        x = np.einsum("nij,i->nj", to_g, n) * tau[:, None]
        b, *_ = np.linalg.lstsq(x, y, rcond=None)
        return float(np.sum((y - x @ b) ** 2)), b

    grid = c + np.radians(np.arange(-search_deg, search_deg + 0.25, 0.5))
    cost = np.array([residual(h)[0] for h in grid])
    k = int(np.clip(np.argmin(cost), 1, grid.size - 2))
    c0, c1, c2 = cost[k - 1:k + 2]
    den = c0 - 2.0 * c1 + c2
    step = float(grid[1] - grid[0])
    h = float(grid[k] + (0.5 * step * (c0 - c2) / den if den > 0 else 0.0))
    return h, residual(h)[1]


def foot_stances(t, gyro, accel, bias, usable, th: GaitThresholds = GaitThresholds()) -> list:
    """Find the stance instants of a foot, one per stride, as short windows.

    Per stride the minimum of the (0.1 s smoothed) rate, below ``stance_rate_rad_s``; then,
    within ``stance_search_s`` of it, the instant whose |a| is nearest g (the foot still, away
    from the heel strike's impact), kept when within ``stance_accel_tol_m_s2``.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity in the sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force in the sensor frame, m/s².
    bias : ndarray, shape (3,)
        Gyro bias in the sensor frame, rad/s.
    usable : ndarray of bool, shape (N,)
        Walking and not turning.
    th : GaitThresholds, optional

    Returns
    -------
    list of (int, int)
        Stance windows as index ranges ``(i0, i1)``.
    """
    dt = float(np.median(np.diff(t)))
    ok = usable & np.all(np.isfinite(gyro), axis=1) & np.all(np.isfinite(accel), axis=1)
    n = max(1, int(round(0.1 / dt)))
    w = uniform_filter1d(np.linalg.norm(np.where(ok[:, None], gyro - bias, 0.0), axis=1), n, mode="nearest")
    w = np.where(ok, w, 10.0 * th.stance_rate_rad_s)
    a = np.linalg.norm(np.where(ok[:, None], accel, 0.0), axis=1)
    dev = np.where(ok, np.abs(uniform_filter1d(a, max(1, int(round(th.min_stance_s / dt))), mode="nearest")
                              - 9.81), np.inf)
    idx, _ = find_peaks(-w, height=-th.stance_rate_rad_s, distance=max(1, int(th.min_stride_s / dt)))
    half = max(1, int(round(th.min_stance_s / dt / 2)))
    reach = int(round(th.stance_search_s / dt))
    out = []
    for k in idx:
        lo, hi = max(0, k - reach), min(t.size, k + reach + 1)
        m = lo + int(np.argmin(dev[lo:hi]))
        if dev[m] < th.stance_accel_tol_m_s2 and np.all(ok[max(0, m - half):m + half + 1]):
            out.append((max(0, m - half), min(t.size, m + half + 1)))
    return out


def foot_progression_heading(t, gyro, accel, bias, q_g_sensor, usable, th: GaitThresholds = GaitThresholds(),
                             seg: str = "foot") -> tuple:
    """Compute the heading of a foot's x axis in ``G`` from its strides between flat-foot stances.

    Per stride, from one mid-stance to the next: orientation from the stance's gravity (tilt)
    and the bias-corrected gyro, specific force to that frame minus gravity, integrated to
    velocity with the drift that leaves it non-zero at the next stance removed linearly
    (zero-velocity update, Foxlin 2005), and to the stride's displacement. Its direction
    minus the circular mean yaw of the foot's ``G`` x axis over the same stride is the
    heading: the frame's own yaw cancels, so each stride stands alone (no drift across
    strides), and the foot's axial rotations in gait average over the cycle.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity in the sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force in the sensor frame, m/s².
    bias : ndarray, shape (3,)
        Gyro bias in the sensor frame, rad/s.
    q_g_sensor : Rotation
        Orientation of the sensor in its gravity-aligned frame ``G``.
    usable : ndarray of bool, shape (N,)
        Walking and not turning.
    th : GaitThresholds, optional
    seg : str, optional
        Segment name, for messages.

    Returns
    -------
    heading : float
        Heading of the foot's x axis in ``G``, rad.
    uncertainty_deg : float
        1 SD, degrees.
    metrics : dict
        Strides used and found, per-stride spread.

    Raises
    ------
    CalibrationError
        With fewer than ``min_strides`` strides.
    """
    stances = foot_stances(t, gyro, accel, bias, usable, th)
    per, lengths = [], []
    for (a0, a1), (b0, b1) in zip(stances[:-1], stances[1:]):
        i, j = (a0 + a1) // 2, (b0 + b1) // 2
        if not (th.min_stride_s <= t[j] - t[i] <= th.max_stride_s) or not np.all(usable[i:j + 1]):
            continue
        if not (np.all(np.isfinite(gyro[i:j + 1])) and np.all(np.isfinite(accel[i:j + 1]))):
            continue   # a gap in the stride: its integral would be wrong (saturated samples stay)
        sl = slice(i, j + 1)
        f0 = np.mean(accel[a0:a1], axis=0)
        r = _tilt_only(f0) * _integrate_gyro(t[sl], gyro[sl] - bias, returns=False)
        acc = r.apply(accel[sl]) - float(np.linalg.norm(f0)) * Z
        v = cumulative_trapezoid(acc, t[sl], axis=0, initial=0.0)
        v -= np.outer((t[sl] - t[i]) / (t[j] - t[i]), v[-1])
        d = np.trapezoid(v, t[sl], axis=0)
        x = (r * q_g_sensor.inv()).apply([1.0, 0.0, 0.0])
        yaw = np.angle(np.mean(np.exp(1j * np.arctan2(x[:, 1], x[:, 0]))))
        per.append(np.angle(np.exp(1j * (np.arctan2(d[1], d[0]) - yaw))))
        lengths.append(float(np.hypot(d[0], d[1])))
    per = np.asarray(per)
    if per.size < th.min_strides:
        raise CalibrationError(f"segment {seg}: only {per.size} strides between flat-foot stances found (need "
                               f"{th.min_strides}): walk a few more strides", redo=["walking"])
    centre = float(np.angle(np.mean(np.exp(1j * per))))
    keep = np.abs(np.angle(np.exp(1j * (per - centre)))) <= np.radians(th.stride_gate_deg)
    if np.count_nonzero(keep) < th.min_strides:
        raise CalibrationError(f"segment {seg}: strides disagree on the walking direction: walk straight a few "
                               f"more strides", redo=["walking"])
    h = float(np.angle(np.mean(np.exp(1j * per[keep]))))
    d = np.angle(np.exp(1j * (per[keep] - h)))
    sd = float(np.degrees(np.sqrt(np.mean(d ** 2))))
    n = int(np.count_nonzero(keep))
    unc = float(np.hypot(sd / np.sqrt(n), th.heading_floor_deg))
    return h, unc, {"strides_used": n, "strides_found": int(per.size), "per_stride_spread_deg": sd,
                    "stride_length_m": float(np.median(np.asarray(lengths)[keep]))}


def _tilt_only(f):
    """Minimal rotation taking the specific-force direction ``f`` (3,) to +z."""
    from marcha_common.rotations import align_vectors
    return align_vectors(Z, f / np.linalg.norm(f))


def knee_flexion(t, rate_thigh, rate_shank, strides) -> np.ndarray:
    """Integrate the knee flexion within strides, 0 at each stride's most extended instant.

    The difference of the two rates is integrated over each stride, the drift that leaves the
    stride's end away from its start removed linearly (gait is periodic), and the stride's
    minimum subtracted (the knee comes to near full extension twice a stride). Flexion is
    taken positive: the one-sided excursion (~60° in swing) is the larger tail.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    rate_thigh, rate_shank : ndarray, shape (N,)
        Each segment's rate about its signed medio-lateral (+y) axis, rad/s.
    strides : list of (int, int)
        Strides as index ranges.

    Returns
    -------
    ndarray, shape (N,)
        Knee flexion, rad; NaN outside the strides.
    """
    theta = np.full(t.size, np.nan)
    for a, b in strides:
        r = rate_shank[a:b + 1] - rate_thigh[a:b + 1]
        ang = cumulative_trapezoid(np.where(np.isfinite(r), r, 0.0), t[a:b + 1], initial=0.0)
        ang -= np.linspace(0.0, 1.0, ang.size) * ang[-1]
        theta[a:b] = ang[:-1]
    ok = np.isfinite(theta)
    if np.any(ok):
        med = np.median(theta[ok])
        if np.max(theta[ok]) - med < med - np.min(theta[ok]):
            theta = -theta
    for a, b in strides:
        theta[a:b] -= np.min(theta[a:b])
    return theta


@dataclass
class ExtensionAxis:
    """A leg segment's medio-lateral axis at zero knee flexion (the standing pose)."""

    psi: float              # rad, heading of the unsigned axis in G at zero flexion
    slope: float            # rad of axis turn per rad of knee flexion
    spread_deg: float       # SD of the per-stride estimates at zero flexion
    strides_used: int
    correction_deg: float   # axis at zero flexion minus the pooled axis
    uncertainty_deg: float


def axis_at_extension(omega_g, axis: AxisEstimate, theta, strides, th: GaitThresholds = GaitThresholds(),
                      min_rate_rad_s: float = 1.0, max_dev_deg: float = 30.0) -> ExtensionAxis | None:
    """Extrapolate the medio-lateral axis of a leg segment to zero knee flexion.

    A knee that is not a pure hinge rotates the tibia about its long axis as it flexes
    (and a thigh sensor slides about the thigh with knee flexion): the leg's sagittal
    rotation, seen in the segment's frame, is about an axis that turns with the flexion
    ``theta``. The pooled walking axis (weighted by rate², i.e. by the swing's large
    flexion) is then off by the mean turn. Per sample (horizontal rate at least
    ``min_rate_rad_s``, direction within ``max_dev_deg`` of the pooled axis) the direction
    of the horizontal rate is regressed on ``theta`` (weights: rate²); the intercept is the
    axis at full extension, the frame the standing pose defines.

    Parameters
    ----------
    omega_g : ndarray, shape (N, 3)
        Bias-corrected angular velocity in the segment sensor's ``G``, rad/s.
    axis : AxisEstimate
        The pooled walking axis (:func:`segment_axis`).
    theta : ndarray, shape (N,)
        Knee flexion, rad (:func:`knee_flexion`).
    strides : list of (int, int)
        Strides as index ranges.
    th : GaitThresholds, optional
    min_rate_rad_s : float, optional
        Smallest horizontal rate of a sample used, rad/s.
    max_dev_deg : float, optional
        Largest deviation of a sample's rate direction from the pooled axis, degrees.

    Returns
    -------
    ExtensionAxis or None
        None when too few strides carry enough flexion.
    """
    per, pooled = [], []
    for a, b in strides:
        v = omega_g[a:b, :2]
        th_k = theta[a:b]
        w = np.sum(v ** 2, axis=1)
        d = _axial_diff(np.arctan2(v[:, 1], v[:, 0]), axis.psi)
        ok = (np.isfinite(w) & np.isfinite(th_k) & (w >= min_rate_rad_s ** 2)
              & (np.abs(d) <= np.radians(max_dev_deg)))
        if np.count_nonzero(ok) < 10 or np.ptp(th_k[ok]) < np.radians(th.extension_min_range_deg):
            continue
        pooled.append((d[ok], th_k[ok], w[ok]))
        x = np.column_stack([np.ones(np.count_nonzero(ok)), th_k[ok]])
        sw = np.sqrt(w[ok])
        per.append(np.linalg.lstsq(x * sw[:, None], d[ok] * sw, rcond=None)[0][0])
    if len(per) < th.min_strides:
        return None
    d, th_k, w = (np.concatenate(c) for c in zip(*pooled))
    x = np.column_stack([np.ones(d.size), th_k])
    sw = np.sqrt(w)
    a0, k = np.linalg.lstsq(x * sw[:, None], d * sw, rcond=None)[0]
    per = np.asarray(per)
    sd = float(np.degrees(np.sqrt(np.mean((per - a0) ** 2))))
    # The linear model of the axis's turn holds only roughly: a share of the correction counts as error.
    corr = float(np.degrees(a0))
    unc = float(np.sqrt((sd / np.sqrt(per.size)) ** 2 + th.heading_floor_deg ** 2
                        + (th.extension_correction_share * corr) ** 2))
    return ExtensionAxis(float(axis.psi + a0), float(k), sd, int(per.size), corr, unc)
