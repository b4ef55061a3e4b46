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
* **Bad input** never reaches the state: non-finite samples and out-of-order stamps are
  counted and rejected; a gap longer than ``max_dt_s`` inflates the attitude covariance and
  re-measures the tilt (status ``reacquiring``); saturated samples are flagged and excluded.

Units: time s, angular rate rad/s, acceleration m/s²; quaternions numpy ``(4,)`` w, x, y, z
(:mod:`marcha_common.rotations`). One ``@njit`` kernel (:mod:`ekf_fusion._kernel`) does the
per-sample arithmetic for :meth:`OrientationEkf.update` and the batch API, so live and offline
give identical numbers; ``KERNEL`` is ``"numba"`` or ``"python"`` (``NUMBA_DISABLE_JIT=1`` or no
numba). The same filter in matrix form (filterpy) is :mod:`ekf_fusion.reference_ekf`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

import numpy as np

from ekf_fusion import _kernel, _state
from ekf_fusion._jit import COMPILED
from marcha_common.rotations import quat_multiply_wxyz

__all__ = ["EkfParameters", "OrientationEkf", "EkfBatchResult", "run_filter", "run_filter_batch",
           "SampleStatus", "KERNEL", "quat_multiply", "quat_from_rotvec", "quat_to_matrix",
           "tilt_quaternion_from_accel", "gravity_direction_in_sensor", "ensure_compiled",
           "CLIPPED_VARIANCE_SHARE", "at_full_scale_where_flagged"]

_DEG = math.pi / 180.0
_G0 = 9.80665  # standard gravity: the datasheet's "g"


KERNEL = "numba" if COMPILED else "python"
"""How the kernel runs: "numba" (machine code) or "python" (``NUMBA_DISABLE_JIT=1`` or no numba)."""


# --- clipped axes flagged by the sender -------------------------------------------------
# The bridge (imu_driver.bridge_core) gives a clipped axis (raw count at ±32767/−32768) the
# variance full_scale² in imu/data_raw; after its sensor calibration the value itself may sit
# a little below full scale, where the filter's own rule (|value| ≥ saturation_fraction ×
# range) would miss it. A variance of at least this share of range² is such a flag: no
# sensor noise is half its full scale.
CLIPPED_VARIANCE_SHARE = 0.25


