"""The MPU-6050 model: counts, ranges, noise, errors, clocks, sensor-calibration routines, CSV."""
import math

import numpy as np
import pytest

from imu_driver.simulation import (ACCEL_LSB_PER_G, GYRO_LSB_PER_DPS, STANDARD_GRAVITY, Mpu6050Model,
                                   draw_subject, read_ground_truth_csv, simulate_session,
                                   write_ground_truth_csv)


@pytest.fixture(scope="module")
def session():
    return simulate_session(draw_subject(21), rate_hz=100.0, walk_s=20.0, seed=21)


def test_counts_are_int16_with_the_configured_scale(session):
    for g_range, lsb in ACCEL_LSB_PER_G.items():
        model = Mpu6050Model(accel_range_g=g_range, gyro_range_dps=2000, seed=1)
        acc, gyr = model.measure(session, "pelvis")
        assert acc.dtype == np.int16 and gyr.dtype == np.int16 and acc.shape == (session.t.size, 3)
        idx = session.indices(session.phase("static"))
        # At rest the count vector has a norm of ~1 g worth of LSB (within scale errors).
        norm = np.linalg.norm(acc[idx].astype(float), axis=1).mean()
        assert norm == pytest.approx(lsb * session.gravity_mps2 / STANDARD_GRAVITY, rel=0.06)
    model = Mpu6050Model(accel_range_g=8, gyro_range_dps=250, seed=1)
    assert model.counts_to_si(np.array([4096]), np.array([131]))[0][0] == pytest.approx(STANDARD_GRAVITY)
    assert model.counts_to_si(np.array([4096]), np.array([131]))[1][0] == pytest.approx(math.radians(1.0))


def test_power_on_ranges_saturate_on_the_shank_and_wide_ranges_do_not(session):
    narrow = Mpu6050Model(accel_range_g=2, gyro_range_dps=250, seed=2)
    acc, gyr = narrow.measure(session, "shank_r")
    assert np.any(np.abs(acc.astype(int)) >= 32767) and np.any(np.abs(gyr.astype(int)) >= 32767)
    wide = Mpu6050Model(accel_range_g=16, gyro_range_dps=2000, seed=2)
    acc, gyr = wide.measure(session, "shank_r")
    assert np.abs(acc.astype(int)).max() < 32767 and np.abs(gyr.astype(int)).max() < 32767


def test_quantisation_step_and_errors_are_the_models_true_parameters(session):
    model = Mpu6050Model(accel_range_g=4, gyro_range_dps=500, dlpf_cfg=6, seed=3)
    seg = "thigh_r"
    e = model.errors(seg)
    acc, gyr = model.measure(session, seg)
    a_si, w_si = model.counts_to_si(acc, gyr)
    idx = session.indices(session.phase("static"))
    truth_a = session.accel[seg][idx].mean(axis=0)
    expected_a = e.accel_matrix @ truth_a + e.accel_offset_mps2
    assert np.allclose(a_si[idx].mean(axis=0), expected_a, atol=0.01)
    # Standing still the gyro shows its bias (plus the little postural sway).
    expected_w = e.gyro_matrix @ session.gyro[seg][idx].mean(axis=0) + e.gyro_bias_rps
    assert np.allclose(w_si[idx].mean(axis=0), expected_w, atol=math.radians(0.05))
    assert np.all(np.abs(np.degrees(e.gyro_bias_rps)) <= 20.0)
    assert np.abs(np.degrees(e.gyro_bias_rps)).max() > 0.1  # a real turn-on bias
    assert np.all(np.abs(e.accel_scale - 1.0) <= 0.03)
    # Counts are whole LSBs of the configured range.
    step = STANDARD_GRAVITY / ACCEL_LSB_PER_G[4]
    assert np.allclose(np.round(a_si / step), a_si / step)
    # Different boards differ.
    assert not np.allclose(model.errors("shank_r").gyro_bias_rps, e.gyro_bias_rps)


