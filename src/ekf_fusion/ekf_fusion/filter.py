"""Orientation EKF for one 6-DOF IMU (gyroscope + accelerometer).

The thesis's 4-state quaternion EKF (section 4.1.6, eq. 16 / matrix A) made multiplicative,
with gyro bias states and adaptive trust; the method and the reason for each addition are
in the package README ("The filter", "Gait: heel strikes, clipping, fast swings").

* **State**: ``q_ekfworld_sensor`` (w, x, y, z; maps sensor vectors into a gravity-aligned
  world of arbitrary heading, z up) and the gyro bias ``b`` (rad/s, sensor frame); Kalman
  state ``[δθ (3), δb (3)]`` with ``q_true = q ⊗ exp(δθ/2)``, reset after every correction.
* **Prediction**: ``q̇ = ½ q ⊗ (0, ω)``, integrated exactly over ``dt`` (``q ⊗ exp(ω dt)``).
* **Correction**: ``h(q) = R(q)ᵀ e_z`` (the third **row** of ``R(q)``), measured as
  ``a / g_local``; Jacobian ``[h]×`` w.r.t. ``δθ``, 0 w.r.t. the bias. Accelerometer variance
  ``σ² = σ_noise² + σ_body² + (k_norm·(|a_f| − g))² + (r_lever·|ω|²)² + leak²·⟨|a − a_f|²⟩``
  (m/s²)², ``a_f`` the accelerometer low-passed in an almost inertial frame.
* **Rest**: a zero-rate pseudo-measurement ``z = ω_meas, h = b`` with
  ``R = σ_w²·I + c·(I − h hᵀ)`` (``c`` from the window's slow motion, horizontal axes only).
* **Bad input** never reaches the state (:mod:`ekf_fusion.sample_status`: rejected, flagged,
  counted). Parameters, their ranges and the kernel's packing: :mod:`ekf_fusion.parameters`.

Units: time s, angular rate rad/s, acceleration m/s²; quaternions numpy ``(4,)`` w, x, y, z
(:mod:`marcha_common.rotations`). One ``@njit`` kernel (:mod:`ekf_fusion._kernel`) does the
per-sample arithmetic for :meth:`OrientationEkf.update` and the batch API, so live and offline
give identical numbers; ``KERNEL`` is ``"numba"`` or ``"python"`` (``NUMBA_DISABLE_JIT=1`` or no
numba). The same filter in matrix form (filterpy) is :mod:`ekf_fusion.reference_ekf`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ekf_fusion import _kernel, _state
from ekf_fusion._jit import COMPILED
from ekf_fusion.parameters import _G0, FILTER_PARAMETERS, EkfParameters, FilterParameter, pack_parameters
from ekf_fusion.sample_status import CLIPPED_VARIANCE_SHARE, SampleStatus, at_full_scale_where_flagged
from marcha_common.rotations import quat_multiply_wxyz

__all__ = ["EkfParameters", "OrientationEkf", "EkfBatchResult", "run_filter", "run_filter_batch",
           "SampleStatus", "KERNEL", "quat_multiply", "quat_from_rotvec", "quat_to_matrix",
           "tilt_quaternion_from_accel", "gravity_direction_in_sensor", "ensure_compiled",
           "CLIPPED_VARIANCE_SHARE", "at_full_scale_where_flagged", "FILTER_PARAMETERS",
           "FilterParameter", "pack_parameters"]

KERNEL = "numba" if COMPILED else "python"
"""How the kernel runs: "numba" (machine code) or "python" (``NUMBA_DISABLE_JIT=1`` or no numba)."""


# --- quaternion arithmetic, w,x,y,z (core order of marcha_common.rotations) -----------------
# scipy Rotation costs ~10 µs per call; the filter runs these per sample, so they are
# written out on plain arrays here.  Order and meaning follow marcha_common.rotations.

def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Compute Hamilton products ``p ⊗ q`` of w,x,y,z quaternions, broadcasting.

    :func:`marcha_common.rotations.quat_multiply_wxyz`, the operations of ``_algebra.qmul`` in
    its order (so array paths match the per-sample one bit for bit).

    Parameters
    ----------
    p, q : ndarray, shape (..., 4)
        Quaternions, w,x,y,z.

    Returns
    -------
    ndarray, shape (..., 4)
    """
    return quat_multiply_wxyz(p, q)


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Return the unit quaternion of a rotation vector.

    Parameters
    ----------
    v : ndarray, shape (3,)
        Rotation vector, rad.

    Returns
    -------
    ndarray, shape (4,)
        Quaternion, w,x,y,z.
    """
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * v[0], s * v[1], s * v[2]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Return the rotation matrix of a unit quaternion: ``R @ v_sensor = v_world``.

    Parameters
    ----------
    q : ndarray, shape (4,)
        Unit quaternion ``q_world_sensor``, w,x,y,z.

    Returns
    -------
    ndarray, shape (3, 3)
    """
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def gravity_direction_in_sensor(q: np.ndarray) -> np.ndarray:
    """Return world up in the sensor frame, ``R(q)ᵀ e_z`` (the third row of ``R(q)``).

    Parameters
    ----------
    q
        See :func:`quat_to_matrix`.

    Returns
    -------
    ndarray, shape (3,)
        Unit vector, sensor frame.
    """
    w, x, y, z = q
    return np.array([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])


