#!/usr/bin/env python3
"""Simulated subject: generation speed and how its signals compare with published ranges.

Prints three tables:
1. generation time of a session (minutes of walking x segments at 100 Hz);
2. per subject: height, cadence, speed, stride length, knee peak swing flexion and
   loading bump, hip range, ankle push-off, pelvis forward speed range within strides,
   stance-foot slip;
3. per segment (pooled over subjects, straight walking): 99th percentile of |gyro| and
   of the free acceleration |specific force - g| (world), and the share of samples an MPU-6050 saturates at its power-on
   ranges (±2 g, ±250 °/s) and at ±8 g / ±1000 °/s.

With ``--realism`` (alone: ``typical``; see ``imu_driver.simulation.realism``) the same
tables for subjects with the gait realism options, and a fourth: per segment, the median
and largest peak of |specific force| around each initial contact (g), the share of those
contacts an MPU-6050 at ±8 g clips, and the 99th percentile of |gyro| in swing (rad/s).

Usage: python benchmarks/sim_realism.py [--subjects 4] [--minutes 10] [--realism [SPEC]]
"""
import argparse
import time

import numpy as np

from marcha_common.contract import SEGMENTS
from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
from imu_driver.simulation.realism import GaitRealism

# Published reference ranges (adults, self-selected speed) for the table's last column.
REFERENCE = {
    "cadence": "100-120 steps/min (Perry & Burnfield 2010)",
    "speed": "1.2-1.5 m/s (Perry & Burnfield 2010; Bohannon 1997)",
    "knee_peak": "55-70 deg swing (Kadaba 1990)",
    "knee_bump": "10-25 deg loading response (Kadaba 1990)",
    "gyro_shank": "~300-450 deg/s swing peak (Aminian 2002; Tong & Granat 1999)",
}


def straight_strides(ses, side):
    ic = ses.events[f"initial_contact_{side}"]
    straight = [p for p in ses.phases if p.name == "straight"]
    out = []
    for a, b in zip(ic[:-1], ic[1:]):
        if any(p.start_s <= a and b <= p.end_s for p in straight):
            out.append(np.flatnonzero((ses.t >= a) & (ses.t < b)))
    return out