@pytest.mark.parametrize("dlpf_cfg", [0, 4])
def test_noise_matches_the_datasheet_density(session, dlpf_cfg):
    model = Mpu6050Model(accel_range_g=2, gyro_range_dps=250, dlpf_cfg=dlpf_cfg, seed=4)
    t = np.arange(0, 60.0, 0.01)
    still_acc = np.tile([0.0, 0.0, 9.81], (t.size, 1))
    a, w = model.measure_si(t, still_acc, np.zeros((t.size, 3)), "foot_r")
    bw_a = (260.0, 184.0, 94.0, 44.0, 21.0)[dlpf_cfg]
    bw_g = (256.0, 188.0, 98.0, 42.0, 20.0)[dlpf_cfg]
    enbw = lambda bw: min(bw, 50.0) * (math.pi / 2.0 if bw < 45.0 else 1.0)  # noqa: E731
    sd_a = 400e-6 * STANDARD_GRAVITY * math.sqrt(enbw(bw_a) if bw_a < 45 else bw_a * math.pi / 2)
    sd_g = math.radians(0.005) * math.sqrt(enbw(bw_g) if bw_g < 45 else bw_g * math.pi / 2)
    detrended_a = a - np.mean(a, axis=0)
    hp_w = np.diff(w, axis=0) / math.sqrt(2.0)  # removes the slow bias drift
    assert np.std(detrended_a, axis=0) == pytest.approx(np.full(3, sd_a), rel=0.3)
    if bw_g > 45:
        assert np.std(hp_w, axis=0) == pytest.approx(np.full(3, sd_g), rel=0.3)
    else:
        assert np.all(np.std(w - w.mean(axis=0), axis=0) < 3 * sd_g + math.radians(0.05))


def test_board_clocks_drift_without_sync(session):
    free = Mpu6050Model(sync=False, seed=5, clock_ppm_sd=50.0)
    ppm = [free.errors(s).clock_ppm for s in ("pelvis", "thigh_r", "shank_r")]
    assert len(set(ppm)) == 3 and max(abs(p) for p in ppm) > 1.0
    assert Mpu6050Model(sync=True, seed=5).errors("pelvis").clock_ppm == 0.0
    tb = free.board_times(session.t, "thigh_r")
    assert tb[-1] - session.t[-1] == pytest.approx(session.t[-1] * 1e-6 * ppm[1])


def test_six_position_recording_shows_gravity_on_each_face():
    model = Mpu6050Model(accel_range_g=2, gyro_range_dps=250, seed=6)
    rec = model.simulate_six_position(rate_hz=100.0, seconds_per_face=4.0, seed=1, segment="shank_l")
    e = model.errors("shank_l")
    assert [f[0] for f in rec.faces] == ["+z", "-z", "+x", "-x", "+y", "-y"]
    a_si, w_si = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
    for label, i0, i1 in rec.faces:
        axis = "xyz".index(label[1])
        sign = 1.0 if label[0] == "+" else -1.0
        mean = a_si[i0:i1].mean(axis=0)
        up_board = rec.board_in_world[i0].inv().apply([0, 0, 9.81])
        assert sign * up_board[axis] > 9.75  # the face is nearly level
        assert np.allclose(mean, e.accel_matrix @ up_board + e.accel_offset_mps2, atol=0.01)
        bias = model.true_gyro_bias(rec.t, "shank_l", noise_seed=rec.noise_seed)[i0:i1].mean(axis=0)
        assert np.allclose(w_si[i0:i1].mean(axis=0), bias, atol=math.radians(0.03))
    assert not np.allclose(model.true_gyro_bias(rec.t, "shank_l", rec.noise_seed)[-1], e.gyro_bias_rps,
                           atol=math.radians(0.005))  # the bias drifts
    # The board is handled (turned) between faces.
    moving = np.abs(rec.gyro_counts.astype(float)).max(axis=1) / 131.0 > 20.0
    assert moving.sum() > 100


