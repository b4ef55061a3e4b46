"""End-to-end compare: synthetic and simulated sessions against their ground truth, real files."""
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from validation.compare import CompareError, format_summary_table, main, run_compare
from validation.references import write_angle_csv
from validation.testing import synthetic_walk

LAG = 0.25          # s: the estimate's clock is 1000 s + LAG ahead of the reference's
NOISE_DEG = 1.0
KNEE_OFFSET_DEG = 4.0


def _estimate_from(walk, rng, clock_s):
    est = {}
    for j, x in walk.angles.items():
        e = x + rng.normal(0, math.radians(NOISE_DEG), x.size)
        if j.startswith("knee_flexion"):
            e = e + math.radians(KNEE_OFFSET_DEG)
        est[j] = e
    return clock_s, est


@pytest.fixture(scope="module")
def synthetic_session(tmp_path_factory):
    d = tmp_path_factory.mktemp("cmp")
    walk = synthetic_walk(seed=11, strides=16)
    rng = np.random.default_rng(11)
    t_est, est = _estimate_from(walk, rng, walk.t + 1000.0 + LAG)
    write_angle_csv(d / "estimate.csv", t_est, est)
    write_angle_csv(d / "truth.csv", walk.t, walk.angles)
    gyro = {seg: (t_est, g) for seg, g in walk.gyro.items()}
    summary = run_compare(d / "estimate.csv", d / "truth.csv", d / "out", segments_gyro=gyro)
    return d, walk, summary


def test_lag_recovered_and_metrics_match_the_error_model(synthetic_session):
    d, walk, s = synthetic_session
    assert s["lag"]["source"] == "cross-correlation" and s["lag"]["clear"]
    assert s["lag"]["lag_s"] == pytest.approx(1000.0 + LAG, abs=0.005)
    knee = s["joints"]["knee_flexion_r"]
    assert knee["n"] > 2000 and knee["lag_s"] == s["lag"]["lag_s"]
    assert knee["bias_deg"] == pytest.approx(KNEE_OFFSET_DEG, abs=0.2)
    assert knee["rmse_deg"] == pytest.approx(math.hypot(KNEE_OFFSET_DEG, NOISE_DEG), abs=0.2)
    assert knee["offset_removed"]["rmse_deg"] == pytest.approx(NOISE_DEG, abs=0.1)
    assert knee["offset_removed"]["bias_deg"] == pytest.approx(0.0, abs=1e-9)
    assert knee["loa_high_deg"] - knee["loa_low_deg"] == pytest.approx(2 * 1.96 * NOISE_DEG, rel=0.1)
    assert knee["r"] > 0.99
    hip = s["joints"]["hip_flexion_l"]
    assert abs(hip["bias_deg"]) < 0.2 and hip["rmse_deg"] == pytest.approx(NOISE_DEG, abs=0.1)
    assert not s["partial"]


def test_gait_cycles_and_rom(synthetic_session):
    d, walk, s = synthetic_session
    for side in ("r", "l"):
        g = s["gait"][side]
        assert g["method"] == f"gyro:shank_{side}"
        assert g["n_strides"] >= 12
        assert g["stride_mean_s"] == pytest.approx(1.1, abs=0.05)
    knee = s["joints"]["knee_flexion_r"]
    rom = knee["rom"]
    # Both systems see the same stride; the estimate's noise widens max−min a little.
    assert rom["rom_reference_mean_deg"] == pytest.approx(55, abs=8)
    assert 0.0 < rom["rom_error_mean_deg"] < 4 * NOISE_DEG
    cyc = knee["cycles"]
    assert cyc["n_cycles"] >= 12 and len(cyc["estimate_mean_deg"]) == 101
    peak_pct = int(np.argmax(cyc["reference_mean_deg"]))
    assert 60 <= peak_pct <= 80                                     # swing peak where gait has it
    diff = np.array(cyc["estimate_mean_deg"]) - np.array(cyc["reference_mean_deg"])
    assert np.mean(diff) == pytest.approx(KNEE_OFFSET_DEG, abs=0.5)


