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


def contract_joint_names():
    from imu_driver import contract
    return contract.JOINT_NAMES


def pitch_of(rot) -> "np.ndarray":
    """Pitch (rad) of a segment frame: rotation about its y axis out of the horizontal (ZYX Euler)."""
    m = rot.as_matrix()
    return np.arcsin(np.clip(-m[..., 2, 0], -1.0, 1.0))


def thesis_angles(t, streams_min_max, segments):
    """The thesis's algorithm as published, offline, on one session.

    Six-position *min-max* sensor calibration (done by the caller), gravity alignment (eq. 13)
    of every sensor, heading from the hip abduction/adduction for the leg sensors only (the
    pelvis only gravity-aligned, as in the thesis), the listing's EKF_QUATERNION with its
    convention slip (``ekf_fusion.thesis_ekf``), and each sagittal angle as the difference
    of the pitches of the proximal and distal segments (section 4.1.7). Our calibration core
    supplies the leg headings (eq. 15's weighting as written, which the listing loses: the
    thesis row is, if anything, favoured). Returns joint name → (N,) rad.
    """
    from calibration.anatomical import calibrate
    from ekf_fusion.thesis_ekf import run_thesis_filter
    from imu_driver import contract
    from imu_driver.rotations import Rotation, align_vectors, rotation_from_wxyz

    gyro = {s: streams_min_max[s][1] for s in segments}
    accel = {s: streams_min_max[s][0] for s in segments}
    cal = calibrate(t, gyro, accel, segments)
    i0 = max(0, cal.reference_index)
    seg_from_sensor = dict(cal.segment_from_sensor)
    # Pelvis: gravity alignment only (eq. 13): the minimal rotation taking its mean still
    # accelerometer direction to the segment's z.
    still = slice(max(0, i0 - 100), i0 + 100)
    g_mean = accel["pelvis"][still].mean(axis=0)
    seg_from_sensor["pelvis"] = align_vectors([0.0, 0.0, 1.0], g_mean / np.linalg.norm(g_mean))
    pitch = {}
    for seg in segments:
        q = run_thesis_filter(t, gyro[seg], accel[seg])
        pitch[seg] = pitch_of(rotation_from_wxyz(q) * seg_from_sensor[seg].inv())
    out = {}
    for side in contract.SIDES:
        for joint, name, sign in (("hip", "hip_flexion", -1.0), ("knee", "knee_flexion", 1.0),
                                  ("ankle", "ankle_dorsiflexion", -1.0)):
            prox, dist = contract.joint_segments(joint, side)
            if prox in pitch and dist in pitch:
                out[f"{name}_{side}"] = sign * (pitch[dist] - pitch[prox])
    return out


def run_subject(seed: int, segments: tuple, walk_s: float, study_dir: str, thesis_dir: str = "") -> dict:
    from calibration.sensor_model import fit_six_position, positions_from_stream
    from imu_driver.simulation import write_ground_truth_csv
    from validation.pipeline import run_pipeline
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

    t0 = time.monotonic()
    from calibration.sensor_model import fit_min_max

    session, streams, model = simulated_raw_streams(seed, segments, walk_s, calibrated=False, return_model=True)
    nominal = dict(streams)
    min_max = {}
    for seg in segments:
        rec = model.simulate_six_position(seed=seed, segment=seg, gravity_mps2=LOCAL_GRAVITY)
        positions = positions_from_stream(*model.counts_to_si(rec.accel_counts, rec.gyro_counts), rec.rate_hz)
        streams[seg] = fit_six_position(positions, g=LOCAL_GRAVITY).apply(*nominal[seg])
        min_max[seg] = fit_min_max(positions, g=LOCAL_GRAVITY).apply(*nominal[seg])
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
    if thesis_dir:
        # Same subject, same span as our estimate, through the thesis's algorithm.
        import csv
        with open(os.path.join(trial, "estimate.csv")) as fh:
            first_stamp = float(next(csv.DictReader(fh))["stamp"])
        angles = thesis_angles(session.t, min_max, segments)
        stamps = BASE_STAMP_NS * 1e-9 + np.asarray(session.t)
        keep = stamps >= first_stamp - 1e-6
        tdir = os.path.join(thesis_dir, f"sim{seed:03d}_walk")
        os.makedirs(tdir, exist_ok=True)
        names = [n for n in contract_joint_names() if n in angles]
        np.savetxt(os.path.join(tdir, "estimate.csv"),
                   np.column_stack([stamps[keep]] + [angles[n][keep] for n in names]),
                   delimiter=",", header=",".join(["stamp"] + names), comments="", fmt="%.9f")
        import shutil
        shutil.copy(os.path.join(trial, "reference.csv"), os.path.join(tdir, "reference.csv"))
        # No lag search: the thesis's estimate may correlate too poorly to find one; the
        # clocks are the same (the simulated truth), so the lag is zero by construction.
        with open(os.path.join(tdir, "compare.yaml"), "w") as fh:
            fh.write("lag: 0.0\n")
    return {"seed": seed, "seconds": time.monotonic() - t0, "realtime_factor": res.realtime_factor,
            "notes": list(res.notes)}


