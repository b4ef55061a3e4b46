#!/usr/bin/env python3
"""Compare and study on simulated subjects: gait events, clock offset and drift, agreement.

For each subject seed: ``imu_driver.simulation`` draws a body, mountings and MPU-6050
boards; the subject performs the calibration protocol, then walks ``--walk`` seconds
with turns at the walkway ends and standing between bouts. The raw session is written
as a bag (``validation.simbag``) and reprocessed by the offline pipeline
(``validation.pipeline``: the live nodes' cores) into ``OUT/study/simNNN_walk/bag``;
the simulator's ground truth goes next to it as ``reference.csv`` *on another clock*:
starting from its own zero (a random 0-5 s before the session, as a motion-capture
export) and running at a random rate difference (±300 ppm), as an unsynchronised system
would. Then ``validation study`` compares every
trial (lag and drift searched, gait events from the bag's shank gyroscope) and writes
each trial's report with figures and the study summary.

Printed:

1. initial contacts detected from the simulated shank and foot gyroscopes (MPU-6050
   model: noise, bias, 1000 °/s range) against the simulator's own contacts, per subject
   and pooled: the heel-strike-transient method (``validation.gait``, the default) and
   the post-swing minimum it replaced (Aminian 2002 / Salarian 2004), mean, SD and worst
   error in ms; missed contacts, detections the simulator does not list, fallbacks; and
   the pooled error by walking phase (straight, turn, first stride of a bout);
2. a trial without gait (the protocol only, no walking): what the detector and compare
   say (no crash);
3. the clock: known lag and drift against what compare found;
4. the study summary across subjects (``study.md``), and where the reports are.

Ground truth of the events: ``Session.events['initial_contact_<side>']``, the instants
the simulator's gait phase of that leg crosses 0 (heel strike of the normative curves),
listed while the gait intensity is above one half; the simulator starts its heel-strike
soft-tissue response at those instants.

    python benchmarks/validation_compare.py [--seeds 1 2 ... | --subjects 12] [--walk 40]
                                            [--out benchmarks/out/validation_compare] [--jobs 2]
"""
from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
MATCH_S = 0.3          # a detection within this of a true contact is its match


def match_errors(detected, truth):
    """Signed error (s) of the nearest detection to each true contact (NaN: none within MATCH_S)."""
    detected = np.asarray(detected, dtype=float)
    if detected.size == 0:
        return np.full(len(truth), np.nan)
    err = np.array([detected[np.argmin(np.abs(detected - x))] - x for x in truth])
    err[np.abs(err) > MATCH_S] = np.nan
    return err


def phase_of(session, t_s):
    """'turn', 'first stride' (the first contact after walking starts or after a stand) or 'straight'."""
    walk = session.phase("walk")
    starts = [walk.start_s] + [p.end_s for p in session.phases if p.name == "stand"]
    for p in session.phases:
        if p.name == "turn" and p.start_s <= t_s < p.end_s:
            return "turn"
    return "first stride" if any(0.0 <= t_s - s < 1.6 * session.subject.gait.stride_time_s for s in starts) \
        else "straight"


def make_trial(seed, walk_s, study_dir, raw_dir, rng):
    """Simulate one subject, reprocess its raw bag, write its shifted+stretched reference."""
    from validation.pipeline import run_pipeline
    from validation.references import write_angle_csv
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag
    session, streams = simulated_raw_streams(seed=seed, walk_s=walk_s)
    raw = raw_dir / f"sim{seed:03d}"
    write_raw_bag(raw, session.t, streams)
    trial = study_dir / f"sim{seed:03d}_walk"
    trial.mkdir(parents=True)
    run_pipeline(raw, trial / "bag")
    start = float(rng.uniform(0.0, 5.0))
    drift = float(rng.uniform(-300e-6, 300e-6))
    t0 = BASE_STAMP_NS * 1e-9
    # Reference clock: its own zero a few seconds before the session (like a Vicon export),
    # its rate off by ``drift``: t_est = t_ref + lag + drift·(t_ref − t_ref[0]).
    t_ref = start + session.t / (1.0 + drift)
    write_angle_csv(trial / "reference.csv", t_ref, session.joint_angles)
    return session, raw, {"lag_s": t0 - start, "drift_ppm": 1e6 * drift}