def tilt_quaternion_from_accel(accel: np.ndarray) -> np.ndarray:
    """Compute the minimal rotation taking the measured up direction (sensor frame) to world z.

    Zero heading in the sense of the thesis's eq. 13 (axis-angle alignment).

    Parameters
    ----------
    accel : ndarray, shape (3,)
        Specific force in the sensor frame, m/s² (any scale).

    Returns
    -------
    ndarray, shape (4,)
        ``q_world_sensor``, w,x,y,z.
    """
    u = np.asarray(accel, dtype=float) / np.linalg.norm(accel)
    # q rotates u onto e_z: axis u × e_z, half-angle formula without trigonometry.
    w = 1.0 + u[2]
    if w < 1e-9:  # upside down: any horizontal axis will do
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([w, u[1], -u[0], 0.0])
    return q / np.linalg.norm(q)




@dataclass
class EkfBatchResult:
    """Hold the filter's state after each input sample (one row per sample, rejected ones too).

    Attributes
    ----------
    q : ndarray, shape (N, 4)
        ``q_ekfworld_sensor``, w,x,y,z; NaN before initialisation, a rejected sample repeats
        the previous estimate.
    bias : ndarray, shape (N, 3)
        Gyro bias, sensor frame, rad/s.
    attitude_cov_world : ndarray, shape (N, 3, 3), or None
        ``R(q) P_θθ R(q)ᵀ``, attitude error covariance about the EKF-world axes, rad²
        (None if not requested).
    status : ndarray of int8, shape (N,)
        Codes, ``SampleStatus.NAMES[code]``.
    valid : ndarray of bool, shape (N,)
        Initialised and not rejected (what the node publishes once a calibration exists).
    counts : dict of str to int
        Counters after the last sample.
    ekf : OrientationEkf
        The filter, to continue from.
    """
    q: np.ndarray
    bias: np.ndarray
    attitude_cov_world: np.ndarray | None
    status: np.ndarray
    valid: np.ndarray
    counts: dict
    ekf: "OrientationEkf"


class _StateField:
    """A field of the filter's state record: an array (``shape`` given) read as a new float
    array and assigned, reshaped, in place; a scalar read as ``kind`` and not assignable."""

    def __init__(self, name: str, doc: str, shape: tuple | None = None, kind=float):
        self.name, self.shape, self.kind, self.__doc__ = name, shape, kind, doc

    def __get__(self, ekf, owner=None):
        if ekf is None:
            return self
        value = ekf._state[self.name][0]
        return self.kind(value) if self.shape is None else np.array(value, dtype=float)

    def __set__(self, ekf, value):
        if self.shape is None:
            raise AttributeError(f"{self.name} is read-only")
        ekf._state[self.name][0] = np.asarray(value, dtype=float).reshape(self.shape)


