"""Six-position sensor calibration against an analytic accelerometer model."""
import numpy as np
import pytest

from calibration.board_file import read_board_file, write_board_file
from calibration.sensor_model import (FACES, GRAVITY_M_S2, PositionStats, SensorCalibrationError, face_of,
                                      face_vector, fit_gyro_correction, fit_min_max, fit_six_position,
                                      positions_from_stream, calibrate_board, MAX_GYRO_FIT_RESIDUAL_DEG, SensorFit)
from marcha_common.rotations import Rotation

try:
    from .sensor_recordings import hold, min_jerk, readings
except ImportError:
    from sensor_recordings import hold, min_jerk, readings
from marcha_common.sensor_calibration import load_sensor_calibration

G = GRAVITY_M_S2


def _sequential_gyro_correction(fit: SensorFit, t, accel_nominal, gyro_nominal, windows,
                           max_residual_deg: float = MAX_GYRO_FIT_RESIDUAL_DEG) -> dict:
    """The previous calibration's gyro step, kept as the baseline the joint fit must beat:
    :func:`fit_gyro_correction` on one six-position capture (nominal-scale samples, the
    still ``windows``) with its acceptance check; sets ``fit.gyro_correction`` only when it
    holds. Returns the fit's summary (``used``, ``turns``, residuals, ``reason`` if unused),
    as written to the board file."""
    k, info = fit_gyro_correction(t, fit.apply(accel_nominal, gyro_nominal)[0], gyro_nominal, windows)
    if info["used"] and info["direction_residual_rms_deg"] > max_residual_deg:
        info.update(used=False, reason=f"turns not explained ({info['direction_residual_rms_deg']:.2f}° rms > "
                                       f"{max_residual_deg}°): handled with gaps or knocks")
    elif not info["used"]:
        info["reason"] = f"{info['turns']} usable turns between the faces"
    if info["used"]:
        fit.gyro_correction = k
    return info


def _board(rng, misalign=0.02):
    scale = 1 + rng.uniform(-0.03, 0.03, 3)
    cross = np.eye(3) + (rng.uniform(-misalign, misalign, (3, 3)) * ~np.eye(3, dtype=bool))
    A = np.diag(scale) @ cross
    offset = rng.uniform(-0.6, 0.6, 3)        # MPU-6050: up to ±60 mg
    bias = rng.uniform(-0.3, 0.3, 3)          # rad/s, up to ±20 °/s uncalibrated
    return A, offset, bias


def _faces(A, offset, bias, rng, n=300, accel_noise=0.0, gyro_noise=0.0, tilt_deg=0.0, faces=FACES):
    out = []
    for f in faces:
        up = face_vector(f)
        if tilt_deg:
            perp = np.cross(up, rng.normal(size=3))
            up = Rotation.from_rotvec(np.radians(tilt_deg) * perp / np.linalg.norm(perp)).apply(up)
        a = (A @ (G * up) + offset) + rng.normal(0, accel_noise, (n, 3)) if accel_noise else \
            np.tile(A @ (G * up) + offset, (n, 1))
        g = bias + (rng.normal(0, gyro_noise, (n, 3)) if gyro_noise else np.zeros((n, 3)))
        out.append(PositionStats.from_samples(f, a, g))
    return out


def _accel_error(fit, A, offset, rng, n=200):
    """Max calibrated error (m/s²) over random true specific forces of norm g."""
    v = rng.normal(size=(n, 3))
    true = G * v / np.linalg.norm(v, axis=1, keepdims=True)
    cal, _ = fit.apply(true @ A.T + offset, np.zeros(3))
    return float(np.max(np.linalg.norm(cal - true, axis=1)))


def test_face_of():
    assert face_of([0.1, -9.7, 0.3]) == ("y_down", pytest.approx(np.degrees(np.arctan2(np.hypot(.1, .3), 9.7))))
    assert [face_of(G * face_vector(f))[0] for f in FACES] == list(FACES)


def test_full_fit_recovers_misaligned_board_exactly():
    rng = np.random.default_rng(0)
    A, offset, bias = _board(rng)
    fit = fit_six_position(_faces(A, offset, bias, rng, accel_noise=0.02, gyro_noise=0.002))
    assert fit.method == "least-squares-full"
    np.testing.assert_allclose(np.linalg.inv(fit.accel_correction), A, atol=5e-4)
    np.testing.assert_allclose(fit.accel_offset_m_s2, offset, atol=3e-3)
    np.testing.assert_allclose(fit.gyro_bias_rad_s, bias, atol=3e-4)
    assert _accel_error(fit, A, offset, rng) < 0.01


