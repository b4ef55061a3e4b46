#!/usr/bin/env python3
"""Simulated subject: how far the stance foot turns about the vertical while flat on the ground.

For every stance of each foot (initial contact to the next), the flat-foot window (12-40 %
of the gait cycle: after the loading response, before the heel rises; Perry & Burnfield
2010) is examined: the range of the foot's heading (its forward axis projected on the
floor, deg), the largest rate of turn about the vertical (world z component of the foot's
angular velocity, deg/s) and, to show the foot is flat, the range of its pitch (deg).
Printed per realism setting (off, typical): median and max over strides, straight-walking
strides and all strides (turns and curved paths included).

Usage: python benchmarks/sim_stance_heading.py [--subjects 4] [--walk 40] [--seed 0]
"""
import argparse

import numpy as np

from imu_driver.simulation import draw_subject, simulate_session
from imu_driver.simulation.realism import GaitRealism

FLAT = (0.12, 0.40)   # foot-flat to heel-off, fraction of the gait cycle


def heading_pitch(rot):
    """Heading (rad, unwrapped) and pitch (rad) of a segment's forward (x) axis in world."""
    x = rot.apply([1.0, 0.0, 0.0])
    return np.unwrap(np.arctan2(x[:, 1], x[:, 0])), np.arcsin(np.clip(x[:, 2], -1.0, 1.0))


def stance_windows(ses, side):
    """(sample indices of the flat-foot window, straight?) for each full stride of ``side``."""
    ic = ses.events[f"initial_contact_{side}"]
    straight = [p for p in ses.phases if p.name == "straight"]
    for a, b in zip(ic[:-1], ic[1:]):
        if b - a > 2.0:   # a standing bout in between
            continue
        lo, hi = a + FLAT[0] * (b - a), a + FLAT[1] * (b - a)
        idx = np.flatnonzero((ses.t >= lo) & (ses.t <= hi))
        yield idx, any(p.start_s <= a and b <= p.end_s for p in straight)


def measure(seed, walk_s, realism):
    sub = draw_subject(seed)
    ses = simulate_session(sub, rate_hz=200.0, segments=("foot_r", "foot_l"), walk_s=walk_s, seed=seed,
                           realism=realism, protocol="standing_walking")
    rows = []
    for side in ("r", "l"):
        rot = ses.orientation[f"foot_{side}"]
        head, pitch = heading_pitch(rot)
        # World-frame angular velocity of the segment (from its orientation, central difference).
        q = rot.as_quat()
        from scipy.spatial.transform import Rotation
        r = Rotation.from_quat(q)
        w = (r[2:] * r[:-2].inv()).as_rotvec() * ses.rate_hz / 2.0
        wz = np.concatenate([[0.0], w[:, 2], [0.0]])
        for idx, straight in stance_windows(ses, side):
            if idx.size < 3:
                continue
            rows.append((np.degrees(np.ptp(head[idx])), np.degrees(np.max(np.abs(wz[idx]))),
                         np.degrees(np.ptp(pitch[idx])), straight))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--subjects", type=int, default=4)
    ap.add_argument("--walk", type=float, default=40.0, help="seconds of walking per subject")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    print(f"stance foot, flat-foot window {FLAT[0]:.0%}-{FLAT[1]:.0%} of the cycle; "
          f"{args.subjects} subjects x {args.walk:.0f} s walking (standing_walking protocol)")
    print(f"{'realism':8s} {'strides':12s} {'n':>5s} {'heading range med/max (deg)':>29s} "
          f"{'|yaw rate| med/max (deg/s)':>28s} {'pitch range med/max (deg)':>27s}")
    for label, realism in (("off", None), ("typical", GaitRealism.typical())):
        rows = []
        for s in range(args.seed, args.seed + args.subjects):
            rows += measure(s, args.walk, realism)
        arr = np.array([r[:3] for r in rows])
        straight = np.array([r[3] for r in rows])
        for name, sel in (("straight", straight), ("all", np.ones_like(straight))):
            a = arr[sel]
            print(f"{label:8s} {name:12s} {a.shape[0]:5d} {np.median(a[:, 0]):14.2f} / {np.max(a[:, 0]):6.2f}"
                  f" {np.median(a[:, 1]):16.1f} / {np.max(a[:, 1]):6.1f}"
                  f" {np.median(a[:, 2]):14.2f} / {np.max(a[:, 2]):6.2f}")


if __name__ == "__main__":
    main()
