"""Time alignment of two unsynchronised angle recordings (pure numpy).

Clock model: the two systems run on independent clocks that differ by a constant
offset. ``lag_s`` is that offset: a reference sample stamped ``t_ref`` on the
reference's clock happened at ``t_ref + lag_s`` on the estimate's clock (the ROS
``header.stamp`` time base), so ``estimate(t) ≈ reference(t − lag_s)``. A
reference on the same clock (the simulator's ground truth) has ``lag_s ≈ 0``
plus whatever delay the estimator adds.

The lag is the maximum of the normalised cross-correlation of the joints both
recordings share, each resampled to one uniform rate and z-scored; per lag the
correlation is Pearson's r over the overlapping valid samples only (its own means
and SDs), so NaN gaps, a reference that also covers the calibration phases, and the
shrinking overlap at large lags do not bias it. The joints whose own peak
reaches ``MIN_PEAK_R`` are averaged (a joint the estimator gets wrong would only add
noise to a lag that is common to all); when none does, all are. Gait is nearly periodic: a
shift by one stride also correlates well. The search therefore reports the best
competing peak outside the main lobe and calls the result *clear* only when the
main peak is high enough and beats the competitor by a margin; otherwise the
caller must get the lag from elsewhere (``--lag``, a sync trigger) or bound the
search (``max_lag_s``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# A clear lag needs a main peak of at least this correlation ...
MIN_PEAK_R = 0.5
# ... that beats every peak outside its own lobe by at least this much.
MIN_PEAK_MARGIN = 0.02

__all__ = ["LagResult", "LagSearchError", "median_rate_hz", "resample", "uniform_grid",
           "estimate_lag", "overlap_span", "MIN_PEAK_R", "MIN_PEAK_MARGIN"]


class LagSearchError(ValueError):
    """The lag cannot be searched at all (no shared joint, too little overlap)."""


@dataclass
class LagResult:
    """Outcome of a lag search. Times in seconds, correlations dimensionless."""

    lag_s: float
    peak_r: float
    competitor_r: float            # best correlation outside the main lobe (NaN: none)
    competitor_lag_s: float
    clear: bool
    message: str                   # one line saying what was found
    search_lo_s: float
    search_hi_s: float
    joints: tuple = ()
    lags_s: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)
    curve_r: np.ndarray = field(default_factory=lambda: np.zeros(0), repr=False)

    def as_dict(self) -> dict:
        return {"lag_s": self.lag_s, "peak_r": self.peak_r, "competitor_r": self.competitor_r,
                "competitor_lag_s": self.competitor_lag_s, "clear": self.clear,
                "message": self.message, "search_lo_s": self.search_lo_s,
                "search_hi_s": self.search_hi_s, "joints": list(self.joints)}


def median_rate_hz(t) -> float:
    """Nominal sample rate (Hz) from the median positive step of timestamps ``t`` (s)."""
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[dt > 0]
    if dt.size == 0:
        raise ValueError("fewer than two distinct timestamps")
    return float(1.0 / np.median(dt))


def uniform_grid(t0: float, t1: float, rate_hz: float) -> np.ndarray:
    """Instants ``t0, t0 + 1/rate, ...`` not after ``t1`` (s)."""
    n = int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(max(n, 0)) / rate_hz


def resample(t, x, grid, max_gap_s: float) -> np.ndarray:
    """Linear interpolation of ``x(t)`` at ``grid`` without bridging gaps.

    ``t`` (N,) strictly increasing seconds, ``x`` (N,). A grid instant gets NaN
    when it lies outside ``t``, when either neighbouring sample is NaN, or when the
    neighbours are more than ``max_gap_s`` apart (a hole in the recording).
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    grid = np.asarray(grid, dtype=float)
    out = np.full(grid.shape, np.nan)
    if t.size < 2 or grid.size == 0:
        return out
    i0 = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 2)
    i1 = i0 + 1
    span = t[i1] - t[i0]
    w = (grid - t[i0]) / span
    inside = (w >= -1e-6) & (w <= 1.0 + 1e-6)
    ok = inside & (span <= max_gap_s)
    val = x[i0] + (x[i1] - x[i0]) * np.clip(w, 0.0, 1.0)
    # An exact hit on a valid sample is valid whatever its neighbours (NaN or far away).
    exact0 = inside & (np.abs(w) <= 1e-6) & np.isfinite(x[i0])
    exact1 = inside & (np.abs(w - 1.0) <= 1e-6) & np.isfinite(x[i1])
    out[ok] = val[ok]
    out[exact0] = x[i0][exact0]
    out[exact1] = x[i1][exact1]
    return out