def contact_peaks(ses, seg, model, walk_idx, out):
    """Peak |specific force| (g) in 0-60 ms after each initial contact of the segment's side,
    whether the board at ``model``'s range clipped there, and |gyro| (rad/s) in swing."""
    side = seg[-1] if seg != "pelvis" else None
    contacts = np.concatenate([ses.events[f"initial_contact_{s}"] for s in (("r", "l") if side is None else (side,))])
    acc = np.linalg.norm(ses.accel[seg], axis=1) / 9.80665
    counts, _ = model.measure(ses, seg)
    full = np.any((counts == 32767) | (counts == -32768), axis=1)
    peaks, clipped = [], []
    for t_e in contacts:
        win = (ses.t >= t_e) & (ses.t < t_e + 0.06)
        if win.any():
            peaks.append(acc[win].max())
            clipped.append(bool(full[win].any()))
    out["peak"].append(np.asarray(peaks))
    out["clipped"].append(np.asarray(clipped, dtype=float))
    swing = np.zeros(ses.t.size, dtype=bool)
    for s in ("r", "l") if side is None else (side,):
        for t_off in ses.events[f"toe_off_{s}"]:
            nxt = ses.events[f"initial_contact_{s}"]
            nxt = nxt[nxt > t_off]
            if nxt.size:
                swing |= (ses.t >= t_off) & (ses.t < nxt[0])
    swing[np.setdiff1d(np.arange(ses.t.size), walk_idx)] = False
    out["swing"].append(np.linalg.norm(ses.gyro[seg][swing], axis=1))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--realism", nargs="?", const="typical", default="off",
                    help="gait realism: off (default), typical (the flag alone) or a comma list of components")
    args = ap.parse_args()
    try:
        realism = GaitRealism.parse(args.realism)
    except ValueError as exc:
        ap.error(f"--realism: {exc}")
    if realism.enabled:
        print(f"gait realism: {realism.describe()}\n")

    print("## Generation time (100 Hz, all 7 segments)")
    print("| walk | segments | samples | wall s | CPU s |\n|---|---|---|---|---|")
    t_start, c_start = time.perf_counter(), time.process_time()
    big = simulate_session(draw_subject(0), rate_hz=100.0, segments=SEGMENTS, walk_s=60.0 * args.minutes, seed=0,
                           realism=realism)
    gen_s, cpu_s = time.perf_counter() - t_start, time.process_time() - c_start
    print(f"| {args.minutes:.0f} min | 7 | {big.t.size} | {gen_s:.1f} | {cpu_s:.1f} |")

    print("\n## Per subject (2 min of walking each)")
    print("| seed | height m | cadence /min | speed m/s | stride m | knee peak ° | knee bump ° | hip range ° "
          "| ankle min ° | pelvis v min-max m/s | stance foot slip m/s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    pooled = {seg: {"gyro": [], "acc": []} for seg in SEGMENTS}
    sat = {seg: [0, 0, 0] for seg in SEGMENTS}
    impacts = {}
    for seed in range(1, args.subjects + 1):
        sub = draw_subject(seed)
        ses = simulate_session(sub, rate_hz=100.0, segments=SEGMENTS, walk_s=120.0, seed=seed, realism=realism)
        strides = straight_strides(ses, "r")
        dur = np.mean([s.size for s in strides]) / ses.rate_hz
        knee = [np.degrees(ses.joint_angles["knee_flexion_r"][s]) for s in strides]
        hip = [np.degrees(ses.joint_angles["hip_flexion_r"][s]) for s in strides]
        ankle = [np.degrees(ses.joint_angles["ankle_dorsiflexion_r"][s]) for s in strides]
        p = ses.position["pelvis"]
        v = np.linalg.norm(np.gradient(p, 1.0 / ses.rate_hz, axis=0)[:, :2], axis=1)
        stride_len = np.median([np.linalg.norm(p[s[-1], :2] - p[s[0], :2]) * s.size / (s.size - 1) for s in strides])
        vmin = np.median([v[s].min() for s in strides])
        vmax = np.median([v[s].max() for s in strides])
        fv = np.linalg.norm(np.gradient(ses.position["foot_r"], 1.0 / ses.rate_hz, axis=0)[:, :2], axis=1)
        slip = np.median([fv[s[int(0.2 * s.size):int(0.4 * s.size)]].max() for s in strides])
        print(f"| {seed} | {sub.height_m:.2f} | {120.0 / dur:.0f} | {stride_len / dur:.2f} | {stride_len:.2f} "
              f"| {np.median([k[int(0.6 * k.size):].max() for k in knee]):.1f} "
              f"| {np.median([k[int(0.05 * k.size):int(0.25 * k.size)].max() for k in knee]):.1f} "
              f"| {np.median([h.max() - h.min() for h in hip]):.1f} | {np.median([a.min() for a in ankle]):.1f} "
              f"| {vmin:.2f}-{vmax:.2f} | {slip:.3f} |")
        walk_idx = np.concatenate(strides)
        narrow = Mpu6050Model(accel_range_g=2, gyro_range_dps=250, seed=seed)
        wide = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=seed)
        for seg in SEGMENTS:
            pooled[seg]["gyro"].append(np.degrees(np.linalg.norm(ses.gyro[seg][walk_idx], axis=1)))
            free = ses.sensor_orientation[seg][walk_idx].apply(ses.accel[seg][walk_idx]) - [0, 0, ses.gravity_mps2]
            pooled[seg]["acc"].append(np.linalg.norm(free, axis=1))
            for k, model in ((0, narrow), (1, wide)):
                a, g = model.measure(ses, seg)
                full = (np.abs(a[walk_idx].astype(int)) >= 32767) | (np.abs(g[walk_idx].astype(int)) >= 32767)
                clipped = full.any(axis=1)
                sat[seg][k] += int(clipped.sum())
            sat[seg][2] += walk_idx.size
            if realism.enabled:
                contact_peaks(ses, seg, wide, walk_idx, impacts.setdefault(seg, {"peak": [], "clipped": [],
                                                                                 "swing": []}))

    print("\n## Per segment, straight walking, pooled")
    print("| segment | gyro p99 °/s | gyro max °/s | free acc p99 m/s² | free acc max m/s² "
          "| saturated ±2g/250 | saturated ±8g/1000 |")
    print("|---|---|---|---|---|---|---|")
    for seg in SEGMENTS:
        g = np.concatenate(pooled[seg]["gyro"])
        a = np.concatenate(pooled[seg]["acc"])
        print(f"| {seg} | {np.percentile(g, 99):.0f} | {g.max():.0f} | {np.percentile(a, 99):.1f} | {a.max():.1f} "
              f"| {100.0 * sat[seg][0] / sat[seg][2]:.1f} % | {100.0 * sat[seg][1] / sat[seg][2]:.2f} % |")
    if impacts:
        print("\n## Per segment, around initial contacts (0-60 ms after, the contacting side; pelvis both), "
              "and in swing")
        print("| segment | peak |a| median g | peak |a| max g | contacts clipped at ±8 g | swing gyro p99 rad/s |")
        print("|---|---|---|---|---|")
        for seg in SEGMENTS:
            d = impacts[seg]
            peak = np.concatenate(d["peak"])
            clipped = 100.0 * np.mean(np.concatenate(d["clipped"]))
            print(f"| {seg} | {np.median(peak):.1f} | {peak.max():.1f} | {clipped:.0f} % "
                  f"| {np.percentile(np.concatenate(d['swing']), 99):.1f} |")
    print("\nReferences:", "; ".join(f"{k}: {v}" for k, v in REFERENCE.items()))


if __name__ == "__main__":
    main()
