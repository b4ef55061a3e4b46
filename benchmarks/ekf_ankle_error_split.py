#!/usr/bin/env python3
"""Where a simulated subject's ankle-angle error comes from: shank vs foot, EKF vs calibration vs sensor errors.

    python benchmarks/ekf_ankle_error_split.py [--seeds 4,5,1014] [--walk 60] [--leg r|l]
        [--realism impacts] [--protocol full|standing_walking] [--rate 100]

Per seed, one leg is simulated (gait realism as ``accuracy_suite.py --realism``) and
sensor-calibrated as in ``accuracy_suite.py`` (rolling-routine board calibration, anatomical
calibration on the protocol, or from standing + walking), the EKF core runs on the shank and
foot streams, and the ankle dorsiflexion over the walk is recomputed with parts of the
estimate replaced by the simulator's truth (every estimate turned to the true heading per
sample, so only inclination errors remain):

* ``total``: estimated shank and foot (estimated mounting): what the suite scores;
* ``shank only`` / ``foot only``: one segment estimated, the other true;
* ``EKF only``: estimated orientations with the true sensor mounting (no calibration error);
* ``calibration only``: the true sensor orientation with the estimated mounting;
* ``wobble``: the true sensor orientation (soft tissue included) with the true mounting;
* ``VQF only`` / ``offline VQF only``: the peer filter (the pinned ``vqf`` package, 6D) in
  place of the EKF, with the true mounting, beside ``EKF only``.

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


def leg_segments(side):
    return ("pelvis", f"thigh_{side}", f"shank_{side}", f"foot_{side}")


def _ankle_deg(prox, dist, side="r"):
    from marcha_common.contract import joint_rotation_to_angles
    return np.degrees(joint_rotation_to_angles("ankle", side, prox.inv() * dist)[..., 0])


def _true_heading(est, ref):
    from marcha_common.rotations import heading_of
    return Rotation.from_euler("z", (heading_of(ref) - heading_of(est))[:, None]) * est


def _scores(est, truth, rate_hz):
    err = est - truth
    low = sosfiltfilt(butter(2, 0.5, fs=rate_hz, output="sos"), err)
    return (np.corrcoef(est, truth)[0, 1], np.sqrt(np.mean(err ** 2)), np.std(err), np.std(low))


def subject(seed: int, walk_s: float, segments=SEGMENTS, realism: str = "off", protocol: str = "full",
            rate_hz: float = 100.0):
    from accuracy_suite import LOCAL_GRAVITY
    from calibration.sensor_model import calibrate_board
    from imu_driver.simulation.realism import GaitRealism
    from validation.simbag import simulated_raw_streams
    session, nominal, model = simulated_raw_streams(seed, segments, walk_s, rate_hz=rate_hz, calibrated=False,
                                                    return_model=True, realism=GaitRealism.parse(realism),
                                                    protocol=protocol)
    fits, streams = {}, {}
    for seg in segments:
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


def _peer(name, a, g, rate_hz):
    """The peer's orientation (Rotation, all samples): online or offline VQF, 6D."""
    from marcha_common.rotations import rotation_from_wxyz
    from vqf import VQF, offlineVQF
    a, g = np.ascontiguousarray(a, float), np.ascontiguousarray(g, float)
    if name == "VQF":
        q = VQF(1.0 / rate_hz).updateBatch(g, a)["quat6D"]
    else:
        q = offlineVQF(g, a, None, 1.0 / rate_hz)["quat6D"]
    return rotation_from_wxyz(q)


