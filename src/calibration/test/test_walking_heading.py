"""Walking headings: the leg axes at knee extension, and the pelvis's drift-free direction of progression."""
import functools

import numpy as np
import pytest

from calibration.gait_calibration import (AxisEstimate, GaitThresholds, axis_at_extension, drift_free_direction,
                                          knee_flexion, principal_horizontal_axis)
from calibration.recording_calibration import METHOD_STANDING_WALKING, calibrate_recording
from marcha_common.contract import SEGMENTS
from marcha_common.rotations import Rotation, inclination_heading_error_deg
from imu_driver.simulation import draw_subject, simulate_session
from imu_driver.simulation.realism import GaitRealism

RATE_HZ = 100.0


def _axial_deg(a, b):
    return float(np.degrees(np.angle(np.exp(2j * (a - b))) / 2.0))


def _gait(n_strides=8, stride_s=1.1, seed=0):
    """A knee flexion curve (rad), its rate, and swing-peak stride boundaries of a walking excerpt."""
    t = np.arange(0.0, n_strides * stride_s, 1.0 / RATE_HZ)
    phase = np.mod(t / stride_s, 1.0)
    # Loading response ~18°, swing ~60° (a smooth two-hump curve, 3° at full extension).
    theta = np.radians(3.0 + 15.0 * np.exp(-((phase - 0.15) / 0.07) ** 2) + 57.0 * np.exp(-((phase - 0.72) / 0.1) ** 2))
    rate = np.gradient(theta, t)
    starts = np.flatnonzero(np.diff(np.floor(t / stride_s)) > 0) + 1
    strides = [(int(a), int(b)) for a, b in zip(starts[:-1], starts[1:])]
    return t, theta, rate, strides


def test_knee_flexion_from_the_two_sagittal_rates_recovers_the_curve_above_its_minimum():
    t, theta, rate, strides = _gait()
    thigh = 2.0 * np.sin(2 * np.pi * t / 1.1)           # the hip's swing, whatever it is
    got = knee_flexion(t, thigh, thigh + rate, strides)
    flipped = knee_flexion(t, -thigh, -(thigh + rate), strides)   # the other sign convention: flexion still +
    for a, b in strides:
        expect = theta[a:b] - theta[a:b].min()
        assert np.max(np.abs(got[a:b] - expect)) < np.radians(0.5)
        assert np.max(np.abs(flipped[a:b] - expect)) < np.radians(0.5)
    assert np.all(np.isnan(got[:strides[0][0]]))


@pytest.mark.parametrize("turn_per_rad", [0.0, 0.15])
def test_axis_at_extension_undoes_an_axis_that_turns_with_knee_flexion(turn_per_rad):
    """A tibia that rotates internally as the knee flexes (0.15 rad/rad): the shank's sagittal axis
    turns with the flexion, so its pooled (rate²-weighted, swing-dominated) axis is off by
    several degrees; the axis regressed to zero flexion is the standing pose's."""
    t, theta, rate, strides = _gait()
    psi0 = np.radians(-63.0)
    sagittal = 1.5 * np.sin(2 * np.pi * t / 1.1) + 2.0 * rate     # the thigh's swing plus the knee's
    psi = psi0 + turn_per_rad * theta
    rng = np.random.default_rng(3)
    omega = np.column_stack([sagittal * np.cos(psi), sagittal * np.sin(psi), 0.8 * rate])
    omega += rng.normal(0.0, 0.03, omega.shape)
    pooled_psi, share = principal_horizontal_axis(omega[strides[0][0]:strides[-1][1]])
    pooled = AxisEstimate(pooled_psi, len(strides), len(strides), 0.0, share, 2.5)
    theta_est = knee_flexion(t, np.zeros_like(t), rate, strides)
    ext = axis_at_extension(omega, pooled, theta_est, strides)
    assert ext is not None and ext.strides_used == len(strides)
    if turn_per_rad:
        assert abs(_axial_deg(pooled_psi, psi0)) > 3.0           # the bias the extrapolation removes
    assert abs(_axial_deg(ext.psi, psi0)) < 0.6
    assert ext.slope == pytest.approx(turn_per_rad, abs=0.02)
    assert abs(ext.correction_deg - _axial_deg(ext.psi, pooled_psi)) < 1e-6
    # The stated uncertainty carries the floor and a share of the correction applied.
    th = GaitThresholds()
    assert ext.uncertainty_deg >= np.hypot(th.heading_floor_deg,
                                           th.extension_correction_share * ext.correction_deg) - 1e-9


def test_axis_at_extension_needs_strides_with_flexion():
    t, theta, rate, strides = _gait(n_strides=6)
    omega = np.column_stack([np.sin(t), np.zeros_like(t), np.zeros_like(t)]) * 3.0
    pooled = AxisEstimate(0.0, len(strides), len(strides), 0.0, 1.0, 2.5)
    flat = np.where(np.isfinite(theta), np.radians(2.0), np.nan)    # a knee that hardly bends
    assert axis_at_extension(omega, pooled, flat, strides) is None


