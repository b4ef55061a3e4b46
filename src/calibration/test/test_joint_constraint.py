"""The joint-centre constraint: relative heading of two filter worlds, and the leg's fusion."""
import numpy as np
import pytest
from scipy.interpolate import CubicSpline

from calibration.joint_constraint import fuse_leg_headings, joint_tie, standing_relative_heading
from marcha_common.rotations import Rotation

RATE_HZ = 100.0
G = 9.81


def _two_segments(r_p, r_d, seconds=12.0, ring=None, seed=0):
    """Two rigid bodies joined at a ball joint, swinging at 0.5-1.9 Hz while the joint travels.

    Returns t, (gyro, accel, R_true) of each sensor (sensor frame; rates and specific force
    from the exact motion, sampled at 100 Hz from a 2 kHz grid), and the true orientations.
    ``ring``: (amplitude m/s², frequency Hz) of a decaying oscillation added to the distal
    accelerometer after every "heel strike" (soft tissue)."""
    rng = np.random.default_rng(seed)
    fine = np.arange(0.0, seconds, 1.0 / 2000.0)

    def smooth_rotvec(amp):
        out = np.zeros((fine.size, 3))
        for k in range(3):
            for f in (0.55, 0.9, 1.9):
                out[:, k] += amp * rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * f * fine + rng.uniform(0, 2 * np.pi))
        return out

    swing = Rotation.from_rotvec(np.outer(0.6 * np.sin(2 * np.pi * 0.9 * fine), [0.0, 1.0, 0.0]))
    rot_p = swing * Rotation.from_rotvec(smooth_rotvec(0.15)) * Rotation.from_euler("x", 0.3)
    rot_d = rot_p * Rotation.from_rotvec(smooth_rotvec(0.3))
    centre = np.column_stack([1.1 * fine + 0.05 * np.sin(2 * np.pi * 1.8 * fine), 0.04 * np.sin(2 * np.pi * 0.9 * fine),
                              0.5 + 0.03 * np.sin(2 * np.pi * 1.8 * fine)])
    step = 20
    t = fine[::step]
    out = []
    for rot, r in ((rot_p, r_p), (rot_d, r_d)):
        pos = centre - rot.apply(r)                      # sensor position: joint centre minus R·r
        acc_w = CubicSpline(fine, pos, axis=0)(fine, 2) + np.array([0.0, 0.0, G])
        acc = rot.inv().apply(acc_w)[::step]
        w = (rot[:-1].inv() * rot[1:]).as_rotvec() * 2000.0
        gyro = np.vstack([w, w[-1:]])[::step]
        out.append([gyro, acc, rot[::step]])
    if ring is not None:
        amp, freq = ring
        for t0 in np.arange(0.3, seconds, 1.1):
            tau = t - t0
            on = tau >= 0
            out[1][1][on, 0] += amp * np.exp(-tau[on] / 0.05) * np.sin(2 * np.pi * freq * tau[on])
    return t, out


@pytest.mark.parametrize("ring", [None, (30.0, 15.0)])
def test_joint_tie_recovers_the_relative_heading_of_two_filter_worlds(ring):
    """Each sensor's filter world is the true world turned by its own heading (37° and -112°):
    the tie finds their difference to a tenth of a degree, and the joint centre in each sensor
    frame to millimetres; 15 Hz soft-tissue ringing of 3 g after each heel strike does not move it."""
    r_p, r_d = np.array([0.02, -0.04, -0.21]), np.array([-0.03, 0.05, 0.17])
    t, ((g_p, a_p, rot_p), (g_d, a_d, rot_d)) = _two_segments(r_p, r_d, ring=ring)
    yaw_p, yaw_d = np.radians(37.0), np.radians(-112.0)
    world_p = (Rotation.from_euler("z", yaw_p) * rot_p).as_matrix()
    world_d = (Rotation.from_euler("z", yaw_d) * rot_d).as_matrix()
    tie = joint_tie(t, (g_p, a_p, world_p), (g_d, a_d, world_d), np.ones(t.size, bool))
    assert abs(np.degrees(np.angle(np.exp(1j * (tie.delta_phi - (yaw_p - yaw_d)))))) < 0.1
    tol = 0.003 if ring is None else 0.01
    assert np.allclose(tie.r_proximal, r_p, atol=tol) and np.allclose(tie.r_distal, r_d, atol=tol)
    assert tie.spread_deg < 0.5


