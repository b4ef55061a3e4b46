#!/usr/bin/env python3
"""Joint-angle accuracy over N random simulated subjects, reprocessed offline or through the live graph.

    python benchmarks/accuracy_suite.py [--mode reprocess|live] [--subjects 20] [--seed 0]
                                        [--walk 60 | --walk-min 5] [--jobs 2] [--segments all]
                                        [--realism [off|typical|COMPONENT,...]]
                                        [--out benchmarks/out/accuracy]
                                        [--protocol full|standing_walking|thesis]

Per subject (seeded): ``imu_driver.simulation`` draws a body, sensor mountings and
MPU-6050 boards, and performs the calibration protocol then walks (turns, standing bouts).
Each board is sensor-calibrated from its own simulated rolling-routine recording
(``calibration.sensor_model``, as in the lab), the raw session is written as a rosbag2
MCAP bag of ``<segment>/imu/data_raw``, and ``validation.pipeline`` (the cores the live
nodes run: calibration with automatic phase detection, EKF, joint angles) reprocesses it.
The angles and the simulator's ground truth form a study directory that ``validation
study`` compares (Pearson r, RMSE, Bland-Altman per joint). Printed: per joint the mean
and worst over subjects and a histogram of RMSE. (The live graph is exercised by the
demo; its 1-to-1 agreement with this offline path is tested in src/validation/test.)

``--protocol``: what the subjects do before walking: the six-phase protocol (default),
standing still only (``standing_walking``: calibrated from standing + walking), or the
thesis's standing + hip abduction; the calibration method each segment got and the
sensor-to-segment heading error (median, worst) are printed after the joint tables. Without the
full protocol the angles cover the whole recording; they are scored over the walking.

``--mode live``: instead, each subject runs through the live graph, ``validation demo``
(simulated boards on the virtual CAN bus, bridges, calibration, EKFs, joint angles and the
recorder as three processes, real time), and its recorded bag is the trial's estimate
against the rig's ground-truth CSV. One subject at a time (the graph needs both cores); the
thesis row is left out (it needs the raw streams offline).

``--realism`` (alone: ``typical``): the simulated subjects walk with the gait realism of
``imu_driver.simulation.realism`` (soft-tissue artefact, heel-strike impacts clipped by the
boards' ±8 g, fast swings, a knee that is not a hinge, curved paths and 90°/180° turns),
in both modes; the thesis row sees the same signals.

After the tables, the 3D hip angles' RMSE per minute of walking (zero lag, the same clock
for estimate and truth), mean and worst over subjects: with ``--walk-min 5`` the last
column is the hip after five minutes of walking (target: RMSE <= 4 deg).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
LOCAL_GRAVITY = 9.81  # the simulated lab's


def contract_joint_names():
    from marcha_common import contract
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
    from marcha_common import contract
    from marcha_common.rotations import align_vectors, rotation_from_wxyz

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


def run_subject(seed: int, segments: tuple, walk_s: float, study_dir: str, thesis_dir: str = "",
                realism: str = "off", protocol: str = "full", walkway_m=None, smooth: bool = False,
                rate_hz: float = 100.0) -> dict:
    from calibration.sensor_model import calibrate_board
    from imu_driver.simulation import write_ground_truth_csv
    from validation.pipeline import run_pipeline
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag

    t0 = time.monotonic()
    from calibration.sensor_model import fit_min_max

    from imu_driver.simulation.realism import GaitRealism
    session, streams, model = simulated_raw_streams(seed, segments, walk_s, rate_hz=rate_hz, calibrated=False,
                                                    return_model=True,
                                                    realism=GaitRealism.parse(realism), protocol=protocol,
                                                    walkway_m=walkway_m)
    nominal = dict(streams)
    min_max = {}
    for seg in segments:
        rec = model.simulate_rolling(seed=seed, segment=seg, gravity_mps2=LOCAL_GRAVITY)
        a6, g6 = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        fit, positions, _ = calibrate_board(rec.t, a6, g6, rec.rate_hz, g=LOCAL_GRAVITY)
        streams[seg] = fit.apply(*nominal[seg])
        min_max[seg] = fit_min_max(positions, g=LOCAL_GRAVITY).apply(*nominal[seg])
    trial = os.path.join(study_dir, f"sim{seed:03d}_walk")
    os.makedirs(trial, exist_ok=True)
    # The raw bag lives outside the trial folder: a trial holds one estimate and its reference.
    raw = os.path.join(os.path.dirname(study_dir), "raw", f"sim{seed:03d}")
    write_raw_bag(raw, session.t, streams)
    write_ground_truth_csv(os.path.join(trial, "reference.csv"), session, t0_s=BASE_STAMP_NS * 1e-9)
    if protocol != "full":
        # The angles cover the whole recording; score the walking, as the full protocol's
        # (whose angles start after the protocol): not the abductions' non-sagittal swings.
        from imu_driver.simulation.ground_truth import read_ground_truth_csv
        ref = os.path.join(trial, "reference.csv")
        stamps, cols = read_ground_truth_csv(ref)
        keep = stamps >= BASE_STAMP_NS * 1e-9 + session.phase("walk").start_s
        np.savetxt(ref, np.column_stack([stamps[keep]] + [cols[n][keep] for n in cols]), delimiter=",",
                   header=",".join(["stamp"] + list(cols)), comments="", fmt="%.9f")
    from validation.pipeline_config import PipelineConfig
    res = run_pipeline(raw, csv_path=os.path.join(trial, "estimate.csv"), config=PipelineConfig(smooth=smooth))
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
    from marcha_common.rotations import inclination_heading_error_deg
    heading = {seg: float(inclination_heading_error_deg(res.calibration.segment_from_sensor[seg],
                                                        session.mounting[seg])[1]) for seg in segments}
    return {"seed": seed, "seconds": time.monotonic() - t0, "realtime_factor": res.realtime_factor,
            "notes": list(res.notes), "trial": trial, "heading_error_deg": heading,
            "method": dict(res.calibration.method), "uncertainty_deg": dict(res.calibration.uncertainty_deg),
            "walk_start_stamp": BASE_STAMP_NS * 1e-9 + session.phase("walk").start_s}


def run_subject_live(seed: int, segments: tuple, walk_s: float, study_dir: str, live_dir: str,
                     realism: str = "off") -> dict:
    """One subject through the live graph (``validation demo``, three processes); the trial
    links its recorded bag and the rig's ground truth."""
    import subprocess

    from imu_driver.simulation import draw_subject, simulate_session
    from imu_driver.simulation.ground_truth import read_ground_truth_csv

    t0 = time.monotonic()
    out = os.path.join(live_dir, f"sim{seed:03d}")
    if os.path.exists(out):
        import shutil
        shutil.rmtree(out)
    seg_arg = "all" if tuple(segments) == tuple(contract_segments()) else ",".join(segments)
    cmd = [sys.executable, "-m", "validation.demo", "--seed", str(seed), "--walk", str(walk_s), "--segments", seg_arg,
           "--realism", realism, "--out", out]
    with open(out + ".log", "w") as log:
        proc = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ),
                              timeout=walk_s + 300)
    bag, truth = os.path.join(out, "bag"), os.path.join(out, "ground_truth.csv")
    if not (os.path.isdir(bag) and os.path.isfile(truth)):
        raise RuntimeError(f"the live run left no bag/ground truth (exit {proc.returncode}); see {out}.log")
    trial = os.path.join(study_dir, f"sim{seed:03d}_walk")
    os.makedirs(trial, exist_ok=True)
    for name, target in (("bag", bag), ("reference.csv", truth)):
        link = os.path.join(trial, name)
        if os.path.lexists(link):
            os.remove(link)
        os.symlink(target, link)
    with open(os.path.join(trial, "compare.yaml"), "w") as fh:
        fh.write("max_lag: 0.5\n")
    # Walk start in the truth's time base: protocol length (it depends on the subject only)
    # after the first truth row (session time 0); the live rig runs in real time.
    protocol = simulate_session(draw_subject(seed), rate_hz=100.0, segments=tuple(segments), walk_s=0.0, seed=seed)
    stamps, _ = read_ground_truth_csv(truth)
    walk_start = stamps[0] + protocol.phase("walk").start_s
    return {"seed": seed, "seconds": time.monotonic() - t0, "realtime_factor": 1.0, "notes": [],
            "trial": trial, "walk_start_stamp": float(walk_start), "exit": proc.returncode}


