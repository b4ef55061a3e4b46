"""Gait realism options of the simulated subject: physics, ground truth, sensor model, off = unchanged."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS, joint_rotation_to_angles
from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
from imu_driver.simulation.realism import COMPONENTS, G, GaitRealism, RealismDraws, swing_warp

LEG = ("thigh_r", "shank_r", "foot_r")


def _sim(realism, seed=3, rate_hz=100.0, walk_s=12.0, segments=RIGHT_LEG_SEGMENTS):
    return simulate_session(draw_subject(seed), rate_hz=rate_hz, segments=segments, walk_s=walk_s, seed=1,
                            realism=realism)


@pytest.fixture(scope="module")
def fine():
    """1 kHz, everything on: impacts resolved sample by sample."""
    return _sim(GaitRealism.typical(), rate_hz=1000.0, walk_s=6.0, segments=("pelvis",) + LEG)


def _assert_same(a, b, truth_only=False):
    for seg in a.segments:
        np.testing.assert_array_equal(a.orientation[seg].as_quat(), b.orientation[seg].as_quat())
        np.testing.assert_array_equal(a.position[seg], b.position[seg])
        if not truth_only:
            np.testing.assert_array_equal(a.accel[seg], b.accel[seg])
            np.testing.assert_array_equal(a.gyro[seg], b.gyro[seg])
            np.testing.assert_array_equal(a.sensor_position[seg], b.sensor_position[seg])
    for k in a.joint_angles_3d:
        np.testing.assert_array_equal(a.joint_angles_3d[k], b.joint_angles_3d[k])
    for k in a.events:
        np.testing.assert_array_equal(a.events[k], b.events[k])


def test_all_options_off_is_the_session_without_realism():
    base = _sim(None)
    _assert_same(_sim(GaitRealism()), base)
    assert not GaitRealism().enabled and "realism" not in base.info
    model = Mpu6050Model(seed=3)
    off = _sim(GaitRealism.parse("off"))
    for seg in base.segments:
        for x, y in zip(model.measure(base, seg), model.measure(off, seg)):
            np.testing.assert_array_equal(x, y)


def test_soft_tissue_moves_the_sensor_not_the_bone():
    base, soft = _sim(None), _sim(GaitRealism.parse("soft_tissue"))
    _assert_same(soft, base, truth_only=True)   # the optical system sees the same bones
    for seg in ("thigh_r", "shank_r"):
        rel = (soft.orientation[seg] * soft.mounting[seg]).inv() * soft.sensor_orientation[seg]
        ang = np.degrees(rel.magnitude())
        assert ang[soft.indices(soft.phase("static"))].max() < 1e-9
        assert ang[soft.indices(soft.phase("walk"))].max() > 0.5, seg
        assert not np.array_equal(soft.gyro[seg], base.gyro[seg])
    # Feet and pelvis keep the base model's wobble.
    np.testing.assert_array_equal(soft.accel["foot_r"], base.accel["foot_r"])
    info = soft.info["realism"]
    r = GaitRealism.typical()
    assert r.tissue_thigh_deg[0] <= info["tissue_thigh_r"]["angle_deg"] <= r.tissue_thigh_deg[1]
    assert r.tissue_shank_mm[0] <= info["tissue_shank_r"]["disp_mm"] <= r.tissue_shank_mm[1]


def test_tissue_ringing_has_the_drawn_amplitude_frequency_and_settling():
    r = GaitRealism(soft_tissue=True)
    draws = RealismDraws(r, subject_seed=5, session_seed=0)
    tissue = draws.tissue("thigh_l")
    ts = np.arange(0.0, 1.0, 1e-4)
    contacts = {"r": (np.array([]), np.array([])), "l": (np.array([0.2]), np.array([1.0]))}
    flat = {"r": np.zeros_like(ts), "l": np.zeros_like(ts)}
    rot, disp = draws.sensor_motion("thigh_l", "l", ts, contacts, {"r": [], "l": []}, flat)
    ang = rot @ tissue["axis"]
    assert np.abs(rot).max() > 0 and np.all(ang[ts < 0.2] == 0.0)
    peak = np.abs(ang).max()
    assert 0.8 * tissue["angle_rad"] <= peak <= 1.2 * tissue["angle_rad"] + 1e-12   # ±20 % per impact
    # Zero crossings at the damped natural frequency.
    after = ts > 0.2
    crossings = np.flatnonzero(np.diff(np.sign(ang[after])) != 0)
    period = 2 * np.mean(np.diff(crossings[:6])) * 1e-4
    f_d = tissue["freq_hz"] * np.sqrt(1 - tissue["damping"] ** 2)
    assert abs(1.0 / period - f_d) < 0.05 * f_d
    settle = 3.0 / (2 * np.pi * tissue["freq_hz"] * tissue["damping"])   # envelope at 5 %
    assert r.tissue_settle_s[0] - 1e-9 <= settle <= r.tissue_settle_s[1] + 1e-9
    assert np.abs(ang[ts > 0.2 + settle]).max() < 0.1 * peak
    np.testing.assert_allclose(np.linalg.norm(disp, axis=1).max() / peak * tissue["angle_rad"],
                               tissue["disp_m"], rtol=0.25)
    # Skin slide: knee flexion alone slides the thigh sensor distally and turns it about the axis.
    knee = {"r": np.zeros_like(ts), "l": np.linspace(0.0, 1.0, ts.size)}
    none = {"r": (np.array([]), np.array([])), "l": (np.array([]), np.array([]))}
    rot, disp = draws.sensor_motion("thigh_l", "l", ts, none, {"r": [], "l": []}, knee)
    np.testing.assert_allclose(disp[:, 2], -tissue["slide_m_per_rad"] * knee["l"])
    np.testing.assert_allclose(rot[:, 2], tissue["slide_rad_per_rad"] * knee["l"])
    assert 8e-3 <= tissue["slide_m_per_rad"] <= 16e-3


def test_impact_pulses_have_the_literature_peaks_and_durations():
    r = GaitRealism(impacts=True)
    draws = RealismDraws(r, subject_seed=2, session_seed=4)
    dt = 1e-4
    ts = np.arange(0.0, 12.0, dt)
    t_ic = np.arange(0.5, 11.5, 1.0)
    contacts = {"r": (t_ic, np.ones_like(t_ic)), "l": (np.array([]), np.array([]))}
    toe = {"r": [], "l": []}
    flat = {"r": np.zeros_like(ts), "l": np.zeros_like(ts)}
    for seg, (lo, hi) in (("foot_r", r.impact_foot_g), ("shank_r", r.impact_shank_g),
                          ("thigh_r", r.impact_thigh_g), ("pelvis", r.impact_pelvis_g)):
        _, disp = draws.sensor_motion(seg, None if seg == "pelvis" else "r", ts, contacts, toe, flat)
        acc = np.linalg.norm(np.gradient(np.gradient(disp, dt, axis=0), dt, axis=0), axis=1) / G
        peaks, widths = [], []
        for t_e in t_ic:
            win = (ts > t_e - 0.1) & (ts < t_e + 0.2)
            a = acc[win]
            peaks.append(a.max())
            widths.append(np.count_nonzero(a > 0.5 * a.max()) * dt)
        assert lo * 0.98 <= min(peaks) and max(peaks) <= hi * 1.02, (seg, peaks)
        assert np.ptp(peaks) > 0.1 * (hi - lo), seg          # severity varies impact to impact
        if seg == "foot_r":   # main lobe at half height: 1.24 σ, σ a sixth of the transient
            assert 0.15 * r.impact_duration_s[0] <= min(widths) and max(widths) <= 0.25 * r.impact_duration_s[1]
            # Harder strikes are sharper: the velocity swing stays a landing heel's.
            vel = np.linalg.norm(np.gradient(disp, dt, axis=0), axis=1)
            assert 2 * vel.max() < 0.5
            assert np.corrcoef(peaks, widths)[0, 1] < -0.8
        # No net displacement: the sensor returns onto its segment, by millimetres at most.
        assert np.abs(disp[-1]).max() < 1e-9
        assert np.abs(disp).max() < 3e-3, seg


def test_impacts_saturate_the_accelerometer_at_its_configured_full_scale():
    base, hit = _sim(None, walk_s=20.0), _sim(GaitRealism.parse("impacts"), walk_s=20.0)
    walk = hit.indices(hit.phase("walk"))
    for rng_g in (4, 8):
        model = Mpu6050Model(accel_range_g=rng_g, seed=3)
        acc_hit, _ = model.measure(hit, "foot_r")
        acc_base, _ = model.measure(base, "foot_r")
        clipped = np.flatnonzero(np.any((acc_hit == 32767) | (acc_hit == -32768), axis=1))
        assert clipped.size > 0, rng_g
        assert np.all(np.isin(clipped, walk))
        # Each clipped sample is within a few samples of an initial contact or a toe off.
        events = np.concatenate([hit.events["initial_contact_r"], hit.events["toe_off_r"]])
        near = np.min(np.abs(hit.t[clipped][:, None] - events[None, :]), axis=1)
        assert near.max() < 0.08
        if rng_g == 8:   # without impacts the foot stays within ±8 g
            assert not np.any((acc_base == 32767) | (acc_base == -32768))
    # The true signal itself is not clipped: the foot's specific force exceeds 8 g somewhere.
    assert np.linalg.norm(hit.accel["foot_r"], axis=1).max() > 8 * G


def test_impact_peaks_in_the_session_at_1khz(fine):
    for t_e in fine.events["initial_contact_r"][1:4]:
        win = (fine.t > t_e - 0.02) & (fine.t < t_e + 0.08)
        foot = np.linalg.norm(fine.accel["foot_r"][win], axis=1).max() / G
        shank = np.linalg.norm(fine.accel["shank_r"][win], axis=1).max() / G
        assert 4.0 < foot < 19.0 and 1.5 < shank < 8.0 and shank < foot, (foot, shank)


def test_accelerometer_and_gyro_follow_the_sensor_pose_with_realism(fine):
    # Independent of the simulator's ±0.25 ms stencil: finite differences of the 1 kHz
    # sensor positions. Impacts last a few ms, too short for a second difference at 1 ms,
    # so around them the accelerometer's integral is checked against the velocity change.
    dt = 1.0 / fine.rate_hz
    idx = fine.indices(fine.phase("walk"))[2:-2]
    events = np.concatenate([fine.events[k] for k in ("initial_contact_r", "initial_contact_l")]
                            + [fine.events[k] - 0.04 for k in ("toe_off_r", "toe_off_l")])
    near = np.min(np.abs(fine.t[idx][:, None] - events[None, :]), axis=1) < 0.06
    for seg in fine.segments:
        p = fine.sensor_position[seg]
        a_world = fine.sensor_orientation[seg].apply(fine.accel[seg]) - [0, 0, fine.gravity_mps2]
        a_fd = (p[idx + 1] - 2 * p[idx] + p[idx - 1]) / dt ** 2
        err = np.linalg.norm(a_fd - a_world[idx], axis=1)
        assert np.percentile(err[~near], 99) < 0.05, seg
        checked = 0
        for t_e in fine.events["initial_contact_r"]:
            i0, i1 = np.searchsorted(fine.t, [t_e - 0.03, t_e + 0.07])
            if i0 < idx[0] or i1 > idx[-1]:
                continue
            dv_acc = np.trapezoid(a_world[i0:i1 + 1], dx=dt, axis=0)
            v = lambda i, p=p: (p[i + 1] - p[i - 1]) / (2 * dt)   # noqa: E731
            dv_pos = v(i1) - v(i0)
            scale = dt * np.abs(a_world[i0:i1 + 1]).sum(axis=0).max()
            assert np.linalg.norm(dv_acc - dv_pos) < 0.01 + 0.01 * scale, (seg, t_e, dv_acc, dv_pos)
            checked += 1
        assert checked >= 2
        q, w = fine.sensor_orientation[seg], fine.gyro[seg]
        step_true = (q[idx[:-1]].inv() * q[idx[1:]]).as_rotvec()
        step_gyro = 0.5 * (w[idx[:-1]] + w[idx[1:]]) * dt
        size = np.linalg.norm(step_true, axis=1)
        assert np.percentile(np.linalg.norm(step_true - step_gyro, axis=1) / (size + 1e-6), 99) < 0.01, seg


def test_knee_coupling_shows_in_the_ground_truth_knee():
    base, coupled = _sim(None), _sim(GaitRealism.parse("knee_coupling"))
    info = coupled.info["realism"]
    walk = coupled.indices(coupled.phase("walk"))
    k_on, k_off = coupled.joint_angles_3d[("knee", "r")][walk], base.joint_angles_3d[("knee", "r")][walk]
    np.testing.assert_array_equal(k_on[:, 0], k_off[:, 0])   # flexion itself unchanged
    # In stance the planted foot's heading hold re-solves the leg's transverse rotation (the
    # coupled tibial rotation included); in mid swing the leg hangs free: compare there.
    t = coupled.t[walk]
    swing = np.zeros(t.size, bool)
    for to in coupled.events["toe_off_r"]:
        later = coupled.events["initial_contact_r"][coupled.events["initial_contact_r"] > to]
        if later.size:
            swing |= (t > to + 0.05) & (t < later[0] - 0.1)
    k_on, k_off = k_on[swing], k_off[swing]
    flexion = k_on[:, 0]
    moving = flexion > np.radians(10)
    for col, name, (lo, hi) in ((1, "knee_adduction_per_flexion", (0.02, 0.06)),
                                (2, "knee_rotation_per_flexion", (0.08, 0.16))):
        slope = np.polyfit(flexion[moving], (k_on - k_off)[moving, col], 1)[0]
        assert lo <= info[name]["r"] <= hi
        assert abs(slope - info[name]["r"]) < 0.1 * info[name]["r"], name
    # Tibial rotation over the flexion range of swing: several degrees more internal rotation at peak flexion.
    extra = np.degrees(np.ptp((k_on - k_off)[:, 2]))
    assert 3.0 < extra < 12.0, extra
    # The segment orientations carry it: the contract recovers the 3D knee from them.
    rel = coupled.orientation["thigh_r"].inv() * coupled.orientation["shank_r"]
    np.testing.assert_allclose(joint_rotation_to_angles("knee", "r", rel), coupled.joint_angles_3d[("knee", "r")],
                               atol=1e-9)


def _heading(ses):
    x = ses.orientation["pelvis"].apply([1.0, 0.0, 0.0])
    return np.unwrap(np.arctan2(x[:, 1], x[:, 0]))


def test_walking_curves_meanders_and_turns_by_the_chosen_angles():
    straight = _sim(None, walk_s=40.0, segments=("pelvis",))
    curved = _sim(GaitRealism(curved_walking=True), walk_s=40.0, segments=("pelvis",))
    quarter = _sim(GaitRealism(turn_angles_deg=(90.0,)), walk_s=40.0, segments=("pelvis",))
    for ses, turn_deg in ((straight, 180.0), (curved, 180.0), (quarter, 90.0)):
        h = _heading(ses)
        for ph in (p for p in ses.phases if p.name == "turn" and p.end_s < ses.t[-1] - 1.0):
            i0, i1 = np.searchsorted(ses.t, [ph.start_s - 0.3, ph.end_s + 0.3])
            assert abs(abs(np.degrees(h[i1] - h[i0])) - turn_deg) < 25.0, (turn_deg, ph)
    # Along the straights: the plain subject keeps its heading (within the pelvis's rotation in
    # gait), the curved one drifts by curvature x distance plus the meander.
    def drift(ses):
        out = []
        for ph in (p for p in ses.phases if p.name == "straight" and p.end_s - p.start_s > 4.0):
            i = ses.indices(ph)
            h = _heading(ses)[i]
            stride = int(ses.subject.gait.stride_time_s * ses.rate_hz)
            smooth = np.convolve(h, np.ones(stride) / stride, mode="valid")   # one stride: no pelvic rotation
            out.append(np.degrees(np.ptp(smooth)))
        return max(out)
    assert drift(straight) < 3.0    # sway and the ends of the turns
    assert drift(curved) > 5.0      # 0.5-2°/m over a 8-12 m walkway, plus the meander


def test_swing_warp_speeds_mid_swing_only():
    u = np.linspace(-1.0, 3.0, 40001)
    w = swing_warp(u, 1.4)
    frac = np.mod(u, 1.0)
    np.testing.assert_array_equal(w[frac < 0.62], u[frac < 0.62])
    rate = np.gradient(w, u)
    assert abs(rate[np.argmin(np.abs(u - 0.81))] - 1.4) < 1e-3
    assert rate.min() > 0.7 and np.max(np.abs(np.diff(rate))) < 1e-3   # monotonic, C1
    np.testing.assert_allclose(swing_warp(np.array([0.62, 1.0, 2.62]), 1.4), [0.62, 1.0, 2.62], atol=1e-12)
    base, fast = _sim(None, walk_s=20.0), _sim(GaitRealism(swing_speed_scale=1.4), walk_s=20.0)
    walk = base.indices(base.phase("walk"))
    for seg in ("shank_r", "foot_r"):
        p_base = np.percentile(np.linalg.norm(base.gyro[seg][walk], axis=1), 99)
        p_fast = np.percentile(np.linalg.norm(fast.gyro[seg][walk], axis=1), 99)
        assert p_fast > p_base, seg
    np.testing.assert_array_equal(fast.events["initial_contact_r"], base.events["initial_contact_r"])


def test_parse_and_validation():
    assert GaitRealism.parse("off") == GaitRealism() == GaitRealism.parse("")
    assert GaitRealism.parse("typical") == GaitRealism.typical()
    assert set(GaitRealism.typical().components()) == set(COMPONENTS)
    only = GaitRealism.parse("impacts, knee_coupling")
    assert only.components() == ("impacts", "knee_coupling") and only.describe() == "impacts,knee_coupling"
    assert GaitRealism(turn_angles_deg=(90.0,)).describe() == "turns 90 deg"
    with pytest.raises(ValueError, match="'wobble' is not"):
        GaitRealism.parse("impacts,wobble")
    with pytest.raises(ValueError, match="impact_foot_g"):
        GaitRealism(impact_foot_g=(17.0, 5.0))
    with pytest.raises(ValueError, match="swing_speed_scale"):
        GaitRealism(swing_speed_scale=3.0)
    with pytest.raises(ValueError, match="turn_angles_deg"):
        GaitRealism(turn_angles_deg=())
    with pytest.raises(ValueError, match="realism must be"):
        simulate_session(draw_subject(0), walk_s=1.0, realism="typical")


def test_typical_realism_is_reproducible_and_all_segments_finite():
    a = _sim(GaitRealism.typical(), seed=6, walk_s=8.0, segments=SEGMENTS)
    b = _sim(GaitRealism.typical(), seed=6, walk_s=8.0, segments=SEGMENTS)
    _assert_same(a, b)
    for seg in a.segments:
        assert np.all(np.isfinite(a.accel[seg])) and np.all(np.isfinite(a.gyro[seg]))
    assert Rotation.from_quat(a.orientation["pelvis"].as_quat()).magnitude().size == a.t.size
