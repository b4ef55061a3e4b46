#!/usr/bin/env python3
"""Residual sensor errors per board after ``calibration.sensor_model.calibrate_board``.

    python benchmarks/calibration_sensor_residuals.py [--seeds 0-39] [--segments pelvis,thigh_r,shank_r,foot_r]
        [--routine rolling|six-position]

Each (seed, segment) board is the one the accuracy suite uses
(``Mpu6050Model(8 g, 1000 °/s, seed)``, ``simulate_rolling(seed=seed, segment=seg, gravity
9.81)``, or with ``--routine six-position`` the older ``simulate_six_position``); its
calibration recording goes through ``calibrate_board`` and the fit is compared with the
simulator's TRUE error model (read only):

* accelerometer: residual offset ``M·(o − ô)`` (mg, largest axis), residual matrix
  ``E_a = M·A − I``: scale (diagonal, %) and cross-axis (off-diagonal, %, largest entry);
* gyro: ``E_g = K·G − I``: scale and cross-axis (%);
* ``acc↔gyro``: the rotation between the calibrated accelerometer and gyro frames
  (antisymmetric part of ``E_g − E_a``, deg). A rotation common to both is harmless (the
  anatomical calibration absorbs it); a relative one tilts gravity against the turns;
* what the fit says of itself: the largest per-axis posterior SD of the gyro scale
  (``gyro_scale_sd_pct``, %) and how many axes it flags as poorly determined.

Prints per board and then median / 90 % / worst over the boards.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for pkg in ("imu_driver", "calibration"):
    sys.path.insert(0, os.path.join(REPO, "src", pkg))

from calibration.sensor_model import calibrate_board  # noqa: E402
from imu_driver.simulation import Mpu6050Model  # noqa: E402

GRAVITY = 9.81  # the simulated lab's (accuracy_suite.LOCAL_GRAVITY)
COLUMNS = ("acc off mg", "acc scale %", "acc cross %", "gyro scale %", "gyro cross %", "acc<>gyro °", "gyro K used",
           "g sc sd %", "poor axes")
ROUTINES = {"rolling": "simulate_rolling", "six-position": "simulate_six_position"}


def _seeds(text):
    out = []
    for part in text.split(","):
        if "-" in part:
            a, b = part.split("-")
            out.extend(range(int(a), int(b) + 1))
        elif part:
            out.append(int(part))
    return out


def board_residuals(seed: int, segment: str, routine: str = "rolling") -> dict:
    """Residuals (module docstring) of the board on ``segment`` of simulated subject ``seed``."""
    model = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=seed)
    rec = getattr(model, ROUTINES[routine])(seed=seed, segment=segment, gravity_mps2=GRAVITY)
    a6, g6 = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
    fit, _, gyro_fit = calibrate_board(rec.t, a6, g6, rec.rate_hz, g=GRAVITY)
    e = model.errors(segment)
    m, k = fit.accel_correction, fit.gyro_correction
    off = m @ (e.accel_offset_mps2 - fit.accel_offset_m_s2)
    ea = m @ e.accel_matrix - np.eye(3)
    eg = k @ e.gyro_matrix - np.eye(3)
    od = ~np.eye(3, dtype=bool)
    rel = 0.5 * ((eg - ea) - (eg - ea).T)
    return {"acc off mg": 1e3 * np.max(np.abs(off)) / GRAVITY,
            "acc scale %": 100 * np.max(np.abs(np.diag(ea))), "acc cross %": 100 * np.max(np.abs(ea[od])),
            "gyro scale %": 100 * np.max(np.abs(np.diag(eg))), "gyro cross %": 100 * np.max(np.abs(eg[od])),
            "acc<>gyro °": np.degrees(np.linalg.norm([rel[2, 1], rel[0, 2], rel[1, 0]])),
            "gyro K used": float(bool(gyro_fit.get("used"))),
            "g sc sd %": max(gyro_fit.get("gyro_scale_sd_pct", [np.nan])),
            "poor axes": float(len(gyro_fit.get("poorly_determined_axes", "xyz")))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-39")
    ap.add_argument("--routine", default="rolling", choices=sorted(ROUTINES))
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r")
    ap.add_argument("--quiet", action="store_true", help="summary only")
    args = ap.parse_args()
    rows = []
    head = f"{'seed':>5} {'segment':<8} " + " ".join(f"{c:>12}" for c in COLUMNS)
    if not args.quiet:
        print(head)
    for seed in _seeds(args.seeds):
        for seg in args.segments.split(","):
            r = board_residuals(seed, seg, args.routine)
            rows.append([r[c] for c in COLUMNS])
            if not args.quiet:
                print(f"{seed:5d} {seg:<8} " + " ".join(f"{r[c]:12.3f}" for c in COLUMNS))
    a = np.array(rows)
    print(f"\nResiduals after calibrate_board, {args.routine} routine, over {len(rows)} boards "
          f"(largest entry per board)")
    print(f"{'':14} " + " ".join(f"{c:>12}" for c in COLUMNS))
    for name, fn in (("median", np.median), ("90 %", lambda x, axis: np.percentile(x, 90, axis=axis)),
                     ("worst", np.max)):
        print(f"{name:14} " + " ".join(f"{v:12.3f}" for v in fn(a, axis=0)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
