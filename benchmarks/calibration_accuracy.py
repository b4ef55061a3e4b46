#!/usr/bin/env python3
"""Accuracy of the anatomical calibration (q_segment_sensor) on simulated subjects.

    python benchmarks/calibration_accuracy.py [--subjects 20] [--seed 0] [--signals measured|true]

Per subject (``imu_driver.simulation``): ``draw_subject`` (random body, protocol habits
and mountings: ±30° per axis times one of the 24 axis permutations), the calibration
protocol on all seven segments, and, with ``--signals measured`` (default), each
board's MPU-6050 errors, noise, DLPF and quantisation (``Mpu6050Model``). Each board
is first sensor-calibrated from its own simulated six-position recording
(``calibration.sensor_model``), as in the lab. Then ``calibration.anatomical.calibrate``
with phases detected from the data. Error of the recovered q_segment_sensor against
the truth, split by ``imu_driver.rotations.inclination_heading_error_deg`` into
inclination and heading (about the segment's vertical), per segment; median and worst
over the subjects. Refused calibrations are counted and listed (not scored).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for pkg in ("imu_driver", "calibration"):
    sys.path.insert(0, os.path.join(REPO, "src", pkg))

from calibration.anatomical import CalibrationError, calibrate  # noqa: E402
from calibration.sensor_model import fit_six_position, positions_from_stream  # noqa: E402
from imu_driver.contract import SEGMENTS  # noqa: E402
from imu_driver.rotations import inclination_heading_error_deg, rotation_to_wxyz  # noqa: E402
from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session  # noqa: E402


def measured_signals(session, model, seed):
    gyro, accel = {}, {}
    for seg in session.segments:
        rec = model.simulate_six_position(seed=seed, segment=seg, gravity_mps2=session.gravity_mps2)
        a6, g6 = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        fit = fit_six_position(positions_from_stream(a6, g6, rec.rate_hz), g=session.gravity_mps2)
        ac, gc = model.measure(session, seg, noise_seed=seed)
        accel[seg], gyro[seg] = fit.apply(*model.counts_to_si(ac, gc))
    return gyro, accel


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--signals", choices=("measured", "true"), default="measured")
    args = ap.parse_args()
    inc = {s: [] for s in SEGMENTS}
    head = {s: [] for s in SEGMENTS}
    refused = Counter()
    signed = {s: [] for s in SEGMENTS}
    t0 = time.monotonic()
    for k in range(args.subjects):
        seed = args.seed + k
        subject = draw_subject(seed)
        session = simulate_session(subject, rate_hz=100.0, segments=SEGMENTS, walk_s=2.0, seed=seed)
        if args.signals == "measured":
            gyro, accel = measured_signals(session, Mpu6050Model(accel_range_g=8, gyro_range_dps=1000,
                                                                 seed=seed), seed)
        else:
            gyro, accel = session.gyro, session.accel
        try:
            cal = calibrate(session.t, gyro, accel, SEGMENTS)
        except CalibrationError as exc:
            refused[exc.reason.split(":")[0] + ": " + exc.reason.split(":")[1].split("(")[0].strip()
                    if ":" in exc.reason else exc.reason] += 1
            print(f"subject {seed}: refused: {exc}", file=sys.stderr)
            continue
        for s in SEGMENTS:
            i, h = inclination_heading_error_deg(cal.segment_from_sensor[s], session.mounting[s])
            inc[s].append(float(i))
            head[s].append(float(h))
            e = rotation_to_wxyz(cal.segment_from_sensor[s] * session.mounting[s].inv())
            signed[s].append(float(np.degrees(2.0 * np.arctan2(e[3], e[0]))))
    n_ok = len(inc["pelvis"])
    print(f"Anatomical calibration accuracy: {n_ok}/{args.subjects} subjects calibrated "
          f"(signals: {args.signals}; seeds {args.seed}..{args.seed + args.subjects - 1}; "
          f"{time.monotonic() - t0:.0f} s)")
    print(f"{'segment':<9} {'inclination (deg)':>20} {'heading (deg)':>20}")
    print(f"{'':<9} {'median':>10} {'worst':>9} {'median':>10} {'worst':>9}")
    for s in SEGMENTS:
        if inc[s]:
            print(f"{s:<9} {np.median(inc[s]):10.2f} {np.max(inc[s]):9.2f} {np.median(head[s]):10.2f} "
                  f"{np.max(head[s]):9.2f}")
    if n_ok:
        all_i = np.concatenate([inc[s] for s in SEGMENTS])
        all_h = np.concatenate([head[s] for s in SEGMENTS])
        print(f"{'all':<9} {np.median(all_i):10.2f} {np.max(all_i):9.2f} {np.median(all_h):10.2f} "
              f"{np.max(all_h):9.2f}")
    if n_ok:
        # What a joint sees: the difference of the two segments' signed heading errors.
        print("heading error difference across a joint (deg): the part that reaches the joint angle")
        print(f"{'joint':<9} {'median':>10} {'worst':>9}")
        for side in ("r", "l"):
            for joint, (a, b) in (("hip", ("pelvis", f"thigh_{side}")), ("knee", (f"thigh_{side}", f"shank_{side}")),
                                  ("ankle", (f"shank_{side}", f"foot_{side}"))):
                d = np.abs(np.angle(np.exp(1j * np.radians(np.subtract(signed[a], signed[b])))))
                d = np.degrees(d)
                print(f"{joint + '_' + side:<9} {np.median(d):10.2f} {np.max(d):9.2f}")
    for reason, n in refused.most_common():
        print(f"refused {n}x: {reason}")


if __name__ == "__main__":
    main()
