"""Gait: clipped heel strikes, impact bursts and fast swings against analytic expectations."""
import math
import os
import sys

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf_test_signals import _IMPACT_PEAK, _IMPACT_PHASE, G, foot_walking, inclination_error_deg, still_sensor  # noqa: E402

from ekf_fusion.filter import EkfParameters, OrientationEkf, SampleStatus, run_filter_batch

FOOT_RANGES = dict(gyro_range=np.radians(2000.0), accel_range=16 * G)
ACCEL_SAT = SampleStatus.CODES[SampleStatus.ACCEL_SATURATED]


def tilt_deg(q, up_true_sensor):
    """Angle (deg) between the estimate's world up in the sensor frame and the true one."""
    w, x, y, z = q
    h = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z])
    return math.degrees(math.acos(min(1.0, float(np.dot(h, up_true_sensor)))))


def taps(accel, rate_hz, every_s, peak_g, seed=0):
    """Add a zero-mean heel-strike-like transient (30 Hz, 8 ms decay, mostly along sensor z) every ``every_s``."""
    rng = np.random.default_rng(seed)
    out = accel.copy()
    t = np.arange(len(accel)) / rate_hz
    for t0 in np.arange(1.0, t[-1], every_s):
        dt = np.clip(t - t0, 0.0, None)
        pulse = np.where(t >= t0, np.exp(-dt / 0.008) * np.sin(2 * np.pi * 30.0 * dt + _IMPACT_PHASE), 0.0)
        out += peak_g * G * pulse[:, None] * (np.array([0.35, 0.15, 1.0]) + 0.1 * rng.standard_normal(3)) / _IMPACT_PEAK
    return out


def test_clipped_accelerometer_samples_are_counted_and_do_not_enter_the_estimate():
    t, gyro, accel, truth, info = foot_walking(20.0, 200.0, seed=2, impact_g=(15.0, 40.0))
    params = EkfParameters(**FOOT_RANGES)
    res = run_filter_batch(t, gyro, accel, params)
    at_full_scale = np.max(np.abs(accel), axis=1) >= params.saturation_fraction * params.accel_range
    assert at_full_scale.sum() >= 10 and np.array_equal(at_full_scale, info["accel_clipped"])
    assert res.counts["accel_saturated"] == at_full_scale.sum()
    assert np.array_equal(res.status == ACCEL_SAT, at_full_scale & (res.status != SampleStatus.CODES["initialising"]))
    # Excluded: whatever a clipped sample reads (another clipped value, any direction) the
    # estimate is the same bit for bit.
    other = accel.copy()
    rng = np.random.default_rng(0)
    other[at_full_scale] = np.sign(rng.standard_normal((at_full_scale.sum(), 3))) * params.accel_range
    again = run_filter_batch(t, gyro, other, params)
    np.testing.assert_array_equal(again.q, res.q)
    np.testing.assert_array_equal(again.bias, res.bias)
    # And the walk stays well tracked through the heel strikes.
    err = inclination_error_deg(res.q, truth)
    walking = info["walking"] & (t > 8.0)
    assert np.sqrt(np.nanmean(err[walking] ** 2)) < 2.5


def test_tilt_error_is_corrected_at_the_bounded_rate_under_impacts():
    rate = 200.0
    tilt = Rotation.from_euler("xy", [12.0, -5.0], degrees=True)
    t, gyro, accel = still_sensor(12.0, rate, tilt, seed=3, gyro_noise=0.0, accel_noise=0.002)
    accel = taps(accel, rate, 0.5, 6.0)        # 6 g taps twice a second, unclipped at ±16 g
    params = EkfParameters(**FOOT_RANGES)
    limit = params.max_tilt_correction_rate     # rad/s
    ekf = OrientationEkf(params)
    wrong = tilt * Rotation.from_euler("x", 20.0, degrees=True)   # 20° tilt error
    q0 = wrong.as_quat()[[3, 0, 1, 2]]
    cov = np.diag([math.radians(30.0) ** 2] * 3 + [1e-8] * 3)       # "very unsure": the gain wants to jump
    ekf.start_from(q0, np.zeros(3), cov)
    up = tilt.inv().apply([0.0, 0.0, 1.0])
    errs = np.array([tilt_deg(ekf.update(t[i], gyro[i], accel[i]), up) for i in range(len(t))])
    steps = np.diff(errs)
    # never faster than the bound (the gyro reads exactly zero: every change is a correction)
    assert np.max(np.abs(steps)) <= math.degrees(limit) / rate * (1 + 1e-6)
    # and at that speed while the error is large: 20° in 20/5 = 4 s (+1 s for the taps' hold-offs)
    time_to_2deg = t[np.argmax(errs < 2.0)]
    assert errs[-1] < 1.0 and 20.0 / math.degrees(limit) - 0.5 < time_to_2deg < 20.0 / math.degrees(limit) + 1.5


