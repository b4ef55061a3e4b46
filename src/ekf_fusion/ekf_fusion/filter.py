"""Orientation EKF for one 6-DOF IMU (gyroscope + accelerometer), plain numpy.

The thesis's 4-state quaternion EKF (section 4.1.6) with its slips fixed and extended
where the data demands it:

* **State**: the orientation ``q_ekfworld_sensor`` (w, x, y, z; active, maps sensor
  vectors into a gravity-aligned world of arbitrary heading, z up) and the gyroscope
  bias ``b`` (rad/s, sensor frame).  The filter is *multiplicative* (error-state):
  the Kalman state is ``[δθ (3), δb (3)]`` with ``q_true = q ⊗ exp(δθ/2)`` (``δθ`` a
  small rotation vector in the sensor frame), reset to zero after every correction.
  This keeps the quaternion exactly unit and the 6×6 covariance full rank (a 4×4
  covariance of a unit quaternion is singular along ``q``).
* **Prediction** (thesis eq. 16 / matrix A, ``q̇ = ½ q ⊗ (0, ω)``): the bias-corrected
  rate is integrated exactly over ``dt`` (``q ⊗ exp(ω dt)``) rather than to first order.
* **Correction**: a still accelerometer measures the specific force ``+g`` along world
  up, i.e. in the sensor frame the third **row** of ``R(q)`` (the thesis listing used the
  third column):  ``h(q) = R(q)ᵀ e_z``, measured as ``a / g_local`` (g units).
  Jacobian w.r.t. ``δθ``: ``[h]×``; w.r.t. the bias: 0.
* **Adaptive measurement noise** (the right way round): the accelerometer is trusted
  less while it measures more than gravity,
  ``σ² = σ_noise² + σ_body² + (k_norm·(|a| − g))² + (r_lever·|ω|²)²`` (m/s²)²:
  the norm departure is a lower bound on the linear acceleration, ``r_lever·|ω|²`` the
  centripetal acceleration of a sensor ``r_lever`` from the rotation centre.
* **Rest detection**: while gyro and accelerometer stay within small bounds of their
  mean for ``rest_min_duration_s``, the gyro reads its own bias: a zero-rate
  pseudo-measurement ``z = ω_meas, h = b`` makes all three bias axes observable.
* **Bad input** never reaches the state: NaN/inf samples and out-of-order or repeated
  stamps are rejected (counted); a gap longer than ``max_dt_s`` is not integrated
  (the motion during it is unknown) but inflates the attitude covariance; a saturated
  gyro axis inflates the process noise, a saturated accelerometer skips the correction.

Units: time s, angular rate rad/s, acceleration m/s² (the measurement is converted to g
with the configurable ``gravity_mps2``).  Quaternions are numpy ``(4,)`` w, x, y, z
(the core order of :mod:`imu_driver.rotations`).  ``run_filter`` loops the very same
``update`` so live (node) and offline (bag reprocessing) give identical numbers.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
# Imported here, not at the first sample: scipy.signal takes ~1 s to import, long enough to
# overflow a live node's input queue.
from scipy.signal import butter, lfilter_zi

__all__ = ["EkfParameters", "OrientationEkf", "run_filter", "SampleStatus", "RestDetector",
           "quat_multiply", "quat_from_rotvec", "quat_to_matrix", "tilt_quaternion_from_accel"]

_DEG = math.pi / 180.0
_G0 = 9.80665  # standard gravity: the datasheet's "g"
_MIN_DT_S = 1e-6
_I6 = np.eye(6)
_D3 = np.arange(3)  # stamps closer than this are duplicates, not a 1 MHz sample rate


# --- quaternion arithmetic, w,x,y,z (core order of imu_driver.rotations) -----------------
# scipy Rotation costs ~10 µs per call; the filter runs these per sample, so they are
# written out on plain arrays here.  Order and meaning follow imu_driver.rotations.

def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product ``p ⊗ q`` of two (4,) w,x,y,z quaternions."""
    pw, px, py, pz = p
    qw, qx, qy, qz = q
    return np.array([pw * qw - px * qx - py * qy - pz * qz,
                     pw * qx + px * qw + py * qz - pz * qy,
                     pw * qy - px * qz + py * qw + pz * qx,
                     pw * qz + px * qy - py * qx + pz * qw])


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Unit quaternion (w,x,y,z) of the rotation vector ``v`` (rad, (3,))."""
    angle = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    if angle < 1e-12:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]])
    s = math.sin(0.5 * angle) / angle
    return np.array([math.cos(0.5 * angle), s * v[0], s * v[1], s * v[2]])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """3×3 rotation matrix of a unit quaternion (w,x,y,z): ``R @ v_sensor = v_world``."""
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def gravity_direction_in_sensor(q: np.ndarray) -> np.ndarray:
    """``R(q)ᵀ e_z``: world up in the sensor frame, the third ROW of R(q) (3,)."""
    w, x, y, z = q
    return np.array([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])


def tilt_quaternion_from_accel(accel: np.ndarray) -> np.ndarray:
    """Minimal rotation taking the measured up direction (sensor frame) to world z.

    Zero heading in the sense of the thesis's eq. 13 (axis-angle alignment). (4,) w,x,y,z.
    """
    u = np.asarray(accel, dtype=float) / np.linalg.norm(accel)
    # q rotates u onto e_z: axis u × e_z, half-angle formula without trigonometry.
    w = 1.0 + u[2]
    if w < 1e-9:  # upside down: any horizontal axis will do
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([w, u[1], -u[0], 0.0])
    return q / np.linalg.norm(q)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


@dataclass
class EkfParameters:
    """Filter parameters; defaults from the MPU-6050 datasheet (PS-MPU-6000A rev 3.4) and physics.

    Sensor noise (datasheet, "total RMS noise" / "noise spectral density"):
      ``gyro_noise_density``   0.005 °/s/√Hz → rad/s/√Hz
      ``accel_noise_density``  400 µg/√Hz → m/s²/√Hz
      ``gyro_bias_instability`` rad/s/√s: bias random walk. Not in the datasheet; chosen so
        the bias can wander ~0.1 °/s in a minute (MEMS gyros of this class drift with
        temperature by ~0.03 °/s/°C).
      ``gyro_scale_error``: relative scale/cross-axis error after six-position calibration
        (datasheet: ±3 % initial tolerance, ±2 % cross-axis before calibration).
    Motion model (physics of a body segment, not of any data set):
      ``body_accel_std_mps2``: linear acceleration of a segment that the norm does not show.
      ``norm_gain``: multiplies ``| |a| − g |`` (a lower bound on the linear acceleration).
      ``lever_arm_m``: distance from sensor to the rotation centre (centripetal term).
    ``gravity_mps2``: local gravity (the thesis used 9.78 for Mexico City).
    """

    gyro_noise_density: float = 0.005 * _DEG          # rad/s/√Hz
    accel_noise_density: float = 400e-6 * _G0          # m/s²/√Hz
    gyro_bias_instability: float = 2e-5                 # rad/s/√s
    gyro_scale_error: float = 0.0                       # relative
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
    rest_max_rate: float = 3.0 * _DEG                   # rad/s, max measured |ω| at rest (a slow turn is no rest)
    bias_clip: float = 3.0 * _DEG                       # rad/s: |bias| bound (calibrated sensor)
    rest_bias_update: bool = True
    init_duration_s: float = 0.5                        # s of rest averaged for the start
    init_timeout_s: float = 5.0                         # s: start anyway (flagged) after this
    # Timing and input validation.
    max_dt_s: float = 0.1                               # s: longer steps are gaps, not integrated
    gyro_range: float = 1000.0 * _DEG                   # rad/s full scale (0: unknown)
    accel_range: float = 8.0 * _G0                      # m/s² full scale (0: unknown)
    saturation_fraction: float = 0.995                  # |value| ≥ this × range is saturated
    heading_variance_cap: float = math.pi ** 2          # rad²: unobservable heading, bounded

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
        return tuple(f.name for f in fields(cls))


class SampleStatus:
    """What ``update`` did with the last sample (strings, stable for diagnostics)."""
    OK = "ok"
    INITIALISING = "initialising"
    NON_FINITE = "non_finite"
    OUT_OF_ORDER = "out_of_order"
    GAP = "gap"
    GYRO_SATURATED = "gyro_saturated"
    ACCEL_SATURATED = "accel_saturated"


class RestDetector:
    """Rest = gyro and accelerometer stay within fixed bounds of their running mean.

    ``update(dt, gyro, accel) -> bool`` (rad/s, m/s², sensor frame); the running means
    (``mean_gyro``, ``mean_accel``) are over the current rest window. A constant rotation
    has a small deviation too, so the measured rate must also stay below ``max_rate``.
    """

    def __init__(self, gyro_deviation: float, accel_deviation: float, min_duration_s: float,
                 max_rate: float = math.inf):
        self.max_rate = max_rate
        self.gyro_deviation = gyro_deviation
        self.accel_deviation = accel_deviation
        self.min_duration_s = min_duration_s
        self.reset()

    def reset(self):
        self.duration_s = 0.0
        self.count = 0
        self._sum_gyro = np.zeros(3)
        self._sum_accel = np.zeros(3)

    @property
    def mean_gyro(self):
        return self._sum_gyro / max(self.count, 1)

    @property
    def mean_accel(self):
        return self._sum_accel / max(self.count, 1)

    def update(self, dt: float, gyro: np.ndarray, accel: np.ndarray) -> bool:
        # The raw rate, not the bias-corrected one: a wandering bias estimate must not be able
        # to declare a slow turn "rest" and then learn the turn as bias (positive feedback).
        if float(gyro @ gyro) > self.max_rate * self.max_rate:
            self.reset()
            return False
        if self.count:
            if (np.max(np.abs(gyro - self.mean_gyro)) > self.gyro_deviation
                    or np.max(np.abs(accel - self.mean_accel)) > self.accel_deviation):
                self.reset()
            else:
                self.duration_s += dt
        self.count += 1
        self._sum_gyro += gyro
        self._sum_accel += accel
        return self.duration_s >= self.min_duration_s

    @property
    def at_rest(self) -> bool:
        return self.duration_s >= self.min_duration_s


class InertialAccelFilter:
    """Low-pass filter of the accelerometer in a gyro-propagated, almost inertial frame (VQF's idea).

    Linear acceleration of a body moving in place averages out in an inertial frame; a
    second-order Butterworth low-pass there (time constant ``tau_s``, cutoff
    ``√2/(2π·tau_s)`` as in VQF) rejects it with −40 dB/decade, where correcting the tilt
    with the raw accelerometer (white measurement noise) only gives −20 dB/decade.
    ``step`` returns the filtered specific force expressed in the *current* sensor frame
    (m/s², (3,)), the quantity the EKF's gravity measurement model expects.
    """

    def __init__(self, tau_s: float):
        self.tau_s = float(tau_s)
        self._coeff_rate = None
        self.q_inertial_sensor = None

    def _coefficients(self, rate_hz: float):
        fc = math.sqrt(2.0) / (2.0 * math.pi * self.tau_s)
        wn = min(fc / (0.5 * rate_hz), 0.99)
        b, a = butter(2, wn)
        self._b, self._a, self._zi = b, a, lfilter_zi(b, a)
        self._coeff_rate = rate_hz

    def reset(self, q_sensor: np.ndarray, accel: np.ndarray, rate_hz: float) -> None:
        """Restart at orientation ``q_sensor`` with the filter settled on ``accel``."""
        self._coefficients(rate_hz)
        self.q_inertial_sensor = np.array(q_sensor, dtype=float)
        a_inertial = quat_to_matrix(self.q_inertial_sensor) @ accel
        self._z = np.outer(self._zi, a_inertial)  # (2, 3) transposed direct form II state

    def step(self, dt: float, omega: np.ndarray, accel: np.ndarray, rate_hz: float) -> np.ndarray:
        if abs(rate_hz - self._coeff_rate) > 0.05 * self._coeff_rate:
            self._coefficients(rate_hz)  # the stamps say the rate changed: redesign, keep state
        self.q_inertial_sensor = quat_multiply(self.q_inertial_sensor, quat_from_rotvec(omega * dt))
        self.q_inertial_sensor /= math.sqrt(float(self.q_inertial_sensor @ self.q_inertial_sensor))
        r = quat_to_matrix(self.q_inertial_sensor)
        x = r @ accel
        b, a, z = self._b, self._a, self._z
        y = b[0] * x + z[0]
        z[0] = b[1] * x - a[1] * y + z[1]
        z[1] = b[2] * x - a[2] * y
        return r.T @ y


class OrientationEkf:
    """Multiplicative quaternion EKF with gyro bias (see the module docstring).

    ``update(t_s, gyro (3,) rad/s, accel (3,) m/s²) -> q_wxyz (4,)``, the orientation of the
    sensor in the EKF's world (gravity-aligned, heading arbitrary, zero at the start).
    Until the initial rest window has been seen the result is NaN (``initialised`` False):
    a made-up attitude would look valid and not be.
    """

    def __init__(self, params: EkfParameters | None = None):
        self.params = params if params is not None else EkfParameters()
        self.P = np.eye(6)
        self._accel_lpf = InertialAccelFilter(self.params.accel_lowpass_tau_s) \
            if self.params.accel_lowpass_tau_s > 0.0 else None
        self._lpf_fresh = True  # the low-pass must be (re)started from the next sample
        self._rest = RestDetector(self.params.rest_gyro_deviation, self.params.rest_accel_deviation,
                                  self.params.rest_min_duration_s, self.params.rest_max_rate)
        self._init_rest = RestDetector(self.params.rest_gyro_deviation, self.params.rest_accel_deviation,
                                       self.params.init_duration_s, self.params.rest_max_rate)
        self.q = np.full(4, np.nan)
        self.bias = np.zeros(3)
        self.initialised = False
        self.initialised_at_rest = False
        self.last_t = None
        self._first_t = None
        self.status = SampleStatus.INITIALISING
        self.accel_trust = 0.0
        self.at_rest = False
        self.counts = {k: 0 for k in ("samples", "non_finite", "out_of_order", "gap",
                                      "gyro_saturated", "accel_saturated", "rest")}
        self.rate_hz = None

    # -- public views -------------------------------------------------------------------
    @property
    def covariance(self) -> np.ndarray:
        """6×6 covariance of ``[δθ (sensor frame, rad), δb (rad/s)]``."""
        return self.P

    def attitude_covariance_world(self) -> np.ndarray:
        """3×3 attitude error covariance (rad²) about the EKF-world axes."""
        r = quat_to_matrix(self.q)
        return r @ self.P[:3, :3] @ r.T

    # -- the filter ---------------------------------------------------------------------
    def update(self, t_s: float, gyro, accel) -> np.ndarray:
        """Process one sample stamped ``t_s`` (s); returns the orientation (4,) w,x,y,z (a copy)."""
        p = self.params
        self.counts["samples"] += 1
        gyro = np.asarray(gyro, dtype=float)
        accel = np.asarray(accel, dtype=float)
        t_s = float(t_s)
        if not (math.isfinite(t_s) and np.all(np.isfinite(gyro)) and np.all(np.isfinite(accel))):
            return self._reject(SampleStatus.NON_FINITE, "non_finite")
        if self.last_t is not None and t_s <= self.last_t + _MIN_DT_S:
            # Older, repeated or (within 1 µs) duplicated stamp.
            return self._reject(SampleStatus.OUT_OF_ORDER, "out_of_order")

        gyro_sat = p.gyro_range > 0 and np.max(np.abs(gyro)) >= p.saturation_fraction * p.gyro_range
        accel_sat = p.accel_range > 0 and np.max(np.abs(accel)) >= p.saturation_fraction * p.accel_range
        dt = 0.0 if self.last_t is None else t_s - self.last_t
        gap = dt > p.max_dt_s
        self.last_t = t_s
        self._track_rate(dt)

        if not self.initialised:
            self._initialise(t_s, dt if not gap else 0.0, gyro, accel, gyro_sat or accel_sat)
            return self.q.copy()

        status = SampleStatus.OK
        if gap:
            self.counts["gap"] += 1
            status = SampleStatus.GAP
            self._inflate_after_gap(dt)
        else:
            self._predict(dt, gyro, gyro_sat)
        if gyro_sat:
            self.counts["gyro_saturated"] += 1
            status = SampleStatus.GYRO_SATURATED
        self.at_rest = (not gap and not gyro_sat and not accel_sat
                        and self._rest.update(dt, gyro, accel))
        if gap or gyro_sat or accel_sat:
            self._rest.reset()
        if gap:
            self._lpf_fresh = True
        if accel_sat:
            self._lpf_fresh = True  # the filtered vector would hold a clipped reading
            self.counts["accel_saturated"] += 1
            status = SampleStatus.ACCEL_SATURATED
            self.accel_trust = 0.0
        else:
            self._correct_accel(0.0 if gap else dt, gyro, accel)
        if self.at_rest:
            self.counts["rest"] += 1
            if p.rest_bias_update:
                self._correct_rest(gyro)
        self._condition_covariance()
        self.status = status
        return self.q.copy()

    def _reject(self, status: str, counter: str) -> np.ndarray:
        self.counts[counter] += 1
        self.status = status
        return self.q.copy()

    def _initialise(self, t_s, dt, gyro, accel, saturated):
        """Wait for ``init_duration_s`` of rest; start from its mean accel (tilt) and mean gyro (bias)."""
        p = self.params
        self.status = SampleStatus.INITIALISING
        if self._first_t is None:
            self._first_t = t_s
        if saturated:
            self._init_rest.reset()
            return
        still = self._init_rest.update(dt, gyro, accel)
        timed_out = t_s - self._first_t >= p.init_timeout_s
        if not (still or timed_out):
            return
        if still:
            mean_accel, bias = self._init_rest.mean_accel, self._init_rest.mean_gyro
            # The mean over n rest samples: its uncertainty is the white noise over the window.
            n = max(self._init_rest.count, 1)
            rate = n / max(self._init_rest.duration_s, 1e-3)
            bias_var = (p.gyro_noise_density ** 2 * rate / n) + (0.05 * _DEG) ** 2
            tilt_var = p.initial_tilt_std ** 2
        else:
            # No rest seen: start from the latest accel direction, flagged, with wide covariance.
            mean_accel, bias = accel, np.zeros(3)
            bias_var = p.initial_bias_std ** 2
            tilt_var = (30.0 * _DEG) ** 2
        if np.linalg.norm(mean_accel) < 1e-6:
            return
        self.q = tilt_quaternion_from_accel(mean_accel)
        self.bias = np.array(bias, dtype=float)
        self.P = np.diag([tilt_var, tilt_var, tilt_var, bias_var, bias_var, bias_var])
        self.initialised = True
        self.initialised_at_rest = bool(still)

    def _predict(self, dt: float, gyro: np.ndarray, gyro_sat: bool):
        p = self.params
        omega = gyro - self.bias
        rotvec = omega * dt
        self.q = quat_multiply(self.q, quat_from_rotvec(rotvec))
        self.q /= math.sqrt(float(self.q @ self.q))
        # Error dynamics δθ' = −[ω]× δθ − δb; exact rotation for the first block.
        rot_back = quat_to_matrix(quat_from_rotvec(-rotvec))
        f = _I6.copy()
        f[:3, :3] = rot_back
        f[_D3, _D3 + 3] = -dt
        rate = float(np.linalg.norm(omega))
        att_var = p.gyro_noise_density ** 2 * dt + (p.gyro_scale_error * rate * dt) ** 2
        if gyro_sat:
            # The true rate exceeds full scale by an unknown amount: assume up to half of it.
            att_var += (0.5 * p.gyro_range * dt) ** 2
        bias_var = p.gyro_bias_instability ** 2 * dt
        p_new = f @ self.P @ f.T
        p_new[_D3, _D3] += att_var
        p_new[_D3 + 3, _D3 + 3] += bias_var
        self.P = p_new

    def _inflate_after_gap(self, dt: float):
        p = self.params
        # Unknown motion during the gap: the tilt must be re-learned from the accelerometer.
        self.P[:3, :3] += np.eye(3) * (30.0 * _DEG) ** 2
        self.P[3:, 3:] += np.eye(3) * p.gyro_bias_instability ** 2 * dt

    def accel_variance(self, gyro: np.ndarray, accel: np.ndarray, rate_hz: float) -> float:
        """Measurement variance (m/s²)² of one accelerometer axis for this sample."""
        p = self.params
        omega = gyro - self.bias
        noise_var = p.accel_noise_density ** 2 * 0.5 * rate_hz  # white noise over Nyquist
        norm_dev = p.norm_gain * (float(np.linalg.norm(accel)) - p.gravity_mps2)
        centripetal = p.lever_arm_m * float(omega @ omega)
        # At rest there is no linear acceleration: only the sensor noise remains.
        motion_var = 0.0 if self.at_rest else p.body_accel_std_mps2 ** 2 + norm_dev ** 2 + centripetal ** 2
        self.accel_trust = noise_var / (noise_var + motion_var)
        return noise_var + motion_var

    def _correct_accel(self, dt: float, gyro: np.ndarray, accel: np.ndarray):
        p = self.params
        rate = self._estimate_rate()
        g = p.gravity_mps2
        if self._accel_lpf is not None:
            if self._lpf_fresh or dt <= 0.0:
                self._accel_lpf.reset(self.q, accel, rate)
                self._lpf_fresh = False
            else:
                accel = self._accel_lpf.step(dt, gyro - self.bias, accel, rate)
        # The trust follows the vector actually used: with the low-pass, a filtered norm still
        # away from g means sustained linear acceleration (a momentary jolt is already damped).
        var = self.accel_variance(gyro, accel, rate)
        h = gravity_direction_in_sensor(self.q)
        jac = np.zeros((3, 6))
        jac[:, :3] = _skew(h)
        self._kalman_update(accel / g - h, jac, var / (g * g), heading_axis=h)

    def _correct_rest(self, gyro: np.ndarray):
        p = self.params
        rate = self._estimate_rate()
        jac = np.zeros((3, 6))
        jac[:, 3:] = np.eye(3)
        # At rest ω_true = 0, so the gyro reads bias + white noise (per-sample variance).
        var = p.gyro_noise_density ** 2 * 0.5 * rate + (0.01 * _DEG) ** 2
        # Heading stays the gyro's business here too: through the attitude-bias correlation the
        # per-sample gyro noise would otherwise random-walk the unobservable heading.
        self._kalman_update(gyro - self.bias, jac, var, heading_axis=gravity_direction_in_sensor(self.q))

    def _kalman_update(self, innovation: np.ndarray, jac: np.ndarray, var: float, heading_axis=None):
        """Error-state update with the Joseph form (valid for any gain: P stays SPD).

        With ``heading_axis`` (world up in the sensor frame) the attitude part of the gain
        is projected off that axis: neither gravity nor the rest pseudo-measurement carries
        heading information, and through the large, unobservable heading variance and its
        correlations their noise would otherwise random-walk the heading (measured: ~1° in
        60 s at rest without the projection, < 0.1° with it).
        """
        p_ht = self.P @ jac.T
        s = jac @ p_ht
        s[0, 0] += var
        s[1, 1] += var
        s[2, 2] += var
        k = np.linalg.solve(s, p_ht.T).T  # S is symmetric
        if heading_axis is not None:
            u = heading_axis / math.sqrt(float(heading_axis @ heading_axis))
            k[:3] -= np.outer(u, u @ k[:3])
        i_kh = _I6 - k @ jac
        self.P = i_kh @ self.P @ i_kh.T + var * (k @ k.T)
        dx = k @ innovation
        self.q = quat_multiply(self.q, quat_from_rotvec(dx[:3]))
        self.q /= math.sqrt(float(self.q @ self.q))
        # A calibrated gyro's bias is small; an estimate beyond that is the filter fooling itself.
        self.bias = np.clip(self.bias + dx[3:], -self.params.bias_clip, self.params.bias_clip)

    def _track_rate(self, dt: float):
        """Sample rate (Hz) from the stamps, smoothed: per-sample noise variances depend on it."""
        if not 0.0 < dt <= self.params.max_dt_s:
            return
        if self.rate_hz is None:
            self.rate_hz = 1.0 / dt
        elif 0.2 < dt * self.rate_hz < 5.0:  # one odd interval (jitter, a dropped sample) is no new rate
            self.rate_hz = 0.99 * self.rate_hz + 0.01 / dt

    def _estimate_rate(self) -> float:
        return self.rate_hz if self.rate_hz is not None else 100.0

    def _condition_covariance(self):
        """Keep P symmetric positive definite and the unobservable heading variance bounded."""
        p_mat = self.P
        p_mat = 0.5 * (p_mat + p_mat.T)
        up = gravity_direction_in_sensor(self.q)  # world vertical in the sensor frame
        var_heading = float(up @ p_mat[:3, :3] @ up)
        if var_heading > self.params.heading_variance_cap:
            # Congruence T P Tᵀ shrinks only the vertical direction and keeps P PSD.
            s = math.sqrt(self.params.heading_variance_cap / var_heading)
            t = np.eye(6)
            t[:3, :3] -= (1.0 - s) * np.outer(up, up)
            p_mat = t @ p_mat @ t.T
        d = np.diagonal(p_mat)
        if np.any(d < 1e-15):
            p_mat = p_mat + np.diag(np.where(d < 1e-15, 1e-15, 0.0))
        self.P = p_mat


def run_filter(t, gyro, accel, params: EkfParameters | None = None, *, return_filter: bool = False):
    """Run :class:`OrientationEkf` over a recording.

    ``t`` (N,) s, ``gyro`` (N,3) rad/s, ``accel`` (N,3) m/s², sensor frame. Returns (N,4)
    w,x,y,z ``q_ekfworld_sensor`` (NaN rows before initialisation; a rejected sample repeats
    the previous estimate), and the filter too if ``return_filter``.
    """
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    if gyro.shape != (len(t), 3) or accel.shape != (len(t), 3):
        raise ValueError(f"shapes: t {t.shape}, gyro {gyro.shape}, accel {accel.shape}; expected (N,), (N,3), (N,3)")
    ekf = OrientationEkf(params)
    out = np.empty((len(t), 4))
    for i in range(len(t)):
        out[i] = ekf.update(t[i], gyro[i], accel[i])
    return (out, ekf) if return_filter else out
