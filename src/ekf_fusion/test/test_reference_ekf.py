"""The fast kernel against the filterpy reference (ekf_fusion.reference_ekf): same numbers.

Real BROAD excerpts (CC BY 4.0, see data/README.md: the initial rest and ~5 s of movement
each), a simulated walk with clipped heel strikes and fast swings, and a stream with every
kind of bad input (gap and re-acquisition, saturation). Orientations agree to 1e-9 rad, the
statuses exactly.
"""
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf_test_signals import foot_walking  # noqa: E402
from test_kernel import troubled_stream  # noqa: E402

from ekf_fusion.filter import EkfParameters, SampleStatus, quat_multiply, quat_to_matrix, run_filter_batch
from ekf_fusion.reference_ekf import ReferenceEkf, run_reference

DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")
BROAD_RANGES = dict(gyro_range=np.radians(2000.0), accel_range=16 * 9.80665)
CODES = SampleStatus.CODES


def angle_between(q1, q2):
    """(N,) rad: the rotation angle of q1⁻¹ ⊗ q2 (w,x,y,z)."""
    e = quat_multiply(q1 * np.array([1.0, -1.0, -1.0, -1.0]), q2)
    return 2.0 * np.arcsin(np.clip(np.linalg.norm(e[:, 1:], axis=1), 0.0, 1.0))


def assert_kernel_is_reference(t, gyro, accel, params):
    res = run_filter_batch(t, gyro, accel, params)
    q, b, P, status = run_reference(t, gyro, accel, params)
    np.testing.assert_array_equal(res.status, status)
    ok = res.valid
    assert ok.sum() > 0.5 * len(t)
    assert np.array_equal(np.isnan(res.q), np.isnan(q))
    assert angle_between(q[ok], res.q[ok]).max() < 1e-9                     # rad
    assert np.abs(res.bias - b).max() < 1e-9                                # rad/s
    r = np.stack([quat_to_matrix(qi) for qi in q[ok]])
    cov_ref = r @ P[ok][:, :3, :3] @ np.transpose(r, (0, 2, 1))              # R P_θθ Rᵀ, rad²
    np.testing.assert_allclose(res.attitude_cov_world[ok], cov_ref, rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(res.ekf.P, P[-1], rtol=1e-6, atol=1e-16)
    return res


@pytest.mark.parametrize("name", ["broad_21_excerpt.npz", "broad_24_excerpt.npz"])
def test_kernel_is_the_reference_on_real_data(name):
    d = np.load(os.path.join(DATA, name))
    n = 2500
    t = np.arange(n) / float(d["rate"])
    res = assert_kernel_is_reference(t, d["gyr"][:n].astype(float), d["acc"][:n].astype(float),
                                     EkfParameters(**BROAD_RANGES))
    assert res.counts["rest"] > 100                     # the zero-rate update ran too


def test_kernel_is_the_reference_in_simulated_gait_with_impacts():
    t, gyro, accel, _, info = foot_walking(6.0, 200.0, seed=5, impact_g=(15.0, 40.0), rest_s=1.0)
    assert info["accel_clipped"].sum() >= 3
    res = assert_kernel_is_reference(t, gyro, accel, EkfParameters(**BROAD_RANGES))
    assert np.any(res.status == CODES[SampleStatus.ACCEL_SATURATED])
    # the corrections for gait were exercised: swings above the bias-learning bound, and
    # samples whose accelerometer correction hit the tilt-rate bound
    omega = gyro - res.bias
    assert np.any(np.linalg.norm(omega, axis=1) > EkfParameters().motion_bias_max_rate)
    ref = ReferenceEkf(EkfParameters(**BROAD_RANGES))
    bounded = 0
    limit = EkfParameters().max_tilt_correction_rate / 200.0
    for i in range(len(t)):
        q_before = ref.q.copy()
        ref.update(t[i], gyro[i], accel[i])
        if ref.st.initialised and np.all(np.isfinite(q_before)):
            bounded += angle_between(q_before[None], ref.q[None])[0] > 0.5 * limit
    assert bounded > 10


def test_kernel_is_the_reference_on_bad_input():
    t, gyro, accel = troubled_stream()
    res = assert_kernel_is_reference(t, gyro, accel, EkfParameters())
    for name in (SampleStatus.GAP, SampleStatus.REACQUIRING, SampleStatus.GYRO_SATURATED,
                 SampleStatus.ACCEL_SATURATED, SampleStatus.NON_FINITE, SampleStatus.OUT_OF_ORDER):
        assert np.any(res.status == CODES[name]), name


def test_reference_uses_filterpy_for_the_prediction():
    """P after one prediction step is filterpy's F P Fᵀ + Q with the documented F."""
    ekf = ReferenceEkf()
    ekf.start_at(np.array([0.0, 0.0, 1.0]), np.zeros(3), 1e-3, 1e-6)
    ekf.st.initialised = True
    P0 = ekf.P.copy()
    w, dt = np.array([0.3, -0.2, 0.5]), 0.01
    ekf.predict(dt, w, False)
    F = np.eye(6)
    ang = np.linalg.norm(w) * dt
    k = w / np.linalg.norm(w)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    F[:3, :3] = np.eye(3) - math.sin(ang) * K + (1 - math.cos(ang)) * K @ K   # exp(−[ω dt]×), Rodrigues
    F[:3, 3:] = -dt * np.eye(3)
    p = EkfParameters()
    att_var = (p.gyro_noise_density ** 2 * dt
               + (p.gyro_scale_error * np.linalg.norm(w)) ** 2 * p.gyro_scale_correlation_s * dt)
    Q = np.diag([att_var] * 3 + [p.gyro_bias_instability ** 2 * dt] * 3)
    np.testing.assert_allclose(ekf.P - F @ P0 @ F.T, Q, rtol=1e-9, atol=1e-18)
