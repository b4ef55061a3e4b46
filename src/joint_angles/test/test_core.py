"""JointAngleEstimator against analytic cases, the pitch difference, batch = stream, drift."""
import math

import numpy as np
import pytest

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS, angles_to_joint_rotation, joint_names
from marcha_common.rotations import Rotation, rotation_to_wxyz
from joint_angles.core import HeadingCorrectionParameters, JointAngleEstimator, joint_layout

DEG = math.pi / 180.0
NO_CORRECTION = HeadingCorrectionParameters(enabled=False)


def chain(pelvis, hip, knee, ankle, side="r"):
    """Segment orientations in world from a pelvis orientation and contract joint angle triples."""
    thigh = pelvis * angles_to_joint_rotation("hip", side, np.asarray(hip, float))
    shank = thigh * angles_to_joint_rotation("knee", side, np.asarray(knee, float))
    foot = shank * angles_to_joint_rotation("ankle", side, np.asarray(ankle, float))
    return {"pelvis": pelvis, f"thigh_{side}": thigh, f"shank_{side}": shank, f"foot_{side}": foot}


def by_name(sample):
    return dict(zip(sample.names, sample.angles))


def test_layout_follows_contract_order_and_worn_segments():
    assert [e[0] for e in joint_layout(RIGHT_LEG_SEGMENTS)] == list(joint_names("r"))
    assert [e[0] for e in joint_layout(SEGMENTS)] == list(joint_names("r") + joint_names("l"))
    # Without the foot there is no ankle angle; without the pelvis no hip angles.
    assert [e[0] for e in joint_layout(("thigh_r", "shank_r"))] == ["knee_flexion_r"]
    with pytest.raises(ValueError, match="no joint"):
        JointAngleEstimator(("pelvis", "shank_r"))
    with pytest.raises(ValueError, match="unknown segment"):
        JointAngleEstimator(("pelvis", "thigh_x"))
    with pytest.raises(ValueError, match="twice"):
        JointAngleEstimator(("pelvis", "thigh_r", "thigh_r"))


