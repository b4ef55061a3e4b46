"""Agreement metrics between an estimated and a reference joint angle (pure numpy).

All functions take two 1-D arrays of the same length sampled at the same instants
(after :mod:`validation.alignment`), in any one unit; the ``*_deg`` keys of
:func:`agreement` are in degrees because the inputs given to it are radians.
Pairs where either value is NaN are excluded and counted (``n`` is the number of
pairs used).

Sign of differences: always **estimate − reference** (a positive bias means the
IMU system reads more flexion than the optical reference).

Pearson's r is computed exactly as eq. 17 of the thesis (section 4.3)::

    P(A, B) = 1/(N−1) · Σ_i ((A_i − μ_A)/σ_A) · ((B_i − μ_B)/σ_B)

with σ the *sample* standard deviation (N−1 denominator); with that σ the
expression equals the usual product-moment coefficient (``numpy.corrcoef``).

Bland-Altman (Bland & Altman 1986): bias = mean(d), limits of agreement
bias ± 1.96·SD(d), SD with N−1, d = estimate − reference.

"Offset removed" variants subtract the constant mean difference from the estimate
before computing the metric (a mounting or static-posture offset is not counted):
r is unchanged, bias becomes 0, RMSE becomes the (N-denominator) SD of d.
"""
from __future__ import annotations

import math

import numpy as np

LOA_Z = 1.96  # two-sided 95 % of a normal distribution

__all__ = ["paired_finite", "pearson_r", "rmse", "mae", "bland_altman", "agreement",
           "range_of_motion", "rom_errors", "LOA_Z"]


def paired_finite(estimate, reference):
    """The pairs where both values are finite: ``(estimate[m], reference[m], m)``.

    Raises ValueError when the shapes differ (an alignment bug, not bad data).
    """
    a = np.asarray(estimate, dtype=float).ravel()
    b = np.asarray(reference, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"estimate and reference differ in length: {a.size} vs {b.size}")
    mask = np.isfinite(a) & np.isfinite(b)
    return a[mask], b[mask], mask


def pearson_r(a, b) -> float:
    """Pearson's r by the thesis's eq. 17 (dimensionless, NaN pairs excluded).

    Returns NaN when fewer than 3 pairs remain or either signal is constant
    (r is undefined then; the caller reports it, it is never replaced by 0).
    """
    a, b, _ = paired_finite(a, b)
    n = a.size
    if n < 3:
        return math.nan
    sd_a, sd_b = a.std(ddof=1), b.std(ddof=1)
    if not (sd_a > 0.0 and sd_b > 0.0):
        return math.nan
    z_a = (a - a.mean()) / sd_a
    z_b = (b - b.mean()) / sd_b
    r = float(np.sum(z_a * z_b) / (n - 1))
    return max(-1.0, min(1.0, r))  # rounding can leave |r| a hair above 1


def rmse(estimate, reference) -> float:
    """Root-mean-square of estimate − reference (input unit); NaN if no pair."""
    a, b, _ = paired_finite(estimate, reference)
    return float(np.sqrt(np.mean((a - b) ** 2))) if a.size else math.nan


def mae(estimate, reference) -> float:
    """Mean absolute difference (input unit); NaN if no pair."""
    a, b, _ = paired_finite(estimate, reference)
    return float(np.mean(np.abs(a - b))) if a.size else math.nan


def bland_altman(estimate, reference) -> dict:
    """Bland-Altman statistics of d = estimate − reference (input unit).

    Returns ``bias`` (mean d), ``sd`` (N−1), ``loa_low``/``loa_high``
    (bias ∓ 1.96·sd) and ``n``. NaN statistics with fewer than 2 pairs.
    """
    a, b, _ = paired_finite(estimate, reference)
    d = a - b
    n = int(d.size)
    if n < 2:
        return {"bias": math.nan, "sd": math.nan, "loa_low": math.nan, "loa_high": math.nan, "n": n}
    bias = float(d.mean())
    sd = float(d.std(ddof=1))
    return {"bias": bias, "sd": sd, "loa_low": bias - LOA_Z * sd, "loa_high": bias + LOA_Z * sd, "n": n}


def agreement(estimate_rad, reference_rad) -> dict:
    """Every agreement metric of one joint, inputs in radians, outputs in degrees.

    Returns ``{'raw': {...}, 'offset_removed': {...}, 'n': int, 'offset_deg': float}``
    where each inner dict has ``r``, ``rmse_deg``, ``mae_deg``, ``bias_deg``,
    ``sd_deg``, ``loa_low_deg``, ``loa_high_deg``. ``raw`` compares the signals as
    they are; ``offset_removed`` first subtracts the mean difference
    (``offset_deg``) from the estimate.
    """
    a, b, _ = paired_finite(np.degrees(estimate_rad), np.degrees(reference_rad))
    offset = float(np.mean(a - b)) if a.size else math.nan
    out = {"n": int(a.size), "offset_deg": offset}
    for key, est in (("raw", a), ("offset_removed", a - (offset if a.size else 0.0))):
        ba = bland_altman(est, b)
        out[key] = {"r": pearson_r(est, b), "rmse_deg": rmse(est, b), "mae_deg": mae(est, b),
                    "bias_deg": ba["bias"], "sd_deg": ba["sd"],
                    "loa_low_deg": ba["loa_low"], "loa_high_deg": ba["loa_high"]}
    return out


def range_of_motion(angle, cycles) -> np.ndarray:
    """Range of motion (max − min, input unit) of ``angle`` in each cycle.

    ``cycles`` is a sequence of ``(start_idx, end_idx)`` (end exclusive). A cycle
    with any NaN sample gets NaN (a gap hides the true extreme).
    """
    angle = np.asarray(angle, dtype=float)
    out = np.full(len(cycles), math.nan)
    for k, (i0, i1) in enumerate(cycles):
        seg = angle[i0:i1]
        if seg.size >= 2 and np.all(np.isfinite(seg)):
            out[k] = float(seg.max() - seg.min())
    return out


def rom_errors(estimate_rad, reference_rad, cycles) -> dict:
    """Per-stride range of motion of both systems and its error, in degrees.

    Returns ``rom_estimate_deg``, ``rom_reference_deg``, ``rom_error_deg``
    (estimate − reference, per cycle, lists) and their summary (mean, SD with N−1,
    mean absolute error) over the cycles where both are defined.
    """
    est = range_of_motion(np.degrees(estimate_rad), cycles)
    ref = range_of_motion(np.degrees(reference_rad), cycles)
    err = est - ref
    ok = np.isfinite(err)
    n = int(ok.sum())
    return {
        "rom_estimate_deg": est.tolist(), "rom_reference_deg": ref.tolist(), "rom_error_deg": err.tolist(),
        "n_cycles": n,
        "rom_estimate_mean_deg": float(est[ok].mean()) if n else math.nan,
        "rom_reference_mean_deg": float(ref[ok].mean()) if n else math.nan,
        "rom_error_mean_deg": float(err[ok].mean()) if n else math.nan,
        "rom_error_sd_deg": float(err[ok].std(ddof=1)) if n >= 2 else math.nan,
        "rom_error_mae_deg": float(np.abs(err[ok]).mean()) if n else math.nan,
    }