def test_drift_free_direction_finds_forward_under_a_linear_velocity_drift():
    """Walking at 1.2 m/s along 25° in the segment's frame, the pelvis yawing ±5° per stride and
    slowly turning (a curved path); an accelerometer bias of 0.12 m/s² across the walk grows the
    integrated velocity's error linearly. The plain mean direction is off by degrees; the fit is not."""
    tau = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
    h = np.radians(25.0)
    f = np.array([np.cos(h), np.sin(h), 0.0])
    speed = 1.2 * (1.0 - np.exp(-tau / 0.6)) + 0.08 * np.sin(2 * np.pi * tau / 0.55)
    yaw = np.radians(5.0) * np.sin(2 * np.pi * tau / 1.1) + np.radians(2.0) * tau
    to_g = Rotation.from_euler("z", -yaw[:, None]).as_matrix()          # integration frame -> segment's G
    b = np.array([0.05, -0.11, 0.01])
    v_g = speed[:, None] * f + np.einsum("nij,j->ni", to_g, b) * tau[:, None]
    naive = np.angle(np.sum(v_g[:, 0] + 1j * v_g[:, 1]))
    assert abs(np.degrees(np.angle(np.exp(1j * (naive - h))))) > 2.0
    est, drift = drift_free_direction(v_g, to_g, tau)
    assert abs(np.degrees(np.angle(np.exp(1j * (est - h))))) < 0.3
    n = np.array([-np.sin(h), np.cos(h), 0.0])
    across = np.einsum("nij,i->nj", to_g, n)
    assert np.allclose(across @ drift, across @ b, atol=0.01)   # the drift across the walk is found


@functools.lru_cache(maxsize=4)
def _realistic(seed):
    return simulate_session(draw_subject(seed), rate_hz=RATE_HZ, segments=SEGMENTS, walk_s=20.0, seed=seed,
                            protocol="standing_walking", realism=GaitRealism.typical())


def _errors(cal, session):
    return {s: float(inclination_heading_error_deg(cal.segment_from_sensor[s], session.mounting[s])[1])
            for s in SEGMENTS}


def _turned_error(cal, session, seg, key):
    """Heading error (deg) the segment would have had with the heading in ``quality[key]``."""
    q = cal.quality[seg]
    turn = np.radians(q["heading_in_gravity_frame_deg"] - q[key])
    return float(inclination_heading_error_deg(Rotation.from_euler("z", turn) * cal.segment_from_sensor[seg],
                                               session.mounting[seg])[1])


@pytest.mark.parametrize("seed", [0, 7])
def test_legs_with_a_coupled_knee_are_calibrated_at_extension_and_joined_at_the_joints(seed):
    """Simulated subjects with gait realism (tibial rotation and varus coupled to knee flexion, soft
    tissue, impacts, curved path). The shanks' pooled walking axes are turned by the coupled
    rotation, the axes at knee extension much less; the knee and ankle ties then join each leg,
    each foot's strides link it to the pelvis, and every leg segment ends within 2.5° of its
    true heading, within its stated uncertainty (subject 7's left shank and foot are 6.6° and
    7.1° off from their own axes alone, 4.0° and 4.5° joined by the ties alone, 0.4° and 0.6°
    with the link)."""
    session = _realistic(seed)
    cal = calibrate_recording(session.t, session.gyro, session.accel, SEGMENTS)
    err = _errors(cal, session)
    for seg in ("shank_r", "shank_l", "foot_r", "foot_l", "thigh_r", "thigh_l"):
        assert cal.method[seg] == METHOD_STANDING_WALKING
        assert cal.quality[seg]["heading_from"] == ("walking axis at knee extension + joint ties + "
                                                    "the foot's strides against the pelvis"), seg
        assert err[seg] < 2.5, (seg, err[seg])
        assert err[seg] < 2.5 * cal.uncertainty_deg[seg], (seg, err[seg], cal.uncertainty_deg[seg])
    for seg in ("shank_r", "shank_l"):
        assert _turned_error(cal, session, seg, "walking_axis_heading_deg") > err[seg] + 3.0, seg
    for seg in ("shank_r", "shank_l", "foot_r", "foot_l"):
        q = cal.quality[seg]
        joint = "knee" if seg.startswith("shank") else "ankle"
        assert q[f"walking_{joint}_tie_uncertainty_deg"] < 5.0
        assert 0.0 < q[f"walking_{joint}_tie_residual_m_s2"] < 3.0
    for seg in ("foot_r", "foot_l"):
        assert cal.quality[seg]["walking_stride_link_strides_before_turn"] >= 3
    if seed == 7:
        assert max(_turned_error(cal, session, s, "walking_own_heading_deg") for s in ("shank_l", "foot_l")) > 5.0


