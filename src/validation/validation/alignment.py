"""Time alignment of two unsynchronised angle recordings (pure numpy).

Clock model: the two systems run on independent clocks that differ by an offset and
may run at slightly different rates (crystal tolerances are tens of ppm; 100 ppm is
60 ms over 10 minutes). A reference sample stamped ``t_ref`` on the reference's clock
happened at ::

    t_est = t_ref + lag_s + drift · (t_ref − anchor_s)

on the estimate's clock (the ROS ``header.stamp`` time base): ``lag_s`` is the offset
at the reference instant ``anchor_s`` (its first sample) and ``drift`` the relative
rate difference (dimensionless; reported in ppm). With ``drift = 0`` this is a
constant offset and ``estimate(t) ≈ reference(t − lag_s)``. A reference on the same
clock (the simulator's ground truth) has ``lag_s ≈ 0`` plus whatever delay the
estimator adds, and no drift.

:func:`estimate_lag` finds the lag by cross-correlation, :func:`estimate_drift` the drift
from windowed lags; their docstrings give the method.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

# A clear lag needs a main peak of at least this correlation ...
MIN_PEAK_R = 0.5
# ... that beats every peak outside its own lobe by at least this much, or by a quarter
# of it when the competitor leaves at least RESIDUAL_RATIO times the main peak's
# unexplained variance (1 − r is proportional to the residual of the best linear fit:
# r = 0.999 against 0.980 is a 20-fold better match, though only 0.019 higher).
MIN_PEAK_MARGIN = 0.02
RESIDUAL_RATIO = 2.0

# Drift: windows of at least this length (s) ...
MIN_DRIFT_WINDOW_S = 10.0
# ... whose usable centres span at least this (s), else no drift is estimated.
MIN_DRIFT_SPAN_S = 20.0

__all__ = ["LagResult", "LagSearchError", "ClockModel", "median_rate_hz", "resample", "uniform_grid",
           "estimate_lag", "estimate_drift", "overlap_span", "MIN_PEAK_R", "MIN_PEAK_MARGIN",
           "RESIDUAL_RATIO"]


class LagSearchError(ValueError):
    """The lag cannot be searched at all (no shared joint, too little overlap)."""


@dataclass
class LagResult:
    """Hold the outcome of a lag search. Times in seconds, correlations dimensionless.

    Attributes
    ----------
    lag_s : float
        Lag of the main peak, s.
    peak_r : float
        Correlation at the main peak.
    competitor_r, competitor_lag_s : float
        Best correlation outside the main lobe and its lag, s (NaN: none).
    clear : bool
        Whether the main peak is high enough and beats the competitor by the margin.
    message : str
        One line saying what was found.
    search_lo_s, search_hi_s : float
        Range of lags searched, s.
    joints : tuple of str
        Joints averaged into the curve.
    lags_s : ndarray, shape (L,)
        Lags of the correlation curve, s.
    curve_r : ndarray, shape (L,)
        Correlation at each lag.
    """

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
        """Return the result without the curve, as a JSON-ready dict."""
        return {"lag_s": self.lag_s, "peak_r": self.peak_r, "competitor_r": self.competitor_r,
                "competitor_lag_s": self.competitor_lag_s, "clear": self.clear,
                "message": self.message, "search_lo_s": self.search_lo_s,
                "search_hi_s": self.search_hi_s, "joints": list(self.joints)}


def median_rate_hz(t) -> float:
    """Compute the nominal sample rate from the median positive step of timestamps.

    Parameters
    ----------
    t : array_like, shape (N,)
        Timestamps, s.

    Returns
    -------
    float
        Rate, Hz.
    """
    dt = np.diff(np.asarray(t, dtype=float))
    dt = dt[dt > 0]
    if dt.size == 0:
        raise ValueError("fewer than two distinct timestamps")
    return float(1.0 / np.median(dt))


def uniform_grid(t0: float, t1: float, rate_hz: float) -> np.ndarray:
    """Build the instants ``t0, t0 + 1/rate, ...`` not after ``t1``.

    Parameters
    ----------
    t0, t1 : float
        First and last allowed instant, s.
    rate_hz : float
        Grid rate, Hz.

    Returns
    -------
    ndarray, shape (M,)
        Instants, s.
    """
    n = int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1
    return t0 + np.arange(max(n, 0)) / rate_hz


def resample(t, x, grid, max_gap_s: float) -> np.ndarray:
    """Interpolate ``x(t)`` linearly at ``grid`` without bridging gaps.

    A grid instant gets NaN when it lies outside ``t``, when either neighbouring sample is NaN,
    or when the neighbours are more than ``max_gap_s`` apart (a hole in the recording).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s, strictly increasing.
    x : array_like, shape (N,)
        Values, any unit.
    grid : array_like, shape (M,)
        Instants to interpolate at, s.
    max_gap_s : float
        Largest step bridged, s.

    Returns
    -------
    ndarray, shape (M,)
        Values at ``grid``, same unit.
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
    """Find the common span of both recordings on the estimate's clock.

    Parameters
    ----------
    t_est : array_like, shape (N,)
        Estimate sample times, s.
    t_ref : array_like, shape (M,)
        Reference sample times on the reference's clock, s.
    lag_s : float
        Constant clock offset, s.

    Returns
    -------
    (float, float) or None
        ``(start, end)`` in s, or None if disjoint.
    """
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
    """Find the clock offset ``lag_s`` maximising the correlation of estimate and reference.

    The lag is the maximum of the normalised cross-correlation of the joints both recordings
    share, each resampled to one uniform rate and z-scored; per lag the correlation is
    Pearson's r over the overlapping valid samples only (its own means and SDs), so NaN gaps,
    a reference that also covers the calibration phases, and the shrinking overlap at large
    lags do not bias it. The joints whose own peak reaches ``MIN_PEAK_R`` are averaged (a joint
    the estimator gets wrong would only add noise to a lag that is common to all); when none
    does, all are. Gait is nearly periodic: a shift by one stride also correlates well. The
    search therefore reports the best competing peak outside the main lobe and calls the
    result *clear* only when the main peak is high enough and beats the competitor by a
    margin; otherwise the caller must get the lag from elsewhere (``--lag``, a sync trigger)
    or bound the search (``max_lag_s``). "Beats" means by ``MIN_PEAK_MARGIN`` in r, or by a
    quarter of that when the competitor's ``1 − r`` is at least ``RESIDUAL_RATIO`` times the
    main peak's (near r = 1 a small difference in r is a large one in residual).

    Parameters
    ----------
    t_est : array_like, shape (N,)
        Estimate sample times, s, own clock, strictly increasing.
    est : array_like, shape (N, J)
        Estimated joint angles.
    t_ref : array_like, shape (M,)
        Reference sample times, s, own clock, strictly increasing.
    ref : array_like, shape (M, J)
        Reference joint angles: the same J joints in the same unit.
    rate_hz : float
        Rate both are resampled to, Hz.
    max_lag_s : float, optional
        Limit ``|lag| ≤ max_lag_s``, s.
    min_overlap_fraction : float, optional
        Every lag searched keeps at least this share of the shorter recording's valid samples
        in the overlap.
    joints : sequence of str, optional
        Names of the J joints, for the result.

    Returns
    -------
    LagResult

    Raises
    ------
    LagSearchError
        When no lag qualifies.
    """
    lags, per_joint = _joint_curves(t_est, est, t_ref, ref, rate_hz)
    allowed = _allowed_lags(per_joint, lags, max_lag_s, min_overlap_fraction)
    curve, chosen, allowed = _combined_curve(per_joint, allowed)
    joints = tuple(joints[p[0]] for p in chosen) if joints else tuple(str(p[0]) for p in chosen)
    idx = np.flatnonzero(allowed)
    lo_i, hi_i = idx[0], idx[-1]
    best = int(idx[np.nanargmax(curve[idx])])
    peak = float(curve[best])
    lag = _refined_lag(curve, lags, best, lo_i, hi_i, rate_hz)
    comp_r, comp_lag = _competitor(curve, lags, best, lo_i, hi_i)
    search = f"searched {lags[lo_i]:.2f} … {lags[hi_i]:.2f} s"
    clear, msg = _verdict(peak, lag, comp_r, comp_lag, search, joints)
    return LagResult(lag_s=lag, peak_r=peak, competitor_r=comp_r, competitor_lag_s=comp_lag, clear=clear,
                     message=msg, search_lo_s=float(lags[lo_i]), search_hi_s=float(lags[hi_i]),
                     joints=tuple(joints), lags_s=lags[lo_i:hi_i + 1], curve_r=curve[lo_i:hi_i + 1])