def test_rolling_routine_turns_every_axis_a_full_turn_while_horizontal():
    model = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=6)
    rec = model.simulate_rolling(seed=4, segment="thigh_l", gravity_mps2=9.81)
    assert rec.routine == "rolling" and len(rec.faces) == 14
    labels = [f[0] for f in rec.faces]
    assert labels[0] == "+z" and sorted(set(labels)) == ["+x", "+y", "+z", "-x", "-y", "-z"]
    e = model.errors("thigh_l")
    a_si, _ = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
    for label, i0, i1 in rec.faces:
        axis, sign = "xyz".index(label[1]), 1.0 if label[0] == "+" else -1.0
        up_board = rec.board_in_world[i0].inv().apply([0, 0, 9.81])
        assert sign * up_board[axis] > 9.75                               # nearly level
        assert np.allclose(a_si[i0:i1].mean(axis=0), e.accel_matrix @ up_board + e.accel_offset_mps2, atol=0.01)
    # The true body rates (from the orientation): every board axis turns >= 360° while it lies
    # within 30° of horizontal, and the turns stay within the gyro's range.
    dt = 1.0 / rec.rate_hz
    rate = (rec.board_in_world[:-1].inv() * rec.board_in_world[1:]).as_rotvec() / dt
    up = rec.board_in_world[:-1].inv().apply([0.0, 0.0, 1.0])
    for k in range(3):
        horizontal = np.abs(up[:, k]) < 0.5
        assert np.degrees(np.sum(np.abs(rate[horizontal, k])) * dt) > 355.0
    assert np.degrees(np.abs(rate).max()) < 0.5 * model.gyro_range_dps
    # 13 rolls of 1.5 s, each mostly faster than 20 °/s.
    moving = np.abs(rate).max(axis=1) > math.radians(20.0)
    assert 13 * 100 < moving.sum() < 13 * 150


def test_ground_truth_csv_round_trip(tmp_path, session):
    path = tmp_path / "truth.csv"
    cols = write_ground_truth_csv(path, session, t0_s=1000.5)
    assert cols == ["stamp", "hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_flexion_r",
                    "ankle_dorsiflexion_r"]
    assert open(path).readline().strip() == ",".join(cols)
    stamp, angles = read_ground_truth_csv(path)
    np.testing.assert_allclose(stamp, 1000.5 + session.t, atol=1e-6)
    for name, value in angles.items():
        np.testing.assert_allclose(value, session.joint_angles[name], atol=1e-8)


def test_model_rejects_bad_configuration():
    with pytest.raises(ValueError, match="accel_range_g"):
        Mpu6050Model(accel_range_g=3)
    with pytest.raises(ValueError, match="gyro_range_dps"):
        Mpu6050Model(gyro_range_dps=300)
    with pytest.raises(ValueError, match="dlpf_cfg"):
        Mpu6050Model(dlpf_cfg=7)
    assert GYRO_LSB_PER_DPS[1000] == 32.8


def test_measure_names_a_segment_without_a_sensor(session):
    with pytest.raises(ValueError, match="foot_l"):
        Mpu6050Model().measure(session, "foot_l")


def test_six_position_data_recover_offsets_and_scales():
    # The simplest six-position estimate (mean of opposite faces = offset, half difference
    # = scale x g) recovers the model's true errors: they are removable.
    model = Mpu6050Model(accel_range_g=4, gyro_range_dps=500, seed=7)
    for seg in ("pelvis", "foot_r"):
        rec = model.simulate_six_position(rate_hz=100.0, seconds_per_face=3.0, seed=2, segment=seg)
        a_si, _ = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        mean = {label: a_si[i0:i1].mean(axis=0) for label, i0, i1 in rec.faces}
        e = model.errors(seg)
        for k, ax in enumerate("xyz"):
            up, down = mean[f"+{ax}"][k], mean[f"-{ax}"][k]
            assert 0.5 * (up + down) == pytest.approx(e.accel_offset_mps2[k], abs=0.01)
            assert 0.5 * (up - down) / 9.81 == pytest.approx(e.accel_matrix[k, k], abs=2e-4)


def test_free_running_clock_shifts_the_samples_in_time():
    ses = simulate_session(draw_subject(31), rate_hz=100.0, segments=("shank_r",), walk_s=60.0, seed=3)
    free = Mpu6050Model(accel_range_g=16, gyro_range_dps=2000, dlpf_cfg=0, sync=False, seed=9,
                        clock_ppm_sd=2000.0)  # exaggerated so the lag is several samples
    ppm = free.errors("shank_r").clock_ppm
    _, g = free.measure(ses, "shank_r")
    _, w = free.counts_to_si(np.zeros((1, 3)), g)
    truth = ses.gyro["shank_r"][:, 1]
    tail = slice(ses.t.size - 1500, ses.t.size - 100)
    lags = np.arange(-80, 81)
    corr = [np.dot(w[tail, 1] - w[tail, 1].mean(), np.roll(truth, -lag)[tail]) for lag in lags]
    expected = ses.t[tail].mean() * ppm * 1e-6 * ses.rate_hz
    assert abs(lags[int(np.argmax(corr))] - expected) <= 1.0
    assert abs(expected) > 2.0
