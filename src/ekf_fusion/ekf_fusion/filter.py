"""Orientation EKF for one 6-DOF IMU (gyroscope + accelerometer), plain Python floats and numpy.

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
_MIN_DT_S = 1e-6  # stamps closer than this are duplicates, not a 1 MHz sample rate
_I6 = np.eye(6)
_D3 = np.arange(3)
_I3_ROWS = np.eye(3)
_ZERO6x3 = np.zeros((6, 3))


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
    The sums are plain floats (the filter calls this per sample; numpy costs ~1 µs a call).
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
        self._sg = [0.0, 0.0, 0.0]
        self._sa = [0.0, 0.0, 0.0]

    @property
    def _sum_gyro(self):
        return np.array(self._sg)

    @property
    def _sum_accel(self):
        return np.array(self._sa)

    @property
    def mean_gyro(self):
        return np.array(self._sg) / max(self.count, 1)

    @property
    def mean_accel(self):
        return np.array(self._sa) / max(self.count, 1)

    def update(self, dt: float, gyro: np.ndarray, accel: np.ndarray) -> bool:
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        return self._update(dt, gx, gy, gz, ax, ay, az)

    def _update(self, dt, gx, gy, gz, ax, ay, az) -> bool:
        # The raw rate, not the bias-corrected one: a wandering bias estimate must not be able
        # to declare a slow turn "rest" and then learn the turn as bias (positive feedback).
        if gx * gx + gy * gy + gz * gz > self.max_rate * self.max_rate:
            self.reset()
            return False
        sg, sa = self._sg, self._sa
        n = self.count
        if n:
            gd, ad = self.gyro_deviation, self.accel_deviation
            if (abs(gx - sg[0] / n) > gd or abs(gy - sg[1] / n) > gd or abs(gz - sg[2] / n) > gd
                    or abs(ax - sa[0] / n) > ad or abs(ay - sa[1] / n) > ad or abs(az - sa[2] / n) > ad):
                self.reset()
                sg, sa = self._sg, self._sa
            else:
                self.duration_s += dt
        self.count += 1
        sg[0] += gx
        sg[1] += gy
        sg[2] += gz
        sa[0] += ax
        sa[1] += ay
        sa[2] += az
        return self.duration_s >= self.min_duration_s

    @property
    def at_rest(self) -> bool:
        return self.duration_s >= self.min_duration_s


def _qmul(pw, px, py, pz, qw, qx, qy, qz):
    """Hamilton product on plain floats (same formula as :func:`quat_multiply`)."""
    return (pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw)


def _qrotvec(vx, vy, vz):
    """:func:`quat_from_rotvec` on plain floats."""
    angle = math.sqrt(vx * vx + vy * vy + vz * vz)
    if angle < 1e-12:
        return 1.0, 0.5 * vx, 0.5 * vy, 0.5 * vz
    s = math.sin(0.5 * angle) / angle
    return math.cos(0.5 * angle), s * vx, s * vy, s * vz


def _qnormalise(w, x, y, z):
    n = math.sqrt(w * w + x * x + y * y + z * z)
    return w / n, x / n, y / n, z / n


def _qmatrix(w, x, y, z):
    """:func:`quat_to_matrix` on plain floats: 9 floats, row major."""
    return (1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))


class InertialAccelFilter:
    """Low-pass filter of the accelerometer in a gyro-propagated, almost inertial frame (VQF's idea).

    Linear acceleration of a body moving in place averages out in an inertial frame; a
    second-order Butterworth low-pass there (time constant ``tau_s``, cutoff
    ``√2/(2π·tau_s)`` as in VQF) rejects it with −40 dB/decade, where correcting the tilt
    with the raw accelerometer (white measurement noise) only gives −20 dB/decade.
    ``step`` returns the filtered specific force expressed in the *current* sensor frame
    (m/s², (3,)), the quantity the EKF's gravity measurement model expects.
    The per-sample arithmetic is on plain floats (``_reset``/``_step``); ``reset``/``step``
    are the array front ends.
    """

    def __init__(self, tau_s: float):
        self.tau_s = float(tau_s)
        self._coeff_rate = None
        self._qi = None

    @property
    def q_inertial_sensor(self):
        return None if self._qi is None else np.array(self._qi)

    def _coefficients(self, rate_hz: float):
        fc = math.sqrt(2.0) / (2.0 * math.pi * self.tau_s)
        wn = min(fc / (0.5 * rate_hz), 0.99)
        b, a = butter(2, wn)
        self._b, self._a, self._zi = b.tolist(), a.tolist(), lfilter_zi(b, a).tolist()
        self._coeff_rate = rate_hz

    def reset(self, q_sensor: np.ndarray, accel: np.ndarray, rate_hz: float) -> None:
        """Restart at orientation ``q_sensor`` with the filter settled on ``accel``."""
        self._reset(np.asarray(q_sensor, dtype=float).tolist(), *np.asarray(accel, dtype=float).tolist(),
                    rate_hz)

    def _reset(self, q, ax, ay, az, rate_hz):
        self._coefficients(rate_hz)
        self._qi = tuple(q)
        r = _qmatrix(*self._qi)
        x0 = r[0] * ax + r[1] * ay + r[2] * az
        x1 = r[3] * ax + r[4] * ay + r[5] * az
        x2 = r[6] * ax + r[7] * ay + r[8] * az
        z0, z1 = self._zi
        # (2, 3) transposed direct form II state, one row per delay
        self._z = [[z0 * x0, z0 * x1, z0 * x2], [z1 * x0, z1 * x1, z1 * x2]]

    def step(self, dt: float, omega: np.ndarray, accel: np.ndarray, rate_hz: float) -> np.ndarray:
        wx, wy, wz = np.asarray(omega, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        return np.array(self._step(dt, wx, wy, wz, ax, ay, az, rate_hz))

    def _step(self, dt, wx, wy, wz, ax, ay, az, rate_hz):
        if abs(rate_hz - self._coeff_rate) > 0.05 * self._coeff_rate:
            self._coefficients(rate_hz)  # the stamps say the rate changed: redesign, keep state
        qi = _qnormalise(*_qmul(*self._qi, *_qrotvec(wx * dt, wy * dt, wz * dt)))
        self._qi = qi
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = _qmatrix(*qi)
        x0 = r0 * ax + r1 * ay + r2 * az
        x1 = r3 * ax + r4 * ay + r5 * az
        x2 = r6 * ax + r7 * ay + r8 * az
        b0, b1, b2 = self._b
        _, a1, a2 = self._a
        za, zb = self._z
        y0 = b0 * x0 + za[0]
        y1 = b0 * x1 + za[1]
        y2 = b0 * x2 + za[2]
        self._z = [[b1 * x0 - a1 * y0 + zb[0], b1 * x1 - a1 * y1 + zb[1], b1 * x2 - a1 * y2 + zb[2]],
                   [b2 * x0 - a2 * y0, b2 * x1 - a2 * y1, b2 * x2 - a2 * y2]]
        return (r0 * y0 + r3 * y1 + r6 * y2,
                r1 * y0 + r4 * y1 + r7 * y2,
                r2 * y0 + r5 * y1 + r8 * y2)


def _solve3_rows(s, rows):
    """Rows ``x`` of ``x = S⁻¹ r`` for each 3-vector ``r`` in ``rows`` (S: 3×3 nested list, by cofactors)."""
    (s00, s01, s02), (s10, s11, s12), (s20, s21, s22) = s
    c00 = s11 * s22 - s12 * s21
    c01 = s02 * s21 - s01 * s22
    c02 = s01 * s12 - s02 * s11
    c10 = s12 * s20 - s10 * s22
    c11 = s00 * s22 - s02 * s20
    c12 = s02 * s10 - s00 * s12
    c20 = s10 * s21 - s11 * s20
    c21 = s01 * s20 - s00 * s21
    c22 = s00 * s11 - s01 * s10
    det = s00 * c00 + s01 * c10 + s02 * c20
    i00, i01, i02 = c00 / det, c01 / det, c02 / det
    i10, i11, i12 = c10 / det, c11 / det, c12 / det
    i20, i21, i22 = c20 / det, c21 / det, c22 / det
    return [(i00 * r0 + i01 * r1 + i02 * r2, i10 * r0 + i11 * r1 + i12 * r2, i20 * r0 + i21 * r1 + i22 * r2)
            for r0, r1, r2 in rows]


class OrientationEkf:
    """Multiplicative quaternion EKF with gyro bias (see the module docstring).

    ``update(t_s, gyro (3,) rad/s, accel (3,) m/s²) -> q_wxyz (4,)``, the orientation of the
    sensor in the EKF's world (gravity-aligned, heading arbitrary, zero at the start).
    Until the initial rest window has been seen the result is NaN (``initialised`` False):
    a made-up attitude would look valid and not be.

    Cost: the per-sample vector arithmetic runs on plain Python floats (numpy spends ~1 µs
    per call on 3- and 4-element arrays); only the 6×6 covariance products use numpy.
    ``q`` and ``bias`` are views built on access (assigning them sets the state).
    """

    def __init__(self, params: EkfParameters | None = None):
        self.params = params if params is not None else EkfParameters()
        p = self.params
        self.P = np.eye(6)
        self._accel_lpf = InertialAccelFilter(p.accel_lowpass_tau_s) \
            if p.accel_lowpass_tau_s > 0.0 else None
        self._lpf_fresh = True  # the low-pass must be (re)started from the next sample
        self._rest = RestDetector(p.rest_gyro_deviation, p.rest_accel_deviation,
                                  p.rest_min_duration_s, p.rest_max_rate)
        self._init_rest = RestDetector(p.rest_gyro_deviation, p.rest_accel_deviation,
                                       p.init_duration_s, p.rest_max_rate)
        self._q = (math.nan, math.nan, math.nan, math.nan)
        self._b = (0.0, 0.0, 0.0)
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
        # Per-sample constants (the parameters are fixed for the filter's life).
        self._gyro_sat_level = p.saturation_fraction * p.gyro_range if p.gyro_range > 0 else math.inf
        self._accel_sat_level = p.saturation_fraction * p.accel_range if p.accel_range > 0 else math.inf
        self._gyro_nd2 = p.gyro_noise_density ** 2
        self._accel_nd2 = p.accel_noise_density ** 2
        self._bias_rw2 = p.gyro_bias_instability ** 2
        self._body_var = p.body_accel_std_mps2 ** 2
        # Preallocated transition / (I − K H) matrices: only their variable blocks are rewritten.
        self._f = np.eye(6)
        self._ikh_accel = np.eye(6)
        self._ikh_rest = np.eye(6)

    # -- state views --------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        """Orientation (4,) w,x,y,z (a new array; assign to set)."""
        return np.array(self._q)

    @q.setter
    def q(self, value):
        self._q = tuple(np.asarray(value, dtype=float).tolist())

    @property
    def bias(self) -> np.ndarray:
        """Gyro bias estimate (3,) rad/s (a new array; assign to set)."""
        return np.array(self._b)

    @bias.setter
    def bias(self, value):
        self._b = tuple(np.asarray(value, dtype=float).tolist())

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
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        self.update_values(float(t_s), gx, gy, gz, ax, ay, az)
        return np.array(self._q)

    def update_values(self, t_s: float, gx: float, gy: float, gz: float,
                      ax: float, ay: float, az: float) -> tuple:
        """:meth:`update` on plain floats; returns the orientation as a w,x,y,z tuple."""
        p = self.params
        counts = self.counts
        counts["samples"] += 1
        isfinite = math.isfinite
        if not (isfinite(t_s) and isfinite(gx) and isfinite(gy) and isfinite(gz)
                and isfinite(ax) and isfinite(ay) and isfinite(az)):
            return self._reject(SampleStatus.NON_FINITE, "non_finite")
        last_t = self.last_t
        if last_t is not None and t_s <= last_t + _MIN_DT_S:
            # Older, repeated or (within 1 µs) duplicated stamp.
            return self._reject(SampleStatus.OUT_OF_ORDER, "out_of_order")

        gyro_sat = max(abs(gx), abs(gy), abs(gz)) >= self._gyro_sat_level
        accel_sat = max(abs(ax), abs(ay), abs(az)) >= self._accel_sat_level
        dt = 0.0 if last_t is None else t_s - last_t
        gap = dt > p.max_dt_s
        self.last_t = t_s
        self._track_rate(dt)

        if not self.initialised:
            self._initialise(t_s, dt if not gap else 0.0, np.array([gx, gy, gz]), np.array([ax, ay, az]),
                             gyro_sat or accel_sat)
            return self._q

        status = SampleStatus.OK
        if gap:
            counts["gap"] += 1
            status = SampleStatus.GAP
            self._inflate_after_gap(dt)
        else:
            self._predict_values(dt, gx, gy, gz, gyro_sat)
        if gyro_sat:
            counts["gyro_saturated"] += 1
            status = SampleStatus.GYRO_SATURATED
        self.at_rest = (not gap and not gyro_sat and not accel_sat
                        and self._rest._update(dt, gx, gy, gz, ax, ay, az))
        if gap or gyro_sat or accel_sat:
            self._rest.reset()
        if gap:
            self._lpf_fresh = True
        if accel_sat:
            self._lpf_fresh = True  # the filtered vector would hold a clipped reading
            counts["accel_saturated"] += 1
            status = SampleStatus.ACCEL_SATURATED
            self.accel_trust = 0.0
        else:
            self._correct_accel_values(0.0 if gap else dt, gx, gy, gz, ax, ay, az)
        if self.at_rest:
            counts["rest"] += 1
            if p.rest_bias_update:
                self._correct_rest_values(gx, gy, gz)
        self._condition_covariance()
        self.status = status
        return self._q

    def _reject(self, status: str, counter: str):
        self.counts[counter] += 1
        self.status = status
        return self._q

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
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        self._predict_values(dt, gx, gy, gz, gyro_sat)

    def _predict_values(self, dt, gx, gy, gz, gyro_sat):
        p = self.params
        bx, by, bz = self._b
        wx, wy, wz = gx - bx, gy - by, gz - bz
        rx, ry, rz = wx * dt, wy * dt, wz * dt
        self._q = _qnormalise(*_qmul(*self._q, *_qrotvec(rx, ry, rz)))
        # Error dynamics δθ' = −[ω]× δθ − δb; exact rotation for the first block.
        r = _qmatrix(*_qrotvec(-rx, -ry, -rz))
        f = self._f
        f[:3, :3] = (r[0:3], r[3:6], r[6:9])
        f[0, 3] = f[1, 4] = f[2, 5] = -dt
        rate = math.sqrt(wx * wx + wy * wy + wz * wz)
        att_var = self._gyro_nd2 * dt + (p.gyro_scale_error * rate * dt) ** 2
        if gyro_sat:
            # The true rate exceeds full scale by an unknown amount: assume up to half of it.
            att_var += (0.5 * p.gyro_range * dt) ** 2
        bias_var = self._bias_rw2 * dt
        p_new = f @ self.P @ f.T
        p_new[0, 0] += att_var
        p_new[1, 1] += att_var
        p_new[2, 2] += att_var
        p_new[3, 3] += bias_var
        p_new[4, 4] += bias_var
        p_new[5, 5] += bias_var
        self.P = p_new

    def _inflate_after_gap(self, dt: float):
        p = self.params
        # Unknown motion during the gap: the tilt must be re-learned from the accelerometer.
        self.P[:3, :3] += np.eye(3) * (30.0 * _DEG) ** 2
        self.P[3:, 3:] += np.eye(3) * p.gyro_bias_instability ** 2 * dt

    def accel_variance(self, gyro: np.ndarray, accel: np.ndarray, rate_hz: float) -> float:
        """Measurement variance (m/s²)² of one accelerometer axis for this sample."""
        gx, gy, gz = np.asarray(gyro, dtype=float).tolist()
        ax, ay, az = np.asarray(accel, dtype=float).tolist()
        return self._accel_variance_values(gx, gy, gz, ax, ay, az, rate_hz)

    def _accel_variance_values(self, gx, gy, gz, ax, ay, az, rate_hz):
        p = self.params
        bx, by, bz = self._b
        wx, wy, wz = gx - bx, gy - by, gz - bz
        noise_var = self._accel_nd2 * 0.5 * rate_hz  # white noise over Nyquist
        if self.at_rest:
            # At rest there is no linear acceleration: only the sensor noise remains.
            motion_var = 0.0
        else:
            norm_dev = p.norm_gain * (math.sqrt(ax * ax + ay * ay + az * az) - p.gravity_mps2)
            centripetal = p.lever_arm_m * (wx * wx + wy * wy + wz * wz)
            motion_var = self._body_var + norm_dev ** 2 + centripetal ** 2
        self.accel_trust = noise_var / (noise_var + motion_var)
        return noise_var + motion_var

    def _correct_accel_values(self, dt, gx, gy, gz, ax, ay, az):
        rate = self.rate_hz if self.rate_hz is not None else 100.0
        g = self.params.gravity_mps2
        lpf = self._accel_lpf
        if lpf is not None:
            if self._lpf_fresh or dt <= 0.0:
                lpf._reset(self._q, ax, ay, az, rate)
                self._lpf_fresh = False
            else:
                bx, by, bz = self._b
                ax, ay, az = lpf._step(dt, gx - bx, gy - by, gz - bz, ax, ay, az, rate)
        # The trust follows the vector actually used: with the low-pass, a filtered norm still
        # away from g means sustained linear acceleration (a momentary jolt is already damped).
        var = self._accel_variance_values(gx, gy, gz, ax, ay, az, rate)
        w, x, y, z = self._q
        hx, hy, hz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        var = var / (g * g)
        # Jacobian H = [[h]×, 0]: P Hᵀ and S = H P Hᵀ + var·I written out.
        pr = self.P.tolist()
        p_ht = [(r[2] * hy - r[1] * hz, r[0] * hz - r[2] * hx, r[1] * hx - r[0] * hy) for r in pr]
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = p_ht[0], p_ht[1], p_ht[2]
        s = [[hy * c0 - hz * b0 + var, hy * c1 - hz * b1, hy * c2 - hz * b2],
             [hz * a0 - hx * c0, hz * a1 - hx * c1 + var, hz * a2 - hx * c2],
             [hx * b0 - hy * a0, hx * b1 - hy * a1, hx * b2 - hy * a2 + var]]
        k = _solve3_rows(s, p_ht)
        k = self._project_heading(k, hx, hy, hz)
        # I − K H: only the first three columns differ from the identity.
        ikh = self._ikh_accel
        kh = [(kr[1] * hz - kr[2] * hy, kr[2] * hx - kr[0] * hz, kr[0] * hy - kr[1] * hx) for kr in k]
        ikh[:, :3] = _ZERO6x3
        ikh[:3, :3] = _I3_ROWS
        ikh[:, :3] -= kh
        self._joseph(ikh, k, var, ax / g - hx, ay / g - hy, az / g - hz)

    def _correct_rest_values(self, gx, gy, gz):
        rate = self.rate_hz if self.rate_hz is not None else 100.0
        # At rest ω_true = 0, so the gyro reads bias + white noise (per-sample variance).
        var = self._gyro_nd2 * 0.5 * rate + (0.01 * _DEG) ** 2
        # Jacobian H = [0, I]: P Hᵀ is the last three columns of P, S its lower block + var·I.
        pr = self.P.tolist()
        p_ht = [r[3:] for r in pr]
        s = [list(p_ht[3]), list(p_ht[4]), list(p_ht[5])]
        s[0][0] += var
        s[1][1] += var
        s[2][2] += var
        k = _solve3_rows(s, p_ht)
        # Heading stays the gyro's business here too: through the attitude-bias correlation the
        # per-sample gyro noise would otherwise random-walk the unobservable heading.
        w, x, y, z = self._q
        k = self._project_heading(k, 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z)
        ikh = self._ikh_rest
        ikh[:, 3:] = _ZERO6x3
        ikh[3:, 3:] = _I3_ROWS
        ikh[:, 3:] -= k
        bx, by, bz = self._b
        self._joseph(ikh, k, var, gx - bx, gy - by, gz - bz)

    @staticmethod
    def _project_heading(k, hx, hy, hz):
        """Project the attitude rows of the gain (6 rows of 3) off the heading axis ``h``.

        Neither gravity nor the rest pseudo-measurement carries heading information, and
        through the large, unobservable heading variance and its correlations their noise
        would otherwise random-walk the heading (measured: ~1° in 60 s at rest without the
        projection, < 0.1° with it).
        """
        n = math.sqrt(hx * hx + hy * hy + hz * hz)
        ux, uy, uz = hx / n, hy / n, hz / n
        (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = k[0], k[1], k[2]
        c0 = ux * k00 + uy * k10 + uz * k20
        c1 = ux * k01 + uy * k11 + uz * k21
        c2 = ux * k02 + uy * k12 + uz * k22
        return [(k00 - ux * c0, k01 - ux * c1, k02 - ux * c2),
                (k10 - uy * c0, k11 - uy * c1, k12 - uy * c2),
                (k20 - uz * c0, k21 - uz * c1, k22 - uz * c2), k[3], k[4], k[5]]

    def _joseph(self, ikh, k, var, e0, e1, e2):
        """Joseph-form covariance update (valid for any gain: P stays SPD) and state reset."""
        k_arr = np.array(k)
        self.P = ikh @ self.P @ ikh.T + var * (k_arr @ k_arr.T)
        dx = [kr[0] * e0 + kr[1] * e1 + kr[2] * e2 for kr in k]
        self._q = _qnormalise(*_qmul(*self._q, *_qrotvec(dx[0], dx[1], dx[2])))
        # A calibrated gyro's bias is small; an estimate beyond that is the filter fooling itself.
        c = self.params.bias_clip
        bx, by, bz = self._b
        self._b = (min(max(bx + dx[3], -c), c), min(max(by + dx[4], -c), c), min(max(bz + dx[5], -c), c))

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
        w, x, y, z = self._q
        ux, uy, uz = 2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = p_mat[:3, :3].tolist()
        var_heading = ((ux * m00 + uy * m10 + uz * m20) * ux + (ux * m01 + uy * m11 + uz * m21) * uy
                       + (ux * m02 + uy * m12 + uz * m22) * uz)
        if var_heading > self.params.heading_variance_cap:
            # Congruence T P Tᵀ shrinks only the vertical direction and keeps P PSD.
            up = np.array([ux, uy, uz])
            s = math.sqrt(self.params.heading_variance_cap / var_heading)
            t = np.eye(6)
            t[:3, :3] -= (1.0 - s) * np.outer(up, up)
            p_mat = t @ p_mat @ t.T
        d = p_mat.diagonal()
        if d.min() < 1e-15:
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
