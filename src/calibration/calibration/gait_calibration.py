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

This module holds the leg segments' steps; the walking blocks and strides are in
:mod:`calibration.gait_walking`, the progression headings in :mod:`calibration.gait_progression`
(all their names are importable from here).

Samples that are NaN, saturated (heel strikes) or in a turn are left out by rule; a window
is refused only when too few strides remain, with a message that names the segment and
what to record.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import uniform_filter1d

from marcha_common.contract import side_of

from .anatomical import CalibrationError
from .gait_progression import drift_free_direction, foot_progression_heading, foot_stances, progression_heading
from .gait_walking import (GaitThresholds, WalkingData, _axial_diff, _axial_mean, find_strides,
                           principal_horizontal_axis, turning_rate, walking_data)

__all__ = ["GaitThresholds", "WalkingData", "walking_data", "turning_rate", "principal_horizontal_axis",
           "find_strides", "AxisEstimate", "segment_axis", "leg_signs", "leg_heading", "knee_flexion",
           "ExtensionAxis", "axis_at_extension", "progression_heading", "drift_free_direction",
           "foot_stances", "foot_progression_heading"]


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