def contract_segments():
    from marcha_common import contract
    return contract.SEGMENTS


def _estimate_series(trial: str):
    """(stamps s (M,), {joint: (M,) rad}) of a trial's estimate (estimate.csv or bag/)."""
    csv_path = os.path.join(trial, "estimate.csv")
    if os.path.isfile(csv_path):
        from imu_driver.simulation.ground_truth import read_ground_truth_csv
        return read_ground_truth_csv(csv_path)
    from validation.bag_reader import BagReader
    from validation.bag_types import decode_messages
    msgs = decode_messages("sensor_msgs/msg/JointState",
                           [m.data for m in BagReader(os.path.join(trial, "bag")).messages(topics=["/joint_angles"])])
    stamps = np.array([m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 for m in msgs])
    names = list(msgs[0].name) if msgs else []
    pos = np.array([list(m.position) for m in msgs], dtype=float).reshape(len(msgs), len(names))
    return stamps, {n: pos[:, i] for i, n in enumerate(names)}


def hip3d_per_minute(results: list, minutes: int) -> dict:
    """RMSE (deg) of the 3D hip angles per minute of walking, per joint: list per minute of
    per-subject values (NaN where the estimate was invalid all minute)."""
    from imu_driver.simulation.ground_truth import read_ground_truth_csv
    out = {}
    for r in results:
        try:
            est_t, est = _estimate_series(r["trial"])
            ref_t, ref = read_ground_truth_csv(os.path.join(r["trial"], "reference.csv"))
        except Exception as exc:  # noqa: BLE001 - a trial that cannot be read is reported, not fatal
            print(f"subject {r['seed']}: 3D hip per minute not computed: {exc}", file=sys.stderr)
            continue
        for joint in ("hip_adduction_r", "hip_rotation_r", "hip_adduction_l", "hip_rotation_l"):
            if joint not in est or joint not in ref:
                continue
            err = np.degrees(est[joint] - np.interp(est_t, ref_t, ref[joint]))
            per = out.setdefault(joint, [[] for _ in range(minutes)])
            share = out.setdefault(joint + " valid", [[] for _ in range(minutes)])
            for m in range(minutes):
                sel = (est_t >= r["walk_start_stamp"] + 60.0 * m) & (est_t < r["walk_start_stamp"] + 60.0 * (m + 1))
                e = err[sel][np.isfinite(err[sel])]
                per[m].append(float(np.sqrt(np.mean(e ** 2))) if e.size else math.nan)
                share[m].append(e.size / max(int(sel.sum()), 1))
    return out