class OrientationEkf:
    """Multiplicative quaternion EKF with gyro bias (see the module docstring).

    :meth:`update` returns the orientation of the sensor in the EKF's world (gravity-aligned,
    heading arbitrary, zero at the start). Until the initial rest window has been seen the
    result is NaN (``initialised`` False): a made-up attitude would look valid and not be.
    :meth:`update_batch` runs many samples in one kernel call, continuing the same state.

    The state is one record (:mod:`ekf_fusion._state`) the kernel updates in place; ``q``,
    ``bias``, ``P`` return copies (assigning them sets the state). ``kernel``: ``KERNEL``.

    Parameters
    ----------
    params : EkfParameters, optional
        Default :class:`EkfParameters`.
    """

    def __init__(self, params: EkfParameters | None = None):
        self.params = params if params is not None else EkfParameters()
        self.kernel = KERNEL
        self._state = _state.new_state()
        self._p = pack_parameters(self.params)
        self._step_values = _kernel.step_values

    # -- state views --------------------------------------------------------------------
    q = _StateField("q", "Orientation (4,) w,x,y,z (a new array; assign to set).", (4,))
    bias = _StateField("bias", "Gyro bias estimate (3,) rad/s (a new array; assign to set).", (3,))
    P = _StateField("P", "6×6 covariance of ``[δθ (sensor frame, rad), δb (rad/s)]`` (a copy; assign to set).",
                    (6, 6))

    @property
    def covariance(self) -> np.ndarray:
        """Return the 6×6 covariance of ``[δθ (sensor frame, rad), δb (rad/s)]``.

        Returns
        -------
        ndarray, shape (6, 6)
        """
        return self.P

    def attitude_covariance_world(self) -> np.ndarray:
        """Return the attitude error covariance about the EKF-world axes.

        Returns
        -------
        ndarray, shape (3, 3)
            rad².
        """
        r = quat_to_matrix(self.q)
        return r @ self.P[:3, :3] @ r.T

    def attitude_covariance_in(self, c) -> np.ndarray:
        """Return the attitude covariance about the axes of ``C · (EKF world)``.

        Parameters
        ----------
        c : ndarray, shape (3, 3)
            Rotation matrix (the node passes ``Rz(−h)``, its ``world``; identity gives
            :meth:`attitude_covariance_world`).

        Returns
        -------
        ndarray, shape (9,)
            Row-major 3×3 covariance, rad².
        """
        out = np.empty((3, 3))
        _kernel.rotated_attitude_covariance(self._state, np.ascontiguousarray(c, dtype=np.float64), out)
        return out.reshape(9)

    @property
    def status(self) -> str:
        """Return what the last update did with its sample, a :class:`SampleStatus` string."""
        return SampleStatus.NAMES[int(self._state['status'][0])]

    @property
    def counts(self) -> dict:
        """Return the counters (samples, rejections, gaps, ...) as name → int."""
        c = self._state['counts'][0]
        return {name: int(c[name]) for name in _state.COUNT_NAMES}

    initialised = _StateField("initialised", "Whether the filter has an orientation.", kind=bool)
    initialised_at_rest = _StateField("initialised_at_rest", "Whether it started from rest.", kind=bool)
    at_rest = _StateField("at_rest", "Whether the sensor is at rest now.", kind=bool)
    accel_trust = _StateField("trust", "Share of the accelerometer variance that is sensor noise "
                              "(1: fully trusted, 0: skipped).")

    @property
    def rate_hz(self):
        """Return the sample rate estimated from the stamps, Hz; None before two samples."""
        r = float(self._state['rate'][0])
        return r if r > 0.0 else None

    @property
    def last_t(self):
        """Return the stamp of the last accepted sample, s; None before the first."""
        t = float(self._state['last_t'][0])
        return None if math.isnan(t) else t

    def start_from(self, q_wxyz, bias, covariance, *, at_rest: bool = True) -> None:
        """Start (or restart) from a given state instead of waiting for rest.

        The next sample restarts the low-pass and the rest detection; counters and the stamp
        history stay.

        Parameters
        ----------
        q_wxyz : array_like, shape (4,)
            Orientation ``q_ekfworld_sensor``, w,x,y,z.
        bias : array_like, shape (3,)
            Gyro bias, sensor frame, rad/s.
        covariance : array_like, shape (6, 6)
            Covariance of ``[δθ (rad), δb (rad/s)]``.
        at_rest : bool, optional
            Whether the start counts as from rest (``initialised_at_rest``).
        """
        st = _state.record(self._state)
        self.q = np.asarray(q_wxyz, dtype=float) / np.linalg.norm(q_wxyz)
        self.bias = bias
        p_mat = np.asarray(covariance, dtype=float).reshape(6, 6)
        self.P = 0.5 * (p_mat + p_mat.T)
        st.initialised = True
        st.initialised_at_rest = at_rest
        st.lowpass_fresh = True
        st.reacq.active = False
        st.rest.duration = 0.0
        st.rest.count = 0.0
        st.rest.gyro_sum[:] = 0.0
        st.rest.accel_sum[:] = 0.0
        st.rest_centre[:] = st.bias

    def accel_variance(self, gyro, accel, rate_hz: float) -> float:
        """Compute the measurement variance of one accelerometer axis for this sample (sets ``accel_trust``).

        Parameters
        ----------
        gyro : array_like, shape (3,)
            Angular velocity, sensor frame, rad/s.
        accel : array_like, shape (3,)
            Specific force, sensor frame, m/s².
        rate_hz : float
            Sample rate, Hz.

        Returns
        -------
        float
            Variance, (m/s²)².
        """
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        return float(_kernel.accel_variance(self._state, self._p, gx, gy, gz, ax, ay, az, float(rate_hz)))

    # -- the filter ---------------------------------------------------------------------
    def update(self, t_s: float, gyro, accel) -> np.ndarray:
        """Process one sample.

        Parameters
        ----------
        t_s : float
            Sample time, s.
        gyro : array_like, shape (3,)
            Angular velocity, sensor frame, rad/s.
        accel : array_like, shape (3,)
            Specific force, sensor frame, m/s².

        Returns
        -------
        ndarray, shape (4,)
            ``q_ekfworld_sensor`` after the sample, w,x,y,z (a copy); NaN before initialisation.
        """
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        r = self._step_values(self._state, self._p, float(t_s), gx, gy, gz, ax, ay, az)
        return np.array(r[1:5])

    def update_values(self, t_s: float, gx: float, gy: float, gz: float,
                      ax: float, ay: float, az: float) -> tuple:
        """Process one sample given as plain floats (:meth:`update` without arrays).

        Parameters
        ----------
        t_s : float
            Sample time, s.
        gx, gy, gz : float
            Angular velocity, sensor frame, rad/s.
        ax, ay, az : float
            Specific force, sensor frame, m/s².

        Returns
        -------
        tuple
            ``(status_code, qw, qx, qy, qz, bx, by, bz)`` after this sample: status as in
            ``SampleStatus.NAMES``, ``q_ekfworld_sensor`` w,x,y,z, gyro bias rad/s.
        """
        return self._step_values(self._state, self._p, t_s, gx, gy, gz, ax, ay, az)

    def update_batch(self, t, gyro, accel, *, covariance: bool = True) -> EkfBatchResult:
        """Run many samples through the kernel, continuing this filter's state.

        The same arithmetic as N :meth:`update` calls.

        Parameters
        ----------
        t : ndarray, shape (N,)
            Sample times, s.
        gyro : ndarray, shape (N, 3)
            Angular velocity, sensor frame, rad/s.
        accel : ndarray, shape (N, 3)
            Specific force, sensor frame, m/s².
        covariance : bool, optional
            Whether to return the attitude covariance per sample.

        Returns
        -------
        EkfBatchResult
        """
        t = np.ascontiguousarray(t, dtype=np.float64)
        gyro = np.ascontiguousarray(gyro, dtype=np.float64)
        accel = np.ascontiguousarray(accel, dtype=np.float64)
        n = len(t)
        if t.shape != (n,) or gyro.shape != (n, 3) or accel.shape != (n, 3):
            raise ValueError(f"shapes: t {t.shape}, gyro {gyro.shape}, accel {accel.shape}; "
                             "expected (N,), (N,3), (N,3)")
        q = np.empty((n, 4))
        b = np.empty((n, 3))
        cov = np.empty((n if covariance else 0, 3, 3))
        status = np.empty(n, dtype=np.int8)
        valid = np.empty(n, dtype=np.bool_)
        _kernel.run_batch(self._state, self._p, t, gyro, accel, q, b, cov, status, valid)
        return EkfBatchResult(q, b, cov if covariance else None, status, valid, self.counts, self)


