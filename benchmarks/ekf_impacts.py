#!/usr/bin/env python3
"""Inclination RMSE of the marcha EKF against VQF on a foot-worn IMU in simulated walking.

    python benchmarks/ekf_impacts.py [--seeds 0,1,2] [--walk 30] [--rate 200] [--impact 5,17]
        [--accel-range-g 16] [--gyro-range-dps 2000] [--methods ekf,vqf,...]

Signals: ``ekf_fusion/test/ekf_test_signals.foot_walking`` — fast swings (~10 rad/s), a
5-17 g heel-strike transient per stride, soft-tissue wobble, gyro scale error and bias, a
±16 g / ±2000 °/s sensor that clips (``--accel-range-g 8 --gyro-range-dps 1000``: the MPU-6050
as the marcha firmware sets it); the EKF is told the same full scale. Error: inclination of the
estimate against the truth,
RMS over the walking samples after the first 5 s (the filters' start is not the question),
and the worst 2-s window (the "episode" size). All filters run causally from the first
sample except the acausal ones (smoother, offline VQF).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "src", "ekf_fusion"))
sys.path.insert(0, os.path.join(REPO, "src", "ekf_fusion", "test"))
sys.path.insert(0, os.path.join(REPO, "src", "imu_driver"))

from ekf_fusion.filter import EkfParameters, ensure_compiled, run_filter  # noqa: E402
from ekf_test_signals import foot_walking, inclination_error_deg  # noqa: E402

RANGES = dict(gyro_range=np.radians(2000.0), accel_range=16 * 9.80665)   # set from the arguments in main()


def run_vqf(t, gyr, acc, rate):
    from vqf import VQF
    return VQF(1.0 / rate).updateBatch(np.ascontiguousarray(gyr), np.ascontiguousarray(acc))["quat6D"]


def run_offline_vqf(t, gyr, acc, rate):
    from vqf import offlineVQF
    return offlineVQF(np.ascontiguousarray(gyr), np.ascontiguousarray(acc), None, 1.0 / rate)["quat6D"]


def run_smoother(t, gyr, acc, rate):
    from ekf_fusion.smoother import smooth_filter_batch
    return smooth_filter_batch(t, gyr, acc, EkfParameters(**RANGES)).q


METHODS = {
    "ekf": lambda t, g, a, r: run_filter(t, g, a, EkfParameters(**RANGES)),
    "vqf": run_vqf,
    "ekf_smoother": run_smoother,
    "offline_vqf": run_offline_vqf,
}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seeds", default="0,1,2,3")
    ap.add_argument("--walk", type=float, default=30.0, help="walking duration per seed (s)")
    ap.add_argument("--rate", type=float, default=200.0, help="sample rate (Hz)")
    ap.add_argument("--impact", default="5,17", help="heel-strike peak range (g)")
    ap.add_argument("--accel-range-g", type=float, default=16.0, help="accelerometer full scale (g)")
    ap.add_argument("--gyro-range-dps", type=float, default=2000.0, help="gyro full scale (°/s)")
    ap.add_argument("--methods", default=",".join(METHODS))
    args = ap.parse_args(argv)
    RANGES.update(gyro_range=np.radians(args.gyro_range_dps), accel_range=args.accel_range_g * 9.80665)
    methods = [m for m in args.methods.split(",") if m]
    bad = [m for m in methods if m not in METHODS]
    if bad:
        print(f"unknown method(s) {bad}; choose from {', '.join(METHODS)}", file=sys.stderr)
        return 2
    lo, hi = (float(v) for v in args.impact.split(","))
    print(f"EKF kernel ready in {ensure_compiled():.1f} s", file=sys.stderr)
    rows, cost = [], {m: [0.0, 0] for m in methods}
    for seed in (int(s) for s in args.seeds.split(",")):
        t, gyr, acc, truth, info = foot_walking(args.walk, args.rate, seed=seed, impact_g=(lo, hi),
                                                accel_range_g=args.accel_range_g, gyro_range_dps=args.gyro_range_dps)
        scored = info["walking"] & (t > t[np.argmax(info["walking"])] + 5.0)
        row = [f"seed {seed} ({int(info['accel_clipped'].sum())} clipped)"]
        for m in methods:
            c0 = time.process_time()
            q = METHODS[m](t, gyr, acc, args.rate)
            cost[m][0] += time.process_time() - c0
            cost[m][1] += len(t)
            err = inclination_error_deg(q, truth)
            rms = float(np.sqrt(np.nanmean(err[scored] ** 2)))
            w = int(2.0 * args.rate)
            e2 = np.where(scored, err, np.nan) ** 2
            windows = [np.nanmean(e2[i:i + w]) for i in range(0, len(t) - w, w) if np.any(scored[i:i + w])]
            row.append((rms, float(np.sqrt(np.nanmax(windows)))))
        rows.append(row)
    print(f"Inclination RMSE / worst 2-s window (deg), simulated foot walking, {args.rate:.0f} Hz, "
          f"{args.walk:.0f} s, heel strikes {lo:.0f}-{hi:.0f} g, clipping at ±{args.accel_range_g:.0f} g / "
          f"±{args.gyro_range_dps:.0f} °/s")
    head = f"{'subject':<26}|" + "|".join(f"{m:>20}" for m in methods)
    print(head)
    print("-" * len(head))
    for r in rows:
        print(f"{r[0]:<26}|" + "|".join(f"{a:>12.2f} /{b:>6.2f}" for a, b in r[1:]))
    print("-" * len(head))
    means = [np.mean([r[1 + k][0] for r in rows]) for k in range(len(methods))]
    print(f"{'mean':<26}|" + "|".join(f"{v:>20.3f}" for v in means))
    print(f"{'µs per sample':<26}|" + "|".join(f"{1e6 * cost[m][0] / max(cost[m][1], 1):>20.2f}" for m in methods))
    return 0


if __name__ == "__main__":
    sys.exit(main())