def test_least_squares_beats_the_thesis_min_max_formula():
    rng = np.random.default_rng(1)
    A, offset, bias = _board(rng, misalign=0.02)
    pos = _faces(A, offset, bias, rng, accel_noise=0.02)
    err_ls = _accel_error(fit_six_position(pos), A, offset, rng)
    err_mm = _accel_error(fit_min_max(pos), A, offset, rng)
    assert err_ls < 0.01 < 0.1 < err_mm        # 2 % cross-axis: ~0.2 m/s² left by min-max


def test_diagonal_model_when_no_misalignment_is_supported():
    rng = np.random.default_rng(2)
    A = np.diag([1.01, 0.98, 1.02])
    pos = _faces(A, np.array([0.2, -0.1, 0.4]), np.zeros(3), rng, accel_noise=0.05)
    fit = fit_six_position(pos)
    assert fit.method == "least-squares-diagonal"
    np.testing.assert_allclose(fit.accel_scale, np.diag(A), atol=2e-3)
    assert fit_six_position(pos, misalignment="full").method == "least-squares-full"


def test_min_max_exact_on_a_diagonal_board():
    rng = np.random.default_rng(3)
    A, offset = np.diag([1.02, 0.97, 1.01]), np.array([0.3, -0.2, 0.5])
    fit = fit_min_max(_faces(A, offset, np.zeros(3), rng))
    np.testing.assert_allclose(fit.accel_offset_m_s2, offset, atol=1e-9)
    np.testing.assert_allclose(fit.accel_scale, np.diag(A), atol=1e-9)


def test_missing_duplicate_wrong_and_tilted_faces_refused():
    rng = np.random.default_rng(4)
    A, offset, bias = _board(rng)
    with pytest.raises(SensorCalibrationError, match="faces missing: y_down"):
        fit_six_position(_faces(A, offset, bias, rng, faces=FACES[:5]))
    pos = _faces(A, offset, bias, rng)
    wrong = [PositionStats("x_up", p.accel_mean, p.accel_std, p.gyro_mean, p.gyro_std, p.n) if p.face == "y_up"
             else p for p in pos]
    with pytest.raises(SensorCalibrationError):
        fit_six_position(wrong)
    with pytest.raises(SensorCalibrationError, match="held 15.0° off its axis"):
        fit_six_position(_faces(np.eye(3), np.zeros(3), bias, rng, tilt_deg=15.0))
    with pytest.raises(SensorCalibrationError, match="non-finite"):
        PositionStats.from_samples("x_up", np.full((5, 3), np.nan), np.zeros((5, 3)))


def test_stream_split_into_faces():
    rng = np.random.default_rng(5)
    A, offset, bias = _board(rng)
    rate = 100.0
    chunks_a, chunks_g = [], []
    for f in FACES:
        still = np.tile(A @ (G * face_vector(f)) + offset, (300, 1)) + rng.normal(0, 0.02, (300, 3))
        chunks_a += [still, still[:1] + rng.normal(0, 3.0, (150, 3))]        # then handled/turned over
        chunks_g += [bias + rng.normal(0, 0.002, (300, 3)), bias + rng.normal(0, 1.0, (150, 3))]
    pos = positions_from_stream(np.vstack(chunks_a), np.vstack(chunks_g), rate)
    assert sorted(p.face for p in pos) == sorted(FACES)
    fit = fit_six_position(pos)
    assert _accel_error(fit, A, offset, rng) < 0.02


