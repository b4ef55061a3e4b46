"""The foot's standing heading from its strides against the pelvis's yaw: analytic walks."""
import numpy as np
import pytest

from calibration.joint_constraint import fuse_leg_headings
from calibration.stride_link import foot_heading_from_strides
from marcha_common.rotations import Rotation

RATE_HZ = 100.0
G = 9.81
STRIDE_S = 1.1
STANCE_SHARE = 0.4


def _rz(deg):
    return Rotation.from_euler("z", deg, degrees=True)


def _quintic(u):
    """Smoothstep with zero velocity and acceleration at both ends, and its two derivatives (per unit u)."""
    return (10 * u ** 3 - 15 * u ** 4 + 6 * u ** 5, 30 * u ** 2 - 60 * u ** 3 + 30 * u ** 4,
            60 * u - 180 * u ** 2 + 120 * u ** 3)


def _walk(travel_deg=30.0, facing_deg=10.0, toe_out_deg=7.0, pelvis_offset_deg=0.0, strides=6,
          first_length_share=1.0, stand_s=3.0, length_m=1.4):
    """Stand facing ``facing_deg``, then walk straight along ``travel_deg`` (physical world).

    The foot steps one stride per ``STRIDE_S`` (still for the stance share, a quintic step
    in swing with a lift and a pitch swing), turned by ``toe_out_deg`` in gait; the pelvis
    faces the travel plus ``pelvis_offset_deg`` and a ±4° rotation per stride. Each sensor's
    filter world is the physical one turned by its own arbitrary yaw. Returns t, the foot's
    specific force, both filter worlds, both ``q_G_sensor``, the true foot heading in its
    ``G`` (deg), the standing index and the mid-stance windows."""
    t = np.arange(0.0, stand_s + strides * STRIDE_S + 0.3, 1.0 / RATE_HZ)
    walking = t >= stand_s
    tau = np.where(walking, t - stand_s, 0.0)
    k = np.floor(tau / STRIDE_S)
    u_stride = tau / STRIDE_S - k
    u = np.clip((u_stride - STANCE_SHARE / 2) / (1 - STANCE_SHARE), 0.0, 1.0)   # swing progress
    swing_s = (1 - STANCE_SHARE) * STRIDE_S
    lengths = np.full(strides, length_m)
    lengths[0] *= first_length_share
    done = np.concatenate([[0.0], np.cumsum(lengths)])
    kk = k.astype(int).clip(0, strides - 1)
    s, ds, dds = _quintic(u)
    forward = np.where(walking, done[kk] + lengths[kk] * s, 0.0)
    forward_acc = np.where(walking, lengths[kk] * dds / swing_s ** 2, 0.0)
    lift_acc = np.where(walking & (u > 0) & (u < 1), 0.08 * 2 * (np.pi / swing_s) ** 2 * np.cos(2 * np.pi * u), 0.0)
    d = np.array([np.cos(np.radians(travel_deg)), np.sin(np.radians(travel_deg)), 0.0])
    acc_phys = np.outer(forward_acc, d) + np.outer(lift_acc, [0.0, 0.0, 1.0]) + G * np.array([0.0, 0.0, 1.0])
    del forward
    pitch = np.where(walking, 30.0 * np.sin(np.pi * u), 0.0)
    foot_yaw = np.where(walking, travel_deg + toe_out_deg, facing_deg)
    mount_f = Rotation.from_euler("xyz", [100.0, -20.0, 35.0], degrees=True)
    mount_p = Rotation.from_euler("xyz", [-80.0, 15.0, 160.0], degrees=True)
    seg_f = Rotation.from_euler("zy", np.column_stack([foot_yaw, pitch]), degrees=True)
    sens_f = seg_f * mount_f
    accel = sens_f.inv().apply(acc_phys)
    pelvis_yaw = np.where(walking, travel_deg + pelvis_offset_deg + 4.0 * np.sin(2 * np.pi * tau / STRIDE_S),
                          facing_deg)
    sens_p = Rotation.from_euler("z", pelvis_yaw[:, None], degrees=True) * mount_p
    world_f = (_rz(-47.0) * sens_f).as_matrix()     # each filter's own world yaw
    world_p = (_rz(121.0) * sens_p).as_matrix()
    gamma_f, gamma_p = 64.0, -12.0                 # the yaw of each gravity frame G
    g_f, g_p = _rz(gamma_f) * mount_f, _rz(gamma_p) * mount_p
    ref = int(stand_s * RATE_HZ / 2)
    mid = [int(round((stand_s + j * STRIDE_S) * RATE_HZ)) for j in range(strides + 1)]
    stances = [(m - 3, m + 4) for m in mid if m + 4 < t.size]
    return t, accel, world_f, world_p, g_f, g_p, gamma_f, ref, stances


def _err_deg(link, true_deg):
    return float(np.degrees(np.angle(np.exp(1j * (link.heading - np.radians(true_deg))))))


def test_the_stride_link_recovers_the_standing_heading_whatever_the_toe_out():
    """The foot turns 7° (or 15°) out in gait against standing and walks off 20° from where it
    stood: its standing heading is recovered exactly, because only the pelvis's yaw enters."""
    for toe_out in (7.0, 15.0):
        t, accel, wf, wp, gf, gp, true, ref, stances = _walk(toe_out_deg=toe_out)
        usable, turn = t >= 3.0, np.zeros(t.size, bool)
        link = foot_heading_from_strides(t, accel, wf, wp, gf, gp, ref, stances, usable, turn)
        assert link is not None and link.strides_used == 6 and link.strides_before_turn == 6
        assert abs(_err_deg(link, true)) < 0.05, _err_deg(link, true)
        assert link.spread_deg < 0.05
        # the stated σ is the model floor (exact strides): what a pelvis's mean rotation can do
        assert 1.9 < link.uncertainty_deg < 2.2