def print_tables(study) -> dict:
    """Per joint: mean and worst over subjects, and an RMSE histogram; returns the values."""
    from imu_driver import contract
    per = {}
    for trial in study.get("trials", []):
        if not trial.get("ok"):
            print(f"trial {trial['name']}: compare failed: {trial.get('error')}")
        for joint, m in (trial.get("joints") or {}).items():
            per.setdefault(joint, {"r": [], "rmse": [], "bias": [], "loa_lo": [], "loa_hi": []})
            per[joint]["r"].append(m["r"])
            per[joint]["rmse"].append(m["rmse_deg"])
            per[joint]["bias"].append(m["bias_deg"])
            per[joint]["loa_lo"].append(m["loa_low_deg"])
            per[joint]["loa_hi"].append(m["loa_high_deg"])
    print(f"{'joint':22s} {'r mean':>7s} {'r worst':>8s} {'RMSE° mean':>11s} {'RMSE° worst':>12s} "
          f"{'bias° mean':>11s} {'LoA° mean':>16s}")
    for joint in contract.JOINT_NAMES:
        if joint not in per:
            continue
        v = {k: np.asarray(x, dtype=float) for k, x in per[joint].items()}
        print(f"{joint:22s} {np.nanmean(v['r']):7.3f} {np.nanmin(v['r']):8.3f} {np.nanmean(v['rmse']):11.2f} "
              f"{np.nanmax(v['rmse']):12.2f} {np.nanmean(v['bias']):11.2f} "
              f"  [{np.nanmean(v['loa_lo']):5.1f}, {np.nanmean(v['loa_hi']):5.1f}]")
    print("RMSE histogram (subjects per bin, degrees)")
    edges = [0, 1, 2, 3, 4, 6, 10, np.inf]
    labels = ["<1", "1-2", "2-3", "3-4", "4-6", "6-10", ">10"]
    print(f"{'joint':22s} " + " ".join(f"{x:>5s}" for x in labels))
    for joint in contract.JOINT_NAMES:
        if joint in per:
            h, _ = np.histogram(np.asarray(per[joint]["rmse"], dtype=float), bins=edges)
            print(f"{joint:22s} " + " ".join(f"{c:5d}" for c in h))
    return per


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="first subject seed")
    ap.add_argument("--walk", type=float, default=60.0, help="walking time per subject, s")
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r", help="comma list or 'all'")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=os.path.join(REPO, "benchmarks", "out", "accuracy"))
    ap.add_argument("--no-thesis", action="store_true",
                    help="skip the side-by-side row of the thesis's algorithm as published")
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
        thesis_dir = "" if args.no_thesis else os.path.join(os.path.abspath(args.out), "thesis_trials")
        futs = {pool.submit(run_subject, s, segments, args.walk, study_dir, thesis_dir): s for s in seeds}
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
                if thesis_dir:
                    shutil.rmtree(os.path.join(thesis_dir, f"sim{s:03d}_walk"), ignore_errors=True)
    study = run_study(study_dir, os.path.join(os.path.abspath(args.out), "study"), jobs=args.jobs, figures=True,
                      trial_figures=False)
    n_ok = len(seeds) - len(failed)
    print(f"\naccuracy over {n_ok} of {len(seeds)} simulated subjects (seeds {seeds[0]}..{seeds[-1]}), "
          f"{args.walk:g} s walking each, segments {', '.join(segments)}; {time.monotonic() - t0:.0f} s wall")
    print("\n== marcha (calibration, EKF and joint-angle cores, via validation.pipeline) ==")
    per = print_tables(study)
    thesis = {}
    if not args.no_thesis:
        tstudy = run_study(thesis_dir, os.path.join(os.path.abspath(args.out), "thesis_study"), jobs=args.jobs,
                           figures=False, trial_figures=False)
        print("\n== the thesis's algorithm as published (min-max sensor calibration, gravity-only pelvis, "
              "listing's EKF, pitch difference) ==")
        thesis = print_tables(tstudy)
    for s, why in failed.items():
        print(f"subject {s}: not scored: {why}")
    with open(os.path.join(os.path.abspath(args.out), "accuracy_suite.json"), "w") as fh:
        json.dump({"seeds": seeds, "failed": failed, "per_joint": per, "thesis_per_joint": thesis}, fh, indent=1)
    print(f"\nstudy report: {os.path.join(os.path.abspath(args.out), 'study', 'study.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
