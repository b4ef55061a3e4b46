"""The simulated subject: physics consistency, gait realism, protocol, reproducibility."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from marcha_common.contract import SEGMENTS, joint_angles_from_orientations
from imu_driver.simulation import draw_subject, simulate_session
from imu_driver.simulation.subject import proper_axis_permutations


@pytest.fixture(scope="module")
def session():
    return simulate_session(draw_subject(11), rate_hz=100.0, segments=SEGMENTS, walk_s=40.0, seed=5)


def test_at_rest_the_accelerometer_reads_plus_g_up_in_the_sensor_frame(session):
    for phase in ("static", "static_end"):
        idx = session.indices(session.phase(phase))
        for seg in session.segments:
            expected = session.mounting[seg].inv().apply([0.0, 0.0, session.gravity_mps2])
            measured = session.accel[seg][idx].mean(axis=0)
            # Postural sway tilts the body by a few tenths of a degree at most.
            assert np.linalg.norm(measured - expected) < 0.1, (phase, seg, measured, expected)
            assert np.abs(session.gyro[seg][idx]).max() < 0.1


def test_gyro_is_consistent_with_the_sensor_orientation():
    ses = simulate_session(draw_subject(3), rate_hz=400.0, segments=("pelvis", "shank_r", "foot_r"),
                           walk_s=6.0, seed=1)
    dt = 1.0 / ses.rate_hz
    walk = ses.indices(ses.phase("walk"))
    for seg in ses.segments:
        q = ses.sensor_orientation[seg]
        w = ses.gyro[seg]
        step_true = (q[:-1].inv() * q[1:]).as_rotvec()
        step_gyro = 0.5 * (w[:-1] + w[1:]) * dt
        err = np.linalg.norm(step_true - step_gyro, axis=1)
        size = np.linalg.norm(step_true, axis=1)
        # Trapezoidal steps are exact to second order except over the few ms of an
        # impact transient.
        assert np.percentile(err / (size + 1e-6), 99) < 0.01, seg
        assert np.max(err) < 0.1 * np.max(size), seg
        # Integrated over 2 s of walking, the gyro reproduces the orientation change.
        k0, k1 = walk[0], walk[0] + int(2.0 * ses.rate_hz)
        r = q[k0]
        for k in range(k0, k1):
            r = r * Rotation.from_rotvec(0.5 * (w[k] + w[k + 1]) * dt)
        assert (r.inv() * q[k1]).magnitude() < np.radians(0.5), seg


def test_joint_angles_recomputed_from_orientations_match_ground_truth(session):
    recomputed = joint_angles_from_orientations(session.orientation)
    assert set(recomputed) == set(session.joint_angles)
    assert len(recomputed) == 10
    for name, truth in session.joint_angles.items():
        np.testing.assert_allclose(recomputed[name], truth, atol=1e-9, err_msg=name)


def test_static_posture_has_every_segment_parallel_to_world(session):
    idx = session.indices(session.phase("static"))
    for seg in session.segments:
        tilt = np.degrees(session.orientation[seg][idx].magnitude())
        assert tilt.max() < 1.5, seg
        assert np.median(tilt) < 0.8, seg


def _strides(session, side):
    ic = session.events[f"initial_contact_{side}"]
    walk = session.phase("walk")
    straight = [p for p in session.phases if p.name == "straight"]
    out = []
    for a, b in zip(ic[:-1], ic[1:]):
        if any(p.start_s <= a and b <= p.end_s for p in straight) and a > walk.start_s:
            out.append(np.flatnonzero((session.t >= a) & (session.t < b)))
    return out


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gait_curves_are_in_normative_ranges(seed):
    ses = simulate_session(draw_subject(seed), rate_hz=100.0, walk_s=25.0, seed=seed)
    strides = _strides(ses, "r")
    assert len(strides) >= 8
    for idx in strides:
        n = idx.size
        knee = np.degrees(ses.joint_angles["knee_flexion_r"][idx])
        hip = np.degrees(ses.joint_angles["hip_flexion_r"][idx])
        ankle = np.degrees(ses.joint_angles["ankle_dorsiflexion_r"][idx])
        swing = slice(int(0.6 * n), n)
        loading = slice(int(0.05 * n), int(0.25 * n))
        assert 50.0 < knee[swing].max() < 75.0
        assert 0.6 < np.argmax(knee) / n < 0.82  # peak flexion in early/mid swing
        bump = knee[loading].max()
        assert 10.0 < bump < 28.0  # loading-response flexion
        assert knee[int(0.3 * n):int(0.5 * n)].min() < bump - 5.0  # then near-extension
        assert 22.0 < hip.max() < 45.0 and -20.0 < hip.min() < 0.0
        assert -28.0 < ankle.min() < -8.0 and 4.0 < ankle.max() < 20.0
        add = np.degrees(ses.joint_angles["hip_adduction_r"][idx])
        assert 2.0 < add.max() < 15.0 and -15.0 < add.min() < 2.0 and 6.0 < add.max() - add.min() < 25.0
    cadence = 60.0 * 2.0 / np.mean([idx.size / ses.rate_hz for idx in strides])
    assert 85.0 < cadence < 130.0  # steps per minute


def test_legs_are_half_a_cycle_apart(session):
    ic_r = session.events["initial_contact_r"]
    ic_l = session.events["initial_contact_l"]
    stride = np.median(np.diff(ic_r))
    lag = [(left - r) / stride for r in ic_r for left in ic_l if 0 < left - r < stride]
    assert np.median(lag) == pytest.approx(0.5, abs=0.03)
    # Toe off ~62 % into each stride; the knee is then flexing fast (~35-45°).
    to_r = session.events["toe_off_r"]
    share = [(to - ic) / stride for ic in ic_r for to in to_r if 0 < to - ic < stride]
    assert np.median(share) == pytest.approx(0.62, abs=0.02)
    knee_at_to = np.degrees(np.interp(to_r, session.t, session.joint_angles["knee_flexion_r"]))
    assert 25.0 < np.median(knee_at_to) < 50.0


def test_stance_foot_does_not_slide_and_stays_on_the_ground(session):
    # The foot origin (ankle centre) of a foot in mid stance (20-40 % of its stride)
    # barely moves horizontally, and it is a few cm above the ground.
    for side in ("r", "l"):
        p = session.position[f"foot_{side}"]
        v = np.gradient(p, 1.0 / session.rate_hz, axis=0)
        speeds = []
        for idx in _strides(session, side):
            n = idx.size
            mid = idx[int(0.2 * n):int(0.4 * n)]
            speeds.append(np.linalg.norm(v[mid, :2], axis=1).max())
            assert 0.0 < p[mid, 2].min() and p[mid, 2].max() < session.subject.ankle_height + 0.03
        assert np.median(speeds) < 0.12, side


def test_walking_has_turns_stands_and_realistic_speed():
    ses = simulate_session(draw_subject(8), rate_hz=50.0, walk_s=90.0, seed=8)
    names = [p.name for p in ses.phases]
    assert names[:7] == ["static", "abduction_r", "still", "trunk_bow", "still", "squat", "static_end"]
    assert "turn" in names and "stand" in names and "walk" in names
    assert 0.7 < ses.info["expected_speed_mps"] < 1.8
    from marcha_common.rotations import heading_of
    for p in ses.phases:
        idx = ses.indices(p)
        if p.name == "turn" and p.end_s < ses.t[-1] - 0.1:  # (the last one may be cut short)
            h = np.unwrap(heading_of(ses.orientation["pelvis"][idx]))
            assert abs(abs(h[-1] - h[0]) - np.pi) < np.radians(20)
        if p.name == "stand":
            assert np.abs(ses.gyro["shank_r"][idx]).max() < 0.1


def test_protocol_movements(session):
    # Abduction of the right hip with a nearly straight knee; pelvis nearly still.
    idx = session.indices(session.phase("abduction_r"))
    add = np.degrees(session.joint_angles["hip_adduction_r"][idx])
    assert -42.0 < add.min() < -15.0
    assert np.degrees(np.abs(session.joint_angles["knee_flexion_r"][idx])).max() < 8.0
    assert np.degrees(session.orientation["pelvis"][idx].magnitude()).max() < 3.0
    # Three repetitions.
    above = add < 0.5 * add.min()
    assert np.count_nonzero(np.diff(above.astype(int)) == 1) == 3
    # Trunk bow: the pelvis rotates mainly about its medio-lateral (y) axis, legs still.
    idx = session.indices(session.phase("trunk_bow"))
    w_pelvis = session.orientation["pelvis"][idx].inv().apply(
        session.sensor_orientation["pelvis"][idx].apply(session.gyro["pelvis"][idx]))
    share_y = np.sum(w_pelvis[:, 1] ** 2) / np.sum(w_pelvis ** 2)
    assert share_y > 0.9
    assert np.degrees(session.orientation["pelvis"][idx].magnitude()).max() > 25.0
    assert np.degrees(session.orientation["thigh_r"][idx].magnitude()).max() < 2.0
    assert np.degrees(session.joint_angles["hip_flexion_r"][idx]).max() > 25.0


def test_mountings_are_a_turned_board_with_up_to_30_degrees_on_top():
    perms = proper_axis_permutations()
    assert len(perms) == 24
    assert np.allclose(np.linalg.det(perms.as_matrix()), 1.0)
    bases = set()
    for seed in range(6):
        for q in draw_subject(seed).mounting.values():
            residual = min((p.inv() * q).magnitude() for p in perms)
            assert residual <= np.radians(30.0) * np.sqrt(3) + 1e-9
            bases.add(int(np.argmin([(p.inv() * q).magnitude() for p in perms])))
    assert len(bases) > 8  # the base orientation really varies


def test_reproducible_by_seed_and_different_seeds_differ():
    a = simulate_session(draw_subject(4), rate_hz=50.0, walk_s=5.0, seed=9)
    b = simulate_session(draw_subject(4), rate_hz=50.0, walk_s=5.0, seed=9)
    for seg in a.segments:
        np.testing.assert_array_equal(a.accel[seg], b.accel[seg])
        np.testing.assert_array_equal(a.gyro[seg], b.gyro[seg])
    s4, s5 = draw_subject(4), draw_subject(5)
    assert s4.height_m != s5.height_m
    assert s4.lengths["thigh"] != s5.lengths["thigh"]
    assert (s4.mounting["thigh_r"].inv() * s5.mounting["thigh_r"]).magnitude() > 1e-3
    c = simulate_session(draw_subject(4), rate_hz=50.0, walk_s=5.0, seed=10)
    assert not np.array_equal(a.accel["shank_r"], c.accel["shank_r"])
    assert s4.gait.stride_time_s != s5.gait.stride_time_s
    assert s4.gait.scale[("knee_flexion", "r")] != s5.gait.scale[("knee_flexion", "r")]
    heights = [draw_subject(s).height_m for s in range(40)]
    assert 1.50 <= min(heights) and max(heights) <= 1.95 and np.std(heights) > 0.05


def test_soft_tissue_wobble_follows_initial_contacts(session):
    # Sensor-vs-segment rotation (the wobble) is zero in the static posture and a few
    # tenths of a degree shortly after each initial contact.
    seg = "shank_r"
    rel = (session.orientation[seg] * session.mounting[seg]).inv() * session.sensor_orientation[seg]
    ang = np.degrees(rel.magnitude())
    assert ang[session.indices(session.phase("static"))].max() < 1e-9
    peaks = []
    for t_ic in session.events["initial_contact_r"][2:8]:
        win = (session.t >= t_ic) & (session.t < t_ic + 0.15)
        peaks.append(ang[win].max())
    assert 0.05 < np.median(peaks) < 1.0


def test_rejects_bad_arguments():
    with pytest.raises(ValueError, match="segment"):
        simulate_session(draw_subject(0), segments=("pelvis", "arm"))
    with pytest.raises(ValueError, match="rate_hz"):
        simulate_session(draw_subject(0), rate_hz=0.0)


def test_fast_chain_agrees_with_the_contract_joint_rotation():
    from marcha_common.contract import angles_to_joint_rotation
    from imu_driver.simulation.fastchain import _joint_layout, joint_quat, quat_apply, quat_mul, quat_to_rotvec
    rng = np.random.default_rng(0)
    angles = rng.uniform(-1.5, 1.5, (500, 3))
    for joint in ("hip", "knee", "ankle"):
        for side in ("r", "l"):
            assert _joint_layout(joint, side)[2]  # the fast path is in use
            fast = Rotation.from_quat(joint_quat(joint, side, angles))
            ref = angles_to_joint_rotation(joint, side, angles)
            assert np.max((fast.inv() * ref).magnitude()) < 1e-12
    p, q = Rotation.random(50, random_state=1), Rotation.random(50, random_state=2)
    assert np.max((Rotation.from_quat(quat_mul(p.as_quat(), q.as_quat())).inv() * (p * q)).magnitude()) < 1e-12
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(quat_apply(p.as_quat(), v), p.apply(v), atol=1e-12)
    np.testing.assert_allclose(quat_to_rotvec(p.as_quat()), p.as_rotvec(), atol=1e-9)


def test_accelerometer_is_the_second_derivative_of_the_sensor_position(session):
    # Independent of the internal ±1 ms stencil: differentiate the 100 Hz sensor positions
    # over a slow stretch of the calibration (trunk bow) and compare in world axes.
    idx = session.indices(session.phase("trunk_bow"))
    dt = 1.0 / session.rate_hz
    for seg in ("pelvis", "thigh_r"):
        p = session.sensor_position[seg]
        a_fd = (p[idx + 1] - 2 * p[idx] + p[idx - 1]) / dt ** 2
        a_world = session.sensor_orientation[seg][idx].apply(session.accel[seg][idx]) - [0, 0, session.gravity_mps2]
        assert np.percentile(np.linalg.norm(a_fd - a_world, axis=1), 95) < 0.05, seg
        if seg == "pelvis":
            assert np.abs(a_world).max() > 0.5  # the bow really accelerates the sacrum sensor


def test_ten_thousand_samples_have_no_nan(session):
    for seg in session.segments:
        assert np.all(np.isfinite(session.accel[seg])) and np.all(np.isfinite(session.gyro[seg]))
        assert np.all(np.isfinite(session.sensor_position[seg]))
    assert all(np.all(np.isfinite(v)) for v in session.joint_angles.values())


def test_feet_never_go_through_the_ground_and_touch_it_in_stance(session):
    sub = session.subject
    lowest = []
    for side in ("r", "l"):
        foot = f"foot_{side}"
        heel = session.position[foot] + session.orientation[foot].apply(sub.heel)
        toe = session.position[foot] + session.orientation[foot].apply(sub.toe)
        low = np.minimum(heel[:, 2], toe[:, 2])
        assert low.min() > -0.015  # the smoothed load transfer: < 1.5 cm into heel pad and sole
        lowest.append(low)
    # At every instant one foot is on the ground (within the 3 mm contact softness + pad).
    assert np.max(np.minimum(*lowest)) < 0.025
    # And the swing foot clears it: in mid swing the lowest point is > 1 cm up.
    walk = session.indices(session.phase("walk"))
    assert np.percentile(np.maximum(*lowest)[walk], 90) > 0.01
