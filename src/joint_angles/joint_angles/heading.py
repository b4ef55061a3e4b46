"""The heading correction of one instant, compiled: the first half of the shared step.

:func:`instant_step` takes one instant's normalised segment orientations and advances the
per-segment heading filters (see :mod:`joint_angles.core` for the model); it writes the
corrected orientations, the joints' relative rotations and each segment's heading variance.
:func:`joint_angles.instant.instant` calls it once per instant (live and over a recording)
and turns its output into the published angles, their rates and 1-sigma.

Compiled with ``numba.njit(cache=True)`` (IEEE semantics, no fastmath) when numba is
installed; without it the very same functions run as plain Python (slower, same numbers).
The readable reference these are tested against is ``test/heading_reference.py``.

State arrays (float64 unless said, updated in place; S segments, C chain links):

* ``fstate`` (C, 6): per link (its distal segment's filter) heading offset psi (rad), drift
  rate (rad/s), covariance p00, p01, p11, number of corrections;
* ``fparams`` (C, 2): drift-rate noise density squared, observation variance rate (rad² s);
* ``seg_heading`` (S, 2): has a previous heading (0/1), heading (rad) of the segment's y axis;
* ``clock`` (2,): has a previous stamp (0/1), previous stamp (s);
* ``counters`` (4,) int64: samples, non-increasing stamps, gaps, stamp resets;
* ``last_good`` (S,): stamp (s) of each segment's last good sample, NaN: none yet.

Chain description (int64 unless said): ``link_prox``/``link_dist`` (C,) segment indices,
links ordered proximal first; ``link_parent`` (C,) the link whose distal segment is this
link's proximal one (-1: the pelvis); ``link_hip`` (C,) bool, a hip link;
``seg_link`` (S,) the link ending at each segment (-1: pelvis or not worn);
``joint_prox``/``joint_dist`` (K,) segment indices of each joint; ``pelvis`` index or -1.
``cfg`` (float64): see the ``CFG_*`` indices.
"""
from __future__ import annotations

import math

import numpy as np

from marcha_common.rotations import quat_conj_values, quat_mul_values, quat_rotate_values

try:
    import numba
except ImportError:  # the same functions, interpreted
    numba = None

__all__ = ["CFG_SIZE", "CFG_ENABLED", "CFG_MAX_GAP", "CFG_MIN_HORIZONTAL", "CFG_TURN_GAIN",
           "CFG_STALE_AFTER", "CFG_STALE_RATE", "CFG_HIP_VAR", "COMPILED", "jit", "instant_step"]

# cfg entries
CFG_ENABLED = 0         # heading correction on (1.0) or off (0.0)
CFG_MAX_GAP = 1          # a larger step between stamps (s) is propagated as this long
CFG_MIN_HORIZONTAL = 2  # smallest horizontal length of a y axis that gives a heading
CFG_TURN_GAIN = 3       # variance (rad²) added per radian turned about the vertical
CFG_STALE_AFTER = 4     # a segment silent longer than this (s) has a stale heading
CFG_STALE_RATE = 5      # how fast (rad/s) a silent segment's heading may have moved
CFG_HIP_VAR = 6         # variance (rad²) of the mean-hip-rotation assumption
CFG_SIZE = 7

_PI = math.pi
_TWO_PI = 2.0 * math.pi

COMPILED = numba is not None


def jit(fn):
    """``fn`` compiled with ``numba.njit(cache=True, nogil=True)``, or ``fn`` itself without numba."""
    return numba.njit(cache=True, nogil=True)(fn) if numba is not None else fn


if numba is not None:
    _qmul = numba.njit(cache=True, nogil=True)(quat_mul_values)
    _qconj = numba.njit(cache=True, nogil=True)(quat_conj_values)
    _qrotate = numba.njit(cache=True, nogil=True)(quat_rotate_values)
else:
    _qmul, _qconj, _qrotate = quat_mul_values, quat_conj_values, quat_rotate_values


@jit
def _wrap(angle):
    """Angle (rad) wrapped to [-pi, pi)."""
    return (angle + _PI) % _TWO_PI - _PI


