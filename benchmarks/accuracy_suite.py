#!/usr/bin/env python3
"""Joint-angle accuracy over N random simulated subjects, through the offline pipeline.

    python benchmarks/accuracy_suite.py [--subjects 20] [--seed 0] [--walk 60] [--jobs 2]
                                        [--segments all] [--out benchmarks/out/accuracy]

Per subject (seeded): ``imu_driver.simulation`` draws a body, sensor mountings and
MPU-6050 boards, and performs the calibration protocol then walks (turns, standing bouts).
Each board is sensor-calibrated from its own simulated six-position recording
(``calibration.sensor_model``, as in the lab), the raw session is written as a rosbag2
MCAP bag of ``<segment>/imu/data_raw``, and ``validation.pipeline`` (the cores the live
nodes run: calibration with automatic phase detection, EKF, joint angles) reprocesses it.
The angles and the simulator's ground truth form a study directory that ``validation
study`` compares (Pearson r, RMSE, Bland-Altman per joint). Printed: per joint the mean
and worst over subjects and a histogram of RMSE. (The live graph is exercised by the
demo; its 1-to-1 agreement with this offline path is tested in src/validation/test.)
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOCAL_GRAVITY = 9.81  # the simulated lab's


def run_subject(seed: int, segments: tuple, walk_s: float, study_dir: str) -> dict:
    from calibration.sensor_model import fit_six_position, positions_from_stream
    from imu_driver.simulation import write_ground_truth_csv
    from validation.pipeline import run_pipeline
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

    t0 = time.monotonic()
    session, streams, model = simulated_raw_streams(seed, segments, walk_s, calibrated=False, return_model=True)
    for seg in segments:
        rec = model.simulate_six_position(seed=seed, segment=seg, gravity_mps2=LOCAL_GRAVITY)
        fit = fit_six_position(positions_from_stream(*model.counts_to_si(rec.accel_counts, rec.gyro_counts),
                                                     rec.rate_hz), g=LOCAL_GRAVITY)
        streams[seg] = fit.apply(*streams[seg])
    trial = os.path.join(study_dir, f"sim{seed:03d}_walk")
    os.makedirs(trial, exist_ok=True)
    # The raw bag lives outside the trial folder: a trial holds one estimate and its reference.
    raw = os.path.join(os.path.dirname(study_dir), "raw", f"sim{seed:03d}")
    write_raw_bag(raw, session.t, streams)
    write_ground_truth_csv(os.path.join(trial, "reference.csv"), session, t0_s=BASE_STAMP_NS * 1e-9)
    res = run_pipeline(raw, csv_path=os.path.join(trial, "estimate.csv"))
    # Estimate and truth share the simulated rig's clock: only filter delays separate them,
    # so the lag search is bounded (gait is periodic: an unbounded search may lock on a stride).
    with open(os.path.join(trial, "compare.yaml"), "w") as fh:
        fh.write("max_lag: 0.5\n")
    return {"seed": seed, "seconds": time.monotonic() - t0, "realtime_factor": res.realtime_factor,
            "notes": list(res.notes)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="first subject seed")
    ap.add_argument("--walk", type=float, default=60.0, help="walking time per subject, s")
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r", help="comma list or 'all'")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=os.path.join(REPO, "benchmarks", "out", "accuracy"))
    args = ap.parse_args()
    from imu_driver import contract
    from validation.study import run_study

    segments = contract.SEGMENTS if args.segments == "all" else tuple(args.segments.split(","))
    study_dir = os.path.join(os.path.abspath(args.out), "trials")
    os.makedirs(study_dir, exist_ok=True)
    seeds = list(range(args.seed, args.seed + args.subjects))
    t0 = time.monotonic()
    failed = {}
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        futs = {pool.submit(run_subject, s, segments, args.walk, study_dir): s for s in seeds}
        for k, fut in enumerate(as_completed(futs), 1):
            s = futs[fut]
            try:
                r = fut.result()
                print(f"[{k}/{len(seeds)}] subject {s}: reprocessed in {r['seconds']:.1f} s "
                      f"({r['realtime_factor']:.1f}x real time)", file=sys.stderr, flush=True)
            except Exception as exc:  # a refused calibration is a result, not a crash
                failed[s] = f"{type(exc).__name__}: {exc}"
                print(f"[{k}/{len(seeds)}] subject {s}: FAILED: {failed[s]}", file=sys.stderr, flush=True)
                # An unusable trial must not enter the study.
                import shutil
                shutil.rmtree(os.path.join(study_dir, f"sim{s:03d}_walk"), ignore_errors=True)
    study = run_study(study_dir, os.path.join(os.path.abspath(args.out), "study"), jobs=args.jobs, figures=True, trial_figures=False)
    per = {}
    for trial in study.get("trials", []):
        for joint, m in (trial.get("joints") or {}).items():
            per.setdefault(joint, {"r": [], "rmse": [], "bias": [], "loa_lo": [], "loa_hi": []})
            per[joint]["r"].append(m["r"])
            per[joint]["rmse"].append(m["rmse_deg"])
            per[joint]["bias"].append(m["bias_deg"])
            per[joint]["loa_lo"].append(m["loa_low_deg"])
            per[joint]["loa_hi"].append(m["loa_high_deg"])
    n_ok = len(seeds) - len(failed)
    print(f"\naccuracy over {n_ok} of {len(seeds)} simulated subjects (seeds {seeds[0]}..{seeds[-1]}), "
          f"{args.walk:g} s walking each, segments {', '.join(segments)}; {time.monotonic() - t0:.0f} s wall")
    print(f"{'joint':22s} {'r mean':>7s} {'r worst':>8s} {'RMSE° mean':>11s} {'RMSE° worst':>12s} "
          f"{'bias° mean':>11s} {'LoA° mean':>16s}")
    for joint in contract.JOINT_NAMES:
        if joint not in per:
            continue
        v = {k: np.asarray(x, dtype=float) for k, x in per[joint].items()}
        print(f"{joint:22s} {np.nanmean(v['r']):7.3f} {np.nanmin(v['r']):8.3f} {np.nanmean(v['rmse']):11.2f} "
              f"{np.nanmax(v['rmse']):12.2f} {np.nanmean(v['bias']):11.2f} "
              f"  [{np.nanmean(v['loa_lo']):5.1f}, {np.nanmean(v['loa_hi']):5.1f}]")
    print("\nRMSE histogram (subjects per bin, degrees)")
    edges = [0, 1, 2, 3, 4, 6, 10, np.inf]
    labels = ["<1", "1-2", "2-3", "3-4", "4-6", "6-10", ">10"]
    print(f"{'joint':22s} " + " ".join(f"{x:>5s}" for x in labels))
    for joint in contract.JOINT_NAMES:
        if joint in per:
            h, _ = np.histogram(np.asarray(per[joint]["rmse"], dtype=float), bins=edges)
            print(f"{joint:22s} " + " ".join(f"{c:5d}" for c in h))
    for s, why in failed.items():
        print(f"subject {s}: not scored: {why}")
    for trial in study.get("trials", []):
        if not trial.get("ok"):
            print(f"trial {trial['name']}: compare failed: {trial.get('error')}")
    with open(os.path.join(os.path.abspath(args.out), "accuracy_suite.json"), "w") as fh:
        json.dump({"seeds": seeds, "failed": failed, "per_joint": per}, fh, indent=1)
    print(f"\nstudy report: {os.path.join(os.path.abspath(args.out), 'study', 'study.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
