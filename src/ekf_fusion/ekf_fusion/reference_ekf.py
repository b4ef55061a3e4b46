"""The orientation EKF in matrix form (filterpy), the reference the fast kernel is tested against.

The thesis's Kalman filter (section 2.3, eq. 9) reads

    prediction  x = A x,  P = A P Aᵀ + Q
    correction  y = z − H x,  S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x = x + K y,  P = (I − K H) P

with the quaternion model of section 4.1.6 (eq. 16: ``q̇ = ½ q ⊗ (0, ω)``; ``H`` gravity in
the sensor frame; ``J`` its Jacobian). This module writes the same filter the kernel
(:mod:`ekf_fusion._kernel`) runs, one matrix per line, as an *error-state* EKF:

* state ``x = [δθ, δb]`` (6), zero after every correction (moved into ``q`` and ``b``), so
  only ``P`` is propagated, by filterpy's ``KalmanFilter.predict(F, Q)`` with
  ``F = [[exp(−[ω dt]×), −dt I], [0, I]]``; ``q ← q ⊗ exp(ω dt / 2)`` exactly;
* gravity ``h(q) = R(q)ᵀ e_z``, ``H = [[h]×, 0]``, ``z = a_f / g``; at rest ``h = b``,
  ``H = [0, I]``, ``z = ω``;
* ``P`` in Joseph form ``(I − K H) P (I − K H)ᵀ + K R Kᵀ``, valid for the *modified* gains
  (the thesis's ``(I − K H) P`` is only right for the optimal gain).

The gain modifications filterpy's ``update`` cannot express (heading projection, no bias
rows in fast turns, bounded tilt-correction rate, bias clip, heading variance cap, tilt reset
after a gap) are written in numpy where they happen. The signal conditioning
(:mod:`ekf_fusion._conditioning`) is shared with the kernel, its state kept in a kernel state
record that also holds this filter's ``q`` and ``b``. Slow: for tests and for reading.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
from filterpy.kalman import KalmanFilter

from ekf_fusion import _conditioning as cond
from ekf_fusion import _state
from ekf_fusion.filter import (EkfParameters, gravity_direction_in_sensor, pack_parameters, quat_from_rotvec,
                               quat_multiply, quat_to_matrix)

__all__ = ["ReferenceEkf", "run_reference"]

_DEG = math.pi / 180.0
_I3 = np.eye(3)


def skew(v):
    """Return the cross-product matrix ``[v]×``: ``skew(v) @ w = v × w``.

    Parameters
    ----------
    v : array_like, shape (3,)

    Returns
    -------
    ndarray, shape (3, 3)
    """
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotate(q, rotvec):
    """q ⊗ exp(rotvec / 2), normalised (rotvec rad, in q's sensor frame)."""
    r = quat_multiply(q, quat_from_rotvec(rotvec))
    return r / math.sqrt(float(r @ r))


class ReferenceEkf:
    """Run the kernel's filter in matrix form, one sample per :meth:`update`.

    ``q`` (4,) w,x,y,z ``q_ekfworld_sensor``, ``b`` (3,) gyro bias in rad/s and ``P`` (6, 6)
    (``kf.P``) are the estimate.

    Parameters
    ----------
    params : EkfParameters, optional
        Default :class:`EkfParameters`.
    """

    def __init__(self, params: EkfParameters | None = None):
        self.params = params if params is not None else EkfParameters()
        packed = pack_parameters(self.params)
        self.packed = _state.record(packed)   # the record the shared conditioning reads
        self.p = SimpleNamespace(**{name: float(packed[name][0]) for name in _state.PARAMS.names})
        self.st = _state.record(_state.new_state())   # conditioning state (and the home of q, b)
        self.q = self.st.q                    # views into the record: the low-pass reads them
        self.b = self.st.bias
        self.kf = KalmanFilter(dim_x=6, dim_z=3)   # x = [δθ, δb], zero between samples
        self.kf.P = np.eye(6)

    @property
    def P(self):
        """Return the 6×6 covariance of ``[δθ (rad), δb (rad/s)]`` (filterpy's ``kf.P``)."""
        return self.kf.P

    # --- prediction --------------------------------------------------------------------
    def predict(self, dt, gyro, gyro_sat):
        """Predict: ``q ← q ⊗ exp(ω dt / 2)``; ``P ← F P Fᵀ + Q`` (filterpy), ``ω = gyro − b``.

        Parameters
        ----------
        dt : float
            Step, s.
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        gyro_sat : bool
            Whether a gyro axis is saturated (process noise inflated).
        """
        p = self.p
        omega = gyro - self.b
        self.q[:] = _rotate(self.q, omega * dt)
        F = np.eye(6)
        F[:3, :3] = quat_to_matrix(quat_from_rotvec(-omega * dt))   # δθ' = −[ω]× δθ − δb
        F[:3, 3:] = -dt * _I3
        rate2 = float(omega @ omega)
        self.st.rate_power += min(dt / 1.0, 1.0) * (rate2 - self.st.rate_power)   # |ω|² over ~1 s, for a gap
        rate = math.sqrt(rate2)
        if p.scale_corr > 0.0:   # gyro white noise + a rate-proportional error correlated over scale_corr
            att_var = p.gyro_nd2 * dt + (p.scale_err * rate) ** 2 * p.scale_corr * dt
        else:
            att_var = p.gyro_nd2 * dt + (p.scale_err * rate * dt) ** 2
        if gyro_sat:             # beyond full scale by an unknown amount: up to half of it
            att_var += (0.5 * p.gyro_range * dt) ** 2
        Q = np.diag([att_var] * 3 + [p.bias_rw2 * dt] * 3)
        self.kf.predict(F=F, Q=Q)

    def inflate_after_gap(self, dt):
        """Inflate ``P`` after a gap (the motion during it is unknown) by ``(|ω| gap)²``, 30°..90° per axis.

        Parameters
        ----------
        dt : float
            Length of the gap, s.
        """
        var = min((30.0 * _DEG) ** 2 + self.st.rate_power * dt * dt, (90.0 * _DEG) ** 2)
        self.kf.P = self.kf.P + np.diag([var] * 3 + [self.p.bias_rw2 * dt] * 3)

    # --- the update, shared by both measurements ------------------------------------------
    def gain(self, H, R):
        """Compute the optimal gain ``K = P Hᵀ S⁻¹``, then project it off the heading axis.

        Neither measurement carries heading information, and through the large heading variance
        their noise would random-walk it (numpy: filterpy's update has no such step).

        Parameters
        ----------
        H : ndarray, shape (3, 6)
        R : ndarray, shape (3, 3)

        Returns
        -------
        ndarray, shape (6, 3)
        """
        P = self.kf.P
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        u = gravity_direction_in_sensor(self.q)
        u = u / np.linalg.norm(u)
        K[:3] = (_I3 - np.outer(u, u)) @ K[:3]
        return K

    def apply(self, K, H, R, y):
        """Update ``P`` in Joseph form and reset the error state into ``q`` and ``b``.

        ``P ← (I − K H) P (I − K H)ᵀ + K R Kᵀ``; then ``δx = K y`` is moved into ``q`` and ``b``,
        the bias kept within ``bias_clip`` of the initial rest's.

        Parameters
        ----------
        K : ndarray, shape (6, 3)
        H : ndarray, shape (3, 6)
        R : ndarray, shape (3, 3)
        y : ndarray, shape (3,)
            Innovation.
        """
        I_KH = np.eye(6) - K @ H
        self.kf.P = I_KH @ self.kf.P @ I_KH.T + K @ R @ K.T
        dx = K @ y
        self.q[:] = _rotate(self.q, dx[:3])
        centre, c = self.st.rest_centre, self.p.bias_clip
        self.b[:] = np.minimum(np.maximum(self.b + dx[3:], centre - c), centre + c)

    # --- accelerometer: gravity ------------------------------------------------------------
    def accel_variance(self, gyro, f, rate_hz):
        """Compute the accelerometer measurement variance per axis, and set the trust.

        Noise over Nyquist + (not at rest) the bounded motion part
        ``σ_body² + (k_norm (|a_f| − g))² + (r_lever |ω|²)² + leak² ⟨|a − a_f|²⟩``.

        Parameters
        ----------
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        f : ndarray, shape (3,)
            Low-passed specific force ``a_f``, sensor frame, m/s².
        rate_hz : float
            Sample rate, Hz.

        Returns
        -------
        float
            Variance, (m/s²)².
        """
        p, st = self.p, self.st
        noise = p.accel_nd2 * 0.5 * rate_hz
        motion = 0.0
        if not st.at_rest:
            omega = gyro - self.b
            norm_dev = p.norm_gain * (np.linalg.norm(f) - p.gravity)
            centripetal = p.lever * float(omega @ omega)
            motion = min(p.body_var + norm_dev ** 2 + centripetal ** 2 + p.leak ** 2 * st.hf_power,
                         p.motion_var_cap)
        st.trust = noise / (noise + motion)
        return noise + motion

    def correct_accel(self, dt, gyro, f):
        """Correct with gravity: ``z = a_f / g``, ``h(q) = R(q)ᵀ e_z``, ``H = [[h]×, 0]``, ``R = σ²/g² I``.

        Parameters
        ----------
        dt : float
            Step, s.
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        f : ndarray, shape (3,)
            Low-passed specific force, sensor frame, m/s².
        """
        p = self.p
        g = p.gravity
        R = self.accel_variance(gyro, f, cond.rate_or_default(self.st)) / g ** 2 * _I3
        h = gravity_direction_in_sensor(self.q)
        H = np.hstack([skew(h), np.zeros((3, 3))])
        y = f / g - h
        K = self.gain(H, R)
        omega = gyro - self.b
        if omega @ omega > p.motion_bias_rate ** 2:
            K[3:] = 0.0        # turning fast: the accelerometer does not move the bias
        step = np.linalg.norm(K[:3] @ y)
        limit = p.max_corr_rate * (dt if dt > 0.0 else 1.0 / cond.rate_or_default(self.st))
        if step > limit:
            K = K * (limit / step)   # the tilt moves at most max_corr_rate·dt per sample
        self.apply(K, H, R, y)

    # --- zero-rate measurement at rest ------------------------------------------------------
    def correct_rest(self, gyro):
        """Correct with the zero-rate measurement at rest: ``z = ω``, ``h = b``, ``H = [0, I]``.

        ``R = var I + c (I − h hᵀ)``: the window's slow motion ``c`` (sway) on the horizontal axes only.

        Parameters
        ----------
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        """
        rate = cond.rate_or_default(self.st)
        var = self.p.gyro_nd2 * 0.5 * rate + (0.01 * _DEG) ** 2
        c = cond.sway_variance(self.st, self.packed, rate)
        h = gravity_direction_in_sensor(self.q)
        R = var * _I3 + c * (_I3 - np.outer(h, h))
        H = np.hstack([np.zeros((3, 3)), _I3])
        K = self.gain(H, R)
        self.apply(K, H, R, gyro - self.b)

    # --- covariance conditioning, resets ------------------------------------------------------
    def condition(self):
        """Condition ``P``: symmetric, heading variance capped, diagonal kept ≥ 1e-15.

        The heading variance ``uᵀ P_θθ u`` is capped by the congruence ``G P Gᵀ``,
        ``G = diag(I − (1 − σ) u uᵀ, I)``.
        """
        P = 0.5 * (self.kf.P + self.kf.P.T)
        u = gravity_direction_in_sensor(self.q)
        var_heading = u @ P[:3, :3] @ u
        if var_heading > self.p.heading_cap:
            G = np.eye(6)
            G[:3, :3] = _I3 - (1.0 - math.sqrt(self.p.heading_cap / var_heading)) * np.outer(u, u)
            P = G @ P @ G.T
        d = np.diag(P).copy()
        P[np.diag_indices(6)] = np.where(d < 1e-15, d + 1e-15, d)
        self.kf.P = P

    def start_at(self, m, b, tilt_var, bias_var):
        """Start the filter at the tilt of an up direction (thesis eq. 13) with a diagonal covariance.

        ``q`` is the minimal rotation taking ``m`` onto world z; ``P = diag(tilt_var, bias_var)``.

        Parameters
        ----------
        m : ndarray, shape (3,)
            Up direction in the sensor frame (mean specific force), any scale.
        b : ndarray, shape (3,)
            Gyro bias, rad/s.
        tilt_var : float
            rad².
        bias_var : float
            (rad/s)².

        Returns
        -------
        bool
            False when ``m`` has no direction.
        """
        norm = np.linalg.norm(m)
        if norm < 1e-6:
            return False
        u = m / norm
        q = np.array([0.0, 1.0, 0.0, 0.0]) if 1.0 + u[2] < 1e-9 else np.array([1.0 + u[2], u[1], -u[0], 0.0])
        self.q[:] = q / np.linalg.norm(q)
        self.b[:] = b
        self.st.rest_centre[:] = b
        self.kf.P = np.diag([tilt_var] * 3 + [bias_var] * 3)
        return True

    def initialise(self, t, dt, gyro, accel, saturated):
        """Start from the mean of the first rest (tilt and bias), or from the accelerometer after the timeout.

        Parameters
        ----------
        t : float
            Sample time, s.
        dt : float
            Step, s.
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        accel : ndarray, shape (3,)
            Specific force, sensor frame, m/s².
        saturated : bool
            Whether the sample is saturated (restarts the rest window).
        """
        st, p = self.st, self.p
        if st.first_t != st.first_t:
            st.first_t = t
        win = st.init_rest
        if saturated:
            cond.rest_reset(win)
            return
        still = cond.rest_update(win, dt, *gyro, *accel, p.rest_gyro_dev, p.rest_accel_dev,
                                 p.init_duration, p.init_max_rate, (0.0, 0.0, 0.0))
        if not (still or t - st.first_t >= p.init_timeout):
            return
        if still:
            n = max(win.count, 1.0)
            bias_var = p.gyro_nd2 * (n / max(win.duration, 1e-3)) / n + (0.05 * _DEG) ** 2
            started = self.start_at(win.accel_sum / n, win.gyro_sum / n, p.init_tilt_var, bias_var)
        else:
            started = self.start_at(accel, np.zeros(3), (30.0 * _DEG) ** 2, p.init_bias_var)
        if started:
            st.initialised = True
            st.initialised_at_rest = still
            if not still:
                cond.reacquire_start(st)   # one moving sample is not the tilt: measure it

    def reacquire_finish(self):
        """Set the tilt onto the re-acquired gravity ``u`` (smallest rotation, heading kept).

        ``P_θθ = tilt_var (I − u uᵀ) + V_h u uᵀ``, no tilt-bias correlation; the low-pass restarts.
        """
        st, p = self.st, self.p
        rq = st.reacq
        tilt_var = cond.reacquire_tilt_var(st, self.packed)
        mean = rq.force_sum / rq.count
        spread2 = max(rq.force_sq / rq.count - mean @ mean, 0.0)
        rq.active = False
        if np.linalg.norm(mean) < 1e-6:
            return
        u = quat_to_matrix(rq.q).T @ mean / np.linalg.norm(mean)   # up in the sensor frame
        h = gravity_direction_in_sensor(self.q)
        axis = np.cross(u, h)
        sn = np.linalg.norm(axis)
        if sn > 1e-12:
            self.q[:] = _rotate(self.q, axis * (math.atan2(sn, u @ h) / sn))
        P = self.kf.P.copy()
        vh = u @ P[:3, :3] @ u
        P[:3, :3] = tilt_var * (_I3 - np.outer(u, u)) + vh * np.outer(u, u)
        P[:3, 3:] = 0.0
        P[3:, :3] = 0.0
        self.kf.P = P
        if p.tau > 0.0:
            cond.lowpass_reset(st, self.packed, *(p.gravity * u), cond.rate_or_default(st))
        st.lowpass_fresh = False
        st.hf_power = spread2

    # --- one sample ---------------------------------------------------------------------
    def update(self, t, gyro, accel):
        """Process one sample: the kernel's ``step`` in matrix form.

        Parameters
        ----------
        t : float
            Sample time, s.
        gyro : ndarray, shape (3,)
            Angular velocity, sensor frame, rad/s.
        accel : ndarray, shape (3,)
            Specific force, sensor frame, m/s².

        Returns
        -------
        int
            Status code (``SampleStatus.NAMES``).
        """
        st, p = self.st, self.p
        gyro = np.asarray(gyro, dtype=float)
        accel = np.asarray(accel, dtype=float)
        st.counts.samples += 1
        if not (math.isfinite(t) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            st.counts.non_finite += 1
            return self._status(_state.NON_FINITE)
        if st.last_t == st.last_t and t <= st.last_t + 1e-6:
            st.counts.out_of_order += 1
            return self._status(_state.OUT_OF_ORDER)
        gyro_sat = np.max(np.abs(gyro)) >= p.gyro_sat
        accel_sat = np.max(np.abs(accel)) >= p.accel_sat
        dt = t - st.last_t if st.last_t == st.last_t else 0.0
        gap = dt > p.max_dt
        st.last_t = t
        cond.track_rate(st, self.packed, dt)
        if not st.initialised:
            self.initialise(t, 0.0 if gap else dt, gyro, accel, gyro_sat or accel_sat)
            return self._status(_state.INITIALISING)
        status = _state.OK
        if gap:
            st.counts.gap += 1
            status = _state.GAP
            self.inflate_after_gap(dt)
            cond.reacquire_start(st)
        else:
            self.predict(dt, gyro, gyro_sat)
        if gyro_sat:
            st.counts.gyro_saturated += 1
            status = _state.GYRO_SATURATED
        if st.reacq.active:
            status = self._reacquiring(status, 0.0 if gap else dt, gyro_sat, accel_sat, gyro, accel)
        else:
            status = self._corrections(status, dt, gap, gyro_sat, accel_sat, gyro, accel)
        self.condition()
        return self._status(status)

    def _status(self, code):
        self.st.status = code
        return code

    def _reacquiring(self, status, dt, gyro_sat, accel_sat, gyro, accel):
        st = self.st
        status = _state.REACQUIRING if status == _state.OK else status
        if gyro_sat:
            cond.reacquire_start(st)
        elif accel_sat:
            st.counts.accel_saturated += 1
            status = _state.ACCEL_SATURATED
        elif cond.reacquire_step(st, self.packed, dt, *(gyro - self.b), *accel):
            self.reacquire_finish()
        cond.rest_reset(st.rest)
        st.at_rest = False
        st.trust = 0.0
        return status

    def _corrections(self, status, dt, gap, gyro_sat, accel_sat, gyro, accel):
        st, p = self.st, self.p
        at_rest = False
        if not (gap or gyro_sat or accel_sat):
            at_rest = cond.rest_update(st.rest, dt, *gyro, *accel, p.rest_gyro_dev, p.rest_accel_dev,
                                       p.rest_duration, p.rest_max_rate, st.rest_centre)
            cond.sway_update(st, dt, *gyro)
        else:
            cond.rest_reset(st.rest)
        st.at_rest = at_rest
        if gap:
            st.lowpass_fresh = True
        st.clip_age = 0.0 if accel_sat else st.clip_age + dt
        if accel_sat:
            st.counts.accel_saturated += 1
            status = _state.ACCEL_SATURATED
            st.trust = 0.0
        dt_used = 0.0 if gap else dt
        # a clipped sample is held out of the low-pass; it and its ring-down are not measured
        f = np.array(cond.accel_lowpass(st, self.packed, dt_used, *gyro, *accel, accel_sat))
        if accel_sat or st.clip_age < p.clip_hold:
            st.trust = 0.0
        else:
            self.correct_accel(dt_used, gyro, f)
        if at_rest:
            st.counts.rest += 1
            if p.rest_bias_update != 0.0:
                self.correct_rest(gyro)
        return status


def run_reference(t, gyro, accel, params: EkfParameters | None = None):
    """Run :class:`ReferenceEkf` over a recording.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity, sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force, sensor frame, m/s².
    params : EkfParameters, optional

    Returns
    -------
    q : ndarray, shape (N, 4)
        ``q_ekfworld_sensor``, w,x,y,z.
    bias : ndarray, shape (N, 3)
        Gyro bias, rad/s.
    P : ndarray, shape (N, 6, 6)
        Covariance of ``[δθ, δb]``.
    status : ndarray of int8, shape (N,)
        Status codes.
    """
    ekf = ReferenceEkf(params)
    n = len(t)
    q, b, P, status = np.empty((n, 4)), np.empty((n, 3)), np.empty((n, 6, 6)), np.empty(n, dtype=np.int8)
    for i in range(n):
        status[i] = ekf.update(float(t[i]), gyro[i], accel[i])
        q[i], b[i], P[i] = ekf.q, ekf.b, ekf.P
    return q, b, P, status