def test_pure_flexion_each_joint_with_clinical_sign():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS, NO_CORRECTION)
    # Knee forward by 0.5 rad: thigh pitched by -0.5 about y (its -z axis swings to +x).
    thigh = Rotation.from_euler("y", -0.5)
    shank = thigh * Rotation.from_euler("y", 0.9)          # ankle backward: knee flexion 0.9
    foot = shank * Rotation.from_euler("y", -0.25)         # toes up: dorsiflexion 0.25
    got = by_name(est.update(0.0, {"pelvis": Rotation.identity(), "thigh_r": thigh,
                                   "shank_r": shank, "foot_r": foot}))
    assert got["hip_flexion_r"] == pytest.approx(0.5, abs=1e-12)
    assert got["knee_flexion_r"] == pytest.approx(0.9, abs=1e-12)
    assert got["ankle_dorsiflexion_r"] == pytest.approx(0.25, abs=1e-12)
    assert got["hip_adduction_r"] == pytest.approx(0.0, abs=1e-12)
    assert got["hip_rotation_r"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("side", ["r", "l"])
def test_flexion_with_abduction_and_pelvis_rotation_both_sides(side):
    segments = ("pelvis", f"thigh_{side}", f"shank_{side}", f"foot_{side}")
    pelvis = Rotation.from_euler("ZYX", [0.6, 0.1, -0.08])   # heading, anterior tilt, obliquity
    hip, knee, ankle = [0.4, -0.15, 0.1], [1.0, 0.0, 0.0], [-0.2, 0.0, 0.0]
    ori = chain(pelvis, hip, knee, ankle, side)
    # Abduction (negative adduction) moves the knee laterally on either side.
    knee_world = ori[f"thigh_{side}"].apply([0, 0, -0.4])
    lateral = pelvis.inv().apply(knee_world)[1] * (-1.0 if side == "r" else 1.0)
    assert lateral > 0.02
    for correction in (NO_CORRECTION, HeadingCorrectionParameters()):
        got = by_name(JointAngleEstimator(segments, correction).update(12.0, ori))
        assert got[f"hip_flexion_{side}"] == pytest.approx(0.4, abs=1e-12)
        assert got[f"hip_adduction_{side}"] == pytest.approx(-0.15, abs=1e-12)
        assert got[f"hip_rotation_{side}"] == pytest.approx(0.1, abs=1e-12)
        assert got[f"knee_flexion_{side}"] == pytest.approx(1.0, abs=1e-12)
        assert got[f"ankle_dorsiflexion_{side}"] == pytest.approx(-0.2, abs=1e-12)


def test_both_legs_at_once_keep_their_sides_apart():
    pelvis = Rotation.from_euler("z", -0.3)
    ori = chain(pelvis, [0.3, 0.1, 0.05], [0.5, 0, 0], [0.1, 0, 0], "r")
    ori.update(chain(pelvis, [-0.2, 0.07, -0.04], [0.2, 0, 0], [-0.1, 0, 0], "l"))
    got = by_name(JointAngleEstimator(SEGMENTS, NO_CORRECTION).update(0.0, ori))
    expect = {"hip_flexion_r": 0.3, "hip_adduction_r": 0.1, "hip_rotation_r": 0.05, "knee_flexion_r": 0.5,
              "ankle_dorsiflexion_r": 0.1, "hip_flexion_l": -0.2, "hip_adduction_l": 0.07,
              "hip_rotation_l": -0.04, "knee_flexion_l": 0.2, "ankle_dorsiflexion_l": -0.1}
    for name, value in expect.items():
        assert got[name] == pytest.approx(value, abs=1e-12), name


def test_sagittal_angles_equal_pitch_difference_in_the_planar_case_only():
    """Thesis 4.1.7: joint angle = difference of the segments' pitch, exact in the sagittal plane."""
    rng = np.random.default_rng(3)
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS, NO_CORRECTION)
    for _ in range(50):
        pitch = rng.uniform(-1.2, 1.2, 4)  # rotation about world y of pelvis, thigh, shank, foot
        ori = {s: Rotation.from_euler("y", p) for s, p in zip(RIGHT_LEG_SEGMENTS, pitch)}
        got = by_name(est.update(0.0, ori))
        assert got["hip_flexion_r"] == pytest.approx(-(pitch[1] - pitch[0]), abs=1e-9)
        assert got["knee_flexion_r"] == pytest.approx(pitch[2] - pitch[1], abs=1e-9)
        assert got["ankle_dorsiflexion_r"] == pytest.approx(-(pitch[3] - pitch[2]), abs=1e-9)
    # Out of the sagittal plane the pitch difference is no longer the flexion: with 20 deg
    # of pelvic obliquity and 0.6 rad of true hip flexion, the segments' world pitch
    # (Z-Y-X Euler, the usual "pitch") differ by asin(cos 20deg * sin 0.6) = 0.559 rad.
    ori = chain(Rotation.from_euler("x", 20 * DEG), [0.6, 0.0, 0.0], [0, 0, 0], [0, 0, 0])
    got = by_name(est.update(0.0, ori))
    assert got["hip_flexion_r"] == pytest.approx(0.6, abs=1e-12)
    pitch_diff = -(ori["thigh_r"].as_euler("ZYX")[1] - ori["pelvis"].as_euler("ZYX")[1])
    assert pitch_diff == pytest.approx(math.asin(math.cos(20 * DEG) * math.sin(0.6)), abs=1e-9)
    assert abs(pitch_diff - 0.6) > 2.0 * DEG


def test_missing_and_nan_segments_invalidate_only_their_joints():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS)
    ori = chain(Rotation.identity(), [0.3, 0.0, 0.0], [0.4, 0, 0], [0.1, 0, 0])
    q = {s: rotation_to_wxyz(r) for s, r in ori.items()}
    q["foot_r"] = np.array([np.nan, 0.0, 0.0, 0.0])
    sample = est.update_wxyz(0.0, q)
    got = by_name(sample)
    assert math.isnan(got["ankle_dorsiflexion_r"])
    assert got["knee_flexion_r"] == pytest.approx(0.4)
    assert "foot_r orientation not finite" in sample.reasons[sample.names.index("ankle_dorsiflexion_r")]
    q["foot_r"] = rotation_to_wxyz(ori["foot_r"])
    q["thigh_r"] = None
    sample = est.update_wxyz(0.01, q)
    assert list(sample.valid) == [False, False, False, False, True]
    assert all(np.isnan(sample.angles[:4])) and all(np.isnan(sample.sigma[:4]))
    assert "segment thigh_r missing" in sample.reasons[0]
    assert "segment thigh_r missing" in sample.reasons[3]
    q["foot_r"] = np.zeros(4)  # a zero quaternion is as invalid as NaN
    assert not est.update_wxyz(0.02, q).valid[4]


