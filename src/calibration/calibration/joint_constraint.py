"""Relative headings across the knee and ankle from the joint centre's acceleration, and their fusion.

Plain numpy/scipy, no ROS. Two segments joined at a joint share its centre. Its
acceleration, seen from either sensor (the specific force carried to the centre by the
rigid-body terms ``ω̇×r + ω×(ω×r)``) and turned into the world by each sensor's own tilt
filter, is one vector. Without a magnetometer each filter's world has its own heading, so
the two vectors differ by a rotation about the vertical, ``Δφ``: the relative heading of
the two filter worlds (Seel, Raisch & Schauer 2014, the joint-position constraint; Laidig,
Lehmann & Seel 2017, the relative heading from it). ``Δφ`` is a property of the two
filters, not of the joint's motion, so it is not biased by how the joint moves (a knee's
varus and tibial rotation with flexion, a hip's rotation in gait), unlike the axes of the
segments' own rotation. In the standing pose every segment faces one way, so ``Δφ`` and
each filter's heading at the standing instant give the segments' relative heading.

Frames: each sensor's filter world ``W`` (z up), its gravity-aligned standing frame ``G``
(:mod:`calibration.anatomical`); a heading is that of the segment's x axis in its own ``G``
(rad). Units: s, rad, rad/s, m/s², m.

What keeps the constraint from being exact on a body, and how it is met:

* soft tissue rings at 10-20 Hz after heel strike (accelerations of several g that no
  rigid body explains): both sides of the equation are low-passed alike (``lowpass_hz``,
  gait lies below it), and samples that still do not fit weigh less (a Huber weight);
* a thigh sensor slides about the thigh as the knee flexes, so the vector to the knee
  turns with the flexion: it is fitted as ``r + θ·c`` when the knee flexion ``θ`` is given;
* each filter's heading drifts slowly: the walking closest to the standing is used
  (``max_s``) and a jackknife over chunks gives the spread.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.signal import butter, savgol_filter, sosfiltfilt

__all__ = ["JointTie", "joint_tie", "standing_relative_heading", "fuse_leg_headings", "usable_runs"]


@dataclass
class JointTie:
    """The relative heading of two sensors' filter worlds across one joint."""

    delta_phi: float          # rad: distal world → proximal world, a rotation about the vertical
    r_proximal: np.ndarray    # (3,) m, proximal sensor → joint centre, proximal sensor frame
    r_distal: np.ndarray      # (3,) m, distal sensor → joint centre, distal sensor frame
    residual_m_s2: float      # RMS of the weighted misfit of the two centre accelerations
    spread_deg: float         # jackknife SD of delta_phi over chunks
    samples: int