def print_hip3d(per_minute: dict, minutes: int) -> None:
    if not per_minute:
        return
    print("\n3D hip RMSE (deg) per minute of walking, mean / worst over subjects (zero lag; valid samples only)")
    print(f"{'joint':18s} " + " ".join(f"{f'min {m + 1}':>13s}" for m in range(minutes)))
    for joint, per in per_minute.items():
        if joint.endswith(" valid"):
            continue
        cells = []
        for vals in per:
            v = np.asarray(vals, dtype=float)
            cells.append(f"{np.nanmean(v):5.2f} / {np.nanmax(v):5.2f}" if np.isfinite(v).any() else "       -     ")
        print(f"{joint:18s} " + " ".join(f"{c:>13s}" for c in cells))
        shares = [100.0 * float(np.mean(v)) for v in per_minute[joint + " valid"]]
        print(f"{'  valid %':18s} " + " ".join(f"{x:13.1f}" for x in shares))
    last = [np.asarray(per[-1], dtype=float) for j, per in per_minute.items() if not j.endswith(" valid")]
    worst_mean = max(float(np.nanmean(v)) for v in last if np.isfinite(v).any()) if last else math.nan
    print(f"after {minutes} min: worst mean RMSE {worst_mean:.2f} deg "
          f"({'meets' if worst_mean <= 4.0 else 'does NOT meet'} the 4 deg target)")