def test_pelvis_turning_soon_after_standing_is_calibrated_from_the_walk_around_the_turn():
    """This subject turns ~1.2 s after setting off: the walking before and after the turn (within
    ``progression_max_s``) gives the pelvis's forward direction; refused only when too little
    walking outside turns is left, naming the pelvis and what to record."""
    session = _realistic(2)
    cal = calibrate_recording(session.t, session.gyro, session.accel, SEGMENTS)
    assert _errors(cal, session)["pelvis"] < 4.0
    q = cal.quality["pelvis"]
    assert q["walking_progression_straight_s"] >= GaitThresholds().min_progression_s
    own = q.get("walking_progression_uncertainty_deg", cal.uncertainty_deg["pelvis"])   # before the list joins it
    assert own >= GaitThresholds().heading_floor_deg
    from calibration.anatomical import CalibrationError
    strict = GaitThresholds(min_progression_s=q["walking_progression_straight_s"] + 5.0)
    with pytest.raises(CalibrationError, match=r"segment pelvis: only .* s of walking outside turns.*walk straight"):
        calibrate_recording(session.t, session.gyro, session.accel, SEGMENTS, gait=strict)


def test_the_pelvis_drift_prior_keeps_a_curving_walk_from_turning_the_heading():
    """Subjects who walk curving, meandering paths (exact signals: no sensor error, so no true
    drift). A free drift trades against the heading as the path bends; the prior on it, the
    size a tilt error of half a degree gives, keeps the pelvis's heading."""
    curved = GaitRealism.parse("curved_walking")
    free = GaitThresholds(progression_drift_sd_m_s2=1e6)
    errors = {"prior": [], "free": []}
    for seed in range(1000, 1008):
        session = simulate_session(draw_subject(seed), rate_hz=RATE_HZ, segments=SEGMENTS, walk_s=20.0,
                                   seed=seed, protocol="standing_walking", realism=curved)
        for name, gait in (("prior", GaitThresholds()), ("free", free)):   # the walking is found from the legs
            cal = calibrate_recording(session.t, session.gyro, session.accel, SEGMENTS, gait=gait)
            errors[name].append(inclination_heading_error_deg(cal.segment_from_sensor["pelvis"],
                                                              session.mounting["pelvis"])[1])
    prior, free_err = np.asarray(errors["prior"]), np.asarray(errors["free"])
    assert np.median(prior) < 2.0 and np.max(prior) < 0.6 * np.max(free_err), (prior.round(2), free_err.round(2))


def test_the_drift_prior_costs_little_when_the_drift_is_real():
    """A drift of the size the prior allows (0.1 m/s²) is still mostly found: the heading stays
    within 1° (without the prior, within 0.3°: the analytic case above)."""
    tau = np.arange(0.0, 8.0, 1.0 / RATE_HZ)
    h = np.radians(25.0)
    f = np.array([np.cos(h), np.sin(h), 0.0])
    speed = 1.2 * (1.0 - np.exp(-tau / 0.6)) + 0.08 * np.sin(2 * np.pi * tau / 0.55)
    yaw = np.radians(5.0) * np.sin(2 * np.pi * tau / 1.1) + np.radians(2.0) * tau
    to_g = Rotation.from_euler("z", -yaw[:, None]).as_matrix()
    th = GaitThresholds()
    prior = (th.progression_drift_sd_m_s2, th.progression_sway_sd_m_s, th.progression_sway_correlation_s)
    for b in (np.array([0.05, -0.08, 0.01]), np.array([-0.1, 0.0, 0.02])):
        v_g = speed[:, None] * f + np.einsum("nij,j->ni", to_g, b) * tau[:, None]
        est, _ = drift_free_direction(v_g, to_g, tau, drift_prior=prior)
        assert abs(np.degrees(np.angle(np.exp(1j * (est - h))))) < 1.0, b


@pytest.mark.parametrize("segments", [("pelvis", "thigh_r", "shank_r"), ("pelvis", "shank_r", "foot_r")])
def test_one_leg_walking_is_not_taken_for_its_abduction(segments):
    """With only one leg worn (no other leg to show a stance), 20 s of walking that ends the
    recording looks like one protocol-length movement of that leg about a horizontal axis: it is
    walking (it swings at a stride's period many times), calibrated as standing + walking, not
    refused as a failed abduction."""
    session = _realistic(0)
    cal = calibrate_recording(session.t, {s: session.gyro[s] for s in segments},
                              {s: session.accel[s] for s in segments}, segments)
    assert all(cal.method[s] == METHOD_STANDING_WALKING for s in segments)
    assert "abduction_r" not in cal.phases
    assert float(inclination_heading_error_deg(cal.segment_from_sensor["pelvis"], session.mounting["pelvis"])[1]) < 4.0
