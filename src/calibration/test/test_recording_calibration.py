"""Calibration from what a recording holds: standing + walking, the thesis protocol, the full one."""
import dataclasses
import functools

import numpy as np
import pytest

from calibration.anatomical import CalibrationError, calibrate
from calibration.gait_calibration import GaitThresholds, principal_horizontal_axis
from calibration.recording_calibration import (METHOD_FULL, METHOD_STANDING_WALKING, METHOD_THESIS,
                                               calibrate_recording)
from marcha_common.contract import SEGMENTS
from marcha_common.rotations import inclination_heading_error_deg
from imu_driver.simulation.realism import GaitRealism
from imu_driver.simulation import draw_subject, simulate_session

# Bounds from benchmarks/accuracy_suite.py --protocol standing_walking (simulated subjects the
# method was not tuned on): worst heading error a few degrees per segment, with margin; a foot
# whose stances are not found falls back to its walking axis, which the ankle's coupled
# rotations tilt by up to ~10°.
MAX_HEADING_DEG = 7.0
MAX_FOOT_HEADING_DEG = 11.0
MAX_INCLINATION_DEG = 1.5


def _bound(seg):
    return MAX_FOOT_HEADING_DEG if seg.startswith("foot") else MAX_HEADING_DEG


@functools.lru_cache(maxsize=4)
def _session(protocol, seed=7, walk_s=14.0):
    return simulate_session(draw_subject(seed), rate_hz=100.0, segments=SEGMENTS, walk_s=walk_s, seed=seed,
                            protocol=protocol)


def _signals(session, start_s=0.0, end_s=None):
    k = (session.t >= start_s) & (session.t <= (end_s if end_s is not None else session.t[-1]))
    return (session.t[k] - session.t[k][0], {s: session.gyro[s][k].copy() for s in SEGMENTS},
            {s: session.accel[s][k].copy() for s in SEGMENTS})


def _calibrated(session, start_s=0.0, end_s=None):
    """``calibrate_recording`` on the session's samples from ``start_s`` to ``end_s``."""
    t, gyro, accel = _signals(session, start_s, end_s)
    return calibrate_recording(t, gyro, accel, SEGMENTS)


def _heading_errors(cal, session):
    return {s: inclination_heading_error_deg(cal.segment_from_sensor[s], session.mounting[s]) for s in SEGMENTS}


def test_principal_axis_of_a_hinge_with_noise_and_a_turn():
    rng = np.random.default_rng(1)
    psi = np.radians(37.0)
    axis = np.array([np.cos(psi), np.sin(psi), 0.0])
    rate = 4.0 * np.sin(np.linspace(0, 20 * np.pi, 2000))[:, None] * axis
    rate += rng.normal(0.0, 0.05, rate.shape)
    rate[:, 2] += 1.2        # turning about the long axis: not in the horizontal plane
    est, share = principal_horizontal_axis(rate)
    assert abs(np.degrees(np.angle(np.exp(2j * (est - psi))) / 2)) < 0.5
    assert share > 0.99


def test_standing_walking_calibrates_every_segment_with_method_and_uncertainty():
    session = _session("standing_walking")
    cal = _calibrated(session)
    errors = _heading_errors(cal, session)
    for seg in SEGMENTS:
        incl, head = errors[seg]
        assert cal.method[seg] == METHOD_STANDING_WALKING
        assert head < _bound(seg), (seg, head)
        assert incl < MAX_INCLINATION_DEG, (seg, incl)
        assert 0.5 < cal.uncertainty_deg[seg] < 10.0
        assert cal.quality[seg]["method"] == METHOD_STANDING_WALKING
    assert "walking" in cal.phases and "static" in cal.phases


def test_a_handful_of_strides_is_enough():
    session = _session("standing_walking")
    walk = session.phase("walk").start_s
    cal = _calibrated(session, 0.0, walk + 6.0)   # ~5 strides per leg
    for seg, (_, head) in _heading_errors(cal, session).items():
        assert head < _bound(seg) + 1.0, (seg, head)
    assert cal.quality["shank_r"]["walking_strides_used"] <= 5


def test_a_few_strides_with_a_turn_in_the_middle():
    """As the real recordings: ~10 s of walking, a 180° turn after ~4 s, 4-5 strides per leg."""
    import dataclasses
    subject = draw_subject(3)
    subject = dataclasses.replace(subject, gait=dataclasses.replace(subject.gait, walkway_m=4.0))
    session = simulate_session(subject, rate_hz=100.0, segments=SEGMENTS, walk_s=10.0, seed=3,
                               protocol="standing_walking")
    assert any(p.name == "turn" and p.end_s < session.t[-1] - 1.0 for p in session.phases)
    cal = _calibrated(session)
    for seg, (_, head) in _heading_errors(cal, session).items():
        assert head < _bound(seg) + 1.0, (seg, head)


