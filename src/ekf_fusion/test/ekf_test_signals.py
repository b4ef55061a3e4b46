"""Shared synthetic IMU signals for the ekf_fusion tests (analytic, seeded)."""
import numpy as np
from scipy.spatial.transform import Rotation

G = 9.80665


def still_sensor(duration_s, rate_hz, tilt_rotation, gyro_bias=np.zeros(3), seed=0,
                 gyro_noise=6e-4, accel_noise=0.003):
    """Still sensor with orientation ``tilt_rotation`` (scipy Rotation, sensor→world).

    Returns t (N,), gyro (N,3) rad/s = bias + white noise, accel (N,3) m/s² = Rᵀ·(0,0,g) + noise.
    Noise std per sample: gyro ``gyro_noise`` rad/s, accel ``accel_noise`` g (defaults: the
    MPU-6050 datasheet densities over a 50 Hz bandwidth).
    """
    rng = np.random.default_rng(seed)
    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    up_in_sensor = tilt_rotation.inv().apply([0.0, 0.0, G])
    gyro = np.asarray(gyro_bias) + gyro_noise * rng.standard_normal((n, 3))
    accel = up_in_sensor + accel_noise * G * rng.standard_normal((n, 3))
    return t, gyro, accel


def rotating_sensor(rate_hz, rest_s, rotation_axis_sensor, rate_rad_s, rotate_s, start=None, seed=0,
                    gyro_noise=0.002, accel_noise=0.002):
    """Rest, then a constant rotation about a sensor-frame axis, then rest again (rest_s each).

    Accel is the exact specific force of a sensor rotating about its own origin. Returns
    t, gyro, accel and the true orientation (Rotation, N) sensor→world.
    """
    rng = np.random.default_rng(seed)
    start = start if start is not None else Rotation.identity()
    n_rest, n_rot = int(rest_s * rate_hz), int(rotate_s * rate_hz)
    n = 2 * n_rest + n_rot
    t = np.arange(n) / rate_hz
    axis = np.asarray(rotation_axis_sensor, dtype=float)
    axis = axis / np.linalg.norm(axis)
    omega = np.zeros((n, 3))
    omega[n_rest:n_rest + n_rot] = axis * rate_rad_s
    angle = np.clip(t - n_rest / rate_hz, 0.0, rotate_s) * rate_rad_s
    truth = start * Rotation.from_rotvec(angle[:, None] * axis)
    gyro = omega + gyro_noise * rng.standard_normal((n, 3))
    accel = truth.inv().apply([0.0, 0.0, G]) + accel_noise * G * rng.standard_normal((n, 3))
    return t, gyro, accel, truth