def run_filter_batch(t, gyro, accel, params: EkfParameters | None = None, *,
                     covariance: bool = True) -> EkfBatchResult:
    """Run a fresh :class:`OrientationEkf` over a recording.

    Parameters
    ----------
    t, gyro, accel, covariance
        See :meth:`OrientationEkf.update_batch` (pass ``t`` as ``stamp_ns * 1e-9``, as the node
        computes it).
    params : EkfParameters, optional

    Returns
    -------
    EkfBatchResult
    """
    return OrientationEkf(params).update_batch(t, gyro, accel, covariance=covariance)


def run_filter(t, gyro, accel, params: EkfParameters | None = None, *, return_filter: bool = False):
    """Run :class:`OrientationEkf` over a recording.

    Parameters
    ----------
    t, gyro, accel, params
        See :func:`run_filter_batch`.
    return_filter : bool, optional
        Also return the filter.

    Returns
    -------
    q : ndarray, shape (N, 4)
        ``q_ekfworld_sensor``, w,x,y,z; NaN rows before initialisation, a rejected sample
        repeats the previous estimate.
    ekf : OrientationEkf
        Only if ``return_filter``.
    """
    res = run_filter_batch(t, gyro, accel, params, covariance=False)
    return (res.q, res.ekf) if return_filter else res.q


def ensure_compiled() -> float:
    """Compile (or load from numba's disk cache) every kernel entry point the node and the batch API call.

    Call before spinning, so no message waits for the compiler.

    Returns
    -------
    float
        Seconds it took; 0 when the kernel runs as Python.
    """
    global _COMPILED
    if not COMPILED or _COMPILED:
        return 0.0
    import time
    t0 = time.perf_counter()
    ekf = OrientationEkf()
    ekf.update_values(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, _G0)
    ekf.accel_variance(np.zeros(3), np.array([0.0, 0.0, _G0]), 100.0)
    ekf.attitude_covariance_in(np.eye(3))
    OrientationEkf().update_batch(np.zeros(1), np.zeros((1, 3)), np.zeros((1, 3)))
    _COMPILED = True
    return time.perf_counter() - t0


_COMPILED = False