def usable_runs(mask, min_len: int) -> list:
    """Index ranges ``(i0, i1)`` of the runs of ``mask`` (N,) bool at least ``min_len`` long."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(mask, np.int8), [0]])))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2]) if b - a >= min_len]


def _skew(v):
    """(N, 3, 3) cross-product matrices of v (N, 3)."""
    z = np.zeros(len(v))
    return np.stack([np.stack([z, -v[:, 2], v[:, 1]], -1), np.stack([v[:, 2], z, -v[:, 0]], -1),
                     np.stack([-v[:, 1], v[:, 0], z], -1)], axis=1)


def _centre_terms(t, gyro, accel, q_world, runs, lowpass_hz):
    """World-frame ``A`` (M, 3, 3), ``b`` (M, 3) with the centre's specific force ``A·r + b``.

    Per run: ``ω̇`` by a Savitzky-Golay derivative, ``K = [ω]×² + [ω̇]×``, ``A = R·K``,
    ``b = R·a``, then both low-passed (zero phase) within the run.
    """
    dt = float(np.median(np.diff(t)))
    sos = butter(4, min(lowpass_hz, 0.4 / dt) * 2.0 * dt, output="sos")
    a_out, b_out = [], []
    for i0, i1 in runs:
        w = gyro[i0:i1]
        wd = savgol_filter(w, 7, 2, deriv=1, delta=dt, axis=0)
        sw = _skew(w)
        k = sw @ sw + _skew(wd)
        rot = q_world[i0:i1]
        a_m = np.einsum("nij,njk->nik", rot, k)
        b_v = np.einsum("nij,nj->ni", rot, accel[i0:i1])
        a_out.append(sosfiltfilt(sos, a_m, axis=0))
        b_out.append(sosfiltfilt(sos, b_v, axis=0))
    return np.concatenate(a_out), np.concatenate(b_out)


def _rz(phi):
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _solve_positions(a_p, b_p, a_d, b_d, phi, wts, extra):
    """Least-squares joint positions for one ``phi``: (x (6 or 9,), residual (M, 3))."""
    rz = _rz(phi)
    blocks = [a_p, -np.einsum("ij,njk->nik", rz, a_d)]
    if extra is not None:
        blocks.append(a_p * extra[:, None, None])
    x_m = np.concatenate(blocks, axis=2)
    y = b_d @ rz.T - b_p
    sw = np.sqrt(wts)[:, None, None]
    sol = np.linalg.lstsq((x_m * sw).reshape(-1, x_m.shape[2]), (y * sw[:, :, 0]).reshape(-1), rcond=None)[0]
    return sol, np.einsum("nij,j->ni", x_m, sol) - y


def _procrustes_z(f_p, f_d, wts):
    """Rotation about z (rad) taking the horizontal parts of f_d onto f_p, weighted."""
    c = np.sum(wts * (f_d[:, 0] * f_p[:, 0] + f_d[:, 1] * f_p[:, 1]))
    s = np.sum(wts * (f_d[:, 0] * f_p[:, 1] - f_d[:, 1] * f_p[:, 0]))
    return float(np.arctan2(s, c))


def joint_tie(t, proximal, distal, mask, flexion=None, lowpass_hz: float = 5.0, chunk_s: float = 2.0,
              min_run_s: float = 0.5, iterations: int = 3, min_chunk_s: float = 1.0) -> JointTie | None:
    """Fit the relative heading of two sensors' filter worlds across the joint between them.

    Model, per sample: ``R_p (a_p + K_p r_p) = Rz(Δφ) R_d (a_d + K_d r_d)`` (both sides
    low-passed), ``r_p → r_p + θ·c`` with a flexion ``θ``. For a given ``Δφ`` the positions
    are linear least squares, so the misfit is minimised over ``Δφ`` alone (from a 10° grid,
    then a bounded scalar search), under Huber weights on the misfit refreshed each round.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    proximal, distal : tuple of ndarray
        ``(gyro (N, 3) rad/s bias-corrected, accel (N, 3) m/s², R_world_sensor (N, 3, 3))``
        of each sensor, sensor frame.
    mask : ndarray of bool, shape (N,)
        Samples to use (walking, both sensors valid and not clipped).
    flexion : ndarray, shape (N,), optional
        Joint flexion, rad, for a proximal sensor that slides with it (the thigh).
    lowpass_hz, chunk_s, min_run_s, iterations, min_chunk_s
        Low-pass cut-off (Hz), jackknife chunk (s), shortest run used (s), rounds of Huber weights,
        shortest jackknife chunk (s): with fewer than 5 chunks of ``chunk_s`` the chunks shrink
        to give 5, down to this.

    Returns
    -------
    JointTie or None
        None with fewer than 2 s of usable samples.
    """
    dt = float(np.median(np.diff(t)))
    ok = np.asarray(mask, bool).copy()
    for g, a, r in (proximal, distal):
        ok &= np.all(np.isfinite(g), axis=1) & np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(r), axis=(1, 2))
    if flexion is not None:
        ok &= np.isfinite(flexion)
    runs = usable_runs(ok, max(30, int(round(min_run_s / dt))))
    n = sum(b - a for a, b in runs)
    if n * dt < 2.0:
        return None
    a_p, b_p = _centre_terms(t, *proximal, runs, lowpass_hz)
    a_d, b_d = _centre_terms(t, *distal, runs, lowpass_hz)
    extra = None
    if flexion is not None:
        extra = np.concatenate([flexion[i0:i1] for i0, i1 in runs])
    wts = np.ones(n)

    def cost(ph):
        return float(np.sum(wts[:, None] * _solve_positions(a_p, b_p, a_d, b_d, ph, wts, extra)[1] ** 2))

    grid = np.radians(np.arange(-180.0, 180.0, 10.0))
    phi = float(grid[int(np.argmin([cost(ph) for ph in grid]))])
    for _ in range(iterations):
        # the positions are re-solved for every trial heading (a profile over Δφ)
        phi = float(minimize_scalar(cost, bounds=(phi - np.radians(10.0), phi + np.radians(10.0)),
                                    method="bounded", options={"xatol": 1e-5}).x)
        x, res = _solve_positions(a_p, b_p, a_d, b_d, phi, wts, extra)
        e = np.linalg.norm(res, axis=1)
        scale = 1.5 * 1.4826 * float(np.median(e)) + 1e-9
        wts = np.where(e <= scale, 1.0, scale / np.maximum(e, 1e-12))
    x, res = _solve_positions(a_p, b_p, a_d, b_d, phi, wts, extra)
    f_p, f_d = _centre_forces(a_p, b_p, a_d, b_d, x, extra)
    # Chunks of chunk_s, shorter for a short recording (at least 5) but never under a stride's
    # ~1 s, whose samples share one error and are not independent.
    chunk = int(round(max(min_chunk_s, min(chunk_s, n * dt / 5.0)) / dt))
    spread = _jackknife_deg(f_p, f_d, wts, phi, max(1, chunk))
    resid = float(np.sqrt(np.sum(wts[:, None] * res ** 2) / max(1.0, np.sum(wts))))
    return JointTie(float(np.angle(np.exp(1j * phi))), x[:3], x[3:6], resid, spread, int(n))


def _centre_forces(a_p, b_p, a_d, b_d, x, extra):
    """World specific force of the joint centre from each side, (M, 3) each."""
    r_p = x[:3][None, :] + (0.0 if extra is None else extra[:, None] * x[6:9][None, :])
    f_p = np.einsum("nij,nj->ni", a_p, r_p) + b_p
    f_d = np.einsum("nij,j->ni", a_d, x[3:6]) + b_d
    return f_p, f_d


def _jackknife_deg(f_p, f_d, wts, phi, chunk):
    """Jackknife SD (deg) of the Procrustes heading over chunks of ``chunk`` samples."""
    starts = range(0, len(wts) - chunk // 2, chunk)
    loo = []
    for i in starts:
        w = wts.copy()
        w[i:i + chunk] = 0.0
        loo.append(_procrustes_z(f_p, f_d, w))
    if len(loo) < 3:
        return float("nan")
    d = np.angle(np.exp(1j * (np.asarray(loo) - phi)))
    return float(np.degrees(np.sqrt(np.mean(d ** 2) * (len(loo) - 1))))


def standing_relative_heading(tie: JointTie, world_yaw_of_g_proximal: float, world_yaw_of_g_distal: float) -> float:
    """Heading of the distal segment minus that of the proximal one (rad), from the standing pose.

    Standing, both segments face one way: ``α_p + h_p = α_d + h_d + Δφ`` with ``α`` the yaw of
    each sensor's ``G`` in its filter world at the standing instant and ``h`` the heading of the
    segment's x axis in ``G``.
    """
    d = world_yaw_of_g_proximal - world_yaw_of_g_distal - tie.delta_phi
    return float(np.angle(np.exp(1j * d)))


def fuse_leg_headings(chain, heads, unc_deg, ties, links=None, common_sd_deg: float = 0.0) -> tuple:
    """Combine one leg's own walking headings with the joint ties and links by generalised least squares.

    Unknowns: the headings of the segments in ``chain`` (proximal to distal). Measurements:
    each segment's own heading (σ its stated uncertainty), per tie the difference of two
    neighbours' headings (σ the tie's), and any further heading of a segment measured
    another way (``links``). Each own estimate carries its own physiological bias (hip
    rotation in gait for the thigh, knee and ankle couplings for shank and foot); the ties
    are not biased by them, so the leg's common heading is their weighted mean.

    Parameters
    ----------
    chain : sequence of str
        The leg's segments, proximal to distal.
    heads : dict of str to float
        Own heading of each segment, rad.
    unc_deg : dict of str to float
        Their 1-σ uncertainties, degrees.
    ties : dict of (str, str) to (float, float)
        ``(proximal, distal)`` → (distal minus proximal heading, rad; its 1 σ, degrees).
    links : dict of str to (float, float), optional
        Segment → (a further heading of it, rad; its 1 σ, degrees).
    common_sd_deg : float, optional
        1 σ (degrees) of an error common to all the own estimates (on top of their own σ).

    Returns
    -------
    heads : dict of str to float
        Fused headings, rad, in (-π, π].
    unc_deg : dict of str to float
        Their 1 σ from the fit's covariance, degrees, scaled up by the fit's reduced χ² where
        the estimates disagree beyond their own σ.
    """
    names = list(chain)
    ref = heads[names[0]]
    # Angles unwrapped along the chain, so that every row sees the same 2π branch.
    own = [0.0]
    for a, b in zip(names[:-1], names[1:]):
        own.append(own[-1] + float(np.angle(np.exp(1j * (heads[b] - heads[a])))))
    rows, ys, sig = [], [], []
    for k, s in enumerate(names):
        h = np.zeros(len(names))
        h[k] = 1.0
        rows.append(h)
        ys.append(own[k])
        sig.append(np.radians(unc_deg[s]))
    for (p, d), (rel, sd) in ties.items():
        h = np.zeros(len(names))
        h[names.index(d)], h[names.index(p)] = 1.0, -1.0
        rows.append(h)
        diff = own[names.index(d)] - own[names.index(p)]
        ys.append(diff + float(np.angle(np.exp(1j * (rel - diff)))))
        sig.append(np.radians(sd))
    for s_name, (h_link, sd) in (links or {}).items():
        h = np.zeros(len(names))
        k = names.index(s_name)
        h[k] = 1.0
        rows.append(h)
        ys.append(own[k] + float(np.angle(np.exp(1j * (h_link - ref - own[k])))))
        sig.append(np.radians(sd))
    h_m, y, s = np.asarray(rows), np.asarray(ys), np.asarray(sig)
    c = np.diag(s ** 2)
    n_own = len(names)
    # The own estimates share the leg's mean axial rotation in gait against standing: a
    # common error, which does not average out over the leg's segments.
    c[:n_own, :n_own] += np.radians(common_sd_deg) ** 2
    white = np.linalg.inv(np.linalg.cholesky(c))
    hw, yw = white @ h_m, white @ y
    sol, *_ = np.linalg.lstsq(hw, yw, rcond=None)
    cov = np.linalg.inv(hw.T @ hw)
    # Estimates that disagree by more than their σ allow carry biases their spread over
    # strides does not show: the covariance is scaled by the fit's reduced χ² (the Birge
    # ratio), never shrunk.
    dof = len(y) - len(names)
    chi2 = float(np.sum((hw @ sol - yw) ** 2))
    if dof > 0:
        cov = cov * max(1.0, chi2 / dof)
    out = {n: float(np.angle(np.exp(1j * (ref + v)))) for n, v in zip(names, sol)}
    return out, {n: float(np.degrees(np.sqrt(cov[k, k]))) for k, n in enumerate(names)}