def print_tables(study) -> dict:
    """Per joint: mean and worst over subjects, and an RMSE histogram; returns the values."""
    from marcha_common import contract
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


def print_headings(results: list, segments) -> dict:
    """Sensor-to-segment heading error (deg) per segment, median and worst over subjects, and
    the calibration's own uncertainty (mean) beside it."""
    out = {}
    print("\nsensor-to-segment heading error (deg) and the calibration's stated uncertainty (deg, mean)")
    print(f"{'segment':10s} {'median':>7s} {'worst':>7s} {'stated':>7s}  methods")
    for seg in segments:
        e = [r["heading_error_deg"][seg] for r in results if seg in r.get("heading_error_deg", {})]
        if not e:
            continue
        u = [r["uncertainty_deg"][seg] for r in results if seg in r.get("uncertainty_deg", {})]
        methods = sorted({r["method"].get(seg, "?") for r in results})
        out[seg] = {"median": float(np.median(e)), "worst": float(np.max(e))}
        print(f"{seg:10s} {np.median(e):7.2f} {np.max(e):7.2f} {np.mean(u) if u else float('nan'):7.2f}  "
              f"{','.join(methods)}")
    allv = [v for r in results for v in r.get("heading_error_deg", {}).values()]
    if allv:
        print(f"{'all':10s} {np.median(allv):7.2f} {np.max(allv):7.2f}")
    # Whether the stated σ is honest: the share of leg segments within 1, 2 and 3 of it
    # (a normal error: 0.68, 0.95, 0.997).
    pairs = [(r["heading_error_deg"][s], r["uncertainty_deg"][s]) for r in results
             for s in r.get("heading_error_deg", {}) if s != "pelvis" and s in r.get("uncertainty_deg", {})]
    if pairs:
        e, u = np.asarray(pairs).T
        shares = [float(np.mean(e <= k * u)) for k in (1, 2, 3)]
        out["coverage_1_2_3_sigma"] = shares
        print("leg segments within 1, 2, 3 stated σ: " + " / ".join(f"{v:.2f}" for v in shares))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0, help="first subject seed")
    ap.add_argument("--mode", choices=("reprocess", "live"), default="reprocess",
                    help="reprocess: offline pipeline on simulated raw bags (default); live: the live graph "
                         "(validation demo, real time, one subject at a time)")
    ap.add_argument("--walk", type=float, default=60.0, help="walking time per subject, s")
    ap.add_argument("--walk-min", type=float, default=0.0, help="walking time per subject, minutes (overrides --walk)")
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r", help="comma list or 'all'")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--out", default=os.path.join(REPO, "benchmarks", "out", "accuracy"))
    ap.add_argument("--realism", nargs="?", const="typical", default="off",
                    help="gait realism of the simulated subjects: off (default), typical (the flag alone), or a "
                         "comma list of soft_tissue, impacts, fast_swing, knee_coupling, curved_walking")
    ap.add_argument("--protocol", choices=("full", "standing_walking", "thesis"), default="full",
                    help="what the simulated subjects do before walking: the full protocol, standing still only, "
                         "or the thesis's standing + hip abduction (reprocess mode)")
    ap.add_argument("--walkway", type=float, default=None,
                    help="straight walking between turns, m (default: each subject's own, 8-12 m); "
                         "--walk 10 --walkway 4 is a short lab recording: 4-5 strides per leg, a 180° turn")
    ap.add_argument("--rate", type=float, default=100.0,
                    help="the simulated boards' sample rate, Hz (reprocess mode)")
    ap.add_argument("--smooth", action="store_true",
                    help="reprocess with the offline smoother (reprocess --smooth) instead of the causal EKF")
    ap.add_argument("--no-thesis", action="store_true",
                    help="skip the side-by-side row of the thesis's algorithm as published")
    args = ap.parse_args()
    from marcha_common import contract
    from imu_driver.simulation.realism import GaitRealism
    from validation.study import run_study

    try:
        realism = GaitRealism.parse(args.realism)
    except ValueError as exc:
        ap.error(f"--realism: {exc}")

    segments = contract.SEGMENTS if args.segments == "all" else tuple(args.segments.split(","))
    if args.walk_min > 0:
        args.walk = 60.0 * args.walk_min
    minutes = int(args.walk // 60.0)
    live = args.mode == "live"
    if live and args.walkway is not None:
        ap.error("--walkway: reprocess mode only")
    if live and args.smooth:
        ap.error("--smooth: reprocess mode only")
    if live and args.rate != 100.0:
        ap.error("--rate: reprocess mode only")
    if live:
        args.no_thesis = True
    if args.protocol != "full":
        args.no_thesis = True   # the thesis's published algorithm needs the protocol's phases
    study_dir = os.path.join(os.path.abspath(args.out), "trials")
    # A run owns its output folders: a previous run's bags and trials would be refused (a bag
    # directory is never overwritten) or scored with this run's.
    import shutil
    for sub in ("trials", "thesis_trials", "raw", "study", "thesis_study", "live"):
        shutil.rmtree(os.path.join(os.path.abspath(args.out), sub), ignore_errors=True)
    os.makedirs(study_dir, exist_ok=True)
    seeds = list(range(args.seed, args.seed + args.subjects))
    t0 = time.monotonic()
    failed = {}
    results = []
    with ProcessPoolExecutor(max_workers=1 if live else args.jobs) as pool:
        thesis_dir = "" if args.no_thesis else os.path.join(os.path.abspath(args.out), "thesis_trials")
        if live:
            live_dir = os.path.join(os.path.abspath(args.out), "live")
            os.makedirs(live_dir, exist_ok=True)
            futs = {pool.submit(run_subject_live, s, segments, args.walk, study_dir, live_dir,
                                args.realism): s for s in seeds}
        else:
            futs = {pool.submit(run_subject, s, segments, args.walk, study_dir, thesis_dir, args.realism,
                                args.protocol, args.walkway, args.smooth, args.rate): s
                    for s in seeds}
        for k, fut in enumerate(as_completed(futs), 1):
            s = futs[fut]
            try:
                r = fut.result()
                results.append(r)
                print(f"[{k}/{len(seeds)}] subject {s}: {'ran live' if live else 'reprocessed'} in "
                      f"{r['seconds']:.1f} s ({r['realtime_factor']:.1f}x real time)", file=sys.stderr, flush=True)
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
          f"{args.walk:g} s walking each" + (f" ({args.walkway:g} m between turns)" if args.walkway else "")
          + f", segments {', '.join(segments)}"
          + (f", realism {realism.describe()}" if realism.enabled else "")
          + (", offline smoother" if args.smooth else "") + (f", {args.rate:g} Hz" if args.rate != 100.0 else "")
          + f"; {time.monotonic() - t0:.0f} s wall")
    if live:
        print("\n== marcha, live graph (validation demo: virtual CAN, bridges, calibration, EKFs, joint angles, "
              "recorder; real time) ==")
    else:
        print("\n== marcha (calibration, EKF and joint-angle cores, via validation.pipeline) ==")
    per = print_tables(study)
    headings = print_headings(results, segments) if not live else {}
    hip3d = hip3d_per_minute(sorted(results, key=lambda r: r["seed"]), minutes) if minutes >= 1 else {}
    print_hip3d(hip3d, minutes)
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
        json.dump({"mode": args.mode, "walk_s": args.walk, "walkway_m": args.walkway, "realism": realism.describe(),
                   "smooth": args.smooth, "rate_hz": args.rate,
                   "seeds": seeds,
                   "failed": failed, "per_joint": per,
                   "thesis_per_joint": thesis, "hip3d_rmse_per_minute": hip3d, "protocol": args.protocol,
                   "heading_error_deg": headings,
                   "per_subject": {r["seed"]: {"heading_error_deg": r.get("heading_error_deg"),
                                               "method": r.get("method"), "uncertainty_deg": r.get("uncertainty_deg")}
                                   for r in results}}, fh, indent=1)
    print(f"\nstudy report: {os.path.join(os.path.abspath(args.out), 'study', 'study.md')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