@jit
def _y_axis_horizontal(q):
    """World x and y components of the y axis of the unit w,x,y,z quaternion ``q`` (4,)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return 2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z)


@jit
def _advance_clock(stamp_s, clock, counters, max_gap_s):
    """Time step (s) to propagate the filters by from the previous stamp to ``stamp_s``.

    0 for a repeated, earlier or NaN stamp (counted); a step longer than ``max_gap_s`` is cut
    to it (counted); a jump back by more than ``max_gap_s`` restarts the clock (counted).
    """
    dt = 0.0
    if clock[0] != 0.0:
        dt = stamp_s - clock[1]
        if dt < -max_gap_s:
            # The clock jumped back (a board or bag restarted): continue from the new time.
            counters[3] += 1
            clock[1] = stamp_s
            dt = 0.0
        elif not dt > 0.0:   # also NaN
            counters[1] += 1
            dt = 0.0
        elif dt > max_gap_s:
            counters[2] += 1
            dt = max_gap_s
    if dt > 0.0 or clock[0] == 0.0:
        clock[0] = 1.0
        clock[1] = stamp_s
    counters[0] += 1
    return dt


@jit
def _segment_motion(stamp_s, q, good, seg_heading, last_good, cfg, turned, stale_var):
    """Per segment: how far it turned about the vertical since its previous heading
    (``turned``, rad, NaN: unknown) and the variance its heading gained while silent
    (``stale_var``, rad²); updates ``seg_heading`` and ``last_good``."""
    enabled = cfg[CFG_ENABLED] != 0.0
    for s in range(q.shape[0]):
        turned[s] = math.nan
        stale_var[s] = 0.0
        if not good[s]:
            continue
        last = last_good[s]
        if last == last and stamp_s - last > cfg[CFG_STALE_AFTER]:
            x = cfg[CFG_STALE_RATE] * (stamp_s - last)
            stale_var[s] = min(x * x, _PI * _PI)
        last_good[s] = stamp_s
        if enabled:
            yx, yy = _y_axis_horizontal(q[s])
            if math.hypot(yx, yy) > cfg[CFG_MIN_HORIZONTAL]:
                h = math.atan2(yy, yx)
                if seg_heading[s, 0] != 0.0:
                    turned[s] = abs(_wrap(h - seg_heading[s, 1]))
                seg_heading[s, 0] = 1.0
                seg_heading[s, 1] = h


@jit
def _predict(f, q_noise, dt, extra_var):
    """Propagate one filter state ``f`` (6,) by ``dt`` (s): constant drift rate, random-walk
    rate of density ``q_noise``, plus ``extra_var`` (rad²) on the offset."""
    f[0] += f[1] * dt
    p00 = f[2] + dt * (2.0 * f[3] + dt * f[4]) + q_noise * math.pow(dt, 3.0) / 3.0 + extra_var
    p01 = f[3] + dt * f[4] + q_noise * math.pow(dt, 2.0) / 2.0
    f[4] += q_noise * dt
    f[2] = p00
    f[3] = p01


@jit
def _correct(f, innovation, dt, weight, r_rate):
    """Kalman update of ``f`` (6,) with a heading-difference ``innovation`` (rad), an
    observation of variance rate ``r_rate`` held for ``dt`` (s), weighted by ``weight``."""
    # Per-sample variance of a correlated observation of variance rate r_rate.
    r = r_rate / (dt * weight * weight)
    s = f[2] + r
    k0 = f[2] / s
    k1 = f[3] / s
    f[0] += k0 * innovation
    f[1] += k1 * innovation
    p00, p01, p11 = f[2], f[3], f[4]
    f[2] = (1.0 - k0) * p00
    f[3] = (1.0 - k0) * p01
    f[4] = p11 - k1 * p01
    f[5] += 1.0


@jit
def _observe(f, q_prox, q_dist, dt, r_rate, min_horizontal):
    """Correct ``f`` with the heading difference of the two segments' y axes, weighted by
    how horizontal both are (no correction when either is too steep)."""
    yp0, yp1 = _y_axis_horizontal(q_prox)
    yd0, yd1 = _y_axis_horizontal(q_dist)
    hp = math.hypot(yp0, yp1)
    hd = math.hypot(yd0, yd1)
    if hp > min_horizontal and hd > min_horizontal:
        observed = _wrap(math.atan2(yd1, yd0) - math.atan2(yp1, yp0))
        _correct(f, _wrap(observed - f[0]), dt, hp * hd, r_rate)


@jit
def instant_step(stamp_s, q, good, omega, fstate, fparams, seg_heading, clock, counters, last_good,
                 link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis,
                 cfg, corrected, rel, w_rel, head_var):
    """Heading-correct one instant and give its joints' relative rotations.

    Parameters
    ----------
    stamp_s : float
        Sample time (s).
    q : ndarray of float64, shape (S, 4)
        Unit w,x,y,z ``q_world_segment`` per segment (rows where ``good`` is False ignored).
    good : ndarray of bool, shape (S,)
        Segments with a usable orientation at this instant.
    omega : ndarray of float64, shape (S, 3)
        Angular velocity (rad/s) of each segment in its own frame (NaN: not known).
    fstate, fparams, seg_heading, clock, counters, last_good
        Filter state and parameters (module docstring), updated in place.
    link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis
        The chain and the joints (module docstring).
    cfg : ndarray of float64, shape (CFG_SIZE,)
        Settings (``CFG_*``).
    corrected : ndarray of float64, shape (S, 4)
        Out: heading-corrected orientations in ``world`` (NaN: not available).
    rel : ndarray of float64, shape (K, 4)
        Out: ``q_prox* ⊗ q_dist`` per joint from the corrected orientations (NaN: a segment
        not available).
    w_rel : ndarray of float64, shape (K, 3)
        Out: angular velocity (rad/s) of each joint's distal segment relative to its
        proximal one, in the proximal frame: ``rel · omega_dist - omega_prox``.
    head_var : ndarray of float64, shape (S,)
        Out: variance (rad²) of each segment's heading relative to the pelvis.
    """
    n_seg = q.shape[0]
    enabled = cfg[CFG_ENABLED] != 0.0
    dt = _advance_clock(stamp_s, clock, counters, cfg[CFG_MAX_GAP])
    turned = np.empty(n_seg)
    stale_var = np.empty(n_seg)
    _segment_motion(stamp_s, q, good, seg_heading, last_good, cfg, turned, stale_var)
    corrected[:, :] = math.nan
    if pelvis >= 0 and good[pelvis]:
        corrected[pelvis, :] = q[pelvis]
    # Along the chain, proximal first: each distal heading relative to its corrected proximal.
    for c in range(link_prox.shape[0]):
        pr, ds = link_prox[c], link_dist[c]
        f = fstate[c]
        if enabled:
            f[2] += stale_var[pr] + stale_var[ds]
        if dt > 0.0 and enabled:
            t_pr = turned[pr] if turned[pr] == turned[pr] else 0.0
            t_ds = turned[ds] if turned[ds] == turned[ds] else 0.0
            _predict(f, fparams[c, 0], dt, cfg[CFG_TURN_GAIN] * (t_pr + t_ds))
        if not good[ds]:
            continue
        if not enabled:
            corrected[ds, :] = q[ds]
            continue
        if dt > 0.0 and corrected[pr, 0] == corrected[pr, 0]:
            _observe(f, corrected[pr], q[ds], dt, fparams[c, 1], cfg[CFG_MIN_HORIZONTAL])
            f[0] = _wrap(f[0])
        half = 0.5 * f[0]
        out = _qmul((math.cos(half), 0.0, 0.0, -math.sin(half)), (q[ds, 0], q[ds, 1], q[ds, 2], q[ds, 3]))
        for k in range(4):
            corrected[ds, k] = out[k]
    for k in range(joint_prox.shape[0]):
        a, b = corrected[joint_prox[k]], corrected[joint_dist[k]]
        out = _qmul(_qconj((a[0], a[1], a[2], a[3])), (b[0], b[1], b[2], b[3]))
        for m in range(4):
            rel[k, m] = out[m]
        wd, wp = omega[joint_dist[k]], omega[joint_prox[k]]
        turned_dist = _qrotate(out, (wd[0], wd[1], wd[2]))
        for m in range(3):
            w_rel[k, m] = turned_dist[m] - wp[m]
    # Heading variance relative to the pelvis: the links up to it, plus the hip assumption.
    for s in range(n_seg):
        var = 0.0
        c = seg_link[s]
        while c >= 0:
            var += fstate[c, 2]
            if link_hip[c]:
                var += cfg[CFG_HIP_VAR]
            c = link_parent[c]
        head_var[s] = var