def split_rows(session, streams, cal, walk, side):
    """The rows of the split (name, shank, foot) for one leg."""
    from ekf_fusion.filter import run_filter_batch
    from marcha_common.rotations import rotation_from_wxyz
    shank, foot = f"shank_{side}", f"foot_{side}"
    truth = {s: session.orientation[s][walk] for s in (shank, foot)}
    est, est_true_mount, sensor_est_mount, ideal, peers = {}, {}, {}, {}, {"VQF": {}, "offline VQF": {}}
    for seg in (shank, foot):
        q = rotation_from_wxyz(run_filter_batch(session.t, streams[seg][1], streams[seg][0]).q[walk])
        m_true, m_est = session.mounting[seg], cal.segment_from_sensor[seg]
        s_true = session.sensor_orientation[seg][walk]
        est[seg] = _true_heading(q * m_est.inv(), truth[seg])
        est_true_mount[seg] = _true_heading(q * m_true.inv(), truth[seg])
        sensor_est_mount[seg] = _true_heading(s_true * m_est.inv(), truth[seg])
        ideal[seg] = s_true * m_true.inv()
        for name in peers:
            peer = _peer(name, streams[seg][0], streams[seg][1], session.rate_hz)[walk]
            peers[name][seg] = _true_heading(peer * m_true.inv(), truth[seg])
    return truth, [("total", est[shank], est[foot]),
                   ("shank only", est[shank], truth[foot]),
                   ("foot only", truth[shank], est[foot]),
                   ("EKF only (true mounting)", est_true_mount[shank], est_true_mount[foot]),
                   ("  shank EKF only", est_true_mount[shank], truth[foot]),
                   ("  foot EKF only", truth[shank], est_true_mount[foot]),
                   ("VQF only (true mounting)", peers["VQF"][shank], peers["VQF"][foot]),
                   ("offline VQF only (true mounting)", peers["offline VQF"][shank], peers["offline VQF"][foot]),
                   ("calibration only", sensor_est_mount[shank], sensor_est_mount[foot]),
                   ("wobble (ideal EKF)", ideal[shank], ideal[foot])]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seeds", default="4,5,1014")
    ap.add_argument("--walk", type=float, default=60.0)
    ap.add_argument("--leg", choices=("r", "l"), default="r")
    ap.add_argument("--realism", default="off", help="off, typical or a comma list (see accuracy_suite)")
    ap.add_argument("--protocol", choices=("full", "standing_walking"), default="full")
    ap.add_argument("--rate", type=float, default=100.0, help="sample rate, Hz")
    args = ap.parse_args()
    from calibration.anatomical import calibrate
    from calibration.recording_calibration import calibrate_recording
    from ekf_fusion.filter import run_filter_batch
    from marcha_common.rotations import rotation_from_wxyz
    segments, side = leg_segments(args.leg), args.leg
    shank, foot = f"shank_{side}", f"foot_{side}"
    for seed in [int(s) for s in args.seeds.split(",") if s]:
        session, streams, model, fits = subject(seed, args.walk, segments, args.realism, args.protocol, args.rate)
        t, rate = session.t, session.rate_hz
        calibrate_with = calibrate if args.protocol == "full" else calibrate_recording
        cal = calibrate_with(t, {s: streams[s][1] for s in segments}, {s: streams[s][0] for s in segments}, segments)
        walk = session.indices(session.phase("walk"))
        truth, rows = split_rows(session, streams, cal, walk, side)
        ref = _ankle_deg(truth[shank], truth[foot], side)
        print(f"\nseed {seed}, {args.leg} leg, {rate:g} Hz, realism {args.realism}, protocol {args.protocol}: "
              f"ankle dorsiflexion over {len(walk) / rate:.0f} s of walking (truth SD {ref.std():.2f}°)")
        print(f"  {'case':34s} {'r':>7s} {'RMSE°':>6s} {'no-off°':>7s} {'<0.5Hz°':>7s}")
        for name, sh, ft in rows:
            r, rmse, sd, low = _scores(_ankle_deg(sh, ft, side), ref, rate)
            print(f"  {name:34s} {r:7.4f} {rmse:6.2f} {sd:7.2f} {low:7.2f}")
        print("  EKF with only some sensor errors (true mounting): ankle r | shank-only r | foot-only r")
        for variant in ("true", "+bias", "+gyro scale", "+accel errors", "all"):
            seg_est = {}
            for seg in (shank, foot):
                q = rotation_from_wxyz(run_filter_batch(t, *variant_streams(variant, seg, session, streams, model,
                                                                           fits[seg])[::-1]).q[walk])
                seg_est[seg] = _true_heading(q * session.mounting[seg].inv(), truth[seg])
            r = [_scores(_ankle_deg(*pair, side), ref, rate)[0] for pair in
                 ((seg_est[shank], seg_est[foot]), (seg_est[shank], truth[foot]), (truth[shank], seg_est[foot]))]
            print(f"    {variant:16s} {r[0]:.4f} | {r[1]:.4f} | {r[2]:.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