def test_board_file_round_trip_through_the_bridge_loader(tmp_path):
    rng = np.random.default_rng(6)
    A, offset, bias = _board(rng)
    pos = _faces(A, offset, bias, rng, accel_noise=0.02, gyro_noise=0.002)
    fit = fit_six_position(pos)
    path = str(tmp_path / "board_3.yaml")
    write_board_file(path, fit, board_id=3, accel_range_g=8, gyro_range_dps=1000, firmware_version="1.2.0",
                     segment="thigh_r", positions=pos)
    cal = load_sensor_calibration(path)                   # what can_bridge does
    assert cal.board_id == 3 and cal.accel_range_g == 8 and cal.gyro_range_dps == 1000
    a_raw = A @ np.array([0.0, G, 0.0]) + offset
    a_cal, g_cal = cal.apply(a_raw, bias)
    np.testing.assert_allclose(a_cal, [0, G, 0], atol=0.01)
    np.testing.assert_allclose(g_cal, 0, atol=1e-3)
    _, extra = read_board_file(path)
    assert extra["firmware_version"] == "1.2.0" and set(extra["faces"]) == set(FACES)
    assert extra["residuals"]["accel_norm_rms_m_s2"] < 0.01


# ---------------------------------------------------------------- joint fit with the turns

def _hand_recording(A, offset, Gm, bias, rng, tilt_deg=0.7, rate=100.0, still_s=4.0, turn_s=3.0,
                    accel_noise=0.02, gyro_noise=0.001, knock_deg=0.0):
    """A continuous six-position recording held by hand: each face tilted ~``tilt_deg`` (random
    direction) and turned about a random heading, smooth constant-axis turns between the faces.
    True board rates are the analytic rates of those turns; ``knock_deg`` adds an unseen jump of
    the board's orientation (not in the gyro) in the middle of the third turn. Returns
    ``(t, accel, gyro)`` as the bridge reads them without calibration (``A``, ``offset``,
    ``Gm``, ``bias`` applied, white noise)."""
    poses = []
    for f in FACES:
        base, _ = Rotation.align_vectors([[0, 0, 1]], [face_vector(f)])
        tilt = Rotation.from_rotvec(np.radians(tilt_deg) * np.append(rng.normal(size=2) / np.sqrt(2), 0.0))
        poses.append(Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)) * tilt * base)
    dt = 1.0 / rate
    n_still, n_turn = int(still_s * rate), int(turn_s * rate)
    quats, rates = [], []
    for i, pose in enumerate(poses):
        hold(quats, rates, pose, n_still)
        if i + 1 < len(poses):
            rel = (pose.inv() * poses[i + 1]).as_rotvec()
            s, ds = min_jerk(n_turn, dt)
            turn = pose * Rotation.from_rotvec(np.outer(s, rel))
            if knock_deg and i == 2:
                jump = Rotation.from_rotvec(np.radians(knock_deg) * np.array([0.6, 0.8, 0.0]))
                turn = Rotation.concatenate([turn[: n_turn // 2], turn[n_turn // 2:] * jump])
                poses[i + 1] = poses[i + 1] * jump
            quats.append(turn.as_quat())
            rates.append(np.outer(ds, rel))                       # body rate of a constant-axis turn
    return readings(quats, rates, dt, A, offset, Gm, bias, rng, accel_noise, gyro_noise)


def _residual_errors(fit, A, Gm):
    """(largest symmetric accelerometer cross-axis error, largest gyro matrix error), both in %."""
    ea = fit.accel_correction @ A - np.eye(3)
    eg = fit.gyro_correction @ Gm - np.eye(3)
    off = ~np.eye(3, dtype=bool)
    return 100 * np.abs(0.5 * (ea + ea.T)[off]).max(), 100 * np.abs(eg).max()


def _sequential(t, accel, gyro, rate):
    """The previous calibration: faces, then the gyro correction from the turns on top."""
    positions = positions_from_stream(accel, gyro, rate)
    fit = fit_six_position(positions)
    info = _sequential_gyro_correction(fit, t, accel, gyro, [p.window for p in positions])
    return fit, info


def test_joint_fit_separates_cross_axis_terms_from_hand_held_tilts():
    # A board with 1.5 % non-orthogonal axes and 1.5 % gyro errors, faces held ~0.7° off by hand:
    # on the faces alone a tilt looks like a cross-axis term, the turns tell them apart.
    errs_old, errs_new = [], []
    for seed in range(6):
        rng = np.random.default_rng(100 + seed)
        A = np.diag(1 + rng.uniform(-0.02, 0.02, 3)) + 0.015 * np.array([[0, 1, -1], [1, 0, 1], [-1, 1, 0]])
        Gm = np.diag(1 + rng.uniform(-0.015, 0.015, 3)) + rng.uniform(-0.01, 0.01, (3, 3)) * ~np.eye(3, dtype=bool)
        offset, bias = rng.uniform(-0.4, 0.4, 3), rng.uniform(-0.05, 0.05, 3)
        t, accel, gyro = _hand_recording(A, offset, Gm, bias, rng)
        old, _ = _sequential(t, accel, gyro, 100.0)
        new, _, info = calibrate_board(t, accel, gyro, 100.0)
        assert info["used"] and new.method == "least-squares-joint"
        assert info["direction_residual_rms_deg"] < 0.2
        np.testing.assert_allclose(new.accel_offset_m_s2, offset, atol=3e-3)   # 0.3 mg
        np.testing.assert_allclose(np.diag(np.linalg.inv(new.accel_correction)), np.diag(A), atol=5e-4)
        errs_old.append(_residual_errors(old, A, Gm))
        errs_new.append(_residual_errors(new, A, Gm))
    errs_old, errs_new = np.array(errs_old), np.array(errs_new)
    # Symmetric cross-axis (non-orthogonality) and gyro matrix: the joint fit leaves clearly less
    # on average over the boards (not on every one: 1.5 % terms are beyond the datasheet prior
    # and the shrinkage keeps part of them), and the worst gyro error drops.
    assert errs_new[:, 0].mean() < 0.8 * errs_old[:, 0].mean()
    assert errs_new[:, 1].mean() < 0.8 * errs_old[:, 1].mean()
    assert errs_new[:, 1].max() < errs_old[:, 1].max()


def test_joint_fit_exact_on_perfect_jig_with_exact_gyro():
    # Faces exactly on their axes, no noise, exact gyro: the offset, scale and cross-axis terms
    # (those the faces observe) come back exactly, and the gyro correction stays the identity.
    rng = np.random.default_rng(7)
    A, offset, _ = _board(rng, misalign=0.01)
    t, accel, gyro = _hand_recording(A, offset, np.eye(3), np.zeros(3), rng, tilt_deg=0.0, accel_noise=0.0,
                                     gyro_noise=0.0)
    fit, _, info = calibrate_board(t, accel, gyro, 100.0)
    assert info["used"]
    np.testing.assert_allclose(fit.accel_offset_m_s2, offset, atol=1e-3)
    np.testing.assert_allclose(np.linalg.inv(fit.accel_correction), A, atol=1e-3)
    np.testing.assert_allclose(fit.gyro_correction, np.eye(3), atol=2e-3)
    assert info["accel_cross_axis_se_max_pct"] > 0.0 and info["gyro_correction_se_max_pct"] > 0.0


def test_joint_fit_refuses_knocked_or_gapped_turns_and_keeps_the_faces():
    rng = np.random.default_rng(8)
    A, offset, bias = _board(rng, misalign=0.01)
    # The board knocked 8° during a turn (not in the gyro): the turns no longer agree with the faces.
    t, accel, gyro = _hand_recording(A, offset, np.eye(3), bias * 0.1, rng, knock_deg=8.0)
    fit, positions, info = calibrate_board(t, accel, gyro, 100.0)
    assert not info["used"] and "turns not explained" in info["reason"]
    np.testing.assert_array_equal(fit.gyro_correction, np.eye(3))
    assert fit.method.startswith("least-squares-") and fit.method != "least-squares-joint"
    # Samples lost in the middle of two of the five turns: three usable turns (< 4), faces kept.
    t, accel, gyro = _hand_recording(A, offset, np.eye(3), bias * 0.1, rng)
    t = t.copy()
    for turn in (0, 1):
        t[(turn + 1) * 400 + turn * 300 + 150:] += 0.5
    fit, _, info = calibrate_board(t, accel, gyro, 100.0)
    assert info["used"] is False and info["turns"] == 3 and "3 usable turns" in info["reason"]
    np.testing.assert_array_equal(fit.gyro_correction, np.eye(3))
    np.testing.assert_allclose(fit.accel_offset_m_s2, offset, atol=0.05)


def test_calibrate_board_refuses_a_recording_with_a_face_missing():
    rng = np.random.default_rng(10)
    A, offset, bias = _board(rng)
    t, accel, gyro = _hand_recording(A, offset, np.eye(3), bias * 0.1, rng)
    cut = t < 33.0                         # stops before the last face (y_down)
    with pytest.raises(SensorCalibrationError, match="faces missing: y_down"):
        calibrate_board(t[cut], accel[cut], gyro[cut], 100.0)