def test_outputs_written(synthetic_session):
    d, walk, s = synthetic_session
    out = d / "out"
    for name in ("overlay.png", "bland_altman.png", "gait_cycles.png", "lag.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["joints"]["knee_flexion_r"]["rmse_deg"] == pytest.approx(s["joints"]["knee_flexion_r"]["rmse_deg"])
    assert doc["lag"]["lag_s"] == pytest.approx(s["lag"]["lag_s"])
    md = (out / "summary.md").read_text()
    assert "| Knee flexion (right) |" in md and "With a constant offset removed" in md
    assert "![Bland-Altman plots](bland_altman.png)" in md
    table = format_summary_table(s)
    assert "knee_flexion_r" in table.splitlines()[2 + 3] and "RMSE" in table.splitlines()[0]


def _nexus(path, t, angles, gap=None):
    """A Nexus 'Model Outputs' CSV of the right leg (PiG labels, degrees, frame 1 at t = 0)."""
    rate = 1.0 / (t[1] - t[0])
    lines = ["Model Outputs", f"{rate:g}", ",,P1:RHipAngles,,,P1:RKneeAngles,,,P1:RAnkleAngles,,",
             "Frame,Sub Frame,X,Y,Z,X,Y,Z,X,Y,Z", ",," + ",".join(["deg"] * 9)]
    cols = [("hip_flexion_r", "hip_adduction_r", "hip_rotation_r"), ("knee_flexion_r", None, None),
            ("ankle_dorsiflexion_r", None, None)]
    for i in range(t.size):
        cells = []
        for trip in cols:
            for j in trip:
                v = math.degrees(angles[j][i]) if j else 0.0
                if gap and j == "knee_flexion_r" and gap[0] <= t[i] <= gap[1]:
                    cells.append("")
                else:
                    cells.append(f"{v:.4f}")
        lines.append(",".join([str(i + 1), "0"] + cells))
    path.write_text("\n".join(lines) + "\n")


def test_vicon_reference_with_a_gap_is_labelled_partial(tmp_path):
    walk = synthetic_walk(seed=5, strides=12)
    rng = np.random.default_rng(5)
    t_est, est = _estimate_from(walk, rng, walk.t + 500.0 - LAG)
    write_angle_csv(tmp_path / "est.csv", t_est, est)
    _nexus(tmp_path / "vicon.csv", walk.t, walk.angles, gap=(8.0, 8.495))
    s = run_compare(tmp_path / "est.csv", tmp_path / "vicon.csv", tmp_path / "out", figures=False)
    assert s["reference_format"] == "vicon"
    assert s["lag"]["lag_s"] == pytest.approx(500.0 - LAG, abs=0.005)
    assert s["partial"] and any("knee_flexion_r" in r for r in s["partial_reasons"])
    gap_warning = next(w for w in s["warnings"] if "RKneeAngles:X" in w)
    assert "vicon.csv" in gap_warning and "8.00–8.49 s (50 samples)" in gap_warning
    n_total = s["joints"]["hip_flexion_r"]["n"]
    assert n_total - s["joints"]["knee_flexion_r"]["n"] == pytest.approx(50, abs=2)
    assert set(s["joints"]) == {"hip_flexion_r", "hip_adduction_r", "hip_rotation_r", "knee_flexion_r",
                                "ankle_dorsiflexion_r"}
    assert s["gait"]["r"]["method"] == "knee-angle"      # no gyroscope with a CSV estimate
    assert (tmp_path / "out" / "summary.md").read_text().count("PARTIAL RESULT") == 1


def test_bag_estimate_uses_its_shank_gyroscope_and_counts_invalid(tmp_path, write_estimate_bag):
    walk = synthetic_walk(seed=7, strides=10)
    right = {j: x for j, x in walk.angles.items() if j.endswith("_r")}
    t_est = walk.t + 1_765_000_000.0
    write_estimate_bag(tmp_path / "bag", t_est, right, {"shank_r": walk.gyro["shank_r"]}, joint_log_offset_ns=3_000_000,
                       nan_span=(t_est[0] + 6.0, t_est[0] + 6.5))
    write_angle_csv(tmp_path / "truth.csv", t_est, walk.angles)  # same clock: lag 0
    s = run_compare(tmp_path / "bag", tmp_path / "truth.csv", tmp_path / "out", figures=False)
    assert s["estimate_format"] == "bag"
    assert abs(s["lag"]["lag_s"]) < 0.005
    assert s["gait"]["r"]["method"] == "gyro:shank_r" and s["gait"]["r"]["n_strides"] >= 7
    knee = s["joints"]["knee_flexion_r"]
    assert knee["estimate_invalid_samples"] == pytest.approx(51, abs=2)
    assert knee["rmse_deg"] < 0.05 and knee["r"] > 0.9999          # the same signal


def test_simulated_session_through_a_bag_against_its_ground_truth(tmp_path, write_estimate_bag):
    """The simulator's ground truth republished as the estimate: the comparison must be exact,
    and the gait events from the simulated MPU-6050 shank gyroscope must match the simulated contacts."""
    from imu_driver.simulation import write_ground_truth_csv
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams
    session, streams = simulated_raw_streams(seed=2, walk_s=12.0)
    t0 = BASE_STAMP_NS * 1e-9
    write_estimate_bag(tmp_path / "bag", session.t + t0, session.joint_angles,
                       {seg: streams[seg][1] for seg in ("shank_r", "foot_r")}, joint_log_offset_ns=3_000_000)
    write_ground_truth_csv(tmp_path / "truth.csv", session, t0_s=t0)
    for segs in (None, ["foot_r"]):
        s = run_compare(tmp_path / "bag", tmp_path / "truth.csv", tmp_path / "out", figures=False,
                        segments_gyro=segs)
        assert abs(s["lag"]["lag_s"]) < 0.002
        for j, e in s["joints"].items():
            assert e["rmse_deg"] < 1e-3, j
        assert s["gait"]["r"]["method"] == f"gyro:{(segs or ['shank_r'])[0]}"
        ics = np.array(s["gait"]["r"]["ic_s"]) - t0
        truth = session.events["initial_contact_r"]
        truth = truth[(truth > ics.min() - 0.5) & (truth < ics.max() + 0.5)]
        err = [ics[np.argmin(np.abs(ics - x))] - x for x in truth]
        # The heel-strike transient's onset: within 20 ms of each simulated contact.
        assert len(ics) >= len(truth) - 1 and np.max(np.abs(err)) < 0.02, (segs, err)


def test_clock_drift_estimated_reported_and_overridable(tmp_path):
    """An estimate whose clock runs 500 ppm fast: the drift is found and applied; forcing a
    constant lag (drift 0) leaves a time-varying misalignment that costs accuracy."""
    walk = synthetic_walk(seed=9, strides=70)
    rng = np.random.default_rng(9)
    drift = 500e-6
    t_est, est = _estimate_from(walk, rng, walk.t + 700.0 + drift * walk.t)
    write_angle_csv(tmp_path / "est.csv", t_est, est)
    write_angle_csv(tmp_path / "truth.csv", walk.t, walk.angles)
    joints = ["knee_flexion_r", "hip_flexion_r"]
    s = run_compare(tmp_path / "est.csv", tmp_path / "truth.csv", tmp_path / "a", joints=joints)
    lag = s["lag"]
    assert lag["drift_source"] == "estimated" and lag["drift_estimated"]
    assert lag["drift_ppm"] == pytest.approx(500.0, abs=30.0)
    assert lag["lag_s"] == pytest.approx(700.0, abs=0.003)
    assert lag["lag_end_s"] == pytest.approx(700.0 + drift * walk.t[-1], abs=0.004)
    assert s["joints"]["knee_flexion_r"]["offset_removed"]["rmse_deg"] == pytest.approx(NOISE_DEG, abs=0.1)
    assert "ppm (estimated)" in format_summary_table(s) and "Clock drift" in (tmp_path / "a" / "summary.md").read_text()
    fixed = run_compare(tmp_path / "est.csv", tmp_path / "truth.csv", tmp_path / "b", joints=joints,
                        drift_ppm=0.0, figures=False)
    assert fixed["lag"]["drift_source"] == "given" and fixed["lag"]["drift_ppm"] == 0.0
    assert fixed["joints"]["knee_flexion_r"]["offset_removed"]["rmse_deg"] > \
        s["joints"]["knee_flexion_r"]["offset_removed"]["rmse_deg"] + 0.3
    given = run_compare(tmp_path / "est.csv", tmp_path / "truth.csv", tmp_path / "c", joints=joints,
                        lag_s=700.0, drift_ppm=500.0, figures=False)
    assert given["lag"]["source"] == "given" and given["lag"]["drift_source"] == "given"
    assert given["joints"]["knee_flexion_r"]["offset_removed"]["rmse_deg"] == pytest.approx(NOISE_DEG, abs=0.1)
    # The CLI takes it too.
    rc = main([str(tmp_path / "est.csv"), str(tmp_path / "truth.csv"), "--out", str(tmp_path / "d"),
               "--joints", "knee_flexion_r", "--drift", "500", "--no-figures"])
    assert rc == 0
    doc = json.loads((tmp_path / "d" / "metrics.json").read_text())
    assert doc["lag"]["drift_ppm"] == pytest.approx(500.0) and doc["lag"]["drift_source"] == "given"


def test_simulated_session_full_chain(tmp_path):
    """Raw simulated bag → offline pipeline (calibration, EKF, joint angles) → compare with truth.

    Checks the comparison, not the estimator's accuracy (benchmarks/compare_simulated.py
    measures that): the numbers must equal an independent computation on the same clock.
    """
    from imu_driver.simulation import write_ground_truth_csv
    from validation.pipeline import run_pipeline
    from validation.references import read_angle_csv
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag
    session, streams = simulated_raw_streams(seed=3, walk_s=8.0)
    write_raw_bag(tmp_path / "raw", session.t, streams)
    run_pipeline(tmp_path / "raw", tmp_path / "est", csv_path=tmp_path / "est.csv")
    write_ground_truth_csv(tmp_path / "truth.csv", session, t0_s=BASE_STAMP_NS * 1e-9)
    s = run_compare(tmp_path / "est", tmp_path / "truth.csv", tmp_path / "out", lag_s=0.0, figures=False)
    assert s["estimate_format"] == "bag"
    assert s["gait"]["r"]["method"] == "gyro:shank_r" and s["gait"]["r"]["n_strides"] >= 4
    est = read_angle_csv(tmp_path / "est.csv")
    for j in ("knee_flexion_r", "hip_flexion_r"):
        truth = np.interp(est.t, session.t + BASE_STAMP_NS * 1e-9, session.joint_angles[j])
        d = np.degrees(est.angles[j] - truth)
        d = d[np.isfinite(d)]
        assert s["joints"][j]["rmse_deg"] == pytest.approx(np.sqrt(np.mean(d ** 2)), rel=0.05, abs=0.1)
        assert s["joints"][j]["bias_deg"] == pytest.approx(np.mean(d), abs=0.1)
    # The thesis's listed EKF gives |r| < 0.4 on simulated gait; a working chain is far above.
    assert s["joints"]["knee_flexion_r"]["r"] > 0.5


# --- bad input: one line, exit 2 --------------------------------------------------------------

def _cli(capsys, *args):
    rc = main([str(a) for a in args])
    err = capsys.readouterr().err.strip().splitlines()
    return rc, err


def test_cli_errors_are_one_line(tmp_path, capsys, synthetic_session):
    d, walk, _ = synthetic_session
    est, truth, out = d / "estimate.csv", d / "truth.csv", tmp_path / "o"
    bad = tmp_path / "bad.csv"
    bad.write_text("stamp,knee_flexion_r\n0,0.1\n0.01,oops\n")
    cases = [
        ((est, tmp_path / "nope.csv", "--out", out), "nope.csv: no such file"),
        ((est, bad, "--out", out), "bad.csv: line 3, column 'knee_flexion_r': 'oops' is not a number"),
        ((est, truth, "--out", out, "--lag", "5000"), "no time overlap"),
        ((est, truth, "--out", out, "--joints", "knee_flexion_x"), "unknown joint 'knee_flexion_x'"),
        ((est, truth, "--out", out, "--map", "knee_flexion_r"), "expected joint=column"),
        ((est, truth, "--out", out, "--max-lag", "0.1"), "overlap"),
        ((est, truth), "the following arguments are required: --out"),
    ]
    for args, message in cases:
        rc, err = _cli(capsys, *args)
        assert rc == 2, (args, err)
        assert len(err) == 1 and message in err[0], (args, err)


def test_sign_mismatches_are_reported_not_flipped(tmp_path):
    walk = synthetic_walk(seed=9, strides=8)
    right = {j: x for j, x in walk.angles.items() if j.endswith("_r")}
    est = dict(right, knee_flexion_r=-right["knee_flexion_r"])   # an estimator with the knee sign inverted
    write_angle_csv(tmp_path / "est.csv", walk.t, est)
    write_angle_csv(tmp_path / "ref.csv", walk.t, right)
    s = run_compare(tmp_path / "est.csv", tmp_path / "ref.csv", tmp_path / "o", lag_s=0.0, figures=False)
    assert s["joints"]["knee_flexion_r"]["r"] == pytest.approx(-1.0, abs=1e-6)      # reported as measured
    assert any("est.csv" in w and "knee_flexion_r" in w and "inverted" in w for w in s["warnings"])
    assert any("anti-correlated" in w and "knee_flexion_r" in w for w in s["warnings"])


def test_no_clear_lag_peak_is_an_error_not_a_guess(tmp_path, capsys):
    t = np.arange(0, 30, 0.01)
    knee = np.radians(30 + 25 * np.sin(2 * np.pi * t / 1.1))   # perfectly periodic
    write_angle_csv(tmp_path / "a.csv", t, {"knee_flexion_r": knee})
    write_angle_csv(tmp_path / "b.csv", t + 3.0, {"knee_flexion_r": knee})
    with pytest.raises(CompareError, match="no clear correlation peak"):
        run_compare(tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "o")
    # With the lag given there is no search, and the comparison goes ahead.
    s = run_compare(tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "o2", lag_s=-3.0, figures=False)
    assert s["lag"]["source"] == "given" and s["joints"]["knee_flexion_r"]["rmse_deg"] < 1e-6
    # A shared start trigger: the first samples are simultaneous.
    s = run_compare(tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "o3", align_starts=True, figures=False)
    assert s["lag"]["source"] == "starts" and s["lag"]["lag_s"] == pytest.approx(-3.0)


def test_cli_real_process_exit_code_and_no_traceback(tmp_path):
    bad = tmp_path / "est.csv"
    bad.write_text("stamp,knee_flexion_r\n0,0.1\n")
    proc = subprocess.run([sys.executable, "-m", "validation.compare", str(bad), str(bad), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and proc.stderr.count("\n") == 1
    assert "fewer than two samples" in proc.stderr


def test_c3d_reference_at_another_rate(tmp_path):
    """A 120 Hz C3D of Plug-in Gait outputs (written with the c3d package) against a 100 Hz estimate."""
    import warnings

    import c3d
    walk = synthetic_walk(seed=13, strides=10, rate_hz=1200.0)
    t_ref = walk.t[::10]                                      # 120 Hz
    labels = ["RHipAngles", "RKneeAngles", "RAnkleAngles"]
    w = c3d.Writer(point_rate=120.0)
    for i in range(0, walk.t.size, 10):
        pts = np.zeros((3, 5), np.float32)
        pts[0, :3] = np.degrees([walk.angles["hip_flexion_r"][i], walk.angles["hip_adduction_r"][i],
                                 walk.angles["hip_rotation_r"][i]])
        pts[1, 0] = np.degrees(walk.angles["knee_flexion_r"][i])
        pts[2, 0] = np.degrees(walk.angles["ankle_dorsiflexion_r"][i])
        w.add_frames([(pts, np.zeros((0, 0)))])
    w.set_point_labels(labels)
    w.point_group.add_str("ANGLE_UNITS", "", "deg", 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with open(tmp_path / "trial.c3d", "wb") as h:
            w.write(h)
    t_est = np.arange(walk.t[0] + 0.3, walk.t[-1] - 0.3, 0.01)
    est = {j: np.interp(t_est, walk.t, walk.angles[j]) for j in ("hip_flexion_r", "knee_flexion_r",
                                                                   "ankle_dorsiflexion_r")}
    write_angle_csv(tmp_path / "est.csv", t_est + 42.0, est)
    s = run_compare(tmp_path / "est.csv", tmp_path / "trial.c3d", tmp_path / "o", figures=False)
    assert s["reference_format"] == "c3d" and s["rate_hz"] == pytest.approx(100.0)
    assert s["lag"]["lag_s"] == pytest.approx(42.0, abs=0.005)
    assert t_ref[1] - t_ref[0] == pytest.approx(1 / 120.0)
    for j, e in s["joints"].items():
        assert e["rmse_deg"] < 0.3 and e["r"] > 0.999, j   # float32 storage and interpolation only


def test_bad_input_of_the_issue_named_clearly(tmp_path):
    """Each bad input the issue lists gets a message naming the file, the column or the time span."""
    from validation.references import ReferenceFormatError
    walk = synthetic_walk(seed=2, strides=10)
    est = tmp_path / "est.csv"
    write_angle_csv(est, walk.t + 100.0, walk.angles)
    out = tmp_path / "o"

    def error_of(reference, **kw):
        with pytest.raises((CompareError, ReferenceFormatError)) as info:
            run_compare(est, reference, out, figures=False, **kw)
        return str(info.value)

    # Malformed CSV: a ragged row, a cell that is not a number (file, line, column).
    ragged = tmp_path / "ragged.csv"
    ragged.write_text("Time,RKneeFlex (deg)\n0,1\n0.01,2,3\n")
    assert error_of(ragged, maps=["knee_flexion_r=RKneeFlex"]) == f"{ragged}: line 3 has 3 fields, the header 2"
    cell = tmp_path / "cell.csv"
    cell.write_text("Time,RKneeFlex (deg)\n0,1\n0.01,1,5\n".replace("1,5", "x"))
    assert (f"{cell}: line 3, column 'RKneeFlex': 'x' is not a number"
            in error_of(cell, maps=["knee_flexion_r=RKneeFlex"]))
    # Malformed C3D.
    c3d_file = tmp_path / "trial.c3d"
    c3d_file.write_bytes(b"\x02\x50" + bytes(range(256)) * 4)
    assert error_of(c3d_file).startswith(f"{c3d_file}: not a readable C3D file")
    # Missing and misnamed columns: the file, the column asked for, the joint, the near miss.
    mis = tmp_path / "mis.csv"
    mis.write_text("Time,R Knee Flex (deg)\n" + "\n".join(f"{i / 100},{i % 60}" for i in range(300)) + "\n")
    msg = error_of(mis, maps=["knee_flexion_r=RKneeFlex"])
    assert msg == f"{mis}: no column 'RKneeFlex' for knee_flexion_r (did you mean 'R Knee Flex'?)"
    msg = error_of(mis, maps=["knee_flexion_r=Knee"])
    assert f"{mis}: no column 'Knee' for knee_flexion_r; columns: R Knee Flex" in msg
    # No time overlap: both files and both spans on the estimate's clock.
    truth = tmp_path / "truth.csv"
    write_angle_csv(truth, walk.t, walk.angles)
    msg = error_of(truth, lag_s=5000.0)
    assert f"estimate {est} spans 100.00–{walk.t[-1] + 100:.2f} s" in msg
    assert f"reference {truth} spans 5000.00–{walk.t[-1] + 5000:.2f} s on the estimate's clock" in msg
    # No clear lag peak: both files, the two competing peaks and what to do.
    t = np.arange(0, 30, 0.01)
    knee = np.radians(30 + 25 * np.sin(2 * np.pi * t / 1.1))
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    write_angle_csv(a, t, {"knee_flexion_r": knee})
    write_angle_csv(b, t + 3.0, {"knee_flexion_r": knee})
    with pytest.raises(CompareError) as info:
        run_compare(a, b, out, figures=False)
    msg = str(info.value)
    assert f"lag search between {a} and {b}: no clear correlation peak: r = " in msg
    assert " s but r = " in msg and "give the lag or bound the search" in msg
    # NaN gaps in the reference: the file, the column and the span; the result says PARTIAL.
    gappy = dict(walk.angles)
    knee_r = walk.angles["knee_flexion_r"].copy()
    hole = (walk.t >= 6.0) & (walk.t < 6.5)
    knee_r[hole] = np.nan
    gappy["knee_flexion_r"] = knee_r
    ref = tmp_path / "gappy.csv"
    write_angle_csv(ref, walk.t, gappy)
    s = run_compare(est, ref, out, figures=False, lag_s=100.0)
    gap = next(w for w in s["warnings"] if "missing" in w)
    assert gap.startswith(f"{ref}: knee_flexion_r [rad] missing 50 samples") and "6.00–6.49 s (50 samples)" in gap
    assert s["partial"] and s["partial_reasons"] == ["knee_flexion_r: reference gaps excluded (50 samples)"]
    assert "PARTIAL" in format_summary_table(s)
    # A reference column with no valid sample at all: named, not compared, PARTIAL.
    gappy["knee_flexion_r"] = np.full_like(walk.t, np.nan)
    write_angle_csv(ref, walk.t, gappy)
    s = run_compare(est, ref, out, figures=False, lag_s=100.0)
    assert "knee_flexion_r" not in s["joints"] and s["partial"]
    assert f"{ref}: knee_flexion_r has no valid sample in the reference; not compared" in s["warnings"]


def test_trial_without_gait_compares_angles_and_says_no_cycles(tmp_path):
    """The calibration protocol only (no walking, squats included): the angles are compared,
    the gyroscope finds no walking, and the knee's squats are not taken for strides."""
    from validation.simbag import simulated_raw_streams
    session, streams = simulated_raw_streams(seed=99, walk_s=0.0)
    write_angle_csv(tmp_path / "est.csv", session.t, session.joint_angles)
    write_angle_csv(tmp_path / "ref.csv", session.t, session.joint_angles)
    gyro = {seg: (session.t, streams[seg][1]) for seg in ("shank_r", "foot_r")}
    s = run_compare(tmp_path / "est.csv", tmp_path / "ref.csv", tmp_path / "o", lag_s=0.0, segments_gyro=gyro)
    assert s["gait"]["r"]["method"] == "none" and s["gait"]["r"]["n_strides"] == 0
    assert any(w.startswith("side r: no gait cycle found") and "no walking found by the gyroscope" in w
               for w in s["warnings"])
    assert s["joints"]["knee_flexion_r"]["rmse_deg"] < 1e-6 and "rom" not in s["joints"]["knee_flexion_r"]
    assert (tmp_path / "o" / "summary.md").read_text().count("No gait cycle was found") == 1


def test_large_drift_over_a_long_recording_is_followed(tmp_path):
    """1000 ppm over 5 minutes (0.3 s, a quarter of a stride): the overall correlation peak is
    smeared into ambiguity, a one-minute stretch of the reference is not, and the windows
    follow the drift outward from it."""
    walk = synthetic_walk(seed=21, strides=270, amplitude_sd=0.03, stride_sd_s=0.02)
    rng = np.random.default_rng(21)
    drift = 1000e-6
    t_est, est = _estimate_from(walk, rng, walk.t + 300.0 + drift * walk.t)
    joints = ["knee_flexion_r", "hip_flexion_r"]
    write_angle_csv(tmp_path / "est.csv", t_est, {j: est[j] for j in joints})
    write_angle_csv(tmp_path / "truth.csv", walk.t, {j: walk.angles[j] for j in joints})
    s = run_compare(tmp_path / "est.csv", tmp_path / "truth.csv", tmp_path / "o", figures=False)
    lag = s["lag"]
    assert "(from the reference's 0.00–60.00 s)" in lag["message"]     # the overall peak was not clear
    assert lag["drift_ppm"] == pytest.approx(1000.0, abs=20.0), lag["drift_message"]
    assert lag["lag_s"] == pytest.approx(300.0, abs=0.005)
    assert s["joints"]["knee_flexion_r"]["offset_removed"]["rmse_deg"] == pytest.approx(NOISE_DEG, abs=0.15)
