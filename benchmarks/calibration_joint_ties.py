#!/usr/bin/env python3
"""Standing + walking calibration: each leg segment's own walking heading against the leg joined
at the knee and ankle, on simulated subjects (true mounting known).

For every subject (standing 5 s, then walking with a 180° turn) and leg segment: the heading
error of its own estimate (walking axis at knee extension), of the final, joined one, and the
error of each tie (the relative heading of two neighbours). Prints per segment the median and
worst over subjects, and the ties' errors.

    python benchmarks/calibration_joint_ties.py [--subjects 10] [--seed 0] [--walk 20] [--realism typical]
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")

LEGS = ("thigh_r", "shank_r", "foot_r", "thigh_l", "shank_l", "foot_l")
TIES = (("thigh_r", "shank_r", "knee"), ("shank_r", "foot_r", "ankle"),
        ("thigh_l", "shank_l", "knee"), ("shank_l", "foot_l", "ankle"))


def _wrap_deg(x):
    return (np.asarray(x) + 180.0) % 360.0 - 180.0


def run_subject(seed: int, walk_s: float, realism: str) -> dict:
    from calibration.recording_calibration import calibrate_recording
    from imu_driver.simulation.realism import GaitRealism
    from marcha_common.contract import SEGMENTS
    from marcha_common.rotations import Rotation
    from validation.simbag import simulated_raw_streams

    session, streams = simulated_raw_streams(seed, SEGMENTS, walk_s, realism=GaitRealism.parse(realism),
                                             protocol="standing_walking")
    t = np.asarray(session.t)
    cal = calibrate_recording(t, {s: streams[s][1] for s in SEGMENTS}, {s: streams[s][0] for s in SEGMENTS},
                              SEGMENTS)
    true, final, own = {}, {}, {}
    for s in LEGS:
        q = cal.quality[s]
        h = np.radians(q["heading_in_gravity_frame_deg"])
        g = Rotation.from_euler("z", h) * cal.segment_from_sensor[s]      # the sensor's standing frame G
        x = (g * session.mounting[s].inv()).apply([1.0, 0.0, 0.0])         # the true segment x axis in G
        true[s] = float(np.degrees(np.arctan2(x[1], x[0])))
        final[s] = float(np.degrees(h))
        own[s] = float(q.get("walking_own_heading_deg", final[s]))
    out = {"own": {s: float(_wrap_deg(own[s] - true[s])) for s in LEGS},
           "joined": {s: float(_wrap_deg(final[s] - true[s])) for s in LEGS}, "tie": {}}
    for p, d, joint in TIES:
        rel = cal.quality[d].get(f"walking_{joint}_tie_relative_heading_deg")
        if rel is not None:
            out["tie"][f"{joint}_{d[-1]}"] = float(_wrap_deg(rel - (true[d] - true[p])))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--subjects", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--walk", type=float, default=20.0, help="walking time per subject, s")
    ap.add_argument("--realism", default="typical", help="off, typical or a comma list (see accuracy_suite)")
    args = ap.parse_args(argv)
    rows = [run_subject(args.seed + k, args.walk, args.realism) for k in range(args.subjects)]
    print(f"standing + walking, {args.subjects} subjects from seed {args.seed}, walk {args.walk:g} s, "
          f"realism {args.realism}: heading error (deg)")
    print(f"{'segment':10s} {'own median':>10s} {'own worst':>10s} {'joined median':>14s} {'joined worst':>13s}")
    for s in LEGS:
        o = np.abs([r["own"][s] for r in rows])
        j = np.abs([r["joined"][s] for r in rows])
        print(f"{s:10s} {np.median(o):10.2f} {o.max():10.2f} {np.median(j):14.2f} {j.max():13.2f}")
    o = np.abs([v for r in rows for v in r["own"].values()])
    j = np.abs([v for r in rows for v in r["joined"].values()])
    print(f"{'legs':10s} {np.median(o):10.2f} {o.max():10.2f} {np.median(j):14.2f} {j.max():13.2f}")
    print("\ntie error, relative heading of the two segments (deg): mean, SD, worst")
    for name in ("knee_r", "ankle_r", "knee_l", "ankle_l"):
        e = np.array([r["tie"][name] for r in rows if name in r["tie"]])
        if e.size:
            print(f"{name:10s} {e.mean():+7.2f} {e.std():6.2f} {np.abs(e).max():6.2f}   ({e.size} subjects)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
