"""The compiled per-instant step (joint_angles.instant) against its readable reference."""
import math
import os
import sys
import warnings

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from angles_reference import reference_instant  # noqa: E402
from heading_reference import HeadingChain  # noqa: E402
from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS, joint_angle_rates_at
from marcha_common.rotations import Rotation, rotation_to_wxyz
from joint_angles import instant
from joint_angles.core import HeadingCorrectionParameters, JointAngleEstimator
from test_core_batch import drifting_gait


def gait_inputs(n, segments, seed):
    """The drifting gait of test_core_batch plus gyro rates (some missing) and inclination
    sigmas (some absent, NaN or negative)."""
    t, quats = drifting_gait(n, segments, seed)
    rng = np.random.default_rng(seed)
    k = np.arange(n)[:, None]
    gyro = {s: np.sin(0.05 * k * (1.0 + m) + rng.uniform(0.0, 6.0, 3)) * rng.uniform(0.5, 4.0, 3)
            for m, s in enumerate(segments)}
    gyro[segments[-1]][rng.random(n) < 0.1] = np.nan
    incl = {s: np.where(rng.random(n) < 0.7, rng.uniform(0.002, 0.05, n), np.nan) for s in segments[1:]}
    incl[segments[1]][::17] = -1.0
    return t, quats, gyro, incl


def _present(arrays, i):
    return {s: a[i] for s, a in arrays.items() if not np.isnan(a[i]).all()}


@pytest.mark.parametrize("segments", [RIGHT_LEG_SEGMENTS, SEGMENTS])
@pytest.mark.parametrize("enabled", [True, False])
def test_live_angles_sigma_and_velocity_follow_the_reference(segments, enabled):
    n = 900
    t, quats, gyro, incl = gait_inputs(n, segments, seed=3 + len(segments))
    params = HeadingCorrectionParameters(enabled=enabled)
    est = JointAngleEstimator(segments, params)
    chain = HeadingChain(params, sorted(est._joints, key=lambda j: ("hip", "knee", "ankle").index(j[0])))
    live = []
    worst = {"angles": 0.0, "sigma": 0.0, "velocity": 0.0}
    for i in range(n):
        q = _present(quats, i)
        sig = {s: float(v[i]) for s, v in incl.items()}
        rates = {s: tuple(g) for s, g in _present(gyro, i).items()}
        sample = est.update_wxyz(float(t[i]), {s: tuple(v) for s, v in q.items()}, sig, rates)
        live.append(sample)
        corrected = chain.update(float(t[i]), {s: tuple(v / np.linalg.norm(v)) for s, v in q.items()})
        angles, sigma, valid, velocity = reference_instant(est, corrected, rates, sig, chain.heading_var)
        np.testing.assert_array_equal(sample.valid, valid, err_msg=f"instant {i}")
        for name, got, want in (("angles", sample.angles, angles), ("sigma", sample.sigma, sigma),
                                ("velocity", sample.velocity, velocity)):
            assert np.array_equal(np.isnan(got), np.isnan(want)), (i, name, got, want)
            finite = np.isfinite(want)
            assert np.array_equal(np.isinf(got), np.isinf(want)), (i, name)
            if finite.any():
                worst[name] = max(worst[name], float(np.max(np.abs(got[finite] - want[finite]))))
    assert worst["angles"] < 1e-9 and worst["sigma"] < 1e-9 and worst["velocity"] < 1e-9, worst
    valid = np.array([s.valid for s in live])
    assert 0.5 < valid.mean() < 1.0                                     # some joints invalid, most valid
    assert np.isfinite(np.array([s.velocity for s in live])).mean() > 0.5  # rates mostly known
    # The batch path runs the same step: the same bits.
    batch = JointAngleEstimator(segments, params).update_batch_wxyz(t, quats, incl, gyro)
    np.testing.assert_array_equal(batch.valid, valid)
    for field in ("angles", "sigma", "velocity"):
        np.testing.assert_array_equal(getattr(batch, field), np.array([getattr(s, field) for s in live]))


def test_cardan_angles_are_scipys_yxz_angles_and_rates_the_contracts():
    rots = Rotation.random(3000, random_state=11)
    q = rotation_to_wxyz(rots)
    got = np.array([instant.cardan_yxz(*row) for row in q])
    np.testing.assert_allclose(got, rots.as_euler("YXZ"), atol=1e-9, rtol=0)
    omega = np.random.default_rng(2).normal(0.0, 3.0, (3000, 3))
    rates = np.array([instant.cardan_rates(a[0], a[1], *w) for a, w in zip(got, omega)])
    # The contract's rates of the right knee are those of the plain Cardan angles.
    np.testing.assert_allclose(rates, joint_angle_rates_at("knee", "r", got, omega), atol=1e-9, rtol=1e-12)


@pytest.mark.parametrize("b", [math.pi / 2, -math.pi / 2, math.pi / 2 - 1e-9, -math.pi / 2 + 3e-8])
def test_gimbal_lock_sets_the_third_angle_to_zero_as_scipy(b):
    rot = Rotation.from_euler("YXZ", [0.3, b, 0.2])
    a_got, b_got, c_got = instant.cardan_yxz(*rotation_to_wxyz(rot))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")          # scipy warns of the gimbal lock
        expect = rot.as_euler("YXZ")
    assert c_got == 0.0 and expect[2] == 0.0
    assert a_got == pytest.approx(expect[0], abs=1e-6)
    assert b_got == pytest.approx(expect[1], abs=1e-7)
    # still the same rotation
    assert (Rotation.from_euler("YXZ", [a_got, b_got, c_got]).inv() * rot).magnitude() < 1e-6
    assert math.isfinite(instant.cardan_rates(a_got, b_got, 0.1, 0.2, 0.3)[2])


def test_a_malformed_quaternion_is_not_finite_and_a_missing_one_missing():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS)
    q = {"pelvis": (1.0, 0.0, 0.0, 0.0), "thigh_r": (1.0, 0.0, 0.0), "shank_r": (1.0, 0.0, 0.0, 0.0)}
    s = est.update_wxyz(0.0, q)
    reasons = dict(zip(s.names, s.reasons))
    assert not s.valid[list(s.names).index("hip_flexion_r")]
    assert reasons["hip_flexion_r"] == "segment thigh_r orientation not finite"
    assert reasons["knee_flexion_r"] == "segment thigh_r orientation not finite"
    assert reasons["ankle_dorsiflexion_r"] == "segment foot_r missing"
    # the state is the estimator's: an instant later, all good
    q.update(thigh_r=(1.0, 0.0, 0.0, 0.0), foot_r=(2.0, 0.0, 0.0, 0.0))
    s = est.update_wxyz(0.01, q)
    assert s.valid.all() and s.reasons == ("",) * len(s.names)
    np.testing.assert_allclose(s.angles, 0.0, atol=1e-15)