def _gait(t):
    """Smooth periodic gait-like joint angles (rad), 1.1 s stride; zero-mean hip rotation."""
    w = 2 * np.pi / 1.1
    hip = np.stack([0.35 * np.sin(w * t) + 0.1, 0.08 * np.sin(w * t + 1.0), 0.09 * np.sin(2 * w * t)], -1)
    knee = np.stack([0.55 * (1 - np.cos(w * t - 0.6)) + 0.05, 0.02 * np.sin(w * t), 0.05 * np.sin(w * t)], -1)
    ankle = np.stack([0.2 * np.sin(w * t - 1.2), 0.05 * np.sin(w * t), 0.0 * t], -1)
    pelvis = Rotation.from_euler("ZYX", np.stack([0.1 * np.sin(w * t), 0.05 + 0.03 * np.sin(2 * w * t),
                                                   0.05 * np.sin(w * t)], -1))
    return chain(pelvis, hip, knee, ankle), (hip, knee, ankle)


def test_batch_equals_streaming_sample_for_sample():
    t = np.arange(0, 20.0, 0.01)
    ori, _ = _gait(t)
    drift = {s: Rotation.from_euler("z", (r * t)[:, None])
             for s, r in zip(RIGHT_LEG_SEGMENTS, (0.0, 0.004, -0.003, 0.002))}
    ori = {s: drift[s] * ori[s] for s in ori}
    batch = JointAngleEstimator(RIGHT_LEG_SEGMENTS).compute_batch(t, ori)
    live = JointAngleEstimator(RIGHT_LEG_SEGMENTS)
    for i in range(0, len(t)):
        # The node feeds ROS-ordered quaternions converted to w,x,y,z; same path.
        s = live.update_wxyz(t[i], {seg: rotation_to_wxyz(r[i]) for seg, r in ori.items()})
        np.testing.assert_allclose(s.angles, batch.angles[i], atol=1e-9, rtol=0)
        np.testing.assert_allclose(s.sigma, batch.sigma[i], atol=1e-9, rtol=0)


def test_heading_drift_is_corrected_on_a_synthetic_drifting_heading():
    """Each segment's heading drifts linearly (a 6-DOF fusion's gyro z bias): 0.05 deg/s apart."""
    rate = 50.0
    t = np.arange(0, 240.0, 1.0 / rate)
    ori, (hip, knee, ankle) = _gait(t)
    rates = {"pelvis": 0.03, "thigh_r": -0.05, "shank_r": 0.04, "foot_r": -0.02}  # deg/s
    drifted = {s: Rotation.from_euler("z", (rates[s] * DEG * t)[:, None]) * ori[s] for s in ori}
    truth = {"hip_flexion_r": hip[:, 0], "hip_adduction_r": hip[:, 1], "hip_rotation_r": hip[:, 2],
             "knee_flexion_r": knee[:, 0], "ankle_dorsiflexion_r": ankle[:, 0]}
    last = t > t[-1] - 60.0
    rms = {}
    for label, params in (("off", NO_CORRECTION), ("on", HeadingCorrectionParameters())):
        out = JointAngleEstimator(RIGHT_LEG_SEGMENTS, params).compute_batch(t, drifted).as_dict()
        rms[label] = {n: math.degrees(np.sqrt(np.mean((out[n][last] - truth[n][last]) ** 2))) for n in truth}
    # Uncorrected: 240 s x 0.08 deg/s = 19 deg of relative heading ruins rotation and adduction.
    assert rms["off"]["hip_rotation_r"] > 10.0
    assert rms["off"]["hip_adduction_r"] > 2.0
    assert rms["on"]["hip_rotation_r"] < 2.0
    assert rms["on"]["hip_adduction_r"] < 1.0
    for n in ("hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r"):
        assert rms["on"][n] < 1.0, (n, rms)
        assert rms["on"][n] <= rms["off"][n] + 0.05


def test_published_uncertainty_is_larger_for_hip_rotation_than_sagittal_angles():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS, orientation_sigma_rad=1.0 * DEG)
    ori = chain(Rotation.identity(), [0.3, 0.0, 0.0], [0.4, 0, 0], [0.1, 0, 0])
    s = est.update(0.0, ori)
    sig = dict(zip(s.names, s.sigma))
    assert sig["knee_flexion_r"] == pytest.approx(math.sqrt(2) * DEG)
    assert sig["hip_rotation_r"] > 3.0 * DEG  # the mean-hip-rotation assumption floor
    assert sig["hip_adduction_r"] < sig["hip_rotation_r"]  # only sin(flexion) of the heading error


def test_non_increasing_stamps_are_counted_not_integrated():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS)
    ori = chain(Rotation.identity(), [0.3, 0.0, 0.0], [0.4, 0, 0], [0.1, 0, 0])
    est.update(1.0, ori)
    est.update(1.0, ori)
    est.update(0.5, ori)
    s = est.update(float("nan"), ori)
    assert est.counters["non_increasing_stamps"] == 3
    assert np.all(np.isfinite(s.angles))
    est.update(100.0, ori)
    assert est.counters["gaps"] == 1


