"""Agreement metrics between an estimated and a reference joint angle (pure numpy).

All functions take two 1-D arrays of the same length sampled at the same instants
(after :mod:`validation.alignment`), in any one unit; the ``*_deg`` keys of
:func:`agreement` are in degrees because the inputs given to it are radians.
Pairs where either value is NaN are excluded and counted (``n`` is the number of
pairs used). Differences are always **estimate − reference** (a positive bias means the
IMU system reads more flexion than the optical reference).

Pearson's r is eq. 17 of the thesis (section 4.3), :func:`pearson_r`; Bland-Altman
(Bland & Altman 1986), :func:`bland_altman`; the coefficient of multiple correlation
(Ferrari, Cutti & Cappello 2010, eq. 2, after Kadaba et al. 1989), :func:`cmc`; the
intraclass correlation ICC(2,1) (Shrout & Fleiss 1979; McGraw & Wong 1996), :func:`icc`.
"Offset removed" variants subtract the constant mean difference from the estimate before
computing the metric (a mounting or static-posture offset is not counted): r is unchanged,
bias becomes 0, RMSE becomes the (N-denominator) SD of d.
"""
from __future__ import annotations

import math

import numpy as np

LOA_Z = 1.96  # two-sided 95 % of a normal distribution

__all__ = ["paired_finite", "paired_differences", "pearson_r", "rmse", "mae", "bland_altman", "agreement",
           "range_of_motion", "rom_errors", "cmc", "icc", "LOA_Z"]


def paired_finite(estimate, reference):
    """Select the pairs where both values are finite.

    Parameters
    ----------
    estimate, reference : array_like, shape (N,)
        Signals in any one unit.

    Returns
    -------
    estimate, reference : ndarray, shape (M,)
        The finite pairs.
    mask : ndarray of bool, shape (N,)
        Which pairs were kept.

    Raises
    ------
    ValueError
        When the shapes differ (an alignment bug, not bad data).
    """
    a = np.asarray(estimate, dtype=float).ravel()
    b = np.asarray(reference, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"estimate and reference differ in length: {a.size} vs {b.size}")
    mask = np.isfinite(a) & np.isfinite(b)
    return a[mask], b[mask], mask