def at_full_scale_where_flagged(values: np.ndarray, variances: np.ndarray, full_scale: float) -> np.ndarray:
    """Set every axis flagged as clipped by its variance to ±full scale, so the filter counts and excludes it.

    Parameters
    ----------
    values : ndarray, shape (N, 3)
        Samples, m/s² or rad/s.
    variances : ndarray, shape (N, 3) or broadcastable
        The diagonal of the message covariance, in the values' units squared; an axis with a
        variance ≥ ``CLIPPED_VARIANCE_SHARE``·full_scale² is flagged.
    full_scale : float
        Full scale in the values' units; 0 (unknown) leaves the values unchanged.

    Returns
    -------
    ndarray, shape (N, 3)
        A new array with the flagged axes at ±full_scale (sign kept) when any changed, else ``values``.
    """
    if full_scale <= 0.0:
        return values
    flagged = np.asarray(variances) >= CLIPPED_VARIANCE_SHARE * full_scale * full_scale
    if not np.any(flagged):
        return values
    out = np.array(values, dtype=float, copy=True)
    flagged = np.broadcast_to(flagged, out.shape)
    out[flagged] = np.copysign(full_scale, out[flagged])
    return out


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
    q : ndarray, shape (4,)
        Unit quaternion ``q_world_sensor``, w,x,y,z.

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
class EkfParameters:
    """Filter parameters; defaults from the MPU-6050 datasheet (PS-MPU-6000A rev 3.4) and physics.

    All in SI units (the unit of each field is in its comment); the README's "Parameters
    (defaults)" table gives the reasons.

    Sensor noise (datasheet, "total RMS noise" / "noise spectral density"):

    * ``gyro_noise_density``: 0.005 °/s/√Hz, in rad/s/√Hz.
    * ``accel_noise_density``: 400 µg/√Hz, in m/s²/√Hz.
    * ``gyro_bias_instability``: bias random walk, rad/s/√s. Not in the datasheet; chosen so
      the bias can wander ~0.1 °/s in a minute (MEMS gyros of this class drift with
      temperature by ~0.03 °/s/°C).
    * ``gyro_scale_error``, ``gyro_scale_correlation_s``: a rate-proportional gyro error
      (scale, nonlinearity) the bias states cannot explain makes the attitude error grow with
      variance rate ``(gyro_scale_error·|ω|)²·gyro_scale_correlation_s`` (rad²/s), independent
      of the sample rate. Defaults: the datasheet's nonlinearity (±0.2 %), correlated over ~1 s
      of movement. ``gyro_scale_correlation_s = 0`` gives the white-per-sample form
      ``(s·|ω|·dt)²`` (sample-rate dependent).

    Motion model (physics of a body segment, not of any data set):

    * ``lowpass_leak``: the share of the linear acceleration that passes the inertial
      low-pass; the accelerometer variance grows by ``leak²·⟨|a − a_f|²⟩``, the smoothed power
      (over ``accel_lowpass_tau_s``) of what the low-pass removed (linear acceleration +
      noise). Default 0.2 = ``(f_c/f)²`` of the τ = 1.5 s Butterworth (f_c = 0.15 Hz) at
      f = 0.33 Hz, the slow end of limb movements (a 3 s cycle).
    * ``body_accel_std_mps2``: linear acceleration of a segment that the norm does not show.
    * ``norm_gain``: multiplies ``| |a_f| − g |`` (a lower bound on the linear acceleration).
    * ``lever_arm_m``: distance from sensor to the rotation centre (centripetal term).
    * ``gravity_mps2``: local gravity (the thesis used 9.78 for Mexico City).

    Raises
    ------
    ValueError
        On construction, for a non-finite or negative value, or one out of its range.
    """

    gyro_noise_density: float = 0.005 * _DEG          # rad/s/√Hz
    accel_noise_density: float = 400e-6 * _G0          # m/s²/√Hz
    gyro_bias_instability: float = 2e-5                 # rad/s/√s
    gyro_scale_error: float = 0.002                     # relative (datasheet nonlinearity ±0.2 %)
    gyro_scale_correlation_s: float = 1.0               # s (0: the scale term is white per sample)
    lowpass_leak: float = 0.2                           # 1: (f_c / 0.33 Hz)² of the τ = 1.5 s low-pass
    body_accel_std_mps2: float = 0.0                    # m/s²
    norm_gain: float = 1.0                              # 1
    lever_arm_m: float = 0.0                            # m
    gravity_mps2: float = _G0                           # m/s²
    accel_lowpass_tau_s: float = 1.5                    # s: 0 disables the inertial low-pass
    initial_bias_std: float = 0.5 * _DEG               # rad/s, when not initialised at rest
    initial_tilt_std: float = 5.0 * _DEG               # rad, after the still initialisation
    # Rest detection (VQF-like bounds; a still body on a table or a standing subject).
    rest_gyro_deviation: float = 2.0 * _DEG             # rad/s, max |ω − mean ω| at rest
    rest_accel_deviation: float = 0.5                   # m/s², max |a − mean a| at rest
    rest_min_duration_s: float = 1.0                    # s
    # rad/s, max |ω − ω at the initial rest| at rest (a slow turn is no rest)
    rest_max_rate: float = 3.0 * _DEG
    # Only a spin is excluded while waiting for the initial rest: the turn-on bias of an
    # uncalibrated MPU-6050 is up to ±20 °/s (datasheet ZRO tolerance), and the subject
    # stands in the static posture.
    init_max_rate: float = 30.0 * _DEG                  # rad/s, max measured |ω| for the initial rest
    bias_clip: float = 3.0 * _DEG                       # rad/s: |bias − bias at the initial rest| bound
    rest_bias_update: bool = True
    init_duration_s: float = 0.5                        # s of rest averaged for the start
    # s: start anyway (flagged) after this, tilt re-measured as after a gap (so a filter
    # restarted while the subject walks is honest at once; it was 5 s when such a start
    # took one accelerometer sample for the tilt)
    init_timeout_s: float = 2.0
    # Timing and input validation.
    max_dt_s: float = 0.1                               # s: longer steps are gaps, not integrated
    gyro_range: float = 1000.0 * _DEG                   # rad/s full scale (0: unknown)
    accel_range: float = 8.0 * _G0                      # m/s² full scale (0: unknown)
    saturation_fraction: float = 0.995                  # |value| ≥ this × range is saturated
    heading_variance_cap: float = math.pi ** 2          # rad²: unobservable heading, bounded
    # Re-acquisition after a gap (the motion during it was not measured): the tilt is
    # re-measured as the mean specific force in a gyro-carried frame, where gravity is
    # constant and gait's linear acceleration averages out; its error is ~ spread · τ / T for
    # T s of averaging, τ ≈ a third of a stride (the error of a periodic signal's mean over
    # T is at most A·T_s/(π·T), amplitude A, period T_s ≈ 1.1 s).
    # Ends once the mean is good to ``reacquire_tilt_std`` (at rest: at once), else after
    # ``reacquire_max_s`` with the error it has, which the normal corrections then shrink.
    # Measured (benchmarks/ekf_gap_recovery.py, 8 simulated subjects x 6 gaps of 2 s while
    # walking): sagittal angles valid again 2.3-2.5 s after a gap, none > 10° off (max 8.2°);
    # with 1.5 s: 9 values > 10° off.
    reacquire_correlation_s: float = 0.4                # s (τ)
    reacquire_tilt_std: float = 4.0 * _DEG              # rad
    reacquire_min_s: float = 0.1                        # s
    reacquire_max_s: float = 2.5                        # s
    # Gait (heel strikes clip the accelerometer, swings turn the foot at ~10 rad/s): the
    # accelerometer's ring-down after a clipped sample (heel-strike transient and soft-tissue
    # wobble, ~0.1 s) is not used; the tilt moves at most this fast by the accelerometer, so
    # a wrong tilt is corrected at a known speed and a burst of impacts cannot pull it;
    # the accelerometer does not move the bias while the segment turns faster than this.
    clip_holdoff_s: float = 0.1                         # s
    max_tilt_correction_rate: float = 5.0 * _DEG        # rad/s (0: unbounded)
    motion_bias_max_rate: float = 2.0                   # rad/s (0: no limit)
    # bound on the motion part of the accelerometer's std (the leak term overstates fast motion)
    max_motion_accel_std_mps2: float = 2.0              # m/s² (0: unbounded)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"EkfParameters.{f.name} = {v!r} must be finite and >= 0")
        for name in ("gyro_noise_density", "accel_noise_density", "gravity_mps2", "max_dt_s",
                     "rest_min_duration_s", "init_duration_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"EkfParameters.{name} must be > 0")
        if not 0.5 < self.saturation_fraction <= 1.0:
            raise ValueError("EkfParameters.saturation_fraction must be in (0.5, 1]")

    @classmethod
    def field_names(cls):
        """Return the names of all fields, in declaration order.

        Returns
        -------
        tuple of str
        """
        return tuple(f.name for f in fields(cls))


class FilterParameter(NamedTuple):
    """Describe one tunable filter parameter as the EKF node declares it and parameter files name it.

    Attributes
    ----------
    field : str
        The :class:`EkfParameters` field it sets.
    description : str
        Description with units.
    min_value, max_value : float
        Accepted range, in the field's unit.
    """
    field: str
    description: str
    min_value: float
    max_value: float


# Parameter name (ROS parameter of ``ekf_node``, key in a parameters file) -> FilterParameter;
# the name is the EkfParameters field. Float parameters only; ``rest_bias_update`` (bool) is
# declared on its own.
_FILTER_PARAMETER_TABLE = {
    "gyro_noise_density": ("gyro white noise density, rad/s/√Hz (MPU-6050: 0.005 °/s/√Hz)", 1e-9, 1.0),
    "accel_noise_density": ("accelerometer white noise density, m/s²/√Hz (MPU-6050: 400 µg/√Hz)", 1e-9, 10.0),
    "gyro_bias_instability": ("gyro bias random walk, rad/s/√s", 0.0, 1.0),
    "gyro_scale_error": ("relative rate-proportional gyro error (process noise ∝ rate; MPU-6050 nonlinearity 0.2 %)",
                         0.0, 0.5),
    "gyro_scale_correlation_s": ("correlation time of the rate-proportional gyro error, s (0: white per sample)",
                                 0.0, 60.0),
    "lowpass_leak": ("share of the linear acceleration the accelerometer low-pass lets through (trust ∝ 1/leak²)",
                     0.0, 10.0),
    "body_accel_std_mps2": ("std of segment linear acceleration, m/s² (accelerometer trust)", 0.0, 100.0),
    "norm_gain": ("accelerometer variance grows with (norm_gain·(|a|−g))²", 0.0, 100.0),
    "lever_arm_m": ("sensor distance from the rotation centre, m (centripetal term)", 0.0, 5.0),
    "gravity_mps2": ("local gravity, m/s²", 9.7, 9.9),
    "accel_lowpass_tau_s": ("time constant of the accelerometer low-pass in the inertial frame, s (0: off)",
                            0.0, 60.0),
    "rest_gyro_deviation": ("rest detection: max gyro deviation from its mean, rad/s", 1e-4, 1.0),
    "rest_accel_deviation": ("rest detection: max accelerometer deviation from its mean, m/s²", 1e-3, 10.0),
    "rest_min_duration_s": ("rest detection: minimum duration, s", 0.05, 60.0),
    "rest_max_rate": ("rest detection: max deviation of the measured rate from the initial rest's, rad/s",
                      1e-4, 1.0),
    "init_max_rate": ("initial rest: max measured rate (the bias is unknown yet), rad/s", 1e-4, 10.0),
    "bias_clip": ("bound on the gyro bias estimate's change from the initial rest's, per axis, rad/s", 0.0, 1.0),
    "init_duration_s": ("rest needed to start the filter, s", 0.01, 60.0),
    "init_timeout_s": ("start without rest (flagged) after this, s", 0.1, 600.0),
    "max_dt_s": ("a step longer than this is a gap (not integrated), s", 1e-4, 10.0),
    "gyro_range": ("gyro full scale, rad/s (0 = unknown, no saturation check)", 0.0, 100.0),
    "accel_range": ("accelerometer full scale, m/s² (0 = unknown)", 0.0, 2000.0),
    "reacquire_correlation_s": ("after a gap: the tilt re-measured over T s is off by ~ linear-acceleration "
                                "spread x this / T, s", 0.0, 10.0),
    "reacquire_tilt_std": ("after a gap: re-measure the tilt until its error is below this, rad", 1e-4, 1.0),
    "reacquire_min_s": ("after a gap: re-measure the tilt for at least this long, s", 0.0, 10.0),
    "reacquire_max_s": ("after a gap: re-measure the tilt for at most this long, s", 0.01, 60.0),
    "clip_holdoff_s": ("after a clipped accelerometer sample the accelerometer is not used for this long, s",
                       0.0, 5.0),
    "max_tilt_correction_rate": ("the accelerometer turns the tilt at most this fast, rad/s (0: unbounded)",
                                 0.0, 10.0),
    "motion_bias_max_rate": ("the accelerometer moves the gyro bias only below this rate, rad/s (0: always)",
                             0.0, 100.0),
    "max_motion_accel_std_mps2": ("bound on the motion part of the accelerometer std, m/s² (0: unbounded)",
                                  0.0, 100.0),
}
FILTER_PARAMETERS = {name: FilterParameter(name, description, lo, hi)
                     for name, (description, lo, hi) in _FILTER_PARAMETER_TABLE.items()}


class SampleStatus:
    """Name what ``update`` did with the last sample (strings, stable for diagnostics).

    ``NAMES[code]`` maps the kernel's int8 codes (``EkfBatchResult.status``) to these strings,
    ``CODES`` the reverse.
    """
    OK = "ok"
    INITIALISING = "initialising"
    NON_FINITE = "non_finite"
    OUT_OF_ORDER = "out_of_order"
    GAP = "gap"
    GYRO_SATURATED = "gyro_saturated"
    ACCEL_SATURATED = "accel_saturated"
    REACQUIRING = "reacquiring"   # after a gap, the tilt being re-measured (covariance large, honest)
    NAMES = (OK, INITIALISING, NON_FINITE, OUT_OF_ORDER, GAP, GYRO_SATURATED, ACCEL_SATURATED, REACQUIRING)
    CODES = {name: code for code, name in enumerate(NAMES)}


def pack_parameters(p: EkfParameters):
    """Pack the parameters for the kernel: per-sample constants, SI units.

    Parameters
    ----------
    p : EkfParameters

    Returns
    -------
    ndarray, shape (1,)
        A one-element structured array of dtype :data:`ekf_fusion._state.PARAMS`.
    """
    packed = _state.new_params()
    v = _state.record(packed)
    v.gyro_nd2 = p.gyro_noise_density ** 2
    v.accel_nd2 = p.accel_noise_density ** 2
    v.bias_rw2 = p.gyro_bias_instability ** 2
    v.scale_err = p.gyro_scale_error
    v.scale_corr = p.gyro_scale_correlation_s
    v.body_var = p.body_accel_std_mps2 ** 2
    v.norm_gain = p.norm_gain
    v.lever = p.lever_arm_m
    v.gravity = p.gravity_mps2
    v.tau = p.accel_lowpass_tau_s
    v.leak = p.lowpass_leak
    v.init_bias_var = p.initial_bias_std ** 2
    v.init_tilt_var = p.initial_tilt_std ** 2
    v.rest_gyro_dev = p.rest_gyro_deviation
    v.rest_accel_dev = p.rest_accel_deviation
    v.rest_duration = p.rest_min_duration_s
    v.rest_max_rate = p.rest_max_rate
    v.init_max_rate = p.init_max_rate
    v.bias_clip = p.bias_clip
    v.rest_bias_update = 1.0 if p.rest_bias_update else 0.0
    v.init_duration = p.init_duration_s
    v.init_timeout = p.init_timeout_s
    v.max_dt = p.max_dt_s
    v.gyro_range = p.gyro_range
    v.gyro_sat = p.saturation_fraction * p.gyro_range if p.gyro_range > 0 else math.inf
    v.accel_sat = p.saturation_fraction * p.accel_range if p.accel_range > 0 else math.inf
    v.heading_cap = p.heading_variance_cap
    v.reacq_corr = p.reacquire_correlation_s
    v.reacq_tilt = p.reacquire_tilt_std
    v.reacq_min = p.reacquire_min_s
    v.reacq_max = max(p.reacquire_max_s, p.reacquire_min_s)
    v.clip_hold = p.clip_holdoff_s
    v.max_corr_rate = p.max_tilt_correction_rate if p.max_tilt_correction_rate > 0 else math.inf
    v.motion_bias_rate = p.motion_bias_max_rate if p.motion_bias_max_rate > 0 else math.inf
    v.motion_var_cap = p.max_motion_accel_std_mps2 ** 2 if p.max_motion_accel_std_mps2 > 0 else math.inf
    return packed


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
    t : ndarray, shape (N,)
        Sample times, s (pass ``stamp_ns * 1e-9`` as the node computes it).
    gyro : ndarray, shape (N, 3)
        Angular velocity, sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force, sensor frame, m/s².
    params : EkfParameters, optional
    covariance : bool, optional
        Whether to return the attitude covariance per sample.

    Returns
    -------
    EkfBatchResult
    """
    return OrientationEkf(params).update_batch(t, gyro, accel, covariance=covariance)


def run_filter(t, gyro, accel, params: EkfParameters | None = None, *, return_filter: bool = False):
    """Run :class:`OrientationEkf` over a recording.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro : ndarray, shape (N, 3)
        Angular velocity, sensor frame, rad/s.
    accel : ndarray, shape (N, 3)
        Specific force, sensor frame, m/s².
    params : EkfParameters, optional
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
