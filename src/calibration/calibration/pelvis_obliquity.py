"""The pelvis's forward axis from its list in gait (pelvic obliquity), beside its direction of progression.

Plain numpy/scipy, no ROS; inputs as :mod:`calibration.gait_progression`. In walking the
pelvis drops on the swing side once a stride: a rotation about its antero-posterior axis
at the stride frequency (pelvic obliquity, ±3-5°; Perry & Burnfield). Its anterior tilt
moves at twice the stride frequency, its axial rotation about the vertical. The
sensor's rate in its gravity-aligned standing frame ``G``, at the stride frequency (its
first harmonic over each stride), therefore turns about the pelvis's forward axis: the
principal axis of its horizontal part is that axis, modulo π (the direction of progression
tells the sign).

What the data show of the axis's error: its spread over strides, and the share of the
harmonic's horizontal power along it (power across it, noise or tilt out of phase with the list,
enters as ``atan(√((1 − share)/share))/√3``). Tilt at the stride frequency in phase with the
list turns the axis without lowering the share (an asymmetric gait's tilt, a few tenths of a
degree against a ±4° list in healthy walking): a model-error floor (``obliquity_floor_deg``)
stands for it, and where the axis and the progression disagree by more than ``gate`` of their
combined σ the axis is not used.

Units: s, rad, rad/s; headings of the pelvis's x axis in ``G``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gait_walking import GaitThresholds, WalkingData, _axial_diff, _axial_mean
from .heading_geometry import _weighted_heading

__all__ = ["ObliquityAxis", "obliquity_axis", "combine_with_progression"]


@dataclass
class ObliquityAxis:
    """The pelvis's antero-posterior axis from its list, in ``G``."""

    psi: float                 # rad, heading of the unsigned axis in G
    share: float               # share of the harmonic's horizontal power along it
    spread_deg: float          # circular SD of the per-stride axes
    strides_used: int
    model_error_deg: float     # SD of the bias the power across the axis could cause
    uncertainty_deg: float     # 1 σ


def _first_harmonic(t, w_h, a: int, b: int, keep) -> np.ndarray:
    """The stride's first Fourier coefficient of the horizontal rate (2,) complex, rad/s·s."""
    phase = 2.0 * np.pi * (t[a:b] - t[a]) / (t[b] - t[a])
    dt = np.gradient(t[a:b])
    k = keep[a:b]
    return np.sum((w_h[a:b][k] * (np.exp(-1j * phase[k]) * dt[k])[:, None]), axis=0)


def obliquity_axis(t, gyro, bias, q_g_sensor, walking: WalkingData, strides,
                   th: GaitThresholds = GaitThresholds()) -> ObliquityAxis | None:
    """Find the pelvis's antero-posterior axis from its rotation at the stride frequency.

    Per stride, the first Fourier coefficient (over the stride's own duration) of the
    horizontal rate in ``G``; the tilt's two cycles a stride are orthogonal to it. The axis is
    the principal direction of the coefficients' real second moment ``Re(c cᴴ)`` summed over
    strides; its share of the trace is the list's share (a list out of phase with a tilt at
    the stride frequency makes the rotation elliptical and lowers it).

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Pelvis sensor rate, rad/s, sensor frame (NaN where missing).
    bias : ndarray, shape (3,)
        Gyro bias, rad/s.
    q_g_sensor : Rotation
        The sensor in its gravity-aligned standing frame ``G``.
    walking : WalkingData
        Walking found (:func:`calibration.gait_walking.walking_data`); turns are left out.
    strides : list of (int, int)
        One leg's strides (index ranges, each a whole gait cycle).
    th : GaitThresholds, optional

    Returns
    -------
    ObliquityAxis or None
        None with fewer than ``min_strides`` strides mostly outside turns, or no horizontal
        rotation at the stride frequency.
    """
    straight = walking.mask & ~walking.turn
    ok = np.all(np.isfinite(gyro), axis=1)
    # Strides mostly outside turns count (a short walk's turn margins clip the strides next to
    # them); only their straight samples are summed.
    use = [(a, b) for a, b in strides if b - a > 4 and np.mean(straight[a:b] & ok[a:b]) >= 0.7]
    if len(use) < th.min_strides:
        return None
    w_h = q_g_sensor.apply(np.where(ok[:, None], gyro - bias, 0.0))[:, :2]
    moments = []
    for a, b in use:
        c = _first_harmonic(t, w_h, a, b, straight & ok)
        moments.append(np.real(np.outer(c, np.conj(c))))
    total = np.sum(moments, axis=0)
    evals, evecs = np.linalg.eigh(total)
    if evals[-1] <= 0.0:
        return None
    psi = float(np.arctan2(evecs[1, -1], evecs[0, -1]))
    share = float(np.clip(evals[-1] / max(np.sum(evals), 1e-300), 1e-6, 1.0))
    per = np.array([np.arctan2(v[1, -1], v[0, -1]) for v in (np.linalg.eigh(m)[1] for m in moments)])
    keep = np.abs(_axial_diff(per, psi)) <= np.radians(th.stride_gate_deg)
    if np.count_nonzero(keep) < th.min_strides:
        return None
    _, sd = _axial_mean(per[keep])
    n = int(np.count_nonzero(keep))
    model = float(np.degrees(np.arctan(np.sqrt((1.0 - share) / share))) / np.sqrt(3.0))
    unc = float(np.sqrt((np.degrees(sd) / np.sqrt(n)) ** 2 + model ** 2 + th.obliquity_floor_deg ** 2))
    return ObliquityAxis(psi, share, float(np.degrees(sd)), n, model, unc)


def combine_with_progression(progression_heading: float, progression_unc_deg: float, axis: ObliquityAxis,
                             gate: float = 3.0) -> tuple:
    """Weighted mean of the progression's heading and the list's axis, signed by the progression.

    Their disagreement scales the combined σ (by √χ², never down); beyond ``gate`` combined
    σ the axis is left out and the progression's heading and σ are returned.

    Parameters
    ----------
    progression_heading : float
        Heading of the pelvis's x axis in ``G`` from the direction of progression, rad.
    progression_unc_deg : float
        Its 1 σ, degrees.
    axis : ObliquityAxis

    Returns
    -------
    heading : float
        Rad, in (-π, π].
    uncertainty_deg : float
        1 σ, degrees.
    axis_heading : float
        The list's axis as a heading (the progression's side of it), rad.
    used : bool
        Whether the axis entered the mean.
    """
    h_axis = float(progression_heading + _axial_diff(axis.psi, progression_heading))
    d = float(np.angle(np.exp(1j * (h_axis - progression_heading))))
    chi2 = np.degrees(d) ** 2 / (progression_unc_deg ** 2 + axis.uncertainty_deg ** 2)
    h_axis = float(np.angle(np.exp(1j * h_axis)))
    if chi2 > gate ** 2:
        return float(progression_heading), float(progression_unc_deg), h_axis, False
    w_p, w_a = progression_unc_deg ** -2, axis.uncertainty_deg ** -2
    heading = _weighted_heading([progression_heading, h_axis], [w_p, w_a])
    return heading, float((w_p + w_a) ** -0.5 * np.sqrt(max(1.0, chi2))), h_axis, True