def test_the_stride_link_carries_the_pelvis_mean_rotation_in_gait():
    """A pelvis that walks turned 2° from its travel moves the estimate by -2° (the model's
    error, inside its floor)."""
    t, accel, wf, wp, gf, gp, true, ref, stances = _walk(pelvis_offset_deg=2.0)
    link = foot_heading_from_strides(t, accel, wf, wp, gf, gp, ref, stances, t >= 3.0, np.zeros(t.size, bool))
    assert abs(_err_deg(link, true) + 2.0) < 0.05


def test_gait_initiation_and_turns_weigh_less_or_not_at_all():
    """The first, half-length step (gait initiation's sideways shift) is left out; strides after
    a turn weigh less and widen the σ; with a single stride there is no link."""
    t, accel, wf, wp, gf, gp, true, ref, stances = _walk(first_length_share=0.4)
    usable, turn = t >= 3.0, np.zeros(t.size, bool)
    link = foot_heading_from_strides(t, accel, wf, wp, gf, gp, ref, stances, usable, turn)
    assert link.strides_used == 5
    assert abs(_err_deg(link, true)) < 0.05
    turn_at = int(round((3.0 + 2.5 * STRIDE_S) * RATE_HZ))
    turn[turn_at:turn_at + 5] = True
    usable[turn_at:turn_at + 5] = False
    after = foot_heading_from_strides(t, accel, wf, wp, gf, gp, ref, stances, usable, turn)
    assert after.strides_before_turn == 1 and after.strides_used == 4
    assert after.uncertainty_deg > link.uncertainty_deg
    assert foot_heading_from_strides(t, accel, wf, wp, gf, gp, ref, stances[:2], t >= 3.0,
                                     np.zeros(t.size, bool)) is None


def test_a_link_outweighs_own_estimates_that_share_one_bias():
    """All three own estimates +6° off (σ 2.5° each), exact ties, a link on the foot 0° off (σ 2°).
    Independent own errors would leave 6·(3/6.25)/(3/6.25 + 1/4) = 3.95°; with a 3° common
    error the own estimates count as one of variance 6.25/3 + 9, leaving
    6·(1/11.083)/(1/11.083 + 1/4) = 1.59°."""
    true = {"thigh_r": np.radians(170.0), "shank_r": np.radians(-175.0), "foot_r": np.radians(95.0)}
    own = {s: h + np.radians(6.0) for s, h in true.items()}
    unc = {s: 2.5 for s in true}
    rel = lambda a, b: float(np.angle(np.exp(1j * (true[b] - true[a]))))   # noqa: E731
    ties = {("thigh_r", "shank_r"): (rel("thigh_r", "shank_r"), 0.01),
            ("shank_r", "foot_r"): (rel("shank_r", "foot_r"), 0.01)}
    links = {"foot_r": (true["foot_r"], 2.0)}
    chain = ["thigh_r", "shank_r", "foot_r"]
    for common, expect in ((0.0, 6 * (3 / 6.25) / (3 / 6.25 + 0.25)),
                           (3.0, 6 * (1 / (6.25 / 3 + 9)) / (1 / (6.25 / 3 + 9) + 0.25))):
        fused, _ = fuse_leg_headings(chain, own, unc, ties, links, common_sd_deg=common)
        for s in chain:
            err = float(np.degrees(np.angle(np.exp(1j * (fused[s] - true[s])))))
            assert err == pytest.approx(expect, abs=0.01), (common, s, err)


@pytest.mark.parametrize("seed", [0, 3])
def test_a_foot_worn_with_the_pelvis_alone_is_linked_to_it(seed):
    """Simulated subjects with gait realism wearing only the pelvis and one foot: the foot's
    heading is its own strides' direction joined with the link, within 2° of the truth; without
    the pelvis it keeps its own estimate (no link)."""
    from calibration.recording_calibration import calibrate_recording
    from imu_driver.simulation import draw_subject, simulate_session
    from imu_driver.simulation.realism import GaitRealism
    from marcha_common.rotations import inclination_heading_error_deg
    segs = ("pelvis", "foot_r")
    s = simulate_session(draw_subject(seed), rate_hz=RATE_HZ, segments=segs, walk_s=20.0, seed=seed,
                         protocol="standing_walking", realism=GaitRealism.typical())
    cal = calibrate_recording(s.t, s.gyro, s.accel, segs)
    q = cal.quality["foot_r"]
    assert q["heading_from"] == "direction of its strides + the foot's strides against the pelvis"
    assert q["walking_stride_link_strides_used"] >= 6
    err = float(inclination_heading_error_deg(cal.segment_from_sensor["foot_r"], s.mounting["foot_r"])[1])
    assert err < 2.0, err
    assert err < 2.5 * cal.uncertainty_deg["foot_r"]
    alone = calibrate_recording(s.t, {k: s.gyro[k] for k in ("foot_r",)}, {k: s.accel[k] for k in ("foot_r",)},
                                ("foot_r",))
    assert alone.quality["foot_r"]["heading_from"] == "direction of its strides"
    assert "walking_stride_link_heading_deg" not in alone.quality["foot_r"]
