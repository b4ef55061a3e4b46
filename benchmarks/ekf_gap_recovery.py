#!/usr/bin/env python3
"""Is the published uncertainty honest after a gap in the IMU stream? (offline, simulator)

    python benchmarks/ekf_gap_recovery.py [--subjects 3] [--gap-s 2] [--gaps 6] [--rate 100]

Per random subject (``imu_driver.simulation``: the calibration protocol, then walking with
turns), the MPU-6050 model's samples of the right leg and pelvis go through the EKF core
(``ekf_fusion.filter``) with every segment's stream cut for ``--gap-s`` at ``--gaps``
instants spread over the walk (all boards at once, as a bus-off does), then through
``SegmentFrame`` (true mounting) and the joint-angle core with the EKF's inclination
sigma, NaN where the 1-sigma uncertainty exceeds ``--max-sigma-deg`` (the node's
``max_uncertainty_deg``). Printed per joint: sagittal values more than 10° from the truth
while published valid (must be 0), their share, the time from the end of each gap to the
first valid value (mean / max), and the RMSE of valid values in the 3 s after the gaps.
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SAGITTAL_JOINT_NAMES
from marcha_common.rotations import rotation_from_wxyz, rotation_to_wxyz


def simulate(seed, rate, walk_s):
    from imu_driver.simulation import draw_subject, simulate_session
    subject = draw_subject(seed)
    return simulate_session(subject, rate_hz=rate, segments=RIGHT_LEG_SEGMENTS, walk_s=walk_s, seed=seed)


def through_ekf_with_gaps(session, seed, gaps, params=None):
    """segment -> (q_world_segment (N,4) NaN where not published, inclination sigma (N,) rad)."""
    from ekf_fusion.filter import run_filter_batch
    from ekf_fusion.segment_frame import SegmentFrame
    from imu_driver.simulation.mpu6050 import Mpu6050Model
    model = Mpu6050Model(seed=seed)
    static = session.phase("static")
    t_ref = 0.5 * (static.start_s + static.end_s)
    i_ref = int(np.argmin(np.abs(session.t - t_ref)))
    keep = np.ones(len(session.t), bool)
    for t0, t1 in gaps:
        keep &= ~((session.t >= t0) & (session.t < t1))
    out = {}
    for seg in session.segments:
        acc_c, gyr_c = model.measure(session, seg, noise_seed=seed)
        acc, gyr = model.counts_to_si(acc_c, gyr_c)
        idx = np.flatnonzero(keep)
        res = run_filter_batch(session.t[idx], gyr[idx], acc[idx], params)
        q = np.full((len(session.t), 4), np.nan)
        cov = np.full((len(session.t), 3, 3), np.nan)
        q[idx] = np.where(res.valid[:, None], res.q, np.nan)
        cov[idx] = res.attitude_cov_world
        frame = SegmentFrame(session.mounting[seg], t_ref)
        frame.resolve_with(rotation_from_wxyz(q[i_ref]))
        ok = np.all(np.isfinite(q), axis=1)
        world = np.full_like(q, np.nan)
        world[ok] = rotation_to_wxyz(frame.world_from_segment(q[ok]))
        # inclination sigma as the joint-angle node takes it: about world x / y (a rotation
        # about z leaves those two variances' maximum nearly unchanged)
        sig = np.sqrt(np.maximum(cov[:, 0, 0], cov[:, 1, 1]))
        out[seg] = (world, sig)
    return out


def evaluate(session, ori, gaps, max_sigma):
    from joint_angles.core import JointAngleEstimator
    from joint_angles.pairing import suppress_uncertain
    est = JointAngleEstimator(session.segments)
    quats = {s: v[0] for s, v in ori.items()}
    sig = {s: v[1] for s, v in ori.items()}
    present = np.any([np.all(np.isfinite(q), axis=1) for q in quats.values()], axis=0)
    idx = np.flatnonzero(present)
    res = est.update_batch_wxyz(session.t[idx], {s: q[idx] for s, q in quats.items()},
                                {s: v[idx] for s, v in sig.items()})
    angles, _, _ = suppress_uncertain(res.angles, res.sigma, res.valid, max_sigma)
    t = session.t[idx]
    rows = {}
    walk = session.phase("walk")
    for j, name in enumerate(res.names):
        if name not in SAGITTAL_JOINT_NAMES:
            continue
        truth = session.joint_angles[name][idx]
        err = np.degrees(angles[:, j] - truth)
        in_walk = (t >= walk.start_s + 5.0) & (t <= walk.end_s)
        valid = np.isfinite(err) & in_walk
        far = valid & (np.abs(np.nan_to_num(err)) > 10.0)
        rec, post = [], []
        for _t0, t1 in gaps:
            after = np.flatnonzero((t >= t1) & np.isfinite(err))
            rec.append(t[after[0]] - t1 if len(after) else math.inf)
            w = (t >= t1) & (t < t1 + 3.0) & np.isfinite(err)
            post.append(err[w])
        post = np.concatenate(post) if post else np.zeros(0)
        rows[name] = dict(far=int(far.sum()), valid=int(valid.sum()), rec_mean=float(np.mean(rec)),
                          rec_max=float(np.max(rec)),
                          post_rmse=float(np.sqrt(np.mean(post ** 2))) if len(post) else math.nan,
                          post_valid=len(post), max_err=float(np.nanmax(np.abs(np.where(valid, err, np.nan)))))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=3)
    ap.add_argument("--seed0", type=int, default=1)
    ap.add_argument("--gap-s", type=float, default=2.0)
    ap.add_argument("--gaps", type=int, default=6)
    ap.add_argument("--walk-s", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--max-sigma-deg", type=float, default=15.0)
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="an EkfParameters field (SI units), e.g. reacquire_max_s=3; repeatable")
    args = ap.parse_args()
    from ekf_fusion.filter import EkfParameters
    params = EkfParameters(**{k: float(v) for k, v in (a.split("=", 1) for a in args.param)})
    total = {}
    print(f"EKF gap recovery: {args.subjects} subjects, {args.gaps} gaps of {args.gap_s:g} s in {args.walk_s:g} s "
          f"of walking, {args.rate:g} Hz, NaN above {args.max_sigma_deg:g}°; EKF parameters changed: "
          f"{', '.join(args.param) or 'none'}", flush=True)
    print("| subject | joint | >10° off while valid | max |err| valid ° | time to valid after a gap s mean / max | "
          "RMSE valid 3 s after gaps ° (n) |")
    print("|---|---|---|---|---|---|")
    for i in range(args.subjects):
        seed = args.seed0 + i
        session = simulate(seed, args.rate, args.walk_s)
        walk = session.phase("walk")
        span = walk.end_s - walk.start_s - 10.0
        starts = walk.start_s + 6.0 + np.arange(args.gaps) * span / args.gaps
        gaps = [(float(s), float(s + args.gap_s)) for s in starts]
        ori = through_ekf_with_gaps(session, seed, gaps, params)
        rows = evaluate(session, ori, gaps, math.radians(args.max_sigma_deg))
        for name, r in rows.items():
            print(f"| {seed} | {name} | {r['far']} of {r['valid']} | {r['max_err']:.1f} | "
                  f"{r['rec_mean']:.2f} / {r['rec_max']:.2f} | {r['post_rmse']:.2f} ({r['post_valid']}) |", flush=True)
            t = total.setdefault(name, [0, 0, [], []])
            t[0] += r["far"]
            t[1] += r["valid"]
            t[2].append(r["rec_mean"])
            t[3].append(r["rec_max"])
    for name, (far, valid, rm, rx) in total.items():
        print(f"| all | {name} | {far} of {valid} | | {np.mean(rm):.2f} / {np.max(rx):.2f} | |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