def ic_rows(seed, session, raw):
    from validation.compare import read_bag_gyro
    from validation.gait import initial_contacts_from_gyro
    from validation.simbag import BASE_STAMP_NS
    gyro = read_bag_gyro(raw)
    truth = session.events["initial_contact_r"]
    rows = []
    for seg in ("shank_r", "foot_r"):
        t, g = gyro[seg]
        t = t - BASE_STAMP_NS * 1e-9
        new = initial_contacts_from_gyro(t, g, "r", seg)
        old = initial_contacts_from_gyro(t, g, "r", seg, transient=False)
        e_new, e_old = match_errors(new.ic_s, truth), match_errors(old.ic_s, truth)
        unlisted = [x for x in new.ic_s if np.min(np.abs(truth - x)) > MATCH_S]
        rows.append({"seed": seed, "segment": seg, "n": len(truth), "missed": int(np.isnan(e_new).sum()),
                     "unlisted": len(unlisted), "fallback": new.fallback_ic, "new": e_new, "old": e_old,
                     "phase": [phase_of(session, x) for x in truth]})
    return rows


def stats_ms(err):
    e = 1000.0 * np.asarray(err, dtype=float)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return "      -      -      -"
    return f"{e.mean():6.1f} {e.std(ddof=1) if e.size > 1 else 0.0:6.1f} {e[np.argmax(np.abs(e))]:6.0f}"


