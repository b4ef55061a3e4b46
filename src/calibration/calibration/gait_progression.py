"""The heading of the pelvis (and of a foot without a knee angle) from the direction of progression.

Plain numpy/scipy, no ROS; inputs as :mod:`calibration.gait_calibration`. The pelvis integrates
its velocity from the still pose before walking and fits the forward direction against a
linear drift (:func:`progression_heading`); a foot integrates each stride between flat-foot
stances (:func:`foot_progression_heading`).
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import uniform_filter1d
from scipy.signal import find_peaks

from .anatomical import CalibrationError, _integrate_gyro
from .gait_walking import Z, GaitThresholds, WalkingData

__all__ = ["progression_heading", "drift_free_direction", "foot_stances", "foot_progression_heading"]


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
    t, gyro, accel
        See :func:`calibration.phase_detection.stillness`.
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
    prior = (th.progression_drift_sd_m_s2, th.progression_sway_sd_m_s, th.progression_sway_correlation_s)
    heading, drift = drift_free_direction(v_g[fit], to_g[fit], tau[fit], drift_prior=prior)
    speed = np.abs(v_g[fit, :2] @ np.array([np.cos(heading), np.sin(heading)]))
    mean_speed = float(np.mean(speed))
    if mean_speed < th.min_progression_speed_m_s:
        raise CalibrationError(f"segment {seg}: too slow to tell the walking direction ({mean_speed:.2f} m/s): "
                               f"walk straight at a normal pace after standing", redo=["walking"])
    sd, used = _jackknife_sd_deg(t, strides, k1 - 1, stop, fit, v_g, to_g, tau, heading, prior)
    unc = float(np.hypot(sd, th.heading_floor_deg))
    metrics = {"progression_s": float(t[stop - 1] - t[start]), "progression_straight_s": straight_s,
               "progression_speed_m_s": mean_speed, "progression_drift_m_s2": float(np.linalg.norm(drift)),
               "jackknife_sd_deg": sd, "strides_used": used}
    return float(np.angle(np.exp(1j * heading))), unc, metrics


def _jackknife_sd_deg(t, strides, lo, stop, fit, v_g, to_g, tau, heading, prior=None) -> tuple:
    """Jackknife SD (deg) of :func:`progression_heading`'s fit over strides (or seconds), and how many fits.

    The fit is done again without each stride in turn (strides within ``[lo, stop)``; with
    fewer than 3 there, one-second chunks); ``fit``, ``v_g``, ``to_g``, ``tau`` are the
    integration's arrays from index ``lo`` on, ``heading`` its full-data result (rad).
    """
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
        loo.append(drift_free_direction(v_g[keep], to_g[keep], tau[keep], centre=heading, search_deg=10.0,
                                        drift_prior=prior)[0])
    d = np.angle(np.exp(1j * (np.asarray(loo) - heading)))
    sd = float(np.degrees(np.sqrt(np.mean(d ** 2)) * np.sqrt(max(1, d.size - 1)))) if d.size else 0.0
    return sd, len(loo)


def drift_free_direction(v_g, to_g, tau, centre=None, search_deg: float = 30.0, drift_prior=None) -> tuple:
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
    drift_prior : tuple of float, optional
        ``(drift_sd_m_s2, velocity_sd_m_s, correlation_s)``: a zero-mean prior on ``b`` (what a
        tilt error of a few tenths of a degree or an accelerometer's residual offset gives)
        against the misfit of the gait's own lateral sway, correlated over ``correlation_s``.
        Without it the drift is free, and a walk that curves lets it trade against the
        heading. None: free.

    Returns
    -------
    heading : float
        Forward direction in ``G``, rad.
    drift : ndarray, shape (3,)
        Drift ``b`` in the integration frame, m/s².
    """
    c = float(np.angle(np.sum(v_g[:, 0] + 1j * v_g[:, 1]))) if centre is None else float(centre)

    lam = 0.0
    if drift_prior is not None:
        drift_sd, velocity_sd, correlation_s = drift_prior
        dt = float(np.median(np.diff(tau))) if tau.size > 1 else 1.0
        lam = velocity_sd ** 2 * max(1.0, correlation_s / dt) / drift_sd ** 2

    def residual(h):
        n = np.array([-np.sin(h), np.cos(h), 0.0])
        y = v_g @ n
        x = np.einsum("nij,i->nj", to_g, n) * tau[:, None]
        if lam > 0.0:
            b = np.linalg.solve(x.T @ x + lam * np.eye(3), x.T @ y)
        else:
            b, *_ = np.linalg.lstsq(x, y, rcond=None)
        return float(np.sum((y - x @ b) ** 2) + lam * float(b @ b)), b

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
    t, gyro, accel, bias
        See :func:`progression_heading`.
    usable, th
        See :func:`calibration.gait_walking.find_strides`.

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
    t, gyro, accel, bias, q_g_sensor, seg
        See :func:`progression_heading`.
    usable, th
        See :func:`foot_stances`.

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
