#!/usr/bin/env python3
"""Load: the highest rate at which 7 IMUs stream through the whole graph with nothing dropped.

    python benchmarks/load_suite.py [--rates 100,200,300,500] [--imus 7] [--walk 20] [--no-record]

For each rate, the graph runs as in ``soak.py`` (rig + bridges | calibration + EKFs + joint
angles | recorder | a RELIABLE controller-side subscriber, ``graph_harness.py``) through the
calibration protocol and ``--walk`` s of walking. Dropped = instants whose samples were all
on the bus but which reached the controller missing or with a normally valid joint NaN, from
5 s into the walk to its end; plus what the bag lost. The highest rate with zero drops (and
zero bag losses, with the recorder) is printed at the end. Runs stop at the first rate that
fails twice in a row unless ``--all``.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import graph_harness as gh  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="100,200,300,500")
    ap.add_argument("--imus", type=int, default=7, choices=(4, 7))
    ap.add_argument("--walk", type=float, default=20.0, help="walking time per rate, s")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--graph-nice", type=int, default=0,
                    help="niceness of the graph's processes (fusion, recorder, controller; default 0)")
    ap.add_argument("--rig-nice", type=int, default=gh.RIG_NICE,
                    help="niceness of the simulated rig's process (default -10 when allowed; 0: leave it)")
    ap.add_argument("--all", action="store_true", help="run every rate even after failures")
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from marcha_common import contract
    segs = contract.SEGMENTS if args.imus == 7 else contract.RIGHT_LEG_SEGMENTS
    root = os.path.abspath(args.out) if args.out else tempfile.mkdtemp(prefix="load_suite_")
    load0 = os.getloadavg()
    results = []
    fails_in_row = 0
    for rate in [float(x) for x in args.rates.split(",")]:
        wd = os.path.join(root, f"{int(rate)}hz")
        os.makedirs(wd, exist_ok=True)
        print(f"{rate:g} Hz: generating the session ...", file=sys.stderr, flush=True)
        run = gh.StreamRun(segs, rate, args.walk, args.seed, wd, record=not args.no_record, sample_every_s=2.0,
                           rig_nice=None if args.rig_nice == 0 else args.rig_nice, graph_nice=args.graph_nice)
        err = ""
        ticks0, t0 = gh.host_cpu_ticks(), time.monotonic()
        try:
            run.run()
        except RuntimeError as exc:
            err = str(exc)
        finally:
            run.close()
        host = gh.host_load(ticks0, gh.host_cpu_ticks(), time.monotonic() - t0)
        if run.clock.steps or run.clock.stalls:
            err = (err + "; " if err else "") + run.clock.describe(run.t_start).replace("\n", "; ")
        try:
            rows, _notes, never = run.analyse(None)
        except Exception as exc:  # noqa: BLE001 - a run that produced nothing is a result
            rows, never, err = [], [], err or f"analysis failed: {exc}"
        mem = run.memory_table()
        cpu = {m["process"]: m["cpu_cores"] for m in mem}
        r = rows[0] if rows else {}
        bag_complete = args.no_record or (r["raw_lost"] == 0 and r["ja_lost"] == 0)
        ok = bool(rows) and r["missing"] + r["nan"] == 0 and bag_complete
        err = err or ("" if rows and rows[0]["instants"] > rows[0]["missing"] else
                      f"calibration_node: {getattr(run, 'calibration_status', '?')}")
        results.append((rate, r, cpu, ok, err, never, host))
        print(f"{rate:g} Hz: {r} cpu {cpu} {'OK' if ok else 'DROPS'} {err}", file=sys.stderr, flush=True)
        fails_in_row = 0 if ok else fails_in_row + 1
        if fails_in_row >= 2 and not args.all:
            break
    recorder = ", recorder on" if not args.no_record else ""
    print(f"Load: {len(segs)} IMUs through the whole graph (4 processes{recorder}), "
          f"{args.walk:g} s walking per rate; host load average {load0[0]:.1f} at the start, "
          f"{os.getloadavg()[0]:.1f} at the end ({os.cpu_count()} cores, shared); simulated rig process at nice "
          f"{args.rig_nice}, the graph's processes at {args.graph_nice}.")
    print("")
    head = "| rate Hz | instants | missing | NaN | dropped | latency p50 ms | p99 ms | max ms |"
    sep = "|---|---|---|---|---|---|---|---|"
    if not args.no_record:
        head += " bag raw lost | bag joint_angles lost |"
        sep += "---|---|"
    head += " CPU rig / fusion / record | host: CPU stolen |"
    sep += "---|---|"
    print(head)
    print(sep)
    best = None
    for rate, r, cpu, ok, err, _never, host in results:
        if not r or r["missing"] == r["instants"]:
            print(f"| {rate:g} | no joint angles arrived ({err}) |")
            continue
        drops = r["missing"] + r["nan"]
        line = (f"| {rate:g} | {r['instants']} | {r['missing']} | {r['nan']} "
                f"| {100.0 * drops / max(r['instants'], 1):.2f} % | "
                f"{r['p50']:.1f} | {r['p99']:.1f} | {r['max']:.1f} |")
        if not args.no_record:
            line += f" {r['raw_lost']} of {r['raw_delivered']} | {r['ja_lost']} |"
        line += " " + " / ".join(f"{cpu.get(n, math.nan):.2f}" for n in ("rig", "fusion", "record")) + " |"
        line += f" {100 * host.get('host_steal', math.nan):.1f} % |"
        print(line)
        if ok:
            best = rate
    print("")
    print(f"Highest rate with nothing dropped: {f'{best:g} Hz' if best else 'none of those tried'}.")
    if not args.out:
        shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
