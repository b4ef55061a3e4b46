#!/usr/bin/env python3
"""Compare tool on simulated sessions: lag recovery, gait events, metrics, speed.

For each seed: simulate a right-leg session (imu_driver.simulation), write the raw bag,
run the offline pipeline (validation.pipeline) to an angle CSV, write the simulator's
ground truth on a clock shifted by a known offset (so the lag search has something to
find), and run ``validation.compare.run_compare``. Prints three tables:

1. lag: the known clock offset, the one found, its error, the correlation peak and
   its margin over the next peak;
2. gait events: initial contacts detected from the simulated MPU-6050 shank and foot
   gyroscopes against the simulator's contact instants (mean, SD, max error; missed);
3. agreement of the chain's angles with the truth (r, RMSE, offset-removed RMSE) and the
   compare run time.

    python benchmarks/validation_compare.py [--seeds 1 2 3] [--walk 20]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from validation.compare import read_bag_gyro, run_compare
from validation.gait import initial_contacts_from_gyro
from validation.pipeline import run_pipeline
from validation.references import read_angle_csv, write_angle_csv
from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

JOINTS = ("hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r")


def ic_errors(detected, truth):
    detected = np.asarray(detected)
    if detected.size == 0:
        return np.full(len(truth), np.nan), len(truth)
    err = np.array([detected[np.argmin(np.abs(detected - x))] - x for x in truth])
    missed = int(np.sum(np.abs(err) > 0.3))
    return err[np.abs(err) <= 0.3], missed


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--walk", type=float, default=20.0, help="walking seconds per session")
    ns = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="bench_compare_"))
    rng = np.random.default_rng(0)
    lag_rows, ic_rows, agree_rows = [], [], []
    try:
        for seed in ns.seeds:
            d = work / f"s{seed}"
            d.mkdir()
            session, streams = simulated_raw_streams(seed=seed, walk_s=ns.walk)
            write_raw_bag(d / "raw", session.t, streams)
            run_pipeline(d / "raw", None, csv_path=d / "est.csv")
            t0 = BASE_STAMP_NS * 1e-9
            offset = float(rng.uniform(-5.0, 5.0))  # the reference system's clock offset
            write_angle_csv(d / "truth.csv", session.t + t0 - offset, session.joint_angles)
            tic = time.perf_counter()
            s = run_compare(d / "est.csv", d / "truth.csv", d / "out", gyro_bag=d / "raw", joints=JOINTS)
            elapsed = time.perf_counter() - tic
            lag = s["lag"]
            lag_rows.append((seed, offset, lag["lag_s"], lag["lag_s"] - offset, lag["peak_r"],
                             lag["peak_r"] - lag["competitor_r"]))
            gyro = read_bag_gyro(d / "raw")
            for seg in ("shank_r", "foot_r"):
                t, g = gyro[seg]
                ev = initial_contacts_from_gyro(t - t0, g, "r", seg)
                truth = session.events["initial_contact_r"]
                truth = truth[(truth > session.phase("walk").start_s + 1.0) & (truth < session.t[-1] - 0.5)]
                err, missed = ic_errors(ev.ic_s, truth)
                ic_rows.append((seed, seg, len(truth), missed, 1000 * np.mean(err), 1000 * np.std(err),
                                1000 * np.max(np.abs(err))))
            est = read_angle_csv(d / "est.csv")
            for j in JOINTS:
                e = s["joints"][j]
                agree_rows.append((seed, j, e["r"], e["rmse_deg"], e["offset_removed"]["rmse_deg"],
                                   e.get("rom", {}).get("rom_error_mean_deg", float("nan")),
                                   float(np.isfinite(est.angles[j]).mean()), elapsed))
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print("\nLag recovery (reference clock shifted by a known offset)")
    print(f"{'seed':>4} {'offset s':>9} {'found s':>9} {'error ms':>9} {'peak r':>7} {'margin':>7}")
    for seed, off, found, err, peak, margin in lag_rows:
        print(f"{seed:>4} {off:>9.3f} {found:>9.3f} {1000 * err:>9.1f} {peak:>7.3f} {margin:>7.3f}")
    print("\nInitial contact from the simulated MPU-6050 gyroscope vs the simulator's contacts")
    print(f"{'seed':>4} {'segment':>8} {'contacts':>8} {'missed':>6} {'mean ms':>8} {'SD ms':>6} {'max ms':>7}")
    for seed, seg, n, missed, m, sd, mx in ic_rows:
        print(f"{seed:>4} {seg:>8} {n:>8} {missed:>6} {m:>8.0f} {sd:>6.0f} {mx:>7.0f}")
    print("\nAgreement of the offline chain with the ground truth (lag searched)")
    print(f"{'seed':>4} {'joint':<22} {'r':>6} {'RMSE °':>7} {'RMSE−off °':>10} {'ROM err °':>9} "
          f"{'valid':>6} {'compare s':>9}")
    for seed, j, r, rmse, rmse_off, rom, valid, el in agree_rows:
        print(f"{seed:>4} {j:<22} {r:>6.3f} {rmse:>7.2f} {rmse_off:>10.2f} {rom:>9.2f} {valid:>6.0%} {el:>9.2f}")


if __name__ == "__main__":
    main()
