"""Offline (acausal) orientation for ``reprocess --smooth``: offline VQF, with the EKF's honesty.

Where the whole recording is known, an estimate can use every sample's future. Offline VQF
(Laidig & Seel, *Information Fusion* 91, 2023; the pinned ``vqf`` package) does this with a
forward-backward pass over its inertial-frame low-pass and bias estimate. The causal filter
(:func:`ekf_fusion.filter.run_filter_batch`) runs first, so the output means what its does:

* rejected samples (non-finite, out-of-order or repeated stamps) are not given to offline VQF
  and keep the causal filter's status, ``valid = False``, estimate and ``counts``;
* a gap (a step longer than ``max_dt_s``) splits the recording: offline VQF runs on each
  stretch on its own, at that stretch's median step;
* each stretch is turned about world z onto the causal filter's heading (circular mean of
  the difference), so ``q`` lives in the same EKF world and the segment frames line up;
* ``attitude_cov_world`` is the causal filter's (an upper bound), ``bias`` offline VQF's;
* a clipped accelerometer sample reaches offline VQF as gravity as the causal filter
  estimates it there (no information); the status and counts still flag it.

Limits: a clipped gyro sample is integrated at full scale (flagged); samples before the
causal filter's initialisation are filled from offline VQF, with the covariance of the causal
filter's first valid sample. See the package README ("The smoother").
"""
from __future__ import annotations

import numpy as np

from ekf_fusion.filter import EkfBatchResult, EkfParameters, SampleStatus, quat_multiply, run_filter_batch

__all__ = ["smooth_filter_batch", "stretches"]

_REJECTED = (SampleStatus.CODES[SampleStatus.NON_FINITE], SampleStatus.CODES[SampleStatus.OUT_OF_ORDER])
_GAP = SampleStatus.CODES[SampleStatus.GAP]


def stretches(status: np.ndarray) -> list:
    """Split the accepted samples into stretches between gaps (a gap sample starts a new stretch).

    Parameters
    ----------
    status : ndarray of int8, shape (N,)
        Per-sample status codes of the causal filter (``SampleStatus.NAMES``).

    Returns
    -------
    list of ndarray of int
        Indices of the accepted samples of each stretch, in order; empty stretches left out.
    """
    accepted = ~np.isin(status, _REJECTED)
    idx = np.flatnonzero(accepted)
    if not idx.size:
        return []
    cut = np.flatnonzero(status[idx] == _GAP)
    return [part for part in np.split(idx, cut) if part.size]


def _heading_aligned(q_vqf: np.ndarray, q_ekf: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``Rz(−h) ⊗ q_vqf`` with h the circular mean heading of ``q_vqf ⊗ q_ekf⁻¹`` over ``ok``."""
    if not np.any(ok):
        return q_vqf
    e = quat_multiply(q_vqf[ok], q_ekf[ok] * np.array([1.0, -1.0, -1.0, -1.0]))
    heading = 2.0 * np.arctan2(e[:, 3], e[:, 0])
    h = float(np.arctan2(np.mean(np.sin(heading)), np.mean(np.cos(heading))))
    turn = np.array([np.cos(-0.5 * h), 0.0, 0.0, np.sin(-0.5 * h)])
    out = quat_multiply(np.broadcast_to(turn, q_vqf.shape), q_vqf)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def _clipped_replaced(accel: np.ndarray, fwd: EkfBatchResult, params: EkfParameters) -> np.ndarray:
    """``accel`` with each clipped sample (the causal filter's rule) replaced by gravity as the
    causal estimate sees it (m/s², sensor frame): offline VQF has no notion of a clipped
    sample, and a clipped heel strike is not a measurement of anything; gravity alone adds
    no information to its low-pass. Clipped samples before the causal filter initialised
    stay as they are."""
    if params.accel_range <= 0:
        return accel
    clipped = np.max(np.abs(accel), axis=1) >= params.saturation_fraction * params.accel_range
    clipped &= np.all(np.isfinite(fwd.q), axis=1) & np.all(np.isfinite(accel), axis=1)
    if not np.any(clipped):
        return accel
    out = accel.copy()
    w, x, y, z = fwd.q[clipped].T
    up = np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], axis=1)
    out[clipped] = params.gravity_mps2 * up
    return out


def smooth_filter_batch(t, gyro, accel, params: EkfParameters | None = None) -> EkfBatchResult:
    """Estimate ``q_ekfworld_sensor`` acausally over a whole recording (offline VQF).

    Every output depends on the whole stretch between gaps it belongs to.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity, sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force, sensor frame, m/s².
    params : EkfParameters, optional
        The causal filter's (its gap length, ranges and rest settings decide what is accepted).

    Returns
    -------
    EkfBatchResult
        As :func:`~ekf_fusion.filter.run_filter_batch`, ``q`` (N, 4) w,x,y,z the smoothed estimate.
    """
    from vqf import offlineVQF
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    params = params or EkfParameters()
    fwd = run_filter_batch(t, gyro, accel, params)
    accel = _clipped_replaced(accel, fwd, params)
    q = fwd.q.copy()
    bias = fwd.bias.copy()
    cov = fwd.attitude_cov_world.copy()
    valid = fwd.valid.copy()
    for idx in stretches(fwd.status):
        if idx.size < 2:
            continue
        dt = float(np.median(np.diff(t[idx])))
        out = offlineVQF(np.ascontiguousarray(gyro[idx]), np.ascontiguousarray(accel[idx]), None, dt)
        ok = fwd.valid[idx]
        q[idx] = _heading_aligned(np.asarray(out["quat6D"], dtype=float), fwd.q[idx], ok)
        bias[idx] = out["bias"]
        if np.any(ok):
            first = idx[np.argmax(ok)]
            cov[idx[~ok]] = fwd.attitude_cov_world[first]
        valid[idx] = True
    return EkfBatchResult(q, bias, cov, fwd.status, valid, fwd.counts, fwd.ekf)