def test_joint_tie_needs_walking_and_ignores_missing_samples():
    r_p, r_d = np.array([0.0, 0.0, -0.2]), np.array([0.0, 0.0, 0.2])
    t, ((g_p, a_p, rot_p), (g_d, a_d, rot_d)) = _two_segments(r_p, r_d, seconds=6.0)
    world_p, world_d = rot_p.as_matrix(), (Rotation.from_euler("z", 0.5) * rot_d).as_matrix()
    short = np.zeros(t.size, bool)
    short[:150] = True
    assert joint_tie(t, (g_p, a_p, world_p), (g_d, a_d, world_d), short) is None
    a_d = a_d.copy()
    a_d[200:260] = np.nan                                   # a gap in one sensor
    tie = joint_tie(t, (g_p, a_p, world_p), (g_d, a_d, world_d), np.ones(t.size, bool))
    assert abs(np.degrees(np.angle(np.exp(1j * (tie.delta_phi + 0.5))))) < 0.5


def test_standing_relative_heading_from_the_filter_yaws_at_the_standing_instant():
    class Tie:
        delta_phi = np.radians(30.0)
    # α_p + h_p = α_d + h_d + Δφ
    rel = standing_relative_heading(Tie, np.radians(100.0), np.radians(-20.0))
    assert np.isclose(np.degrees(rel), 100.0 + 20.0 - 30.0)


def test_fuse_leg_headings_is_the_weighted_mean_through_exact_ties():
    """Own estimates off by +3°, -1° and -5° with σ 2°, 2°, 4°, exact ties: every segment ends
    off by the weighted mean error, (3/4 - 1/4 - 5/16)/(1/4 + 1/4 + 1/16) = 1/3°."""
    true = {"thigh_r": np.radians(170.0), "shank_r": np.radians(-175.0), "foot_r": np.radians(95.0)}
    own_err = {"thigh_r": 3.0, "shank_r": -1.0, "foot_r": -5.0}
    own = {s: true[s] + np.radians(e) for s, e in own_err.items()}
    unc = {"thigh_r": 2.0, "shank_r": 2.0, "foot_r": 4.0}
    rel = lambda a, b: float(np.angle(np.exp(1j * (true[b] - true[a]))))   # noqa: E731
    ties = {("thigh_r", "shank_r"): (rel("thigh_r", "shank_r"), 0.01),
            ("shank_r", "foot_r"): (rel("shank_r", "foot_r"), 0.01)}
    fused, fused_unc = fuse_leg_headings(["thigh_r", "shank_r", "foot_r"], own, unc, ties)
    expect = (3 / 4 - 1 / 4 - 5 / 16) / (1 / 4 + 1 / 4 + 1 / 16)
    for s in true:
        err = np.degrees(np.angle(np.exp(1j * (fused[s] - true[s]))))
        assert abs(err - expect) < 0.01, (s, err)
        assert fused_unc[s] < min(unc.values())
    # They disagree beyond their σ (χ² = 4 on 2 degrees of freedom): the fit's σ,
    # (1/4 + 1/4 + 1/16)^-1/2 = 4/3°, is scaled by √2; estimates that agree keep it.
    for s in true:
        assert abs(fused_unc[s] - 4.0 / 3.0 * np.sqrt(2.0)) < 0.01, (s, fused_unc[s])
    agree = {s: true[s] + np.radians(0.1 * e) for s, e in own_err.items()}
    _, agree_unc = fuse_leg_headings(["thigh_r", "shank_r", "foot_r"], agree, unc, ties)
    assert all(abs(u - 4.0 / 3.0) < 0.01 for u in agree_unc.values()), agree_unc
    # a tie that is missing leaves that segment to its own estimate
    only_knee = {("thigh_r", "shank_r"): ties[("thigh_r", "shank_r")]}
    fused, _ = fuse_leg_headings(["thigh_r", "shank_r"], own, unc, only_knee)
    assert abs(np.degrees(np.angle(np.exp(1j * (fused["thigh_r"] - true["thigh_r"])))) - 1.0) < 0.01
