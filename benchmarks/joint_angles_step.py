#!/usr/bin/env python3
"""Per-instant cost of the joint-angle live path, in µs (no DDS traffic).

Two rows per leg set (right leg: 4 segments, both legs: 7):

* ``estimator``: :meth:`joint_angles.core.JointAngleEstimator.update_wxyz`, called as the
  node calls it (dicts of w,x,y,z tuples, inclination sigmas and gyro rate tuples);
* ``node``: the whole per-instant work of ``joint_angle_node`` without the network: one
  :meth:`JointAngleNode._on_fields` per segment (conversion, pairing), the last completing
  the instant, which runs the estimator, the statuses, the two JointState encodings and
  their publishes (a real rclpy node, no subscriber).

Inputs: a drifting gait (per-segment heading drift, random quaternion norms; for the
estimator 2 % of the samples missing, for the node none) at 200 Hz with gyro rates from the
orientations. Timed per instant with ``perf_counter_ns`` after a warm-up (numba compiled or
loaded, caches filled); median and p99 over ``--instants``, of the wall time and of the
thread's CPU time (the latter leaves out the time the thread waited for a core on a loaded
host). ``--profile`` adds a cProfile of the node row (both legs).

Usage: python benchmarks/joint_angles_step.py [--instants 3000] [--profile]
Needs `. scripts/env.sh` (the node row also ROS_DOMAIN_ID; DDS stays on loopback).
"""
from __future__ import annotations

import argparse
import cProfile
import gc
import io
import os
import pstats
import sys
import time

import numpy as np

from marcha_common.contract import RIGHT_LEG_SEGMENTS, SEGMENTS, angles_to_joint_rotation
from marcha_common.rotations import Rotation, rotation_to_wxyz

RATE_HZ = 200.0
WARM_UP = 300


def drifting_gait(n: int, segments, missing: float = 0.02, seed: int = 0):
    """Stamps (N,) s and per segment w,x,y,z quaternions (N, 4) (any norm, NaN rows: the
    ``missing`` share, missing) and body-frame gyro rates (N, 3) rad/s of a walking leg chain
    whose segments' headings drift apart (a 6-DOF fusion's gyro z bias)."""
    rng = np.random.default_rng(seed)
    t = 100.0 + np.arange(n) / RATE_HZ
    ph = 2 * np.pi * t / 1.1
    pelvis = Rotation.from_euler("zyx", np.stack([0.3 * np.sin(0.1 * t), 0.05 * np.sin(ph), 0.02 * np.cos(ph)], 1))
    ori = {"pelvis": pelvis}
    for side in ("r", "l"):
        s = 1.0 if side == "r" else -1.0
        hip = np.stack([0.4 * np.sin(ph * s), 0.05 * np.cos(ph), 0.1 * np.sin(2 * ph)], 1)
        knee = np.stack([0.6 + 0.5 * np.sin(ph), 0.02 * np.sin(ph), 0.05 * np.cos(ph)], 1)
        ankle = np.stack([0.2 * np.cos(ph), 0.05 * np.sin(ph), 0 * t], 1)
        ori[f"thigh_{side}"] = pelvis * angles_to_joint_rotation("hip", side, hip)
        ori[f"shank_{side}"] = ori[f"thigh_{side}"] * angles_to_joint_rotation("knee", side, knee)
        ori[f"foot_{side}"] = ori[f"shank_{side}"] * angles_to_joint_rotation("ankle", side, ankle)
    quats, gyro = {}, {}
    for seg in segments:
        drift = Rotation.from_euler("z", np.linspace(0.0, rng.uniform(-0.3, 0.3), n)[:, None])
        r = drift * ori[seg]
        w = np.zeros((n, 3))
        w[:-1] = (r[:-1].inv() * r[1:]).as_rotvec() * RATE_HZ
        w[-1] = w[-2]
        q = rotation_to_wxyz(r) * rng.uniform(0.5, 2.0)
        q[rng.random(n) < missing] = np.nan
        quats[seg], gyro[seg] = q, w
    return t, quats, gyro


def _summary(ns) -> tuple:
    """Median and p99 (µs) of each column of ``ns`` (N, 2): wall and thread CPU ns."""
    us = np.asarray(ns, float) * 1e-3
    return tuple(float(f(us[:, k])) for k in (0, 1) for f in (np.median, lambda x: np.percentile(x, 99)))


