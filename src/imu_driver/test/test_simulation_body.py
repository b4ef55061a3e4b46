"""The simulated body's vertical motion against published walking data.

Trunk accelerometry at the sacrum / L3 in adult level walking at 1.0-1.4 m/s shows a
vertical acceleration within about ±3-5 m/s² (Zijlstra & Hof, Gait Posture 2003;
Moe-Nilssen, Clin Biomech 1998) and a vertical excursion of the pelvis of ~3-5 cm; the
stance foot stays on the ground. See src/imu_driver/docs/simulation.md.
"""
import numpy as np
import pytest
from imu_driver.simulation import draw_subject, simulate_session
from imu_driver.simulation.fastchain import quat_apply
from imu_driver.simulation.session import _leg_compression


def _straight(ses, skip_s=1.5):
    sel = np.zeros(len(ses.t), bool)
    for p in ses.phases:
        if p.name == "straight":
            sel |= (ses.t >= p.start_s + skip_s) & (ses.t < p.end_s - 0.5)
    return sel


@pytest.fixture(scope="module")
def walking():
    seed = 3
    subject = draw_subject(seed)
    return subject, simulate_session(subject, rate_hz=100.0, segments=("pelvis", "thigh_r", "foot_r", "foot_l"),
                                     walk_s=25.0, seed=seed)


def test_sacrum_vertical_acceleration_is_within_trunk_accelerometry(walking):
    _, ses = walking
    sel = _straight(ses)
    assert sel.sum() > 500
    dt = 1.0 / ses.rate_hz
    z = ses.sensor_position["pelvis"][:, 2]
    az = np.gradient(np.gradient(z, dt), dt)[sel]
    lo, hi = np.percentile(az, [1, 99])
    # Published peaks ~±3-5 m/s²; allow the model's spread, but not the 6-10 m/s² of a
    # rigid chain on mean curves.
    assert -5.5 < lo < -1.0, lo
    assert 2.0 < hi < 6.0, hi
    assert 1.0 < az.std() < 3.0
    excursion_cm = 100 * np.ptp(z[sel])
    assert 2.0 < excursion_cm < 6.0


def test_stance_foot_stays_near_the_ground(walking):
    subject, ses = walking
    sel = _straight(ses)
    lows = []
    for foot in ("foot_r", "foot_l"):
        q = ses.orientation[foot].as_quat()
        for point in (subject.heel, subject.toe):
            lows.append(ses.position[foot][:, 2] + quat_apply(q, point)[:, 2])
    lowest = np.min(np.array(lows), axis=0)[sel]
    lo, hi = np.percentile(lowest, [1, 99])
    assert -0.025 < lo < 0.0 and 0.0 < hi < 0.03, (lo, hi)


def test_leg_compression_is_taken_up_by_the_loaded_leg_only():
    m = 3
    rel = {"thigh_r": np.tile([0.0, -0.09, 0.0], (m, 1)), "foot_r": np.tile([0.0, -0.09, -0.85], (m, 1))}
    compress = np.column_stack([np.full(m, 0.01), [1.0, 0.5, 0.0]])   # 1 cm; right load 1, 0.5, 0
    ankle = _leg_compression("r", rel["foot_r"], rel, compress)
    hip = _leg_compression("r", rel["thigh_r"], rel, compress)
    knee = _leg_compression("r", np.tile([0.0, -0.09, -0.425], (m, 1)), rel, compress)
    np.testing.assert_allclose(ankle, [0.01, 0.005, 0.0])
    np.testing.assert_allclose(hip, 0.0)
    np.testing.assert_allclose(knee, [0.005, 0.0025, 0.0])


def _flat_foot_heading_ranges(ses, side, straight_only=True):
    """Range (deg) of the foot's heading from foot flat to heel-off (12-40 %) of each stride."""
    x = ses.orientation[f"foot_{side}"].apply([1.0, 0.0, 0.0])
    heading = np.unwrap(np.arctan2(x[:, 1], x[:, 0]))
    ic = ses.events[f"initial_contact_{side}"]
    straight = [p for p in ses.phases if p.name == "straight"]
    out = []
    for a, b in zip(ic[:-1], ic[1:]):
        if b - a > 2.0 or (straight_only and not any(p.start_s <= a and b <= p.end_s for p in straight)):
            continue
        idx = np.flatnonzero((ses.t >= a + 0.12 * (b - a)) & (ses.t <= a + 0.40 * (b - a)))
        out.append(np.degrees(np.ptp(heading[idx])))
    return np.array(out), heading


def _stride_mean_change(ses, heading, t0, t1):
    """Change (deg) of ``heading`` (rad, unwrapped) averaged over a stride from ``t0`` to ``t1``."""
    half = 0.5 * ses.subject.gait.stride_time_s
    mean = [np.mean(heading[(ses.t >= t - half) & (ses.t <= t + half)]) for t in (t0, t1)]
    return float(np.degrees(mean[1] - mean[0]))


@pytest.mark.parametrize("realism", [False, True])
def test_flat_stance_foot_keeps_its_heading_and_turns_still_re_aim_it(walking, realism):
    # A foot flat on the floor does not turn about the vertical (foot progression angle
    # constant in mid stance; Perry & Burnfield 2010): the chained transverse curves alone
    # turned it 12-14° there. Turns still happen, in swing and at push-off / heel strike.
    from imu_driver.simulation.realism import GaitRealism
    if realism:
        subject = draw_subject(4)
        ses = simulate_session(subject, rate_hz=100.0, segments=("pelvis", "foot_r", "foot_l"), walk_s=25.0, seed=4,
                               realism=GaitRealism.typical(), protocol="standing_walking")
    else:
        _, ses = walking
    for side in ("r", "l"):
        ranges, heading = _flat_foot_heading_ranges(ses, side)
        assert ranges.size >= 8, side
        assert np.median(ranges) < 1.0 and ranges.max() < 2.0, (side, ranges)
        # Across a walkway-end turn the foot is re-aimed as the body turns: its heading
        # averaged over a stride changes as the pelvis's does (the turn's angle plus the
        # path's curvature either side; each one's oscillation in the stride averaged out).
        turn = next(p for p in ses.phases if p.name == "turn")
        x = ses.orientation["pelvis"].apply([1.0, 0.0, 0.0])
        pelvis = np.unwrap(np.arctan2(x[:, 1], x[:, 0]))
        t_before, t_after = turn.start_s - 1.5, turn.end_s + 1.5
        foot_turn = _stride_mean_change(ses, heading, t_before, t_after)
        body_turn = _stride_mean_change(ses, pelvis, t_before, t_after)
        assert abs(body_turn) > 60.0
        assert abs(foot_turn - body_turn) < 4.0, (side, foot_turn, body_turn)
