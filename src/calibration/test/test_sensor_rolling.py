"""The rolling routine determines the gyro's scale on every axis; a routine that leaves an axis
unturned still calibrates and says which axis it could not determine (analytic recordings)."""
import numpy as np
import pytest

from calibration.sensor_model import (DATASHEET_SCALE_SD, GYRO_SCALE_SD_WARN_PCT, calibrate_board, fit_jointly,
                                      fit_six_position, gyro_determination_warning, one_per_face, quarter_turn_axis,
                                      rolled_face, rolling_faces, still_positions)
from imu_driver.simulation import Mpu6050Model

try:
    from .sensor_recordings import NO_Y_TURN, ROLLS, board as _board, recording as _recording
except ImportError:
    from sensor_recordings import NO_Y_TURN, ROLLS, board as _board, recording as _recording


def _gyro_errors(fit, A, Gm):
    """(per-axis scale error, largest symmetric cross-axis error, accel-gyro relative rotation) of the
    calibrated gyro, % and deg. An antisymmetric part common to both sensors is a rotation of the
    board frame (unobservable, absorbed by the anatomical calibration), so it is left out."""
    eg = fit.gyro_correction @ Gm - np.eye(3)
    ea = fit.accel_correction @ A - np.eye(3)
    off = ~np.eye(3, dtype=bool)
    rel = 0.5 * ((eg - ea) - (eg - ea).T)
    return (100 * np.abs(np.diag(eg)), 100 * np.abs(0.5 * (eg + eg.T)[off]).max(),
            np.degrees(np.linalg.norm([rel[2, 1], rel[0, 2], rel[1, 0]])))


def test_rolling_routine_faces_agree_between_simulator_node_and_readme():
    assert rolling_faces() == ["z_up", "y_up", "z_down", "y_down", "z_up", "x_down", "z_down", "x_up", "z_up",
                               "x_down", "y_up", "x_up", "y_down", "x_down"]
    rec = Mpu6050Model(seed=1).simulate_rolling(seed=1, segment="foot_r")
    assert [f"{lab[1]}_{'up' if lab[0] == '+' else 'down'}" for lab, _, _ in rec.faces] == rolling_faces()
    assert rec.routine == "rolling"
    assert [quarter_turn_axis(a, b) for a, b in zip(rolling_faces()[:-1], rolling_faces()[1:])] == \
        list("xxxxyyyyyzzzz")
    assert quarter_turn_axis("z_up", "z_down") is None and rolled_face("x_down", "z") == "y_up"


def test_rolling_routine_recovers_the_gyro_matrix_on_every_axis():
    # Tolerance: every axis's scale to 0.1 % (its 360° roll: the gravity direction is known to
    # ~0.01° per face, 0.1 % of 90° is 0.09°; measured ≤ 0.02 %), the symmetric cross-axis terms
    # to 0.2 % (measured ≤ 0.11 %), the accelerometer and gyro frames to 0.05° of each other.
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        A, offset, Gm, bias = _board(rng)
        t, accel, gyro = _recording(ROLLS, A, offset, Gm, bias, rng)
        fit, positions, info = calibrate_board(t, accel, gyro, 100.0)
        assert info["used"] and info["positions"] == 14 and info["turns"] == 13
        assert len(positions) == 6                               # one per face for the six-position fit
        assert info["poorly_determined_axes"] == [] and gyro_determination_warning(info) == ""
        assert max(info["gyro_scale_sd_pct"]) < GYRO_SCALE_SD_WARN_PCT
        scale, cross, rel = _gyro_errors(fit, A, Gm)
        assert scale.max() < 0.1, scale
        assert cross < 0.2 and rel < 0.05, (cross, rel)
        np.testing.assert_allclose(fit.accel_offset_m_s2, offset, atol=3e-3)


def test_a_routine_that_never_turns_about_y_still_calibrates_and_names_the_axis():
    rng = np.random.default_rng(50)
    A, offset, Gm, bias = _board(rng)
    t, accel, gyro = _recording(NO_Y_TURN, A, offset, Gm, bias, rng, still_s=4.0, turn_s=2.5)
    fit, positions, info = calibrate_board(t, accel, gyro, 100.0)
    assert info["used"] and info["turns"] == 5 and len(positions) == 6
    sd = dict(zip("xyz", info["gyro_scale_sd_pct"]))
    # Nothing in the data touches the y scale: its posterior SD is the datasheet prior's.
    assert sd["y"] == pytest.approx(100 * DATASHEET_SCALE_SD, rel=0.05)
    assert sd["y"] > 4 * max(sd["x"], sd["z"])
    assert "y" in info["poorly_determined_axes"] and "z" not in info["poorly_determined_axes"]
    warning = gyro_determination_warning(info)
    assert "axis y " in warning and "rolling routine" in warning
    scale, _, _ = _gyro_errors(fit, A, Gm)
    assert scale[0] < 0.3 and scale[2] < 0.3                     # the turned axes are still corrected


def test_a_recording_whose_turns_cannot_be_used_flags_every_axis():
    rng = np.random.default_rng(51)
    A, offset, Gm, bias = _board(rng)
    t, accel, gyro = _recording(ROLLS, A, offset, Gm, bias, rng)
    t = t.copy()
    for k in range(10):                                          # a gap in ten of the 13 rolls
        t[int((k + 1) * 300 + k * 150 + 75):] += 0.5
    fit, _, info = calibrate_board(t, accel, gyro, 100.0)
    assert not info["used"] and info["turns"] == 3
    np.testing.assert_array_equal(fit.gyro_correction, np.eye(3))
    assert info["poorly_determined_axes"] == ["x", "y", "z"]
    assert "axis x/y/z" in gyro_determination_warning(info) and "3 usable turns" in gyro_determination_warning(info)


def test_a_too_tight_placement_prior_is_raised_to_the_fitted_tilts():
    # The six faces' estimate of the hand's placement scatter can come out far too small (one
    # opposite-face pair per axis); the joint fit raises it to the rms of the tilts it fits
    # instead of refusing a good capture on χ². True scatter: 0.7°/√2 ≈ 0.49° per tilt angle.
    rng = np.random.default_rng(53)
    A, offset, Gm, bias = _board(rng)
    t, accel, gyro = _recording(ROLLS, A, offset, Gm, bias, rng, tilt_deg=0.7)
    positions = still_positions(accel, gyro, 100.0)
    initial = fit_six_position(one_per_face(positions))
    initial.residuals["placement_tilt_rms_deg"] = 0.05
    fit, info = fit_jointly(t, accel, gyro, positions, initial=initial)
    assert info["used"] and info["chi2"] < info["chi2_limit"]
    assert 0.3 < info["placement_tilt_prior_deg"] < 0.75
    scale, _, _ = _gyro_errors(fit, A, Gm)
    assert scale.max() < 0.1