def _timed(call, *args) -> tuple:
    """``call(*args)``'s wall and thread CPU time, ns."""
    w0, c0 = time.perf_counter_ns(), time.thread_time_ns()
    call(*args)
    return time.perf_counter_ns() - w0, time.thread_time_ns() - c0


def time_estimator(segments, n: int) -> tuple:
    """Median and p99 (µs) of ``update_wxyz`` per instant, as the node calls it."""
    from joint_angles.core import JointAngleEstimator
    t, quats, gyro = drifting_gait(n + WARM_UP, segments)
    est = JointAngleEstimator(segments)
    calls = []
    for i in range(n + WARM_UP):
        q = {s: tuple(float(v) for v in quats[s][i]) for s in segments if not np.isnan(quats[s][i, 0])}
        calls.append((float(t[i]), q, {s: 0.01 for s in q}, {s: tuple(float(v) for v in gyro[s][i]) for s in q}))
    gc.collect()
    out = []
    for i, args in enumerate(calls):
        dt = _timed(est.update_wxyz, *args)
        if i >= WARM_UP:
            out.append(dt)
    return _summary(out)


def _node_fields(segments, n: int):
    """Per instant, per segment: the ``decode_imu`` fields of its imu/data (steady streaming,
    none missing: a missing one would wait for the deadline timer, not timed here)."""
    t, quats, gyro = drifting_gait(n + WARM_UP, segments, missing=0.0)
    cov = (1e-4, 0.0, 0.0, 0.0, 1e-4, 0.0, 0.0, 0.0, 1e-3)
    instants = []
    for i in range(n + WARM_UP):
        t_ns = int(round(t[i] * 1e9))
        sec, nsec = divmod(t_ns, 1_000_000_000)
        row = []
        for s in segments:
            w, x, y, z = (float(v) for v in quats[s][i])
            values = (x, y, z, w) + cov + tuple(float(v) for v in gyro[s][i]) + (0.0,) * 9 + (0.0, 0.0, 9.81) \
                + (0.0,) * 9
            row.append((s, (sec, nsec, b"world", values)))
        instants.append(row)
    return instants


def time_node(segments, n: int, profile: bool = False):
    """Median and p99 (µs) of the node's work per instant (all its segments' samples), and
    the profile text if asked."""
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from joint_angles.joint_angle_node import JointAngleNode
    ctx = Context()
    rclpy.init(context=ctx)
    node = JointAngleNode(context=ctx, parameter_overrides=[Parameter("segments", value=list(segments))])
    try:
        instants = _node_fields(segments, n)
        gc.collect()
        out = []
        prof = cProfile.Profile() if profile else None

        def one_instant(row):
            for seg, fields in row:
                node._on_fields(fields, seg)
        for i, row in enumerate(instants):
            if prof is not None and i == WARM_UP:
                prof.enable()
            dt = _timed(one_instant, row)
            if i >= WARM_UP:
                out.append(dt)
        if prof is not None:
            prof.disable()
        assert node._pairing.published >= len(instants) - 2, "instants not published"
        text = None
        if prof is not None:
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(25)
            text = s.getvalue()
        return _summary(out), text
    finally:
        node.destroy_node()
        ctx.try_shutdown()


def _row(legs: str, path: str, figures: tuple) -> None:
    print(f"{legs:>6} {path:>10} " + " ".join(f"{v:>{w}.1f}" for v, w in zip(figures, (10, 8, 14, 11))), flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--instants", type=int, default=3000, help="timed instants per row (after the warm-up)")
    ap.add_argument("--profile", action="store_true", help="cProfile the node row, both legs")
    ap.add_argument("--no-node", action="store_true", help="only the estimator rows (no rclpy)")
    args = ap.parse_args()
    print(f"{'legs':>6} {'path':>10} {'median us':>10} {'p99 us':>8} {'CPU median us':>14} {'CPU p99 us':>11}")
    profile_text = None
    for label, segments in (("right", RIGHT_LEG_SEGMENTS), ("both", SEGMENTS)):
        _row(label, "estimator", time_estimator(segments, args.instants))
        if args.no_node:
            continue
        if "ROS_DOMAIN_ID" not in os.environ:
            print("set ROS_DOMAIN_ID for the node rows", file=sys.stderr)
            return 2
        figures, text = time_node(segments, args.instants, profile=args.profile and label == "both")
        profile_text = text or profile_text
        _row(label, "node", figures)
    print(f"# 1-min load average {os.getloadavg()[0]:.2f} ({os.cpu_count()} cores)")
    if profile_text:
        print(profile_text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
