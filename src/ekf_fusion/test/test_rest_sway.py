"""Zero-rate update at rest against a standing subject's postural sway (analytic cases, no ROS).

A standing subject is "at rest" for the detector (rate within 2 °/s of its mean) but its
segments still turn by a few tenths of °/s. The zero-rate update must not learn that motion
as gyro bias on the horizontal axes (the accelerometer sees the sway as the tilt it is), yet
must keep learning the vertical axis' bias at full weight (nothing else observes it).
"""
import math
import os
import sys

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf_test_signals import G  # noqa: E402

from ekf_fusion.filter import EkfParameters, OrientationEkf, run_filter_batch

RATE = 100.0
GYRO_NOISE = 6e-4      # rad/s per sample: MPU-6050 0.005 °/s/√Hz over 50 Hz
ACCEL_NOISE = 0.003    # g per sample


def standing_subject(sway_rate_dps, sway_hz, bias_dps, vertical_bias_step_dps=0.0, still_s=3.0, sway_s=5.0, seed=1):
    """Upright sensor (z up): ``still_s`` motionless, then sway about the sensor x axis (horizontal)
    with rate ``sway_rate_dps·sin(2π·sway_hz·t')`` for ``sway_s`` s (half a slow period: the rate
    keeps one sign, like the lean before gait initiation). From the sway's start the vertical (z)
    bias steps by ``vertical_bias_step_dps``. Returns t, gyro rad/s, accel m/s², true bias (N, 3)."""
    rng = np.random.default_rng(seed)
    n0, n1 = int(still_s * RATE), int(sway_s * RATE)
    n = n0 + n1
    t = np.arange(n) / RATE
    omega = np.zeros((n, 3))
    ts = t[n0:] - still_s
    omega[n0:, 0] = np.radians(sway_rate_dps) * np.sin(2.0 * math.pi * sway_hz * ts)
    angle = np.concatenate([[0.0], np.cumsum(omega[1:, 0] / RATE)])   # the rate of sample i over (i-1, i]
    up = Rotation.from_rotvec(np.outer(angle, [1.0, 0.0, 0.0])).inv().apply([0.0, 0.0, G])
    bias = np.tile(np.radians(bias_dps), (n, 1))
    bias[n0:, 2] += math.radians(vertical_bias_step_dps)
    gyro = omega + bias + GYRO_NOISE * rng.standard_normal((n, 3))
    accel = up + ACCEL_NOISE * G * rng.standard_normal((n, 3))
    return t, gyro, accel, bias, omega


def test_sway_is_rest_for_the_detector_but_not_learned_as_horizontal_bias():
    bias_dps = [0.3, -0.2, 0.1]
    # 0.6 °/s peak over half a 0.1 Hz period: 0.38 °/s mean rate, 1.9° of lean, all within the
    # rest bounds (the subject counts as still throughout).
    t, gyro, accel, bias, omega = standing_subject(0.6, 0.1, bias_dps)
    res = run_filter_batch(t, gyro, accel, EkfParameters())
    ekf = res.ekf
    sway = t >= 3.0
    mean_sway_dps = math.degrees(float(np.mean(omega[sway, 0])))
    assert mean_sway_dps > 0.3
    assert ekf.counts["rest"] > 0.9 * len(t) - 100   # at rest (after the first window) all along
    err_x = abs(math.degrees(res.bias[-1, 0] - bias[-1, 0]))
    # A zero-rate update at full weight takes (almost all of) the mean sway as bias: 0.3-0.4 °/s.
    # Weighted by the window's own rate spread it learns a small share of it.
    assert err_x < 0.25 * mean_sway_dps, (err_x, mean_sway_dps)
    # The tilt follows the lean (the accelerometer, trusted at rest, sees it).
    lean_deg = math.degrees(np.sum(omega[:, 0]) / RATE)
    up_est = np.array([2 * (res.q[-1, 1] * res.q[-1, 3] - res.q[-1, 0] * res.q[-1, 2]),
                       2 * (res.q[-1, 2] * res.q[-1, 3] + res.q[-1, 0] * res.q[-1, 1]),
                       res.q[-1, 0] ** 2 - res.q[-1, 1] ** 2 - res.q[-1, 2] ** 2 + res.q[-1, 3] ** 2])
    tilt_deg = math.degrees(math.atan2(up_est[1], up_est[2]))    # rotation about x: up moves to +y·sin
    assert abs(tilt_deg - lean_deg) < 0.3, (tilt_deg, lean_deg)


def test_vertical_bias_keeps_full_weight_while_swaying():
    # The vertical bias changes as the sway starts: only the zero-rate update observes it.
    t, gyro, accel, bias, _ = standing_subject(0.6, 0.1, [0.0, 0.0, 0.0], vertical_bias_step_dps=0.3)
    res = run_filter_batch(t, gyro, accel, EkfParameters())
    err_z = abs(math.degrees(res.bias[-1, 2] - bias[-1, 2]))
    # 5 s after the step the plain zero-rate update (no sway term) is 0.04 °/s off: the same.
    assert err_z < 0.06, err_z


def _bias_error_after_rest(t, gyro, accel, true_bias):
    """|learned − true| gyro bias (°/s, per axis) after the filter ran through the samples,
    started level with no bias and 1° / 0.5 °/s of uncertainty; it must be at rest then."""
    ekf = OrientationEkf(EkfParameters())
    p0 = np.diag([math.radians(1.0) ** 2] * 3 + [math.radians(0.5) ** 2] * 3)
    ekf.start_from([1.0, 0.0, 0.0, 0.0], np.zeros(3), p0)
    for i in range(len(t)):
        ekf.update(t[i], gyro[i], accel[i])
    assert ekf.at_rest
    return np.degrees(np.abs(ekf.bias - true_bias))


def test_still_table_keeps_full_weight_on_every_axis():
    # No motion: the window's spread is the white noise, the update is the plain zero-rate one
    # and a bias the filter was not told about is learned on all axes within seconds.
    true_bias = np.radians([0.4, -0.3, 0.2])
    t, gyro, accel, _, _ = standing_subject(0.0, 0.1, np.degrees(true_bias), still_s=4.0, sway_s=0.0)
    err = _bias_error_after_rest(t, gyro, accel, true_bias)
    assert np.all(err < 0.03), err


def test_hand_tremor_is_no_slow_motion():
    # A sensor held still by hand: 10 Hz tremor of ±1 °/s on a horizontal axis (within the rest
    # bounds) averages out within the window: the bias is learned as on a table.
    true_bias = np.radians([0.4, -0.3, 0.2])
    t, gyro, accel, _, _ = standing_subject(0.0, 0.1, np.degrees(true_bias), still_s=4.0, sway_s=0.0)
    tremor = np.radians(1.0) * np.sin(2.0 * math.pi * 10.0 * t)
    gyro[:, 1] += tremor
    # the tilt it causes (±0.016°) in the accelerometer, exactly
    angle = np.concatenate([[0.0], np.cumsum(tremor[1:] / RATE)])
    accel = Rotation.from_rotvec(np.outer(angle, [0.0, 1.0, 0.0])).inv().apply([0.0, 0.0, G]) \
        + (accel - [0.0, 0.0, G])
    err = _bias_error_after_rest(t, gyro, accel, true_bias)
    assert np.all(err < 0.03), err