def test_a_few_strides_with_gait_realism_still_join_each_leg_at_the_knee():
    """A short walk (4 m, a turn, 10 s) leaves the knee flexion, known within whole strides only,
    too few samples for the thigh sensor's slide with it: the knee tie falls back to the rigid
    thigh and still joins the leg (without it this subject's left shank and foot are 6-7° off)."""
    import dataclasses
    subject = draw_subject(6)
    subject = dataclasses.replace(subject, gait=dataclasses.replace(subject.gait, walkway_m=4.0))
    session = simulate_session(subject, rate_hz=100.0, segments=SEGMENTS, walk_s=10.0, seed=6,
                               protocol="standing_walking", realism=GaitRealism.typical())
    cal = _calibrated(session)
    for side in ("r", "l"):
        assert "walking_knee_tie_relative_heading_deg" in cal.quality[f"shank_{side}"], cal.quality[f"shank_{side}"]
    for seg, (_, head) in _heading_errors(cal, session).items():
        if seg != "pelvis":
            assert head < 5.0, (seg, head)


def test_thesis_protocol_uses_the_abduction_and_the_walking_after_it():
    session = _session("thesis")
    cal = _calibrated(session)
    errors = _heading_errors(cal, session)
    for seg in SEGMENTS:
        assert cal.method[seg] == (METHOD_STANDING_WALKING if seg == "pelvis" else METHOD_THESIS)
        assert errors[seg][1] < _bound(seg), (seg, errors[seg])
    assert {"abduction_r", "abduction_l", "walking"} <= set(cal.phases)


def test_thesis_protocol_without_walking_refuses_the_pelvis_by_name():
    session = _session("thesis")
    t, gyro, accel = _signals(session, 0.0, session.phase("walk").start_s)
    with pytest.raises(CalibrationError, match="pelvis.*walk a few strides"):
        calibrate_recording(t, gyro, accel, SEGMENTS)
    legs = [s for s in SEGMENTS if s != "pelvis"]
    cal = calibrate_recording(t, {s: gyro[s] for s in legs}, {s: accel[s] for s in legs}, legs)
    assert all(cal.method[s] == METHOD_THESIS for s in legs)


def test_full_protocol_result_is_unchanged():
    session = _session("full", walk_s=4.0)
    t, gyro, accel = _signals(session)
    cal = calibrate_recording(t, gyro, accel, SEGMENTS)
    ref = calibrate(t, gyro, accel, SEGMENTS)
    for seg in SEGMENTS:
        assert cal.method[seg] == METHOD_FULL
        assert np.array_equal(cal.segment_from_sensor[seg].as_quat(), ref.segment_from_sensor[seg].as_quat())
        assert cal.uncertainty_deg[seg] > 0


def test_no_still_standing_is_refused_saying_what_to_record():
    session = _session("standing_walking")
    t, gyro, accel = _signals(session, session.phase("walk").start_s + 1.0)
    with pytest.raises(CalibrationError, match="stand still 3 s first"):
        calibrate_recording(t, gyro, accel, SEGMENTS)


def test_too_few_strides_is_refused_saying_walk_more():
    session = _session("standing_walking")
    walk = session.phase("walk").start_s
    t, gyro, accel = _signals(session, 0.0, walk + 3.0)
    with pytest.raises(CalibrationError, match="walk a few more strides"):
        calibrate_recording(t, gyro, accel, SEGMENTS)


def test_a_leg_not_sending_or_not_worn_is_named():
    session = _session("standing_walking")
    t, gyro, accel = _signals(session)
    walk = t >= session.phase("walk").start_s
    gyro["shank_l"][walk] = np.nan
    with pytest.raises(CalibrationError, match="segment shank_l: .*missing or saturated"):
        calibrate_recording(t, gyro, accel, SEGMENTS)
    t, gyro, accel = _signals(session)
    # A sensor left lying still (not on the leg): it sees gravity, never the walking.
    gyro["foot_r"][:] = gyro["foot_r"][:100].mean(axis=0)
    accel["foot_r"][:] = accel["foot_r"][:100].mean(axis=0)
    with pytest.raises(CalibrationError, match="segment foot_r: did not move"):
        calibrate_recording(t, gyro, accel, SEGMENTS)
    with pytest.raises(CalibrationError, match="segment thigh_l: no gyro data"):
        calibrate_recording(t, {s: g for s, g in gyro.items() if s != "thigh_l"}, accel, SEGMENTS)


def test_saturated_heel_strikes_are_left_out_not_refused():
    session = _session("standing_walking")
    t, gyro, accel = _signals(session)
    sat = 0.98 * 8 * 9.80665
    hits = np.searchsorted(t, session.events["initial_contact_r"])
    for k in hits[hits < t.size - 2]:
        accel["foot_r"][k:k + 2, 2] = sat          # clipped impact samples
    cal = calibrate_recording(t, gyro, accel, SEGMENTS)
    assert inclination_heading_error_deg(cal.segment_from_sensor["foot_r"], session.mounting["foot_r"])[1] \
        < MAX_FOOT_HEADING_DEG


def test_thresholds_are_frozen_and_named_in_units():
    th = GaitThresholds()
    assert th.min_strides >= 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        th.min_strides = 1          # frozen: one set of thresholds per calibration
