"""Offline smoother (offline VQF inside the causal filter's bad-input handling): better than the
causal filter where the future is known, and as honest about bad input."""
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf_test_signals import rotating_sensor  # noqa: E402
from test_broad_regression import BROAD_RANGES, inclination_rmse, load  # noqa: E402

from ekf_fusion.filter import EkfParameters, SampleStatus, run_filter_batch
from ekf_fusion.smoother import smooth_filter_batch, stretches
from marcha_common.rotations import inclination_heading_error_deg, rotation_from_wxyz


def test_smoother_beats_the_causal_filter_on_broad_excerpts():
    # Measured when set: 21 → 1.35° (forward 1.48°), 24 → 0.49° (forward 0.51°).
    for name, limit in (("broad_21_excerpt.npz", 1.42), ("broad_24_excerpt.npz", 0.50)):
        t, gyr, acc, opt, movement = load(name)
        params = EkfParameters(**BROAD_RANGES)
        fwd = run_filter_batch(t, gyr, acc, params)
        smooth = smooth_filter_batch(t, gyr, acc, params)
        e_fwd, e_smooth = inclination_rmse(fwd.q, opt, movement), inclination_rmse(smooth.q, opt, movement)
        assert e_smooth < limit and e_smooth < e_fwd
        # unit quaternions, a valid forward sample stays valid
        assert np.allclose(np.linalg.norm(smooth.q[smooth.valid], axis=1), 1.0)
        assert np.all(smooth.valid[fwd.valid])


def test_smoother_keeps_heading_continuous_and_fills_the_start():
    """Rest, a rotation, rest: before the forward filter has initialised the backward pass
    answers; the output heading is the forward pass's (no jump where the two meet)."""
    t, gyro, accel, truth = rotating_sensor(100.0, 3.0, (1.0, 0.5, 0.2), math.radians(90.0), 2.0, seed=31)
    fwd = run_filter_batch(t, gyro, accel)
    smooth = smooth_filter_batch(t, gyro, accel)
    first = int(np.argmax(fwd.valid))
    assert first > 0 and np.all(smooth.valid)
    inc, _ = inclination_heading_error_deg(rotation_from_wxyz(smooth.q), truth)
    assert np.max(inc) < 1.0
    step = np.degrees((rotation_from_wxyz(smooth.q[1:]) * rotation_from_wxyz(smooth.q[:-1]).inv()).magnitude())
    assert np.max(step) < 1.5  # 90 °/s at 100 Hz is 0.9° per sample


def test_smoother_is_offline_vqf_within_the_causal_filters_bad_input_handling():
    from test_kernel import troubled_stream
    from vqf import offlineVQF
    t, gyro, accel = troubled_stream()
    fwd = run_filter_batch(t, gyro, accel)
    smooth = smooth_filter_batch(t, gyro, accel)
    assert smooth.counts == fwd.counts
    np.testing.assert_array_equal(smooth.status, fwd.status)
    rejected = np.isin(fwd.status,
                       [SampleStatus.CODES[SampleStatus.NON_FINITE], SampleStatus.CODES[SampleStatus.OUT_OF_ORDER]])
    assert rejected.sum() == 4 and not np.any(smooth.valid[rejected])
    assert np.all(smooth.valid[~rejected]) and np.all(np.isfinite(smooth.q[~rejected]))
    # the 2 s gap splits the recording: offline VQF on each stretch, turned onto the EKF heading
    parts = stretches(fwd.status)
    assert len(parts) == 2 and parts[1][0] == 250
    # the clipped accelerometer sample (index 270) is not a measurement: offline VQF sees
    # gravity as the causal filter estimates it there instead, so its reading does not matter
    params = EkfParameters()
    clipped = ((np.max(np.abs(accel), axis=1) >= params.saturation_fraction * params.accel_range)
               & np.isfinite(accel).all(axis=1))
    assert np.flatnonzero(clipped).tolist() == [270]
    other = accel.copy()
    other[270] = (-params.accel_range, 3.0, 1.0)
    np.testing.assert_array_equal(smooth_filter_batch(t, gyro, other).q, smooth.q)
    w, x, y, z = fwd.q[270]
    seen = accel.copy()
    seen[270] = params.gravity_mps2 * np.array([2 * (x * z - w * y), 2 * (y * z + w * x),
                                                w * w - x * x - y * y + z * z])
    for idx in parts:
        dt = float(np.median(np.diff(t[idx])))
        ref = offlineVQF(np.ascontiguousarray(gyro[idx]), np.ascontiguousarray(seen[idx]), None, dt)["quat6D"]
        inc, _ = inclination_heading_error_deg(rotation_from_wxyz(smooth.q[idx]), rotation_from_wxyz(ref))
        assert np.max(inc) < 1e-4   # deg: same inclination (to acos precision), only the heading differs
        ok = fwd.valid[idx]
        _, head = inclination_heading_error_deg(rotation_from_wxyz(smooth.q[idx][ok]),
                                                rotation_from_wxyz(fwd.q[idx][ok]))
        assert np.median(np.abs(head)) < 2.0   # in the causal filter's world