def pearson_r(a, b) -> float:
    """Compute Pearson's r by the thesis's eq. 17 (dimensionless, NaN pairs excluded).

    ::

        P(A, B) = 1/(N−1) · Σ_i ((A_i − μ_A)/σ_A) · ((B_i − μ_B)/σ_B)

    with σ the *sample* standard deviation (N−1 denominator); with that σ the expression
    equals the usual product-moment coefficient (``numpy.corrcoef``).

    Parameters
    ----------
    a, b : array_like, shape (N,)
        Signals in any one unit; pairs with a NaN are left out (:func:`paired_finite`).

    Returns
    -------
    float
        r in [-1, 1]; NaN when fewer than 3 pairs remain or either signal is constant (r is
        undefined then; the caller reports it, it is never replaced by 0).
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


def paired_differences(estimate, reference) -> np.ndarray:
    """Compute ``estimate − reference`` over the pairs where both values are finite.

    Parameters
    ----------
    estimate, reference
        See :func:`paired_finite`.

    Returns
    -------
    ndarray, shape (M,)
        The differences, in the input unit; empty if no pair.
    """
    a, b, _ = paired_finite(estimate, reference)
    return a - b


def rmse(estimate, reference) -> float:
    """Compute the root-mean-square of estimate − reference (of :func:`paired_differences`).

    Parameters
    ----------
    estimate, reference : array_like, shape (N,)
        Signals in any one unit; pairs with a NaN are left out.

    Returns
    -------
    float
        In the input unit; NaN if no pair.
    """
    d = paired_differences(estimate, reference)
    return float(np.sqrt(np.mean(d ** 2))) if d.size else math.nan


def mae(estimate, reference) -> float:
    """Compute the mean absolute difference of estimate and reference (of :func:`paired_differences`).

    Parameters
    ----------
    estimate, reference : array_like, shape (N,)
        As in :func:`rmse`.

    Returns
    -------
    float
        In the input unit; NaN if no pair.
    """
    d = paired_differences(estimate, reference)
    return float(np.mean(np.abs(d))) if d.size else math.nan


def bland_altman(estimate, reference) -> dict:
    """Compute the Bland-Altman statistics of ``d = estimate − reference`` (Bland & Altman 1986).

    Parameters
    ----------
    estimate, reference
        See :func:`paired_differences`, whose result is ``d``.

    Returns
    -------
    dict
        ``bias`` (mean d), ``sd`` (N−1 denominator), ``loa_low``/``loa_high``
        (bias ∓ 1.96·sd), all in the input unit, and ``n``. NaN statistics with fewer than 2 pairs.
    """
    d = paired_differences(estimate, reference)
    n = int(d.size)
    if n < 2:
        return {"bias": math.nan, "sd": math.nan, "loa_low": math.nan, "loa_high": math.nan, "n": n}
    bias = float(d.mean())
    sd = float(d.std(ddof=1))
    return {"bias": bias, "sd": sd, "loa_low": bias - LOA_Z * sd, "loa_high": bias + LOA_Z * sd, "n": n}


def agreement(estimate_rad, reference_rad) -> dict:
    """Compute every agreement metric of one joint.

    ``raw`` compares the signals as they are; ``offset_removed`` first subtracts the mean
    difference (``offset_deg``) from the estimate.

    Parameters
    ----------
    estimate_rad, reference_rad : array_like, shape (N,)
        Joint angle, rad.

    Returns
    -------
    dict
        ``{'raw': {...}, 'offset_removed': {...}, 'n': int, 'offset_deg': float}``, each inner
        dict with ``r``, ``rmse_deg``, ``mae_deg``, ``bias_deg``, ``sd_deg``, ``loa_low_deg``,
        ``loa_high_deg`` (degrees).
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
    """Compute the range of motion (max − min) of ``angle`` in each cycle.

    Parameters
    ----------
    angle : array_like, shape (N,)
        Signal in any one unit.
    cycles : sequence of (int, int)
        ``(start_idx, end_idx)``, end exclusive.

    Returns
    -------
    ndarray, shape (C,)
        In the input unit; NaN for a cycle with any NaN sample (a gap hides the true extreme).
    """
    angle = np.asarray(angle, dtype=float)
    out = np.full(len(cycles), math.nan)
    for k, (i0, i1) in enumerate(cycles):
        seg = angle[i0:i1]
        if seg.size >= 2 and np.all(np.isfinite(seg)):
            out[k] = float(seg.max() - seg.min())
    return out