def test_a_burst_of_impacts_cannot_pull_the_tilt_beyond_the_bound():
    rate = 200.0
    tilt = Rotation.from_euler("y", 8.0, degrees=True)
    t, gyro, accel = still_sensor(30.0, rate, tilt, seed=4, gyro_noise=0.0, accel_noise=0.002)
    burst = (t >= 4.0) & (t < 5.0)
    # one second of one-sided 3 g jolts along sensor x (a rectified 25 Hz vibration): a mean of ~2 g
    accel[burst, 0] += 3.0 * G * np.abs(np.sin(2 * np.pi * 12.5 * t[burst]))
    params = EkfParameters(**FOOT_RANGES)
    res = run_filter_batch(t, gyro, accel, params)
    up = tilt.inv().apply([0.0, 0.0, 1.0])
    errs = np.array([tilt_deg(q, up) if np.all(np.isfinite(q)) else np.nan for q in res.q])
    before = errs[t < 4.0][-1]
    assert before < 0.3
    # The low-passed vector is off for the burst and the low-pass's memory after it; the tilt
    # follows it at most at the bound, then comes back.
    limit_deg = math.degrees(params.max_tilt_correction_rate)
    # (plus the learnt bias integrated meanwhile: the gyro reads exactly 0)
    assert np.nanmax(np.abs(np.diff(errs[t > 3.0]))) <= 1.05 * limit_deg / rate
    assert np.nanmax(errs) <= before + limit_deg * (1.0 + 2 * params.accel_lowpass_tau_s)
    assert errs[-1] < 1.0


def test_gyro_bias_is_not_pulled_by_walking():
    bias_dps = np.array([0.4, -0.3, 0.2])
    t, gyro, accel, truth, info = foot_walking(60.0, 200.0, seed=6, impact_g=(5.0, 17.0), gyro_bias_dps=bias_dps,
                                               gyro_scale_error=0.01)
    res = run_filter_batch(t, gyro, accel, EkfParameters(**FOOT_RANGES))
    walking = info["walking"]
    err_dps = np.degrees(res.bias[walking]) - bias_dps
    # the initial rest measured the bias to its white-noise error; a minute of gait (10 rad/s
    # swings, 1 % scale error, heel strikes) does not move it by more than 0.05 °/s per axis
    assert np.max(np.abs(err_dps)) < 0.05


def test_gyro_clipped_sample_is_flagged_and_inflates_the_covariance():
    rate = 200.0
    t, gyro, accel = still_sensor(3.0, rate, Rotation.identity(), seed=7)
    params = EkfParameters(gyro_range=np.radians(500.0), accel_range=16 * G)
    gyro[500, 2] = params.gyro_range            # one sample at full scale
    res = run_filter_batch(t, gyro, accel, params)
    assert res.counts["gyro_saturated"] == 1
    assert SampleStatus.NAMES[res.status[500]] == SampleStatus.GYRO_SATURATED
    # the true rate beyond full scale is unknown: up to half the range over one interval, per
    # axis; the heading (world z, sensor level) is what the accelerometer cannot correct at once
    grown = res.attitude_cov_world[500, 2, 2] - res.attitude_cov_world[499, 2, 2]
    assert grown > 0.99 * (0.5 * params.gyro_range / rate) ** 2


def test_a_clipped_first_sample_does_not_start_the_low_pass():
    """After ``start_from`` the low-pass starts on the next sample; a clipped one must not be it."""
    rate = 200.0
    tilt = Rotation.from_euler("y", 10.0, degrees=True)
    t, gyro, accel = still_sensor(5.0, rate, tilt, seed=8, gyro_noise=0.0, accel_noise=0.002)
    params = EkfParameters(**FOOT_RANGES)
    q0 = tilt.as_quat()[[3, 0, 1, 2]]
    cov = np.diag([math.radians(2.0) ** 2] * 3 + [1e-8] * 3)
    results = []
    for clipped_value in ((params.accel_range, 0.0, params.accel_range),
                          (-params.accel_range, params.accel_range, 0.0)):
        a = accel.copy()
        a[:3] = clipped_value                     # the first three samples clipped
        ekf = OrientationEkf(params)
        ekf.start_from(q0, np.zeros(3), cov)
        results.append(ekf.update_batch(t, gyro, a))
    np.testing.assert_array_equal(results[0].q, results[1].q)
    assert results[0].counts["accel_saturated"] == 3
    up = tilt.inv().apply([0.0, 0.0, 1.0])
    assert tilt_deg(results[0].q[-1], up) < 0.2


def test_axes_flagged_by_their_variance_go_to_full_scale():
    from ekf_fusion.filter import at_full_scale_where_flagged
    full = 8 * G
    values = np.array([[7.9 * G, -7.8 * G, 1.0], [0.5, -7.9 * G, 9.8]])
    noise = 1e-3
    variances = np.array([[full ** 2, noise, noise], [noise, full ** 2, noise]])
    out = at_full_scale_where_flagged(values, variances, full)
    np.testing.assert_array_equal(out, [[full, -7.8 * G, 1.0], [0.5, -full, 9.8]])
    assert values[0, 0] == 7.9 * G                          # the input is not modified
    # a constant (broadcast) covariance row, and an unknown full scale
    row = np.array([[noise, noise, full ** 2]])
    np.testing.assert_array_equal(at_full_scale_where_flagged(values, row, full)[:, 2], [full, full])
    assert at_full_scale_where_flagged(values, variances, 0.0) is values
    # such a sample is then counted and excluded by the filter like any clipped one
    params = EkfParameters(accel_range=full)
    t, gyro, accel = still_sensor(3.0, 100.0, Rotation.identity(), seed=9)
    accel[200, 2] = 7.9 * G
    var = np.full((len(t), 3), noise)
    var[200, 2] = full ** 2
    res = run_filter_batch(t, gyro, at_full_scale_where_flagged(accel, var, full), params)
    assert res.counts["accel_saturated"] == 1 and SampleStatus.NAMES[res.status[200]] == SampleStatus.ACCEL_SATURATED