def _joint_curves(t_est, est, t_ref, ref, rate_hz):
    """Per shared joint, Pearson's r between estimate and reference at every lag of the uniform grids.

    Returns the lags (s) and, per joint that varies in both recordings, ``(index, r per lag,
    overlapping valid samples per lag, valid estimate samples, valid reference samples)``.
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
    return lags, per_joint


def _allowed_lags(per_joint, lags, max_lag_s, min_overlap_fraction):
    """Mask of the lags within ``max_lag_s`` whose overlap keeps ``min_overlap_fraction`` of the shorter recording."""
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
    return allowed


def _combined_curve(per_joint, allowed):
    """Mean correlation per lag over the joints whose own peak reaches ``MIN_PEAK_R`` (else all).

    Returns the curve (NaN where not allowed), the joints used and the allowed lags with a
    finite correlation.
    """
    # The lag is common to every joint, but a joint the estimator gets wrong only adds
    # noise: combine the joints that correlate on their own, else all of them.
    with np.errstate(invalid="ignore"):
        peaks = [float(np.nanmax(np.where(allowed, p[1], np.nan), initial=-np.inf)) for p in per_joint]
    if not np.isfinite(peaks).any():
        raise LagSearchError("every shared joint is constant over the overlapping samples at every lag searched")
    chosen = [p for p, pk in zip(per_joint, peaks) if pk >= MIN_PEAK_R] or per_joint
    stack = np.stack([p[1] for p in chosen])
    with np.errstate(invalid="ignore"):
        total = np.nansum(stack, axis=0)
        used = np.isfinite(stack).sum(axis=0)
        curve = np.where(allowed & (used > 0), total / np.maximum(used, 1), np.nan)
    return curve, chosen, allowed & np.isfinite(curve)


def _refined_lag(curve, lags, best, lo_i, hi_i, rate_hz):
    """Lag of the peak at index ``best``, refined by a parabola through it and its neighbours (s)."""
    lag = float(lags[best])
    if lo_i < best < hi_i and np.isfinite(curve[best - 1]) and np.isfinite(curve[best + 1]):
        c0, c1, c2 = curve[best - 1], curve[best], curve[best + 1]
        denom = c0 - 2 * c1 + c2
        if denom < 0:
            lag += float(np.clip(0.5 * (c0 - c2) / denom, -0.5, 0.5)) / rate_hz
    return lag


def _competitor(curve, lags, best, lo_i, hi_i):
    """Correlation and lag (s) of the best peak outside the main lobe around ``best`` (NaN if none)."""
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
        return float(curve[comp_i]), float(lags[comp_i])
    return math.nan, math.nan


def _verdict(peak, lag, comp_r, comp_lag, search, joints):
    """Whether the peak is clear of its competitor (``MIN_PEAK_R``, ``MIN_PEAK_MARGIN``), and the one-line message."""
    margin = peak - comp_r if np.isfinite(comp_r) else math.inf
    if peak < MIN_PEAK_R:
        return False, f"no clear correlation peak: best r = {peak:.2f} at lag {lag:.3f} s ({search})"
    if margin < MIN_PEAK_MARGIN and not (margin >= 0.25 * MIN_PEAK_MARGIN
                                         and (1.0 - comp_r) >= RESIDUAL_RATIO * (1.0 - peak)):
        return False, (f"no clear correlation peak: r = {peak:.3f} at lag {lag:.3f} s but r = {comp_r:.3f} at "
                       f"{comp_lag:.3f} s ({search}; periodic gait: give the lag or bound the search)")
    comp = f", next peak r = {comp_r:.3f} at {comp_lag:.3f} s" if np.isfinite(comp_r) else ""
    return True, f"lag {lag:.3f} s, r = {peak:.3f}{comp} ({search}; from {', '.join(joints)})"


@dataclass
class ClockModel:
    """Map the reference clock to the estimate clock: ``t_est = t_ref + lag_s + drift·(t_ref − anchor_s)``.

    Attributes
    ----------
    lag_s : float
        Offset at ``anchor_s``, s.
    drift : float
        Relative rate difference, dimensionless (``drift_ppm`` = 1e6·drift).
    anchor_s : float
        Reference-clock instant where the offset is ``lag_s``, s.
    drift_se : float
        Standard error of ``drift`` from the fit (NaN with two windows, or when not estimated).
    drift_estimated : bool
    message : str
        Why the drift was not estimated, or what was found.
    windows : list of dict
        One per window searched: reference-clock centre ``t_ref_s``, found ``lag_s`` (NaN when
        unusable), ``peak_r`` and ``used``.
    """

    lag_s: float
    drift: float = 0.0
    anchor_s: float = 0.0
    drift_se: float = math.nan
    drift_estimated: bool = False
    message: str = ""
    windows: list = field(default_factory=list)

    @property
    def drift_ppm(self) -> float:
        """Return the drift in parts per million."""
        return 1e6 * self.drift

    def to_estimate_clock(self, t_ref):
        """Map reference-clock instants to the estimate's clock.

        Parameters
        ----------
        t_ref : float or ndarray
            Instants on the reference clock, s.

        Returns
        -------
        float or ndarray
            The same instants on the estimate clock, s.
        """
        t_ref = np.asarray(t_ref, dtype=float)
        return t_ref + self.lag_s + self.drift * (t_ref - self.anchor_s)

    def lag_at(self, t_ref) -> float:
        """Return the offset at a reference instant.

        Parameters
        ----------
        t_ref : float
            Instant on the reference clock, s.

        Returns
        -------
        float
            Offset, s.
        """
        return float(self.lag_s + self.drift * (float(t_ref) - self.anchor_s))

    def as_dict(self) -> dict:
        """Return the model as a JSON-ready dict (drift and its standard error in ppm)."""
        return {"lag_s": self.lag_s, "drift_ppm": self.drift_ppm,
                "drift_se_ppm": 1e6 * self.drift_se if np.isfinite(self.drift_se) else math.nan,
                "anchor_s": self.anchor_s, "drift_estimated": self.drift_estimated,
                "drift_message": self.message, "windows": list(self.windows)}


def estimate_drift(t_est, est, t_ref, ref, *, rate_hz: float, lag_s: float, window_s: float | None = None,
                   search_s: float = 0.25, anchor_s: float | None = None, lag_at_s: float | None = None) -> ClockModel:
    """Estimate the lag and a linear clock drift from windowed cross-correlation.

    After the global lag, the lag is searched again in windows along the overlap (each bounded
    to ±``search_s`` around the lag the earlier windows predict, far less than a stride, so the
    periodic ambiguity cannot return), and a straight line fitted through the windows' lags
    against their reference-clock centres: its slope is the drift, its value at ``anchor_s``
    the lag. Windows whose own correlation peak is below ``MIN_PEAK_R`` or on the edge of
    their search (standing, a gap) are left out and counted. Drift needs two usable windows
    whose centres are at least ``MIN_DRIFT_SPAN_S`` apart; otherwise it is not estimated
    (reported as such) and the constant lag stands. Never raises on bad windows.

    Parameters
    ----------
    t_est, est, t_ref, ref
        As for :func:`estimate_lag`.
    rate_hz : float
        Rate both are resampled to, Hz.
    lag_s : float
        The global (constant) lag already found, s.
    window_s : float, optional
        Window length, s; defaults to a quarter of the overlap, at least
        :data:`MIN_DRIFT_WINDOW_S` and at most 60 s. Windows overlap by half.
    search_s : float, optional
        Half-width of each window's search, s (keep it well under half a stride).
    anchor_s : float, optional
        Reference instant of the model's ``lag_s``, s; default the reference's first sample.
    lag_at_s : float, optional
        Reference instant where ``lag_s`` holds best, s (default the overlap's middle, as for
        a lag searched over the whole overlap): windows are searched outward from there.

    Returns
    -------
    ClockModel
        When the drift cannot be estimated it holds ``lag_s``, ``drift = 0`` and ``message``
        says why.
    """
    t_est = np.asarray(t_est, dtype=float)
    t_ref = np.asarray(t_ref, dtype=float)
    est = np.asarray(est, dtype=float).reshape(len(t_est), -1)
    ref = np.asarray(ref, dtype=float).reshape(len(t_ref), -1)
    anchor = float(t_ref[0]) if anchor_s is None else float(anchor_s)
    model = ClockModel(lag_s=float(lag_s), anchor_s=anchor)
    span = overlap_span(t_est, t_ref, lag_s)
    if span is None:
        model.message = "drift not estimated: no overlap at the global lag"
        return model
    lo_r, hi_r = span[0] - lag_s, span[1] - lag_s            # the overlap on the reference's clock
    overlap = hi_r - lo_r
    w = window_s if window_s is not None else float(np.clip(overlap / 4.0, MIN_DRIFT_WINDOW_S, 60.0))
    if overlap < w + MIN_DRIFT_SPAN_S:
        model.message = (f"drift not estimated: {overlap:.0f} s of overlap, needs {w + MIN_DRIFT_SPAN_S:.0f} s "
                         f"(windows of {w:.0f} s at least {MIN_DRIFT_SPAN_S:.0f} s apart)")
        return model
    n_win = int(math.floor((overlap - w) / (0.5 * w))) + 1
    starts = lo_r + np.linspace(0.0, overlap - w, n_win)
    # Windows are searched outward from where ``lag_s`` holds, each around the lag the
    # windows found so far predict (a line once there are two), so a drift that adds up
    # to more than the search bound over a long recording is still followed.
    where = 0.5 * (lo_r + hi_r) if lag_at_s is None else float(lag_at_s)
    centres, lags = [], []
    rows = [None] * n_win
    for idx in np.argsort(np.abs(starts + 0.5 * w - where), kind="stable"):
        a = starts[idx]
        b = a + w
        c = 0.5 * (a + b)
        if len(centres) >= 2:
            slope, icpt = np.polyfit(np.asarray(centres) - anchor, lags, 1)
            guess = float(icpt + slope * (c - anchor))
        else:
            guess = lags[0] if lags else float(lag_s)
        row = {"t_ref_s": float(c), "lag_s": math.nan, "peak_r": math.nan, "used": False}
        rows[idx] = row
        mr = (t_ref >= a) & (t_ref <= b)
        me = (t_est >= a + guess - search_s - 0.5) & (t_est <= b + guess + search_s + 0.5)
        if mr.sum() < 10 or me.sum() < 10:
            continue
        try:
            res = estimate_lag(t_est[me], est[me], t_ref[mr] + guess, ref[mr], rate_hz=rate_hz,
                               max_lag_s=search_s, min_overlap_fraction=0.8)
        except (LagSearchError, ValueError):
            continue
        row["peak_r"] = res.peak_r
        # A peak on the edge of the bounded search is no peak; a weak one is standing or noise.
        edge = min(abs(res.lag_s - res.search_lo_s), abs(res.search_hi_s - res.lag_s)) < 1.5 / rate_hz
        if res.peak_r >= MIN_PEAK_R and not edge:
            row["lag_s"] = float(guess + res.lag_s)
            row["used"] = True
            centres.append(row["t_ref_s"])
            lags.append(row["lag_s"])
    model.windows = rows
    used = len(centres)
    if used < 2 or max(centres) - min(centres) < MIN_DRIFT_SPAN_S:
        model.message = (f"drift not estimated: {used} of {len(model.windows)} windows of {w:.0f} s gave a clear "
                         f"lag" + (f", spanning {max(centres) - min(centres):.0f} s" if used >= 2 else "")
                         + f" (needs 2 spanning {MIN_DRIFT_SPAN_S:.0f} s)")
        return model
    x = np.asarray(centres) - anchor
    y = np.asarray(lags)
    design = np.column_stack([np.ones_like(x), x])
    coef, *_ = np.linalg.lstsq(design, y, rcond=None)
    se = math.nan
    if used >= 3:
        resid = y - design @ coef
        s2 = float(resid @ resid) / (used - 2)
        cov = s2 * np.linalg.inv(design.T @ design)
        se = float(math.sqrt(max(cov[1, 1], 0.0)))
    model.lag_s, model.drift, model.drift_se, model.drift_estimated = float(coef[0]), float(coef[1]), se, True
    end = float(t_ref[-1])
    se_txt = f" ± {1e6 * se:.0f}" if np.isfinite(se) else ""
    model.message = (f"drift {model.drift_ppm:+.0f}{se_txt} ppm from {used} of {len(model.windows)} windows of "
                     f"{w:.0f} s: lag {model.lag_s:.3f} s at the reference start, {model.lag_at(end):.3f} s at its end")
    return model