def rom_errors(estimate_rad, reference_rad, cycles) -> dict:
    """Compute the per-stride range of motion of both systems and its error.

    Parameters
    ----------
    estimate_rad, reference_rad : array_like, shape (N,)
        Joint angle, rad.
    cycles
        See :func:`range_of_motion`.

    Returns
    -------
    dict
        ``rom_estimate_deg``, ``rom_reference_deg``, ``rom_error_deg`` (estimate − reference,
        per cycle, lists, degrees) and their summary (mean, SD with N−1, mean absolute error)
        over the cycles where both are defined.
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


def cmc(waveforms) -> float:
    """Compute the coefficient of multiple correlation of waveforms (Ferrari et al. 2010, eq. 2).

    Ferrari, Cutti & Cappello (2010, Gait & Posture 31:540–542) extend Kadaba et al.'s (1989,
    J Orthop Res 7:849–860) within-subject CMC of repeated gait cycles to G waveforms measured
    synchronously by G systems over S strides of F time-normalised frames::

        CMC = sqrt(1 − [Σ_s Σ_g Σ_f (Y_sgf − Ȳ_sf)² / (S·F·(G−1))]
                     / [Σ_s Σ_g Σ_f (Y_sgf − Ȳ_s)²  / (S·(G·F−1))])

    Ȳ_sf is the mean over the G systems of frame f of stride s, Ȳ_s the mean of stride s over
    systems and frames. With G = 1 system and the cycles as the repetitions it is Kadaba's
    within-day CMC. When the ratio exceeds 1 the square root is imaginary and the CMC undefined
    (Ferrari et al. point out it happens for waveforms of very different shape or a large offset).

    Parameters
    ----------
    waveforms : array_like, shape (S, G, F) or (G, F)
        S strides, G systems (or repetitions), F time-normalised frames, any one unit.
        A 2-D input is one stride (S = 1): G waveforms of F frames, e.g. Kadaba's
        within-day CMC with the cycles as the G repetitions.

    Returns
    -------
    float
        CMC (dimensionless, ≤ 1; 1 for identical waveforms). NaN when undefined: a
        stride with any NaN frame is left out; fewer than one complete stride, G < 2,
        F < 2, all waveforms constant and equal (0/0), or a ratio above 1 (imaginary
        root).
    """
    y = np.asarray(waveforms, dtype=float)
    if y.ndim == 2:
        y = y[None]
    if y.ndim != 3:
        raise ValueError(f"waveforms must be (S, G, F) or (G, F), got shape {y.shape}")
    y = y[np.all(np.isfinite(y), axis=(1, 2))]
    s, g, f = y.shape
    if s == 0 or g < 2 or f < 2:
        return math.nan
    within = np.sum((y - y.mean(axis=1, keepdims=True)) ** 2) / (s * f * (g - 1))
    total = np.sum((y - y.mean(axis=(1, 2), keepdims=True)) ** 2) / (s * (g * f - 1))
    if not total > 0.0:
        return math.nan
    ratio = within / total
    return math.sqrt(1.0 - ratio) if ratio <= 1.0 else math.nan


def icc(ratings) -> dict:
    """Compute intraclass correlations of n targets rated by k raters (Shrout & Fleiss 1979).

    ICC(2,1): two-way random effects, absolute agreement, single measurement — Shrout &
    Fleiss (1979, Psychol Bull 86:420–428), case 2; McGraw & Wong (1996, Psychol Methods
    1:30–46), ICC(A,1). From the two-way ANOVA mean squares BMS (targets), JMS (raters) and
    EMS (residual)::

        ICC(2,1) = (BMS − EMS) / (BMS + (k−1)·EMS + k·(JMS − EMS)/n)

    and ICC(3,1) = (BMS − EMS)/(BMS + (k−1)·EMS) (consistency, Shrout & Fleiss case 3).
    Samples of a waveform are not independent, so these are descriptive values, not a basis
    for the ANOVA's confidence intervals.

    Parameters
    ----------
    ratings : array_like, shape (n, k)
        Row i: the k raters' (systems') values of target i (sample), any one unit.
        Rows with a NaN are left out.

    Returns
    -------
    dict
        ``icc_2_1`` (two-way random, absolute agreement, single measure; McGraw &
        Wong's ICC(A,1)), ``icc_3_1`` (two-way mixed, consistency), the mean squares
        ``bms`` (between targets), ``jms`` (between raters), ``ems`` (residual), in the
        input unit squared, and ``n``, ``k``. NaN ICCs with fewer than 2 targets, fewer
        than 2 raters or a zero denominator.
    """
    x = np.asarray(ratings, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"ratings must be (n targets, k raters), got shape {x.shape}")
    x = x[np.all(np.isfinite(x), axis=1)]
    n, k = x.shape
    out = {"icc_2_1": math.nan, "icc_3_1": math.nan, "bms": math.nan, "jms": math.nan, "ems": math.nan,
           "n": int(n), "k": int(k)}
    if n < 2 or k < 2:
        return out
    grand = x.mean()
    ss_targets = k * np.sum((x.mean(axis=1) - grand) ** 2)
    ss_raters = n * np.sum((x.mean(axis=0) - grand) ** 2)
    ss_error = np.sum((x - grand) ** 2) - ss_targets - ss_raters
    bms, jms = ss_targets / (n - 1), ss_raters / (k - 1)
    ems = max(ss_error, 0.0) / ((n - 1) * (k - 1))   # rounding can leave a hair below 0
    out.update(bms=float(bms), jms=float(jms), ems=float(ems))
    den2 = bms + (k - 1) * ems + k * (jms - ems) / n
    den3 = bms + (k - 1) * ems
    if den2 > 0.0:
        out["icc_2_1"] = float((bms - ems) / den2)
    if den3 > 0.0:
        out["icc_3_1"] = float((bms - ems) / den3)
    return out
