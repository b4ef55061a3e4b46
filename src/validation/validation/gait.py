"""Gait events and cycle normalisation (numpy/scipy, no rclpy).

Initial contact (IC) from a shank (or foot) gyroscope (:func:`initial_contacts_from_gyro`):
the stride structure follows Aminian et al. (2002, J Biomech 35:689) and Salarian et al.
(2004, IEEE TBME 51:1434); the instant inside each stride is the onset of the heel-strike
impact transient (impact features of this kind are among those Falbriard et al. 2018, Front
Physiol 9:610, evaluated for foot-worn sensors; the rule and thresholds are this project's,
checked against the simulator's contacts). Without a gyroscope (an angle CSV estimate)
:func:`initial_contacts_from_knee` takes the knee's extension minimum after swing (Perry &
Burnfield 2010), labelled as such in every output.

:func:`normalise_cycles` time-normalises a signal per stride; :func:`normative_curve` gives
healthy adult mean sagittal curves (Perry & Burnfield 2010; Winter 2009) as a shape guide.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import butter, find_peaks, peak_widths, sosfiltfilt

from validation.alignment import resample

__all__ = ["GaitEvents", "sagittal_rate", "initial_contacts_from_gyro", "initial_contacts_from_knee",
           "strides", "normalise_cycles", "cycle_index_ranges", "normative_curve", "NORMATIVE_SOURCE"]

MIN_SWING_RATE = 1.0      # rad/s (57 °/s): a mid-swing peak is faster than this
# ... and briefer: swing lasts ≈ 40 % of a stride, its rate peak ≈ 0.3 s wide at half
# height (≈ 0.45 s in slow walking); calibration and exercise movements are slower.
MAX_SWING_HALF_WIDTH_S = 0.55
# The heel-strike transient has content up to ~30 Hz; more smoothing moves the
# detected minimum late, into loading response.
IC_CUTOFF_HZ = 30.0
# Heel-strike transient (step 4 of the module docstring).
TRANSIENT_HIGHPASS_HZ = 10.0
TRANSIENT_FRACTION = 0.5          # onset = first reach of this fraction of the burst maximum
TRANSIENT_MIN_RATIO = 3.0         # burst maximum / median high-pass level of the swing before it
TRANSIENT_BEFORE_S, TRANSIENT_AFTER_S = 0.15, 0.10   # search window around the post-swing minimum
MIN_STRIDE_S, MAX_STRIDE_S = 0.4, 3.0
NORMATIVE_SOURCE = ("Perry & Burnfield 2010; Winter 2009 (approximate key values, Fourier fit, "
                    "the shapes of the thesis's Fig. 3.12 after Hamill 2015)")


@dataclass
class GaitEvents:
    """Hold the initial contacts of one side and the strides between them. Times in s.

    Attributes
    ----------
    side : str
        ``'r'`` or ``'l'``.
    method : str
        ``'gyro:<segment>'`` or ``'knee-angle'``.
    ic_s : ndarray, shape (K,)
        Initial contact instants, s.
    strides : list of (float, float)
        Accepted strides ``(start_s, end_s)``.
    rejected : int
        Strides rejected by the duration rules.
    missed_ic : int
        Swing peaks without a negative peak after them.
    notes : list of str
        What was found or why nothing was.
    fallback_ic : int
        ICs at the post-swing minimum (no clear heel-strike transient).
    """

    side: str
    method: str                       # 'gyro:<segment>' or 'knee-angle'
    ic_s: np.ndarray                  # (K,) initial contact instants
    strides: list                     # accepted (start_s, end_s)
    rejected: int = 0                 # strides rejected by the duration rules
    missed_ic: int = 0                # swing peaks without a negative peak after them
    notes: list = field(default_factory=list)
    fallback_ic: int = 0              # ICs at the post-swing minimum (no clear heel-strike transient)

    def as_dict(self) -> dict:
        """Return a JSON-ready summary (counts, strides, notes) of the events."""
        durations = [b - a for a, b in self.strides]
        return {"side": self.side, "method": self.method, "n_ic": int(len(self.ic_s)),
                "n_strides": len(self.strides), "rejected_strides": self.rejected,
                "missed_ic": self.missed_ic, "fallback_ic": self.fallback_ic,
                "stride_mean_s": float(np.mean(durations)) if durations else math.nan,
                "stride_sd_s": float(np.std(durations, ddof=1)) if len(durations) > 1 else math.nan,
                "ic_s": [float(x) for x in self.ic_s], "notes": list(self.notes)}


def _lowpass(x, rate_hz, cutoff_hz):
    if cutoff_hz >= 0.45 * rate_hz or x.size < 30:
        return x.copy()
    sos = butter(2, cutoff_hz / (0.5 * rate_hz), output="sos")
    return sosfiltfilt(sos, x)


def _uniform(t, x, rate_hz):
    """Put a possibly irregular series on a uniform grid, NaN → linear fill (for filtering)."""
    grid = t[0] + np.arange(int(math.floor((t[-1] - t[0]) * rate_hz)) + 1) / rate_hz
    y = resample(t, x, grid, max_gap_s=0.25)
    ok = np.isfinite(y)
    if ok.sum() < 2:
        return grid, np.zeros_like(grid), ok
    y = np.interp(grid, grid[ok], y[ok])
    return grid, y, ok


def sagittal_rate(gyro) -> tuple:
    """Compute the sagittal angular velocity of a shank/foot gyroscope.

    The projection on the gyroscope's principal axis (in walking the shank and foot rotate
    mostly about the medio-lateral axis), so no mounting calibration is needed; signed so that
    swing is positive: the sign whose excursions beyond 1 rad/s have the larger area (swing is
    the broadest fast lobe of the stride; the foot's push-off peak is higher but shorter).

    Parameters
    ----------
    gyro : array_like, shape (N, 3)
        Angular velocity, sensor frame, rad/s; NaN rows are ignored in the axis fit.

    Returns
    -------
    omega : ndarray, shape (N,)
        Sagittal rate, rad/s (NaN where the input row is).
    axis : ndarray, shape (3,)
        Unit principal axis, sensor frame.
    """
    g = np.asarray(gyro, dtype=float)
    ok = np.all(np.isfinite(g), axis=1)
    if ok.sum() < 10:
        raise ValueError("fewer than 10 valid gyroscope samples")
    _, _, vt = np.linalg.svd(g[ok], full_matrices=False)   # uncentred: the rotation axis, not a variance axis
    axis = vt[0]
    omega = g @ axis
    # Swing is the broadest fast lobe of the stride (at the foot the push-off peak can be
    # higher but is shorter): the sign with the larger area beyond MIN_SWING_RATE is swing.
    w = omega[ok]
    pos = np.clip(w - MIN_SWING_RATE, 0, None).sum()
    neg = np.clip(-w - MIN_SWING_RATE, 0, None).sum()
    if neg > pos:
        axis, omega = -axis, -omega
    return omega, axis


def _heel_strike_transient(hf, lo, hi, swing_lo, rate):
    """Onset index (float, sub-sample) of the burst of ``hf`` in ``[lo, hi)``, or None.

    ``hf`` (N,) the high-pass gyroscope magnitude; ``swing_lo`` where the swing before
    the window starts (its median is the background level the burst must exceed).
    """
    seg = hf[lo:hi]
    if seg.size < 3:
        return None
    peak = float(seg.max())
    background = float(np.median(hf[swing_lo:lo])) if lo - swing_lo >= 3 else 0.0
    if not peak > TRANSIENT_MIN_RATIO * background or not peak > 0:
        return None
    thr = TRANSIENT_FRACTION * peak
    j = int(np.flatnonzero(seg >= thr)[0])
    if j == 0:
        return None  # already above half the burst at the window start: no onset inside it
    # Linear interpolation of the threshold crossing between samples j−1 and j.
    frac = (thr - seg[j - 1]) / max(seg[j] - seg[j - 1], 1e-12)
    return lo + j - 1 + float(np.clip(frac, 0.0, 1.0))


def initial_contacts_from_gyro(t, gyro, side: str, segment: str = "", *, transient: bool = True) -> GaitEvents:
    """Detect initial contacts from a shank or foot gyroscope.

    1. ω(t) = :func:`sagittal_rate`.
    2. Mid-swing: peaks of ω low-passed at 3 Hz above 1 rad/s, at most 0.55 s wide at half
       height (swing is brief, about 0.3 s; the slow leg movements of the calibration protocol
       are wider) and above 40 % of the median candidate height, at least 0.5 s apart
       (standing, turning on the spot and shuffling give no such peak, so no stride).
    3. Anchor (Aminian/Salarian): the first negative local minimum of ω (30 Hz low-pass) after
       each mid-swing peak, searched up to 45 % of the median stride after the peak. Without a
       transient (step 4) this minimum is the IC; it lies in loading response, some tens of ms
       after the contact; the transient's onset is within a few ms of it.
    4. Heel-strike transient: contact stops the foot within milliseconds and sets the soft
       tissue and the shank ringing (10–30 Hz), on every gyroscope axis whatever the mounting.
       ``e(t) = |gyro high-passed at 10 Hz|`` (all three axes, zero phase); from terminal swing
       (ω below half its mid-swing peak) or 150 ms before the anchor, whichever is earlier, to
       100 ms after the anchor, the IC is the first instant ``e`` reaches half its maximum there
       (linear interpolation between samples), provided that maximum is at least 3× the median
       of ``e`` over the swing before it (a clear burst). Otherwise step 3's minimum is kept and
       counted (``GaitEvents.fallback_ic``). Below 30 Hz sampling there is no band for the
       transient and every IC is the minimum.
    5. Strides are consecutive ICs; a stride shorter than 0.4 s, longer than 3 s or outside
       0.7–1.4 × the median stride is rejected and counted (:func:`strides`).

    Never raises on a recording without gait: the events are empty and ``notes`` say why.

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s, increasing.
    gyro : array_like, shape (N, 3)
        Angular velocity in the sensor frame (any mounting), rad/s.
    side : str
        ``'r'`` or ``'l'``.
    segment : str, optional
        Segment name, for ``method``.
    transient : bool, optional
        False skips step 4 (every IC at the post-swing minimum, as Aminian and Salarian; for
        comparison).

    Returns
    -------
    GaitEvents
    """
    t = np.asarray(t, dtype=float)
    g = np.asarray(gyro, dtype=float).reshape(len(t), -1)
    events = GaitEvents(side=side, method=f"gyro:{segment}" if segment else "gyro", ic_s=np.zeros(0), strides=[])
    dt = np.diff(t)
    if t.size < 10 or not np.any(dt > 0) or np.all(~np.isfinite(g)):
        events.notes.append(f"{t.size} gyroscope samples without a usable time base: no stride found")
        return events
    try:
        omega, _ = sagittal_rate(g)
    except ValueError as exc:
        events.notes.append(f"{exc}: no stride found")
        return events
    rate = float(1.0 / np.median(dt[dt > 0]))
    grid, w, _ = _uniform(t, omega, rate)
    slow = _lowpass(w, rate, 3.0)
    fast = _lowpass(w, rate, IC_CUTOFF_HZ)
    hf = None
    if transient and rate >= 3.0 * TRANSIENT_HIGHPASS_HZ and grid.size > 30:
        cols = [_uniform(t, g[:, k], rate)[1] for k in range(g.shape[1])]
        sos = butter(4, TRANSIENT_HIGHPASS_HZ / (0.5 * rate), btype="high", output="sos")
        hf = np.linalg.norm(sosfiltfilt(sos, np.column_stack(cols), axis=0), axis=1)
    peaks, props = find_peaks(slow, height=MIN_SWING_RATE, distance=max(1, int(0.5 * rate)))
    wide = 0
    if peaks.size:
        brief = peak_widths(slow, peaks, rel_height=0.5)[0] / rate <= MAX_SWING_HALF_WIDTH_S
        wide = int((~brief).sum())
        peaks, heights = peaks[brief], props["peak_heights"][brief]
        if peaks.size:
            peaks = peaks[heights >= 0.4 * np.median(heights)]
    if wide:
        events.notes.append(f"{wide} slow peak(s) above {MIN_SWING_RATE} rad/s wider than {MAX_SWING_HALF_WIDTH_S} s "
                            f"at half height ignored (not swing)")
    if peaks.size < 2:
        events.notes.append(f"{peaks.size} mid-swing peak(s) above {MIN_SWING_RATE} rad/s: no stride found")
        return events
    period = float(np.median(np.diff(peaks))) / rate
    window = max(2, int(0.45 * period * rate))
    before, after = int(round(TRANSIENT_BEFORE_S * rate)), int(round(TRANSIENT_AFTER_S * rate))
    ics = []
    for n, p in enumerate(peaks):
        seg = fast[p:min(p + window, fast.size)]
        if seg.size < 3:
            events.missed_ic += 1
            continue
        # Anchor: the first local minimum below zero; else the window's minimum when negative.
        d = np.diff(seg)
        mins = np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0)) + 1
        mins = mins[seg[mins] < 0]
        if mins.size:
            k = p + int(mins[0])
        elif seg.min() < 0:
            k = p + int(np.argmin(seg))
        else:
            events.missed_ic += 1
            continue
        onset = None
        if hf is not None:
            # From terminal swing (ω below half its mid-swing peak) or 150 ms before the
            # minimum, whichever is earlier: in a turn the minimum can come late.
            below = np.flatnonzero(fast[p:k] < 0.5 * fast[p])
            lo = max(p, min(k - before, p + int(below[0]) if below.size else k))
            swing_lo = peaks[n - 1] if n else max(0, p - window)
            onset = _heel_strike_transient(hf, lo, min(k + after, hf.size), swing_lo, rate)
        if onset is None:
            events.fallback_ic += 1
            ics.append(grid[k])
        else:
            ics.append(grid[0] + onset / rate)
    events.ic_s = np.asarray(ics)
    if events.fallback_ic:
        events.notes.append(f"{events.fallback_ic} of {len(ics)} initial contacts without a clear heel-strike "
                            f"transient: taken at the post-swing minimum (tens of ms late)")
    events.strides, events.rejected = strides(events.ic_s)
    return events


def initial_contacts_from_knee(t, knee_rad, side: str) -> GaitEvents:
    """Detect fallback initial contacts from the knee flexion angle: the extension minimum after swing.

    The knee is near full extension just before heel strike (Perry & Burnfield 2010).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s.
    knee_rad : array_like, shape (N,)
        Knee flexion, rad.
    side : str
        ``'r'`` or ``'l'``.

    Returns
    -------
    GaitEvents
        ``method`` ``'knee-angle'``.
    """
    t = np.asarray(t, dtype=float)
    rate = float(1.0 / np.median(np.diff(t)))
    grid, k, _ = _uniform(t, np.asarray(knee_rad, dtype=float), rate)
    k = _lowpass(k, rate, 6.0)
    events = GaitEvents(side=side, method="knee-angle", ic_s=np.zeros(0), strides=[],
                        notes=["no gyroscope: initial contact approximated by the knee's extension minimum "
                               "after swing"])
    span = np.percentile(k, 99) - np.percentile(k, 1)
    peaks, _ = find_peaks(k, prominence=max(math.radians(15), 0.5 * span), distance=max(1, int(0.5 * rate)))
    if peaks.size < 2:
        events.notes.append("fewer than two knee swing peaks: no stride found")
        return events
    period = float(np.median(np.diff(peaks))) / rate
    window = max(2, int(0.5 * period * rate))
    ics = []
    for p in peaks:
        seg = k[p:min(p + window, k.size)]
        d = np.diff(seg)
        mins = np.flatnonzero((d[:-1] < 0) & (d[1:] >= 0)) + 1
        if mins.size:
            ics.append(grid[p + int(mins[0])])
        else:
            events.missed_ic += 1
    events.ic_s = np.asarray(ics)
    events.strides, events.rejected = strides(events.ic_s)
    return events


def strides(ic_s) -> tuple:
    """Split consecutive initial contacts into accepted strides.

    A stride shorter than 0.4 s, longer than 3 s or outside 0.7–1.4 × the median stride is
    rejected.

    Parameters
    ----------
    ic_s : array_like, shape (K,)
        Initial contact instants, s.

    Returns
    -------
    strides : list of (float, float)
        Accepted ``(start_s, end_s)``.
    rejected : int
        Number of rejected strides.
    """
    ic = np.sort(np.asarray(ic_s, dtype=float))
    if ic.size < 2:
        return [], 0
    dur = np.diff(ic)
    plausible = (dur >= MIN_STRIDE_S) & (dur <= MAX_STRIDE_S)
    if not plausible.any():
        return [], int(dur.size)
    med = float(np.median(dur[plausible]))
    ok = plausible & (dur >= 0.7 * med) & (dur <= 1.4 * med)
    return [(float(ic[i]), float(ic[i + 1])) for i in np.flatnonzero(ok)], int((~ok).sum())


def normalise_cycles(t, x, stride_list, n_points: int = 101) -> np.ndarray:
    """Time-normalise ``x(t)`` to 0–100 % of each stride.

    A stride whose samples include a NaN or a gap gives a row of NaN (kept so rows match
    ``stride_list``; means use the complete rows only).

    Parameters
    ----------
    t : array_like, shape (N,)
        Sample times, s.
    x : array_like, shape (N,)
        Signal, any unit.
    stride_list : list of (float, float)
        Strides ``(start_s, end_s)``.
    n_points : int, optional
        Points per cycle.

    Returns
    -------
    ndarray, shape (K, n_points)
        One row per stride, same unit as ``x``.
    """
    t = np.asarray(t, dtype=float)
    x = np.asarray(x, dtype=float)
    gap = 2.5 * float(np.median(np.diff(t)))
    out = np.full((len(stride_list), n_points), np.nan)
    pct = np.linspace(0.0, 1.0, n_points)
    for k, (a, b) in enumerate(stride_list):
        row = resample(t, x, a + pct * (b - a), gap)
        inside = x[(t >= a) & (t <= b)]
        if np.all(np.isfinite(row)) and np.all(np.isfinite(inside)):
            out[k] = row
    return out


def cycle_index_ranges(t, stride_list) -> list:
    """Convert strides to index ranges of a uniform time array.

    Parameters
    ----------
    t : array_like, shape (N,)
        Uniform sample times, s.
    stride_list : list of (float, float)
        Strides ``(start_s, end_s)``.

    Returns
    -------
    list of (int, int)
        ``(i0, i1)``, end exclusive.
    """
    t = np.asarray(t, dtype=float)
    out = []
    for a, b in stride_list:
        i0 = int(np.searchsorted(t, a, side="left"))
        i1 = int(np.searchsorted(t, b, side="right"))
        if i1 - i0 >= 2:
            out.append((i0, i1))
    return out


# --- normative sagittal curves ---------------------------------------------------------------

# (percent of the gait cycle, degrees) key values of healthy adult mean curves at
# self-selected speed; flexion / dorsiflexion positive; 0 % = initial contact.
_NORMATIVE_KEYS = {
    "hip_flexion": [(0, 30), (10, 27), (20, 19), (30, 10), (40, 2), (50, -8), (55, -10), (60, -6), (65, 2),
                    (70, 12), (75, 21), (80, 28), (85, 32), (90, 33), (95, 31)],
    "knee_flexion": [(0, 5), (5, 12), (10, 17), (15, 19), (20, 17), (25, 13), (30, 9), (35, 6), (40, 5),
                     (45, 6), (50, 10), (55, 18), (60, 32), (65, 48), (70, 58), (73, 60), (75, 59), (80, 51),
                     (85, 37), (90, 21), (95, 8)],
    "ankle_dorsiflexion": [(0, 0), (5, -5), (10, -3), (15, 1), (20, 4), (25, 6), (30, 8), (35, 9), (40, 10),
                           (45, 10), (50, 6), (55, -2), (60, -14), (62, -17), (65, -14), (70, -6), (75, -1),
                           (80, 1), (85, 1), (90, 1), (95, 0)],
}
_HARMONICS = 8


def _fourier_coefficients(keys):
    from scipy.interpolate import CubicSpline
    pct = np.array([k for k, _ in keys] + [100.0])
    val = np.array([v for _, v in keys] + [keys[0][1]], dtype=float)
    dense_p = np.linspace(0, 100, 400, endpoint=False)
    dense = CubicSpline(pct, val, bc_type="periodic")(dense_p)
    phase = 2 * np.pi * dense_p / 100.0
    cols = [np.ones_like(phase)]
    for h in range(1, _HARMONICS + 1):
        cols += [np.cos(h * phase), np.sin(h * phase)]
    coef, *_ = np.linalg.lstsq(np.column_stack(cols), dense, rcond=None)
    return coef


_NORMATIVE_COEF = {name: _fourier_coefficients(keys) for name, keys in _NORMATIVE_KEYS.items()}


def normative_curve(joint: str, percent=None):
    """Return the normative mean sagittal angle at ``percent`` of the gait cycle.

    A Fourier series (8 harmonics) fitted to key values of the healthy adult mean curves in
    Perry & Burnfield, *Gait Analysis: Normal and Pathological Function*, 2nd ed. (2010) and
    Winter, *Biomechanics and Motor Control of Human Movement*, 4th ed. (2009) — the shapes of
    the thesis's Figure 3.12 (Hamill 2015). The key values are approximate (±5°) readings, good
    as a shape guide, not as a normative database.

    Parameters
    ----------
    joint : str
        A contract name or its side-less stem (``knee_flexion_r`` or ``knee_flexion``).
    percent : array_like, optional
        Points of the cycle, 0–100 %; default every 1 %.

    Returns
    -------
    (ndarray, ndarray) or None
        ``(percent, degrees)``; None for a joint without a normative curve (adduction, rotation).
    """
    stem = joint[:-2] if joint.endswith(("_r", "_l")) else joint
    coef = _NORMATIVE_COEF.get(stem)
    if coef is None:
        return None
    p = np.linspace(0, 100, 101) if percent is None else np.asarray(percent, dtype=float)
    phase = 2 * np.pi * p / 100.0
    y = np.full(p.shape, coef[0])
    for h in range(1, _HARMONICS + 1):
        y = y + coef[2 * h - 1] * np.cos(h * phase) + coef[2 * h] * np.sin(h * phase)
    return p, y
