#!/usr/bin/env python3
"""Where a simulated subject's ankle-angle error comes from: shank vs foot, EKF vs calibration vs sensor errors.

    python benchmarks/ekf_ankle_error_split.py [--seeds 4,5,1014] [--walk 60]

Per seed, the right leg is simulated and sensor-calibrated as in ``accuracy_suite.py``
(rolling-routine board calibration, anatomical calibration on the protocol), the EKF core runs
on the shank and foot streams, and the ankle dorsiflexion over the walk is recomputed with
parts of the estimate replaced by the simulator's truth (every estimate turned to the true
heading per sample, so only inclination errors remain):

* ``total``: estimated shank and foot (estimated mounting): what the suite scores;
* ``shank only`` / ``foot only``: one segment estimated, the other true;
* ``EKF only``: estimated orientations with the true sensor mounting (no calibration error);
* ``calibration only``: the true sensor orientation with the estimated mounting;
* ``wobble``: the true sensor orientation (soft tissue included) with the true mounting.

Then the EKF on sensor streams with only some error sources of the simulated MPU-6050
(``true``: the exact rate and specific force; ``+bias``: plus the residual gyro bias left by
the board calibration, warm-up drift included; ``+gyro scale``: plus the residual gyro
scale/cross-axis; ``+accel errors``: plus the residual accelerometer offset/scale; ``all``:
the measured stream). Printed per case: Pearson r, RMSE, RMSE without offset and the RMS of
the error's part below 0.5 Hz (all degrees). Simulator truth is read, never changed.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
from scipy.signal import butter, sosfiltfilt
from scipy.spatial.transform import Rotation

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(REPO, "benchmarks"))

SEGMENTS = ("pelvis", "thigh_r", "shank_r", "foot_r")


def _ankle_deg(prox, dist):
    from marcha_common.contract import joint_rotation_to_angles
    return np.degrees(joint_rotation_to_angles("ankle", "r", prox.inv() * dist)[..., 0])


def _true_heading(est, ref):
    from marcha_common.rotations import heading_of
    return Rotation.from_euler("z", (heading_of(ref) - heading_of(est))[:, None]) * est


def _scores(est, truth, rate_hz):
    err = est - truth
    low = sosfiltfilt(butter(2, 0.5, fs=rate_hz, output="sos"), err)
    return (np.corrcoef(est, truth)[0, 1], np.sqrt(np.mean(err ** 2)), np.std(err), np.std(low))


def subject(seed: int, walk_s: float):
    from accuracy_suite import LOCAL_GRAVITY
    from calibration.sensor_model import calibrate_board
    from validation.simbag import simulated_raw_streams
    session, nominal, model = simulated_raw_streams(seed, SEGMENTS, walk_s, calibrated=False, return_model=True)
    fits, streams = {}, {}
    for seg in SEGMENTS:
        rec = model.simulate_rolling(seed=seed, segment=seg, gravity_mps2=LOCAL_GRAVITY)
        a6, g6 = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        fits[seg], _, _ = calibrate_board(rec.t, a6, g6, rec.rate_hz, g=LOCAL_GRAVITY)
        streams[seg] = fits[seg].apply(*nominal[seg])
    return session, streams, model, fits


def variant_streams(variant, seg, session, streams, model, fit):
    """(accel, gyro) of ``seg`` with only the named error sources (see the module docstring)."""
    if variant == "all":
        return streams[seg]
    a, g = session.accel[seg], session.gyro[seg]
    e = model.errors(seg)
    if variant == "+bias":
        g = g + (model.true_gyro_bias(session.t, seg) - fit.gyro_bias_rad_s) @ fit.gyro_correction.T
    elif variant == "+gyro scale":
        g = (g @ e.gyro_matrix.T) @ fit.gyro_correction.T
    elif variant == "+accel errors":
        a = fit.apply(a @ e.accel_matrix.T + e.accel_offset_mps2, np.zeros_like(g))[0]
    return a, g


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seeds", default="4,5,1014")
    ap.add_argument("--walk", type=float, default=60.0)
    args = ap.parse_args()
    from calibration.anatomical import calibrate
    from ekf_fusion.filter import run_filter_batch
    from marcha_common.rotations import rotation_from_wxyz
    for seed in [int(s) for s in args.seeds.split(",") if s]:
        session, streams, model, fits = subject(seed, args.walk)
        t, rate = session.t, session.rate_hz
        cal = calibrate(t, {s: streams[s][1] for s in SEGMENTS}, {s: streams[s][0] for s in SEGMENTS}, SEGMENTS)
        walk = session.indices(session.phase("walk"))
        truth = {s: session.orientation[s][walk] for s in ("shank_r", "foot_r")}
        ref = _ankle_deg(truth["shank_r"], truth["foot_r"])

        def ekf(a, g, t=t, walk=walk):
            q = run_filter_batch(t, g, a).q[walk]
            return rotation_from_wxyz(q)
        est, est_true_mount, sensor_est_mount, ideal = {}, {}, {}, {}
        for seg in ("shank_r", "foot_r"):
            q = ekf(*streams[seg])
            m_true, m_est = session.mounting[seg], cal.segment_from_sensor[seg]
            s_true = session.sensor_orientation[seg][walk]
            est[seg] = _true_heading(q * m_est.inv(), truth[seg])
            est_true_mount[seg] = _true_heading(q * m_true.inv(), truth[seg])
            sensor_est_mount[seg] = _true_heading(s_true * m_est.inv(), truth[seg])
            ideal[seg] = s_true * m_true.inv()
        rows = [("total", est["shank_r"], est["foot_r"]),
                ("shank only", est["shank_r"], truth["foot_r"]),
                ("foot only", truth["shank_r"], est["foot_r"]),
                ("EKF only (true mounting)", est_true_mount["shank_r"], est_true_mount["foot_r"]),
                ("  shank EKF only", est_true_mount["shank_r"], truth["foot_r"]),
                ("  foot EKF only", truth["shank_r"], est_true_mount["foot_r"]),
                ("calibration only", sensor_est_mount["shank_r"], sensor_est_mount["foot_r"]),
                ("wobble (ideal EKF)", ideal["shank_r"], ideal["foot_r"])]
        print(f"\nseed {seed}: ankle dorsiflexion over {len(walk) / rate:.0f} s of walking (truth SD {ref.std():.2f}°)")
        print(f"  {'case':34s} {'r':>7s} {'RMSE°':>6s} {'no-off°':>7s} {'<0.5Hz°':>7s}")
        for name, sh, ft in rows:
            r, rmse, sd, low = _scores(_ankle_deg(sh, ft), ref, rate)
            print(f"  {name:34s} {r:7.4f} {rmse:6.2f} {sd:7.2f} {low:7.2f}")
        print("  EKF with only some sensor errors (true mounting): ankle r | shank-only r | foot-only r")
        for variant in ("true", "+bias", "+gyro scale", "+accel errors", "all"):
            seg_est = {}
            for seg in ("shank_r", "foot_r"):
                q = ekf(*variant_streams(variant, seg, session, streams, model, fits[seg]))
                seg_est[seg] = _true_heading(q * session.mounting[seg].inv(), truth[seg])
            r = [_scores(_ankle_deg(*pair), ref, rate)[0] for pair in
                 ((seg_est["shank_r"], seg_est["foot_r"]), (seg_est["shank_r"], truth["foot_r"]),
                  (truth["shank_r"], seg_est["foot_r"]))]
            print(f"    {variant:16s} {r[0]:.4f} | {r[1]:.4f} | {r[2]:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
