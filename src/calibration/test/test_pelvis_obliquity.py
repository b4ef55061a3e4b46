"""The pelvis's forward axis from its list in gait, and its weight beside the direction of progression."""
import numpy as np

from calibration.gait_walking import GaitThresholds, WalkingData
from calibration.pelvis_obliquity import combine_with_progression, obliquity_axis
from calibration.recording_calibration import calibrate_recording
from imu_driver.simulation import draw_subject, simulate_session
from imu_driver.simulation.realism import GaitRealism
from marcha_common.contract import SEGMENTS
from marcha_common.rotations import Rotation, inclination_heading_error_deg

RATE_HZ = 100.0
STRIDE_S = 1.1


def _walk(forward_deg, tilt_in_phase=0.0, seconds=12.0, seed=0):
    """Pelvis rates in ``G`` (the sensor upright: G = sensor frame): list ±4° about the forward
    axis at the stride frequency, tilt ±2° about the lateral axis at twice it, and a share of tilt
    at the stride frequency in phase with the list; the yaw of gait about the vertical."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / RATE_HZ)
    f = 1.0 / STRIDE_S
    h = np.radians(forward_deg)
    fwd, lat = np.array([np.cos(h), np.sin(h), 0.0]), np.array([-np.sin(h), np.cos(h), 0.0])
    list_rate = np.radians(4.0) * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    tilt_rate = np.radians(2.0) * 4 * np.pi * f * np.cos(4 * np.pi * f * t + 0.7) + tilt_in_phase * list_rate
    yaw_rate = np.radians(5.0) * 2 * np.pi * f * np.cos(2 * np.pi * f * t + 1.3)
    gyro = (list_rate[:, None] * fwd + tilt_rate[:, None] * lat + yaw_rate[:, None] * np.array([0, 0, 1.0])
            + rng.normal(0.0, 0.01, (t.size, 3)))
    n = t.size
    walking = WalkingData(np.ones(n, bool), np.zeros(n, bool), [(0, n)], 0, (0, 0))
    k = int(round(STRIDE_S * RATE_HZ))
    strides = [(a, a + k) for a in range(0, n - k, k)]
    return t, gyro, walking, strides


def test_the_list_gives_the_forward_axis_and_a_small_uncertainty():
    t, gyro, walking, strides = _walk(forward_deg=30.0)
    axis = obliquity_axis(t, gyro, np.zeros(3), Rotation.identity(), walking, strides)
    err = np.degrees(np.angle(np.exp(2j * (axis.psi - np.radians(30.0)))) / 2.0)
    assert abs(err) < 0.5, err
    floor = GaitThresholds().obliquity_floor_deg
    assert axis.share > 0.99 and axis.model_error_deg < 1.5 and axis.uncertainty_deg < floor + 1.0, axis
    # signed by the progression, and it outweighs a progression heading 4° off with σ 3°
    heading, unc, h_axis, used = combine_with_progression(np.radians(34.0), 3.0, axis)
    assert used and abs(np.degrees(h_axis) - 30.0) < 0.5
    assert abs(np.degrees(heading) - 30.0) < 2.0 and unc < 3.0
    heading, _, h_axis, _ = combine_with_progression(np.radians(34.0 + 180.0), 3.0, axis)
    assert abs(np.degrees(np.angle(np.exp(1j * (h_axis - np.radians(210.0)))))) < 0.5


def test_tilt_in_phase_with_the_list_turns_the_axis_and_the_progression_refuses_it():
    """Tilt at the stride frequency, half the list and in phase with it, turns the axis by
    atan(1/2) = 26.6° and leaves the share near 1 (one axis still); against a progression
    heading that is right (σ 3°) it disagrees by many σ and is not used."""
    t, gyro, walking, strides = _walk(forward_deg=-60.0, tilt_in_phase=0.5)
    axis = obliquity_axis(t, gyro, np.zeros(3), Rotation.identity(), walking, strides)
    err = abs(np.degrees(np.angle(np.exp(2j * (axis.psi - np.radians(-60.0)))) / 2.0))
    assert 20.0 < err < 30.0, err
    heading, unc, _, used = combine_with_progression(np.radians(-60.0), 3.0, axis)
    assert not used and heading == np.radians(-60.0) and unc == 3.0
    # A milder disagreement is used, and its χ² widens the σ
    heading, unc, _, used = combine_with_progression(axis.psi + np.radians(-8.0), 3.0, axis)
    assert used and unc > (3.0 ** -2 + axis.uncertainty_deg ** -2) ** -0.5


def test_too_few_straight_strides_give_no_axis():
    t, gyro, walking, strides = _walk(forward_deg=0.0, seconds=3.0)
    assert obliquity_axis(t, gyro, np.zeros(3), Rotation.identity(), walking, strides) is None
    t, gyro, walking, strides = _walk(forward_deg=0.0)
    walking.turn[:] = True
    assert obliquity_axis(t, gyro, np.zeros(3), Rotation.identity(), walking, strides) is None


def test_simulated_subjects_pelvis_takes_the_list_beside_the_progression():
    """Simulated subjects with gait realism (curved paths, turns): the pelvis's heading, from the
    progression and the list, is within 3° of the truth and within its stated uncertainty."""
    for seed in (1000, 1002):
        session = simulate_session(draw_subject(seed), rate_hz=RATE_HZ, segments=SEGMENTS, walk_s=20.0, seed=seed,
                                   protocol="standing_walking", realism=GaitRealism.typical())
        cal = calibrate_recording(session.t, session.gyro, session.accel, SEGMENTS)
        q = cal.quality["pelvis"]
        assert q["heading_from"] == "direction of progression + pelvic list", q
        err = inclination_heading_error_deg(cal.segment_from_sensor["pelvis"], session.mounting["pelvis"])[1]
        assert err < 3.0 and err < 2.5 * cal.uncertainty_deg["pelvis"], (seed, err, cal.uncertainty_deg["pelvis"])
        assert cal.uncertainty_deg["pelvis"] < q["walking_progression_uncertainty_deg"]