def no_gait_check(work):
    """The protocol only (no walking): detector and compare must say so, not crash."""
    from imu_driver.simulation import write_ground_truth_csv
    from validation.compare import read_bag_gyro, run_compare
    from validation.gait import initial_contacts_from_gyro
    from validation.simbag import BASE_STAMP_NS, simulated_raw_streams, write_raw_bag
    session, streams = simulated_raw_streams(seed=99, walk_s=0.0)
    write_raw_bag(work / "nogait_raw", session.t, streams)
    t, g = read_bag_gyro(work / "nogait_raw")["shank_r"]
    ev = initial_contacts_from_gyro(t, g, "r", "shank_r")
    write_ground_truth_csv(work / "nogait_truth.csv", session, t0_s=BASE_STAMP_NS * 1e-9)
    s = run_compare(work / "nogait_truth.csv", work / "nogait_truth.csv", work / "nogait_out", lag_s=0.0,
                    gyro_bag=work / "nogait_raw", figures=False)
    warn = next((w for w in s["warnings"] if "no gait cycle" in w), "(no warning)")
    return ev, s, warn


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--subjects", type=int, default=12, help="seeds 1..N when --seeds is not given")
    ap.add_argument("--walk", type=float, default=40.0, help="walking seconds per subject")
    ap.add_argument("--out", default=str(REPO / "benchmarks" / "out" / "validation_compare"))
    ap.add_argument("--jobs", type=int, default=2, help="study workers")
    ns = ap.parse_args()
    from validation.study import run_study

    seeds = ns.seeds or list(range(1, ns.subjects + 1))
    out = Path(ns.out)
    if out.exists():
        shutil.rmtree(out)
    study_dir, raw_dir = out / "study", out / "raw"
    study_dir.mkdir(parents=True)
    raw_dir.mkdir()
    rng = np.random.default_rng(2026)
    rows, clocks = [], {}
    tic = time.perf_counter()
    for k, seed in enumerate(seeds, 1):
        session, raw, clock = make_trial(seed, ns.walk, study_dir, raw_dir, rng)
        clocks[f"sim{seed:03d}_walk"] = clock
        rows += ic_rows(seed, session, raw)
        print(f"[{k}/{len(seeds)}] subject {seed}: simulated, reprocessed ({time.perf_counter() - tic:.0f} s)",
              file=sys.stderr, flush=True)

    print(f"\n1. Initial contact (right leg) from the simulated MPU-6050 gyroscope vs the simulator's contacts, "
          f"{len(seeds)} subjects, {ns.walk:g} s walking each (turns, a stand between bouts)")
    print(f"{'subject':>7} {'segment':>8} {'contacts':>8} {'missed':>6} {'unlisted':>8} {'fallback':>8} | "
          f"{'transient onset (ms): mean SD worst':>35} | {'post-swing minimum (ms): mean SD worst':>38}")
    for r in rows:
        print(f"{r['seed']:>7} {r['segment']:>8} {r['n']:>8} {r['missed']:>6} {r['unlisted']:>8} {r['fallback']:>8} | "
              f"{stats_ms(r['new']):>35} | {stats_ms(r['old']):>38}")
    for seg in ("shank_r", "foot_r"):
        mine = [r for r in rows if r["segment"] == seg]
        new = np.concatenate([r["new"] for r in mine])
        old = np.concatenate([r["old"] for r in mine])
        print(f"{'all':>7} {seg:>8} {sum(r['n'] for r in mine):>8} {sum(r['missed'] for r in mine):>6} "
              f"{sum(r['unlisted'] for r in mine):>8} {sum(r['fallback'] for r in mine):>8} | {stats_ms(new):>35} | "
              f"{stats_ms(old):>38}")
    print("\n   pooled by walking phase (transient onset; mean SD worst ms, contacts)")
    for seg in ("shank_r", "foot_r"):
        mine = [r for r in rows if r["segment"] == seg]
        for ph in ("straight", "turn", "first stride"):
            e = np.concatenate([np.asarray(r["new"])[np.asarray(r["phase"]) == ph] for r in mine])
            print(f"   {seg:>8} {ph:>13}: {stats_ms(e)}  ({e.size})")

    ev, s, warn = no_gait_check(out)
    print("\n2. A trial without gait (the calibration protocol only, no walking)")
    print(f"   detector: {len(ev.ic_s)} contacts, {len(ev.strides)} strides; notes: {'; '.join(ev.notes)}")
    print(f"   compare: {len(s['joints'])} joints compared, warning: {warn}")

    tic = time.perf_counter()
    study = run_study(study_dir, out / "report", jobs=ns.jobs)
    elapsed = time.perf_counter() - tic
    print(f"\n3. Clock: reference offset and rate difference known, found by compare (study of {len(seeds)} trials)")
    print(f"{'trial':>12} {'lag s':>10} {'found s':>10} {'err ms':>7} {'drift ppm':>9} {'found':>11} {'err ppm':>7}")
    for tr in study["trials"]:
        c = clocks[tr["name"]]
        if not tr.get("ok"):
            print(f"{tr['name']:>12} FAILED: {tr['error']}")
            continue
        found_d = tr.get("drift_ppm")
        print(f"{tr['name']:>12} {c['lag_s']:>10.3f} {tr['lag_s']:>10.3f} {1000 * (tr['lag_s'] - c['lag_s']):>7.1f} "
              f"{c['drift_ppm']:>9.0f} {found_d:>11.0f} {found_d - c['drift_ppm']:>7.0f}")
    print(f"\n4. Study summary across subjects (mean ± SD of the subject means; {study['n_ok']}/{study['n_trials']} "
          f"trials, {elapsed:.0f} s with {study['jobs']} workers)")
    print(f"{'joint':<22} {'r':>15} {'RMSE °':>12} {'RMSE−off °':>12} {'bias °':>12} {'LoA °':>16}")
    for j, d in study["across_subjects"].items():
        def ms(k, digits, d=d):
            return f"{d[k + '_mean']:.{digits}f} ± {d[k + '_sd']:.{digits}f}"
        print(f"{j:<22} {ms('r', 3):>15} {ms('rmse_deg', 2):>12} {ms('rmse_offset_removed_deg', 2):>12} "
              f"{ms('bias_deg', 2):>12} {d['loa_low_deg_mean']:>7.1f} … {d['loa_high_deg_mean']:<6.1f}")
    print(f"\nstudy: {out / 'report' / 'study.md'}; one trial's report: "
          f"{out / 'report' / 'trials' / study['trials'][0]['name'] / 'summary.md'}")
    print(f"the same by hand: ros2 run validation study {study_dir} --out {out / 'report'}")
    return 0 if study["n_failed"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
