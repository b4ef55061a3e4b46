#!/usr/bin/env python3
"""Six-position sensor calibration: thesis min-max vs least squares vs imucal's Ferraris method.

    python benchmarks/calibration_sensor.py [--boards 20] [--seed 0] [--routine rolling|six-position]

Per board: ``Mpu6050Model.simulate_rolling`` (the lab's routine; ``--routine six-position``
the older ``simulate_six_position``: hand-held faces tilted ~0.7°, DLPF, noise,
quantisation, ±8 g / ±1000 °/s), faces found from the stream by
``calibration.sensor_model.positions_from_stream`` (the longest window of each face), then
each method on the faces alone (the joint fit with the turns: ``calibration_sensor_residuals.py``). Error of the
calibrated accelerometer against the board's TRUE error model (``BoardErrors``) over
500 random orientations of a still board: direction error of gravity (deg) and norm
error (m/s²); gyro bias error (°/s) against the true bias at the end of the recording.
Table: median and worst over the boards.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for pkg in ("imu_driver", "calibration"):
    sys.path.insert(0, os.path.join(REPO, "src", pkg))

from calibration.sensor_model import (FACES, SensorFit, fit_min_max,  # noqa: E402
                                      fit_six_position, positions_from_stream)
from imu_driver.simulation import Mpu6050Model  # noqa: E402

SEGS = ("pelvis", "thigh_r", "shank_r", "foot_r", "thigh_l", "shank_l", "foot_l")


def imucal_fit(positions, accel, gyro, rate_hz, g):
    """imucal's FerrarisCalibration on the same face windows (accelerometer part and gyro bias)."""
    from imucal import FerrarisCalibration
    from imucal.ferraris_calibration import FerrarisSignalRegions
    by = {p.face: p for p in positions}
    regions = {}
    name = {"x_up": "x_p", "x_down": "x_a", "y_up": "y_p", "y_down": "y_a", "z_up": "z_p", "z_down": "z_a"}
    for f, key in name.items():
        i0, i1 = by[f].window
        regions[f"acc_{key}"], regions[f"gyr_{key}"] = accel[i0:i1], gyro[i0:i1]
    # The six-position protocol has no 360° turns: give the static data as "rotations" so the
    # accelerometer part (which does not use them) can run; the gyro scale it yields is unused.
    for ax in "xyz":
        regions[f"acc_{ax}_rot"], regions[f"gyr_{ax}_rot"] = regions[f"acc_{ax}_p"], regions[f"gyr_{ax}_p"]
    cal = FerrarisCalibration(grav=g).compute(FerrarisSignalRegions(**regions), sampling_rate_hz=rate_hz,
                                              from_acc_unit="m/s^2", from_gyr_unit="rad/s")
    A = cal.K_a @ cal.R_a
    return SensorFit(np.asarray(cal.b_a, float), np.linalg.inv(A), np.asarray(cal.b_g, float), "imucal-ferraris")


def evaluate(fit, errors, true_bias, g, rng):
    v = rng.normal(size=(500, 3))
    true = g * v / np.linalg.norm(v, axis=1, keepdims=True)
    meas = true @ errors.accel_matrix.T + errors.accel_offset_mps2
    cal, _ = fit.apply(meas, np.zeros(3))
    cosang = np.sum(cal * true, axis=1) / (np.linalg.norm(cal, axis=1) * g)
    direction = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    norm = np.abs(np.linalg.norm(cal, axis=1) - g)
    bias = np.degrees(np.linalg.norm(fit.gyro_bias_rad_s - true_bias))
    return direction.max(), norm.max(), bias


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--boards", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--routine", default="rolling", choices=("rolling", "six-position"))
    args = ap.parse_args()
    methods = {"nominal (none)": None, "thesis min-max": "mm", "LS diagonal": "none", "LS full": "full",
               "LS auto": "auto", "imucal Ferraris": "imucal"}
    res = {m: [] for m in methods}
    chosen_full = 0
    rng = np.random.default_rng(args.seed)
    for b in range(args.boards):
        model = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=args.seed * 1000 + b)
        seg = SEGS[b % len(SEGS)]
        g = 9.81
        simulate = model.simulate_rolling if args.routine == "rolling" else model.simulate_six_position
        rec = simulate(seed=b, segment=seg, gravity_mps2=g)
        accel, gyro = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        positions = positions_from_stream(accel, gyro, rec.rate_hz)
        assert sorted(p.face for p in positions) == sorted(FACES), [p.face for p in positions]
        errors = model.errors(seg)
        true_bias = model.true_gyro_bias(rec.t, seg, rec.noise_seed)[-1]
        for name, how in methods.items():
            if how is None:
                fit = SensorFit(np.zeros(3), np.eye(3), np.zeros(3), "nominal")
            elif how == "mm":
                fit = fit_min_max(positions, g=g)
            elif how == "imucal":
                try:
                    fit = imucal_fit(positions, accel, gyro, rec.rate_hz, g)
                except ImportError:
                    continue
            else:
                fit = fit_six_position(positions, g=g, misalignment=how)
                if how == "auto" and fit.method.endswith("full"):
                    chosen_full += 1
            res[name].append(evaluate(fit, errors, true_bias, g, rng))
    print(f"Six-position sensor calibration ({args.routine} routine), {args.boards} simulated MPU-6050 boards "
          f"(±8 g, DLPF 44 Hz), "
          f"errors over 500 random still orientations per board")
    print(f"{'method':<18} {'gravity dir. error (deg)':>26} {'|a| error (m/s²)':>22} {'gyro bias error (°/s)':>24}")
    print(f"{'':<18} {'median':>12} {'worst':>12} {'median':>10} {'worst':>10} {'median':>11} {'worst':>11}")
    for name, rows in res.items():
        if not rows:
            print(f"{name:<18} (not installed)")
            continue
        r = np.array(rows)
        print(f"{name:<18} {np.median(r[:, 0]):12.3f} {r[:, 0].max():12.3f} {np.median(r[:, 1]):10.4f} "
              f"{r[:, 1].max():10.4f} {np.median(r[:, 2]):11.3f} {r[:, 2].max():11.3f}")
    print(f"LS auto chose the full (misalignment) model for {chosen_full}/{args.boards} boards")


if __name__ == "__main__":
    main()
