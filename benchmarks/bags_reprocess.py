#!/usr/bin/env python3
"""Reprocess speed: a simulated session of 7 IMUs at 100 Hz through validation.pipeline.

Prints a table of seconds per stage and the real-time factor (session seconds / wall seconds),
then the per-sample cost of each stage and, with --profile, the top functions of the
orientation stage.  Target (issue 7): a one-hour session at >= 200x real time.

The cost is linear in the number of samples after the calibration scan, so the default
runs a shorter session (--minutes, default 3) and extrapolates to one hour; --minutes 60
measures the hour itself (takes long on a shared 2-core machine).

    python benchmarks/bags_reprocess.py [--minutes 3] [--jobs 1] [--profile]
"""
from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from imu_driver import contract
from validation.pipeline import PipelineConfig, run_pipeline
from validation.simbag import simulated_raw_streams, write_raw_bag


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=3.0, help="session length (default 3)")
    ap.add_argument("--jobs", type=int, default=1, help="processes for the per-segment filters")
    ap.add_argument("--profile", action="store_true", help="cProfile the run, print the top 15")
    ap.add_argument("--seed", type=int, default=11)
    opts = ap.parse_args()
    segs = contract.SEGMENTS
    tmp = Path(tempfile.mkdtemp(prefix="bags_reprocess_"))
    try:
        t0 = time.perf_counter()
        # One simulated protocol + walk, repeated to the wanted length (time keeps running).
        block_walk_s = min(60.0, opts.minutes * 60.0)
        session, streams = simulated_raw_streams(seed=opts.seed, segments=segs, walk_s=block_walk_s)
        block_s = session.t[-1] + 1.0 / session.rate_hz
        repeat = max(1, int(round(opts.minutes * 60.0 / block_s)))
        n_msgs = write_raw_bag(tmp / "raw", session.t, streams, repeat=repeat)
        gen_s = time.perf_counter() - t0
        session_s = repeat * block_s
        size_mb = sum(f.stat().st_size for f in (tmp / "raw").glob("*.mcap")) / 1e6
        print(f"session: {len(segs)} IMUs x 100 Hz, {session_s:.0f} s ({n_msgs} messages, {size_mb:.1f} MB zstd); "
              f"generated in {gen_s:.1f} s")
        prof = cProfile.Profile() if opts.profile else None
        if prof:
            prof.enable()
        t0 = time.perf_counter()
        res = run_pipeline(tmp / "raw", tmp / "out", PipelineConfig(jobs=opts.jobs))
        wall = time.perf_counter() - t0
        if prof:
            prof.disable()
        print()
        print(f"| stage        | seconds | per raw sample (us) |")
        print(f"|--------------|---------|---------------------|")
        for stage, sec in res.seconds.items():
            print(f"| {stage:<12} | {sec:7.2f} | {sec / n_msgs * 1e6:19.1f} |")
        print(f"| total        | {wall:7.2f} | {wall / n_msgs * 1e6:19.1f} |")
        factor = session_s / wall
        per_hour = wall * 3600.0 / session_s
        print()
        print(f"real-time factor: {factor:.1f}x (jobs={opts.jobs}); one hour of 7 IMUs at this rate: "
              f"{per_hour:.0f} s = {3600.0 / per_hour:.1f}x; target 200x: {'MET' if factor >= 200 else 'NOT MET'}")
        print(f"joint-angle instants: {len(res.joint_angles.stamps_ns)}, valid fraction "
              f"{np.isfinite(res.joint_angles.positions).mean():.3f}")
        if prof:
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(15)
            print(s.getvalue())
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