def overlap_span(t_est, t_ref, lag_s: float):
    """Common span ``(start, end)`` on the estimate's clock, or None if disjoint."""
    lo = max(float(t_est[0]), float(t_ref[0]) + lag_s)
    hi = min(float(t_est[-1]), float(t_ref[-1]) + lag_s)
    return (lo, hi) if hi > lo else None


def _zscore(x):
    m = np.isfinite(x)
    z = np.zeros_like(x)
    if m.sum() >= 3 and np.std(x[m]) > 0:
        z[m] = (x[m] - x[m].mean()) / x[m].std()
    else:
        m[:] = False
    return z, m.astype(float)


def _xcorr(a, b):
    """``c[k] = Σ_i a[i]·b[i−k]`` for k = −(len(b)−1) … len(a)−1, via FFT."""
    n = a.size + b.size - 1
    nfft = 1 << (n - 1).bit_length()
    fa = np.fft.rfft(a, nfft)
    fb = np.fft.rfft(b[::-1], nfft)
    full = np.fft.irfft(fa * fb, nfft)[:n]
    return full  # index j ↔ k = j − (len(b) − 1)


def estimate_lag(t_est, est, t_ref, ref, *, rate_hz: float, max_lag_s: float | None = None,
                 min_overlap_fraction: float = 0.5, joints=()) -> LagResult:
    """Clock offset ``lag_s`` (s) maximising the correlation of estimate and reference.

    ``t_est`` (N,), ``est`` (N, J) and ``t_ref`` (M,), ``ref`` (M, J): the same J
    joints in the same unit, each time array strictly increasing (s, own clock).
    The search covers every lag whose overlap holds at least
    ``min_overlap_fraction`` of the shorter recording's valid samples, further
    limited to ``|lag| ≤ max_lag_s`` when given. Raises :class:`LagSearchError`
    when no lag qualifies.
    """
    est = np.asarray(est, dtype=float).reshape(len(t_est), -1)
    ref = np.asarray(ref, dtype=float).reshape(len(t_ref), -1)
    if est.shape[1] != ref.shape[1] or est.shape[1] == 0:
        raise LagSearchError("no joint shared by estimate and reference for the lag search")
    ge = uniform_grid(float(t_est[0]), float(t_est[-1]), rate_hz)
    gr = uniform_grid(float(t_ref[0]), float(t_ref[-1]), rate_hz)
    gap_e = 2.5 / median_rate_hz(t_est)
    gap_r = 2.5 / median_rate_hz(t_ref)
    size = ge.size + gr.size - 1
    k = np.arange(size) - (gr.size - 1)
    lags = (ge[0] - gr[0]) + k / rate_hz
    per_joint = []           # (index, curve, overlap count, valid_e, valid_r)
    for j in range(est.shape[1]):
        ze, me = _zscore(resample(t_est, est[:, j], ge, max(gap_e, 1.5 / rate_hz)))
        zr, mr = _zscore(resample(t_ref, ref[:, j], gr, max(gap_r, 1.5 / rate_hz)))
        if not me.any() or not mr.any():
            continue
        # Pearson r over the overlap at every lag, from sums that are cross-correlations.
        n = np.rint(_xcorr(me, mr))
        s_e, s_r = _xcorr(ze, mr), _xcorr(me, zr)
        s_ee, s_rr = _xcorr(ze * ze, mr), _xcorr(me, zr * zr)
        s_er = _xcorr(ze, zr)
        var = (n * s_ee - s_e ** 2) * (n * s_rr - s_r ** 2)
        with np.errstate(invalid="ignore", divide="ignore"):
            curve = np.where((n >= 3) & (var > 1e-9 * np.maximum(n, 1) ** 4),
                             (n * s_er - s_e * s_r) / np.sqrt(np.abs(var)), np.nan)
        per_joint.append((j, np.clip(curve, -1.0, 1.0), n, me.sum(), mr.sum()))
    if not per_joint:
        raise LagSearchError("every shared joint is constant or NaN in one recording")
    valid_e = max(p[3] for p in per_joint)
    valid_r = max(p[4] for p in per_joint)
    count = np.max([p[2] for p in per_joint], axis=0)
    need = min_overlap_fraction * min(valid_e, valid_r)
    allowed = count >= max(need, 3)
    if max_lag_s is not None:
        allowed &= np.abs(lags) <= max_lag_s
    if not allowed.any():
        rng = f" within ±{max_lag_s:g} s" if max_lag_s is not None else ""
        raise LagSearchError(f"no lag{rng} gives an overlap of {min_overlap_fraction:.0%} of the shorter recording")
    # The lag is common to every joint, but a joint the estimator gets wrong only adds
    # noise: combine the joints that correlate on their own, else all of them.
    peaks = [float(np.nanmax(np.where(allowed, p[1], np.nan))) for p in per_joint]
    chosen = [p for p, pk in zip(per_joint, peaks) if pk >= MIN_PEAK_R] or per_joint
    stack = np.stack([p[1] for p in chosen])
    with np.errstate(invalid="ignore"):
        total = np.nansum(stack, axis=0)
        used = np.isfinite(stack).sum(axis=0)
        curve = np.where(allowed & (used > 0), total / np.maximum(used, 1), np.nan)
    allowed &= np.isfinite(curve)
    joints = tuple(joints[p[0]] for p in chosen) if joints else tuple(str(p[0]) for p in chosen)
    idx = np.flatnonzero(allowed)
    lo_i, hi_i = idx[0], idx[-1]
    best = int(idx[np.nanargmax(curve[idx])])
    peak = float(curve[best])
    # Sub-sample refinement: parabola through the peak and its neighbours.
    lag = float(lags[best])
    if lo_i < best < hi_i and np.isfinite(curve[best - 1]) and np.isfinite(curve[best + 1]):
        c0, c1, c2 = curve[best - 1], curve[best], curve[best + 1]
        denom = c0 - 2 * c1 + c2
        if denom < 0:
            lag += float(np.clip(0.5 * (c0 - c2) / denom, -0.5, 0.5)) / rate_hz
    # Main lobe: walk down from the peak to the first local minimum on each side.
    left = best
    while left > lo_i and curve[left - 1] <= curve[left]:
        left -= 1
    right = best
    while right < hi_i and curve[right + 1] <= curve[right]:
        right += 1
    outside = np.concatenate([np.arange(lo_i, left), np.arange(right + 1, hi_i + 1)])
    outside = outside[np.isfinite(curve[outside])] if outside.size else outside
    if outside.size:
        comp_i = int(outside[np.argmax(curve[outside])])
        comp_r, comp_lag = float(curve[comp_i]), float(lags[comp_i])
    else:
        comp_r, comp_lag = math.nan, math.nan
    margin = peak - comp_r if np.isfinite(comp_r) else math.inf
    search = f"searched {lags[lo_i]:.2f} … {lags[hi_i]:.2f} s"
    if peak < MIN_PEAK_R:
        clear = False
        msg = f"no clear correlation peak: best r = {peak:.2f} at lag {lag:.3f} s ({search})"
    elif margin < MIN_PEAK_MARGIN:
        clear = False
        msg = (f"no clear correlation peak: r = {peak:.3f} at lag {lag:.3f} s but r = {comp_r:.3f} at "
               f"{comp_lag:.3f} s ({search}; periodic gait: give the lag or bound the search)")
    else:
        clear = True
        comp = f", next peak r = {comp_r:.3f} at {comp_lag:.3f} s" if np.isfinite(comp_r) else ""
        msg = f"lag {lag:.3f} s, r = {peak:.3f}{comp} ({search}; from {', '.join(joints)})"
    return LagResult(lag_s=lag, peak_r=peak, competitor_r=comp_r, competitor_lag_s=comp_lag, clear=clear,
                     message=msg, search_lo_s=float(lags[lo_i]), search_hi_s=float(lags[hi_i]),
                     joints=tuple(joints), lags_s=lags[lo_i:hi_i + 1], curve_r=curve[lo_i:hi_i + 1])
