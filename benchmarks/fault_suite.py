#!/usr/bin/env python3
"""Fault suite: faults injected while the whole graph runs, and what a controller saw.

    python benchmarks/fault_suite.py [--segments all] [--long-silence-s 30] [--out DIR]

The graph runs as four processes (``graph_harness.py``): the simulated rig + bridges (this
process, so the faults can be driven on the rig object), calibration + EKFs + joint angles
(``validation graph --stages calibration,ekf,joint_angles --session-file ...``), the recorder
(``validation graph --stages record``) and a controller-side subscriber (BEST_EFFORT depth 1,
the controller QoS, plus ``/diagnostics``). After the calibration protocol and a few
seconds of walking, the faults follow one another, each once the previous one has
recovered; the run stops by itself (about 4-5 min with the 30 s silence).

Per fault, from the controller's log, the rig's log of what reached the bus, the bag and
the simulator's truth:

* NaN share: share of the messages received during the fault (injection to recovery)
  whose affected joints were NaN; the affected joints are those of the silenced segment,
  or all joints for rig-wide faults;
* stale valid (must be 0): finite angles of a joint for an instant at which one of its two
  segments had no sample on the bus (silent, lost, sensor failed) or whose stamp is not a
  sample time of the rig (> 30 % of a period off), or a stamp received twice;
* >10° off: finite sagittal angles more than 10° from the simulator's truth (baseline: the
  same count between faults);
* gap: longest time the controller received no message at all;
* diag: time from the injection to the first new WARN/ERROR status on /diagnostics about
  it (and from which node); ``ja diag``: the joint_angle_node's own report; for a killed
  process only a survivor's status naming what it provided counts (the recorder: the
  bridges' recording watch, read until 25 s after the kill, past the DDS lease);
* recovery: from the end of the fault (or the restart) to the first message after which
  0.5 s of messages have every affected joint valid;
* bag lost: raw samples that reached the bus but are not in the bag / instants with every
  sample on the bus but no ``joint_angles`` message in the bag, from injection to recovery.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from collections import deque

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import graph_harness as gh  # noqa: E402

SETTLE_S = 2.0
RECOVERY_TIMEOUT_S = 30.0
RECORDER_GAP_WINDOW_S = 15.0
# After the recorder's SIGKILL the run goes on this long (from the kill): the killed
# recorder's DDS participant stays in the graph until its lease expires (Fast DDS default
# 20 s), and the bridges' recording watch is read until then.
RECORDER_LEASE_WAIT_S = 25.0
FAR_OFF_DEG = 10.0


class Monitor:
    """joint_angles as a controller sees them, inside the rig process (to pace the faults)."""

    def __init__(self, ctx, executor):
        import rclpy
        from sensor_msgs.msg import JointState

        from marcha_common.contract import TOPIC_JOINT_ANGLES
        from marcha_common.qos import CONTROLLER_QOS
        self.node = rclpy.create_node("fault_suite_monitor", context=ctx)
        self.names = []
        self.recent = deque(maxlen=400)  # (arrival s, finite mask)
        self.lock = threading.Lock()
        self.node.create_subscription(JointState, TOPIC_JOINT_ANGLES, self._on, CONTROLLER_QOS)
        executor.add_node(self.node)

    def _on(self, msg):
        fin = np.isfinite(np.asarray(msg.position, dtype=float))
        with self.lock:
            if not self.names:
                self.names = list(msg.name)
            self.recent.append((time.time(), fin))

    def valid_run(self, after_s, idx, n=40) -> bool:
        with self.lock:
            got = [f for t, f in self.recent if t > after_s]
        return len(got) >= n and all(f[idx].all() for f in got[-n:])

    def valid_share(self, after_s):
        with self.lock:
            got = np.array([f for t, f in self.recent if t > after_s])
        return got.mean(axis=0) if got.size else None


def build_schedule(args):
    """(name, segments affected (None = all), duration s, start(ctx), end(ctx)) per fault."""
    silent_seg, sensor_seg = "thigh_r", "shank_r"
    sched = [
        ("board silent 0.5 s", (silent_seg,), 0.5, lambda c: c.rig.silence(silent_seg, 0.5), None),
        ("SYNC master (pelvis) silent 0.5 s", None, 0.5, lambda c: c.rig.silence("pelvis", 0.5), None),
        ("MPU-6050 not answering 2 s", (sensor_seg,), 2.0, lambda c: c.rig.fail_sensor(sensor_seg, 2.0), None),
        ("5 % random frame loss, 10 s", None, 10.0, lambda c: setattr(c.rig, "frame_loss", 0.05),
         lambda c: setattr(c.rig, "frame_loss", 0.0)),
        ("5 % duplicated frames, 10 s", None, 10.0, lambda c: setattr(c.rig, "duplicate_prob", 0.05),
         lambda c: setattr(c.rig, "duplicate_prob", 0.0)),
        ("5 % corrupt frames, 10 s", None, 10.0, lambda c: setattr(c.rig, "corrupt_prob", 0.05),
         lambda c: setattr(c.rig, "corrupt_prob", 0.0)),
        ("bus-off 2 s (adapter unplugged)", None, 2.0, lambda c: c.rig.bus_off(2.0), None),
        (f"main-board clock {args.drift_ppm:+g} ppm, 20 s", None, 20.0,
         lambda c: c.rig.set_clock_ppm(args.drift_ppm), lambda c: c.rig.set_clock_ppm(0.0)),
    ]
    if args.long_silence_s > 0:
        d = args.long_silence_s
        sched.append((f"board silent {d:g} s", (silent_seg,), d, lambda c: c.rig.silence(silent_seg, d), None))
    sched += [
        ("fusion process SIGKILL, restarted (calibration from session file)", None, 0.0,
         lambda c: c.kill_fusion(), lambda c: c.restart_fusion()),
        ("recorder SIGKILL, restarted into a new bag, old bag repaired", None, 0.0,
         lambda c: c.kill_recorder(), lambda c: c.restart_recorder()),
    ]
    if args.only:
        keys = [k.strip().lower() for k in args.only.split(",") if k.strip()]
        sched = [f for f in sched if any(k in f[0].lower() for k in keys)]
        if not sched:
            raise SystemExit(f"--only {args.only!r} matches no fault")
    return sched


# Faults that kill a process: only a survivor's report counts (the dead node cannot report
# its own death; after the restart its start-up statuses are not a report of the fault).
_KILLED_NODES = {"fusion": ("calibration_node", "ekf_node", "joint_angle_node"), "recorder": ("recorder",)}


_KILLED_OUTPUTS = {"fusion": ("imu/data", "joint_angles", "calibration"), "recorder": ("record", "bag")}


def _diag_counts(fault_name: str, status: dict) -> bool:
    """Whether ``status`` can be a report of the fault: for a killed process, a survivor's
    status that names what the dead process provided."""
    for key, nodes in _KILLED_NODES.items():
        if fault_name.startswith(key):
            survivor = not any(n in status["d"].split(":")[0] for n in nodes)
            return survivor and any(w in status["m"] for w in _KILLED_OUTPUTS[key])
    return True


class Run:
    def __init__(self, args, workdir):
        from marcha_common import contract
        self.args = args
        self.workdir = workdir
        self.segments = contract.SEGMENTS if args.segments == "all" else tuple(args.segments.split(","))
        self.channel = f"faults-{os.getpid()}"
        self.sched = build_schedule(args)
        walk_s = 45.0 + sum(d + 8.0 + (RECORDER_LEASE_WAIT_S if n.startswith("recorder") else 0.0)
                            for n, _, d, _, _ in self.sched) + 60.0
        print(f"generating the simulated session ({walk_s:.0f} s walking, {len(self.segments)} IMUs) ...",
              file=sys.stderr, flush=True)
        self.rp = gh.RigProcess(self.segments, args.rate, walk_s, args.seed, self.channel, workdir,
                                rig_nice=None if args.rig_nice == 0 else args.rig_nice)
        self.rig = self.rp.rig
        self.procs = gh.Processes(workdir, nice=args.graph_nice)
        self.session_file = os.path.join(workdir, "calibration.yaml")
        self.bags = [os.path.join(workdir, "bag1")]
        self.repair = None
        self.events = []
        self.load = os.getloadavg()
        self.host_ticks0, self.host_t0 = gh.host_cpu_ticks(), time.monotonic()

    # --- processes ------------------------------------------------------------------
    def fusion_cmd(self):
        return gh.graph_cmd("calibration,ekf,joint_angles", self.segments, self.args.rate, self.channel,
                            ["--session-file", self.session_file])

    def record_cmd(self, bag):
        return gh.graph_cmd("record", self.segments, self.args.rate, self.channel,
                            ["--record", bag, "--subject", f"sim{self.args.seed:03d}", "--session", "faults"])

    def kill_fusion(self):
        self.procs.kill("fusion")

    def restart_fusion(self):
        self.procs.start("fusion", self.fusion_cmd())

    def kill_recorder(self):
        self.procs.kill("record")

    def restart_recorder(self):
        """A new recorder into a new bag at once (as an operator would), then the killed one's
        bag is repaired (``validation repair``'s core) while the new one records."""
        from validation.bag_repair import repair_bag
        self.bags.append(os.path.join(self.workdir, f"bag{len(self.bags) + 1}"))
        self.procs.start("record", self.record_cmd(self.bags[-1]))
        t = time.monotonic()
        reports = repair_bag(self.bags[-2])
        self.repair = {"seconds": time.monotonic() - t, "messages": sum(r.messages for r in reports),
                       "torn_bytes": sum(r.torn_bytes for r in reports),
                       "problems": [r.problem for r in reports if r.problem]}

    # --- the run --------------------------------------------------------------------
    def run(self):
        ctl_log = os.path.join(self.workdir, "controller.jsonl")
        self.procs.start("record", self.record_cmd(self.bags[0]))
        self.procs.start("fusion", self.fusion_cmd())
        self.procs.start("controller", gh.controller_cmd(ctl_log))
        self.monitor = Monitor(self.rp.ctx, self.rp.executor)
        if not self.rp.wait_subscribers(3, 60.0):
            raise RuntimeError(f"graph did not come up: subscribers {self.rp.subscriber_counts()}")
        time.sleep(1.0)   # the controller's subscription
        self.rp.start()
        t_start = time.time()
        print(f"rig started; calibration protocol ({self.rig.source.phases[-1][1]:.0f} s) ...",
              file=sys.stderr, flush=True)
        protocol_s = next(s for n, s, _ in self.rig.source.phases if n == "walk")
        deadline = time.monotonic() + protocol_s + 60.0
        while time.monotonic() < deadline:
            share = self.monitor.valid_share(time.time() - 2.0)
            if share is not None and time.time() - t_start > protocol_s and share.max() > 0.95:
                break
            if self.procs.dead():
                raise RuntimeError(f"process(es) ended: {self.procs.dead()}; logs in {self.workdir}")
            time.sleep(0.2)
        else:
            raise RuntimeError("no valid joint angles after the protocol")
        t_base = time.time()
        time.sleep(self.args.baseline_s)
        share = self.monitor.valid_share(t_base)
        self.normal = share > 0.9
        self.baseline = (t_base, time.time())
        names = self.monitor.names
        print(f"walking; joints valid in the baseline: {[n for n, v in zip(names, self.normal) if v]}",
              file=sys.stderr, flush=True)
        for name, segs, dur, start, end in self.sched:
            affected = self.affected_joints(segs, names)
            t0 = time.time()
            start(self)
            if dur:
                time.sleep(dur)
            if end is not None:
                end(self)
            t1 = time.time()
            while time.time() - t1 < RECOVERY_TIMEOUT_S and not self.monitor.valid_run(t1, affected):
                time.sleep(0.05)
            t_rec = time.time()
            print(f"  {name}: {t_rec - t1:.1f} s to recover in the rig's view", file=sys.stderr, flush=True)
            self.events.append({"name": name, "segments": segs, "t_inject": t0, "t_end": t1, "affected": affected})
            if name.startswith("recorder"):
                time.sleep(max(0.0, t0 + RECORDER_LEASE_WAIT_S - time.time()))
            time.sleep(SETTLE_S)
        self.t_stop = time.time()
        time.sleep(1.0)

    def affected_joints(self, segs, names):
        idx = np.array([bool(v) for v in self.normal])
        if segs is None:
            return idx
        dep = np.zeros(len(names), bool)
        for j, n in enumerate(names):
            dep[j] = any(s in joint_segment_names(n) for s in segs)
        return idx & dep

    def close(self):
        codes = self.procs.stop_all(("controller", "fusion", "record"))
        self.rp.close()
        return codes


def joint_segment_names(joint_name: str):
    from marcha_common import contract
    base, side = joint_name[:-2], joint_name[-1]
    joint = {"hip_flexion": "hip", "hip_adduction": "hip", "hip_rotation": "hip", "knee_flexion": "knee",
             "ankle_dorsiflexion": "ankle"}[base]
    return contract.joint_segments(joint, side)


# --------------------------------------------------------------------------- analysis

def analyse(run: Run, ctl: gh.ControllerLog):
    from marcha_common.contract import SAGITTAL_JOINT_NAMES
    rig = run.rig
    names = ctl.names
    delay = run.rp.filter_delay_s
    n = rig.delivered.shape[0]
    period = 1.0 / rig.rate_hz
    kf = rig.index_float(ctl.stamp_ns * 1e-9 + delay)
    k = np.rint(kf).astype(np.int64)
    inside = (k >= 0) & (k < n)
    stamp_err = np.abs(kf - k) * period
    # Which segments each joint needs; delivered[k] of those.
    seg_idx = {s: i for i, s in enumerate(rig.segments)}
    need = np.array([[seg_idx[s] for s in joint_segment_names(nm)] for nm in names])
    kk = np.clip(k, 0, n - 1)
    ok_in = rig.delivered[kk][:, need].all(axis=2) & inside[:, None]      # (M, J)
    finite = np.isfinite(ctl.position)
    off_grid = stamp_err > 0.3 * period
    dup = np.zeros(len(k), bool)
    seen = set()
    for i, s in enumerate(ctl.stamp_ns):
        dup[i] = s in seen
        seen.add(s)
    stale = finite & (~ok_in | dup[:, None])
    # Truth at the stamp (motion time): sagittal joints.
    truth = rig.source.session.joint_angles
    ktruth = rig.index_float(ctl.stamp_ns * 1e-9)
    err = np.full(ctl.position.shape, np.nan)
    for j, nm in enumerate(names):
        if nm in truth and nm in SAGITTAL_JOINT_NAMES:
            err[:, j] = np.degrees(ctl.position[:, j] - np.interp(ktruth, np.arange(len(truth[nm])), truth[nm]))
    far = np.abs(np.nan_to_num(err, nan=0.0)) > FAR_OFF_DEG
    recorded, ja_bag, bag_notes = gh.read_bag_indices(run.bags, rig, delay, rig.segments)

    def window(t0, t1):
        return (ctl.arrival >= t0) & (ctl.arrival < t1)

    rows = []
    b0, b1 = run.baseline
    wb = window(b0, b1)
    base = {"msgs": int(wb.sum()),
            "nan": float((~finite[wb][:, run.normal]).any(axis=1).mean()) if wb.any() else math.nan,
            "stale": int(stale[wb].sum()), "far": int(far[wb].sum()),
            "rate": wb.sum() / max(b1 - b0, 1e-9)}
    prev_level = {}
    diag = sorted(ctl.diag, key=lambda r: r["t"])
    for i_ev, ev in enumerate(run.events):
        t0, t1, aff = ev["t_inject"], ev["t_end"], ev["affected"]
        t_next = run.events[i_ev + 1]["t_inject"] if i_ev + 1 < len(run.events) else run.t_stop
        # Recovery: first message after t1 followed by 0.5 s of messages with every affected
        # joint valid, before the next fault.
        after = np.flatnonzero((ctl.arrival >= t1) & (ctl.arrival < t_next - 0.5))
        t_rec = math.nan
        good = finite[:, aff].all(axis=1) if aff.any() else np.ones(len(finite), bool)
        for i in after:
            run_sel = (ctl.arrival >= ctl.arrival[i]) & (ctl.arrival < ctl.arrival[i] + 0.5)
            if run_sel.sum() >= 10 and good[run_sel].all():
                t_rec = ctl.arrival[i]
                break
        t_hi = t_rec if math.isfinite(t_rec) else t_next
        w = window(t0, max(t_hi, t0 + 0.05))
        arr = ctl.arrival[w]
        gaps = np.diff(np.concatenate([[t0], arr, [t_hi]])) if arr.size else np.array([t_hi - t0])
        # First new WARN/ERROR about this fault after the injection.
        segs = ev["segments"]
        first, first_ja, first_ja_err = None, None, None
        deadline_ms = None   # joint_angle_node's deadline in use before the fault
        for r in diag:
            if r["t"] < t0:
                prev_level[r["d"]] = (r["l"], r["m"])
                if "deadline_ms" in r.get("v", {}):
                    deadline_ms = float(r["v"]["deadline_ms"])
                continue
            # The next fault's reports are not about this one; a killed recorder may only be
            # noticed when its DDS lease expires: up to the next fault.
            if r["t"] > (t_next if ev["name"].startswith("recorder") else min(t_hi + 5.0, t_next)):
                break
            if r["l"] < 1:
                continue
            pl, pm = prev_level.get(r["d"], (0, ""))
            about = (True if segs is None else any(s in r["d"] or s in r["m"] for s in segs)) \
                and _diag_counts(ev["name"], r)
            new = r["l"] > pl or r["m"] != pm
            if about and new:
                if first is None:
                    first = (r["t"] - t0, r["d"].split(":")[0])
                if first_ja is None and r["d"].startswith("joint_angle_node"):
                    first_ja = r["t"] - t0
                if first_ja_err is None and r["l"] >= 2 and r["d"].startswith("joint_angle_node"):
                    first_ja_err = r["t"] - t0
        # A sensor that stops: the joint-angle node's report, counted from the nominal
        # instant of the first sample that never came (target: within two periods).
        ja_due = ja_err_due = None
        if first_ja is not None and ("silent" in ev["name"] or "not answering" in ev["name"]):
            cols = [seg_idx[s] for s in (segs or rig.segments)]
            k0 = max(int(math.floor(float(rig.index_float(np.array([t0]))[0]))), 0)
            miss = np.flatnonzero(~rig.delivered[k0:, cols].all(axis=1))
            if miss.size:
                t_miss = float(rig.deadline(np.array([k0 + miss[0]]))[0])
                ja_due = (t0 + first_ja - t_miss) / period
                if first_ja_err is not None and first_ja_err > first_ja:   # a WARN first
                    ja_err_due = (t0 + first_ja_err - t_miss) / period
        # Bag: from the injection to the recovery, in sample indices (the recorder's own
        # fault: until well after its restart, so the whole gap is counted).
        bag_hi = t_hi + (RECORDER_GAP_WINDOW_S if ev["name"].startswith("recorder") else 0.0)
        k_lo, k_hi = (int(v) for v in np.rint(rig.index_float(np.array([t0, bag_hi]))))
        k_lo, k_hi = max(k_lo, 0), min(k_hi + 1, n)
        dl = rig.delivered[k_lo:k_hi]
        raw_lost = int((dl & ~recorded[k_lo:k_hi]).sum())
        complete = dl.all(axis=1)
        ja_lost = int((complete & ~ja_bag[k_lo:k_hi]).sum())
        rows.append({
            "name": ev["name"], "msgs": int(w.sum()),
            "nan_share": float((~finite[w][:, aff]).any(axis=1).mean()) if w.any() and aff.any() else math.nan,
            "stale": int(stale[w].sum()), "far": int(far[w].sum()), "gap": float(gaps.max()),
            "diag": first, "diag_ja": first_ja, "diag_ja_due_periods": ja_due, "deadline_ms": deadline_ms,
            "diag_ja_error_due_periods": ja_err_due,
            "recovery": t_rec - t1 if math.isfinite(t_rec) else math.nan, "recovery_bound": t_next - t1,
            "raw_lost": raw_lost, "raw_delivered": int(dl.sum()), "ja_lost": ja_lost,
            "ja_complete": int(complete.sum()),
            "stamp_err_ms": float(stamp_err[w].max() * 1e3) if w.any() else math.nan,
            "duration": t1 - t0,
        })
    total = {"stale": int(stale.sum()), "off_grid": int(off_grid.sum()), "dup": int(dup.sum()),
             "msgs": len(k)}
    if run.args.out:
        # Per message, for a look at any row afterwards (numpy .npz next to the table).
        np.savez_compressed(os.path.join(run.workdir, "messages.npz"), arrival=ctl.arrival, stamp_ns=ctl.stamp_ns,
                            position=ctl.position, err_deg=err, stamp_err_s=stamp_err, stale=stale,
                            names=np.array(names), clock_pieces=np.array(rig.clock_pieces, dtype=float),
                            events=np.array([[e["t_inject"], e["t_end"]] for e in run.events], dtype=float),
                            event_names=np.array([e["name"] for e in run.events]))
    fus_ev = [ev for ev in run.events if ev["name"].startswith("fusion")]
    if fus_ev:
        t_kill = fus_ev[0]["t_inject"]
        loaded = [r["t"] for r in diag if r["t"] > t_kill and r["d"].startswith("calibration_node")
                  and "loaded" in r["m"]]
        total["reload_s"] = min(loaded) - t_kill if loaded else math.nan
    rec_ev = [ev for ev in run.events if ev["name"].startswith("recorder")]
    if rec_ev and len(run.bags) >= 2:
        # Tail lost by the kill (last raw sample in the repaired bag vs the kill) and the gap
        # until the restarted recorder's first sample.
        r1, _, _ = gh.read_bag_indices(run.bags[:1], rig, delay, rig.segments)
        r2, _, _ = gh.read_bag_indices(run.bags[1:2], rig, delay, rig.segments)
        k_kill = float(rig.index_float(np.array([rec_ev[0]["t_inject"]]))[0])
        last1 = np.flatnonzero(r1.any(axis=1))
        first2 = np.flatnonzero(r2.any(axis=1))
        total["rec_tail_s"] = (k_kill - last1.max()) * period if last1.size else math.nan
        total["rec_gap_s"] = (first2.min() - k_kill) * period if first2.size else math.nan
        # The bridges' recording watch: first report of the kill, and when it was back to OK
        # (the killed recorder's participant gone from the graph).
        t_kill = rec_ev[0]["t_inject"]
        bridge = [r for r in diag if r["t"] > t_kill and "can_bridge" in r["d"].split(":")[0]]
        first = next((r for r in bridge if r["l"] >= 1 and _diag_counts(rec_ev[0]["name"], r)), None)
        if first is not None:
            total["rec_watch"] = (first["t"] - t_kill, first["m"])
            back = next((r for r in bridge if r["t"] > first["t"] and r["d"] == first["d"]
                         and "recorded by" in r["m"] and "interrupted" not in r["m"]), None)
            total["rec_watch_ok_s"] = back["t"] - t_kill if back is not None else math.nan
    return base, rows, total, bag_notes


def format_table(base, rows, total, run, codes, bag_notes, wall_s):
    out = []
    a = run.args
    out.append(f"Fault suite: {len(run.segments)} IMUs at {a.rate:g} Hz, simulated subject {a.seed}, "
               f"graph as 4 processes (rig+bridges | calibration+EKF+joint angles | recorder | controller); "
               f"{wall_s:.0f} s wall; host load average {run.load[0]:.1f} at the start, {os.getloadavg()[0]:.1f} "
               f"at the end ({os.cpu_count()} cores, shared); simulated rig process at nice "
               f"{run.rp.nice if run.rp.nice is not None else 0}, the graph's processes at {a.graph_nice}.")
    hl = gh.host_load(run.host_ticks0, gh.host_cpu_ticks(), time.monotonic() - run.host_t0)
    if "host_busy" in hl:
        out.append(f"The host over the run: {hl['host_busy']:.2f} of {os.cpu_count()} cores busy (every process, "
                   f"this suite's too), {100 * hl['host_steal']:.1f} % of CPU time stolen by the hypervisor.")
    sl = run.rp.sync_lateness_ms()
    out.append(f"The simulated SYNC master's send lateness (a Python thread sharing the GIL with the bridges): "
               f"p50 {sl[0]:.2f}, p99 {sl[1]:.2f}, max {sl[2]:.2f} ms.")
    bc = run.rp.bridge_counters()
    overdue = max(c["sync_overdue"] for c in bc.values())
    late = max(c["sync_after_due"] for c in bc.values())
    out.append(f"The bridges' SYNC watch: {overdue} overdue SYNC(s) reported per bridge (the most of any bridge), "
               f"{late} of them then came late after all (the simulated master later than the SYNC wait: a WARN "
               f"flap of every joint, no data lost).")
    out.append(f"Baseline (walking, no fault, {run.baseline[1] - run.baseline[0]:.0f} s): {base['msgs']} messages "
               f"({base['rate']:.0f}/s) at the controller, {100 * base['nan']:.2f} % with a normally valid joint NaN, "
               f"stale valid {base['stale']}, >10° off {base['far']}.")
    out.append("")
    out.append("| fault | msgs | affected NaN | stale valid (must be 0) | >10° off | longest gap s "
               "| stamp error max ms | "
               "first /diagnostics s (node) | joint_angle_node diag s | same, periods after the first missing "
               "sample's instant (joint_angle_node's deadline before the fault) | recovery s "
               "| bag lost raw / joint_angles |")
    out.append("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        d = f"{r['diag'][0]:.3f} ({r['diag'][1]})" if r["diag"] else "none"
        dj = f"{r['diag_ja']:.3f}" if r["diag_ja"] is not None else "none"
        dd = f"{r['diag_ja_due_periods']:.2f}" if r.get("diag_ja_due_periods") is not None else "-"
        if r.get("deadline_ms") is not None and dd != "-":
            dd += f" ({r['deadline_ms']:.1f} ms)"
        if r.get("diag_ja_error_due_periods") is not None:
            dd = f"WARN {dd}, ERROR {r['diag_ja_error_due_periods']:.2f}"
        rec = f"{r['recovery']:.2f}" if math.isfinite(r["recovery"]) else f"> {r['recovery_bound']:.0f}"
        nan = f"{100 * r['nan_share']:.1f} %" if math.isfinite(r["nan_share"]) else "-"
        out.append(f"| {r['name']} | {r['msgs']} | {nan} | {r['stale']} | {r['far']} | {r['gap']:.2f} | "
                   f"{r['stamp_err_ms']:.2f} | {d} | {dj} | {dd} | "
                   f"{rec} | {r['raw_lost']} of {r['raw_delivered']} / {r['ja_lost']} of {r['ja_complete']} |")
    out.append("")
    out.append(f"Whole run: {total['msgs']} messages at the controller, stale valid {total['stale']} "
               f"(repeated stamps {total['dup']}); stamps more than 30 % of a period from any sample instant of "
               f"the rig: {total['off_grid']} (stamp error = |stamp + DLPF delay - nearest SYNC deadline|, at most "
               f"half a period by construction).")
    if run.repair:
        rp = run.repair
        out.append(f"Recorder SIGKILL: repair took {rp['seconds']:.2f} s, {rp['messages']} messages kept, "
                   f"{rp['torn_bytes']} torn bytes dropped; the repaired bag ends "
                   f"{total.get('rec_tail_s', math.nan):.2f} s of sample time before the kill; the restarted "
                   f"recorder's bag ({os.path.basename(run.bags[-1])}) starts {total.get('rec_gap_s', math.nan):.2f} s "
                   f"after it.")
    if "rec_watch" in total:
        t, m = total["rec_watch"]
        out.append(f"Recorder SIGKILL, the bridges' recording watch: first report {t:.2f} s after the kill "
                   f"(\"{m}\"); OK again (\"recorded by\", the killed recorder gone from the graph) "
                   f"{total.get('rec_watch_ok_s', math.nan):.2f} s after the kill.")
    elif run.repair:
        out.append("Recorder SIGKILL: no bridge reported it.")
    if "reload_s" in total:
        t = total["reload_s"]
        out.append("Fusion restart: " + (f"calibration_node reported the calibration loaded from the session file "
                                         f"{t:.2f} s after the kill." if math.isfinite(t) else
                                         "calibration_node never reported a calibration loaded from the session file."))
    for note in bag_notes:
        out.append(f"bag: {note}")
    bad = {k: v for k, v in codes.items() if v not in (0, None, -2, 130)}
    if bad:
        out.append(f"exit codes: {bad}")
    return "\n".join(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--segments", default="pelvis,thigh_r,shank_r,foot_r",
                    help="comma list or 'all' (default: pelvis and right leg, 4 IMUs)")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--long-silence-s", type=float, default=30.0,
                    help="duration of the long board silence (0: skip it; default 30)")
    ap.add_argument("--drift-ppm", type=float, default=500.0, help="main-board crystal error during the drift fault")
    ap.add_argument("--baseline-s", type=float, default=5.0)
    ap.add_argument("--graph-nice", type=int, default=0,
                    help="niceness of the graph's processes (fusion, recorder, controller; default 0)")
    ap.add_argument("--rig-nice", type=int, default=gh.RIG_NICE,
                    help="niceness of the simulated rig's process (default -10 when allowed; 0: leave it)")
    ap.add_argument("--out", default="", help="keep logs, bags and the table here (default: a temp dir, removed)")
    ap.add_argument("--only", default="", help="comma list of words: run only the faults whose name contains one "
                                               "(e.g. 'bus-off,clock'; default: all)")
    args = ap.parse_args()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    workdir = os.path.abspath(args.out) if args.out else tempfile.mkdtemp(prefix="fault_suite_")
    os.makedirs(workdir, exist_ok=True)
    t_wall = time.monotonic()
    run = Run(args, workdir)
    codes = {}
    try:
        run.run()
    finally:
        codes = run.close()
    ctl = gh.ControllerLog(os.path.join(workdir, "controller.jsonl"))
    base, rows, total, notes = analyse(run, ctl)
    table = format_table(base, rows, total, run, codes, notes, time.monotonic() - t_wall)
    print(table)
    with open(os.path.join(workdir, "fault_table.md"), "w") as fh:
        fh.write(table + "\n")
    if not args.out:
        shutil.rmtree(workdir, ignore_errors=True)
    else:
        print(f"\nlogs, bags and the table in {workdir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