def test_clock_jumping_back_restarts_the_stamp_guard():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS)
    ori = chain(Rotation.identity(), [0.3, 0.0, 0.0], [0.4, 0, 0], [0.1, 0, 0])
    est.update(500.0, ori)
    est.update(3.0, ori)     # a restarted board clock: not a "non-increasing" sample forever
    est.update(3.01, ori)
    assert est.counters["stamp_resets"] == 1
    assert est.counters["non_increasing_stamps"] == 0


def test_equals_the_contract_for_random_postures_of_both_legs():
    """The one-call decomposition (signs derived from the contract) equals the contract's own."""
    from marcha_common.contract import joint_angles_from_orientations
    rots = Rotation.random(7 * 50, random_state=5)
    ori = {s: rots[i::7] for i, s in enumerate(SEGMENTS)}
    res = JointAngleEstimator(SEGMENTS, NO_CORRECTION).compute_batch(np.arange(50) * 0.01, ori).as_dict()
    ref = joint_angles_from_orientations(ori)
    assert set(res) == set(ref)
    for name in ref:
        np.testing.assert_allclose(res[name], ref[name], atol=1e-9, err_msg=name)


def test_uncertainty_follows_the_inputs_inclination_sigma():
    est = JointAngleEstimator(RIGHT_LEG_SEGMENTS, orientation_sigma_rad=1.0 * DEG)
    ori = chain(Rotation.identity(), [0.3, 0.0, 0.0], [0.4, 0, 0], [0.1, 0, 0])
    s = est.update(0.0, ori, inclination_sigma={"thigh_r": 3.0 * DEG, "shank_r": 4.0 * DEG, "foot_r": float("nan")})
    sig = dict(zip(s.names, s.sigma))
    assert sig["knee_flexion_r"] == pytest.approx(5.0 * DEG)                  # sqrt(3² + 4²)
    assert sig["ankle_dorsiflexion_r"] == pytest.approx(math.hypot(4.0, 1.0) * DEG)  # NaN -> default
    assert sig["hip_flexion_r"] == pytest.approx(math.hypot(1.0, 3.0) * DEG)


def test_a_segment_back_after_a_silence_has_a_stale_heading_and_says_so():
    """thigh_r silent for 3 s; its fusion resumes 40° off in heading (the turn it missed):
    the heading uncertainty of every filter it is in grows at once, so hip rotation is NaN
    (above 15°) rather than 40° off, and the observations pull the heading back."""
    from joint_angles.pairing import suppress_uncertain
    t = np.arange(0, 30.0, 0.01)
    ori, (hip, _, _) = _gait(t)
    silent = (t >= 10.0) & (t < 13.0)
    stale = Rotation.from_euler("z", 40.0 * DEG)
    j_rot = list(JointAngleEstimator(RIGHT_LEG_SEGMENTS).names).index("hip_rotation_r")
    out = {}
    for label, params in (("on", HeadingCorrectionParameters()),
                          ("off", HeadingCorrectionParameters(stale_turn_rate=0.0))):
        est = JointAngleEstimator(RIGHT_LEG_SEGMENTS, params)
        rot_err, rot_sig, head_sig = [], [], []
        for i in range(len(t)):
            q = {s: rotation_to_wxyz(r[i]) for s, r in ori.items()}
            if silent[i]:
                del q["thigh_r"]
            elif t[i] >= 13.0:
                q["thigh_r"] = rotation_to_wxyz(stale * ori["thigh_r"][i])
            smp = est.update_wxyz(t[i], q)
            a, s, _ = suppress_uncertain(smp.angles, smp.sigma, smp.valid, 15.0 * DEG)
            rot_err.append(abs(a[j_rot] - hip[i, 2]) / DEG)
            rot_sig.append(s[j_rot] / DEG)
            head_sig.append(est.heading_sigma("thigh_r") / DEG)
        out[label] = np.array(rot_err), np.array(rot_sig), np.array(head_sig)
    err, sig, head = out["on"]
    back = int(np.flatnonzero(t >= 13.0)[0])
    assert head[back] > 45.0 and head[back - 1] < 10.0     # 90° prior (30 °/s x 3 s), one observation
    assert np.isnan(err[back:back + 20]).all()             # NaN, not 40° off
    # whenever hip rotation is published after the return it is within 3 of its sigmas
    shown = np.isfinite(err[back:])
    assert np.all(err[back:][shown] <= 3.0 * sig[back:][shown] + 1.0)
    assert np.nanmax(err[t > 20.0]) < 6.0 and head[-1] < 15.0   # recovered by itself
    # without the inflation the stale heading is published as valid, far off
    err_off = out["off"][0]
    assert np.nanmax(err_off[back:back + 200]) > 20.0
