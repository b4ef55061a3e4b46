"""Compare estimated joint angles with a reference system: ``ros2 run validation compare``.

``compare ESTIMATE REFERENCE --out DIR`` reads the estimate (a rosbag2 bag with the
``joint_angles`` topic, or the project's angle CSV), reads the reference in any
format of :mod:`validation.references`, finds the clock offset and the clock drift
between the two (:mod:`validation.alignment`; both reported, either can be given),
resamples both to one rate over the overlapping span,
computes the metrics of :mod:`validation.metrics` per joint, detects gait cycles
(:mod:`validation.gait`) and writes figures, ``summary.md`` and ``metrics.json``
(:mod:`validation.report`). Bad input ends with one line on stderr and exit code 2.
"""
from __future__ import annotations

import math
import os
import sys
from pathlib import Path

import numpy as np

from marcha_common import cli_args
from marcha_common.contract import JOINT_NAMES, SEGMENTS
from validation import gait as gait_mod
from validation import compare_checks as inputs
from validation.alignment import (ClockModel, LagSearchError, estimate_drift, estimate_lag, overlap_span,
                                  resample, uniform_grid)
from validation.metrics import agreement, cmc, icc, rom_errors
from validation.estimate import CompareError, load_estimate, read_bag_angles, read_bag_gyro
from validation.references import (FORMATS, AngleSeries, ReferenceFormatError, load_map_file, nan_spans,
                                   parse_map_spec, read_reference)
from validation.report import format_summary_table

MIN_OVERLAP_S = 2.0        # shorter overlaps give no meaningful correlation or cycle
MAX_COMMON_RATE_HZ = 200.0
CHUNK_S = 60.0             # reference stretch for the lag when a drift smears the overall peak
MAX_LAG_S = 1e10           # s: an epoch clock (~1.8e9 s) against a zero-based one, with room
MAX_DRIFT_PPM = 1e4        # 1 %: far beyond any crystal, short of a unit mistake

__all__ = ["CompareError", "run_compare", "format_summary_table", "load_estimate", "read_bag_angles", "main"]


# --- the comparison ----------------------------------------------------------------------

def _gyro_sources(estimate: AngleSeries, side: str, segments_gyro):
    """Candidate (segment, t, gyro) for one side, in order of preference."""
    if isinstance(segments_gyro, dict):
        out = []
        for seg, val in segments_gyro.items():
            if seg.endswith(f"_{side}"):
                t, g = val
                out.append((seg, np.asarray(t, float), np.asarray(g, float)))
        return out
    names = list(segments_gyro) if segments_gyro else [f"shank_{side}", f"foot_{side}"]
    return [(s, *estimate.gyro[s]) for s in names if s in estimate.gyro and s.endswith(f"_{side}")]


def _gait_events(estimate, side, segments_gyro, grid, est_on_grid, span):
    notes = []
    gyro_seen = False     # a usable gyroscope that found no gait means no gait, not "ask the knee"
    for seg, t, g in _gyro_sources(estimate, side, segments_gyro):
        inside = (t >= span[0] - 1.0) & (t <= span[1] + 1.0)
        if inside.sum() < 50:
            notes.append(f"{seg}: too few gyroscope samples in the compared span")
            continue
        ev = gait_mod.initial_contacts_from_gyro(t[inside], g[inside], side, seg)
        gyro_seen = gyro_seen or "without a usable time base" not in " ".join(ev.notes)
        if ev.strides:
            ev.notes = notes + ev.notes
            return ev
        notes += [f"{seg}: {n}" for n in ev.notes] or [f"{seg}: no stride found"]
    if gyro_seen:
        return gait_mod.GaitEvents(side=side, method="none", ic_s=np.zeros(0), strides=[],
                                   notes=notes + ["no walking found by the gyroscope: no gait cycles"])
    knee = est_on_grid.get(f"knee_flexion_{side}")
    if knee is not None and np.isfinite(knee).sum() > 50:
        ev = gait_mod.initial_contacts_from_knee(grid, knee, side)
        ev.notes = notes + ev.notes
        return ev
    return gait_mod.GaitEvents(side=side, method="none", ic_s=np.zeros(0), strides=[],
                               notes=notes + ["no shank/foot gyroscope and no knee angle: no gait cycles"])


def _lag_from_reference_chunks(est, est_mat, ref, ref_mat, rate, max_lag_s, lag_joints):
    """``(LagResult, reference-clock centre)`` of the first clear lag of a CHUNK_S stretch of
    the reference searched against the whole estimate, or None (a short reference: None)."""
    t = ref.t
    if t[-1] - t[0] < 2.0 * CHUNK_S:
        return None
    for a in np.arange(t[0], t[-1] - CHUNK_S + 1e-9, 0.5 * CHUNK_S):
        m = (t >= a) & (t <= a + CHUNK_S)
        try:
            res = estimate_lag(est.t, est_mat, t[m], ref_mat[m], rate_hz=rate, max_lag_s=max_lag_s,
                               joints=lag_joints)
        except LagSearchError:
            continue
        if res.clear:
            return res, float(a + 0.5 * CHUNK_S)
    return None


def _fmt_span(lo, hi):
    return f"{lo:.2f}–{hi:.2f} s"


def _load_inputs(estimate, reference, reference_format, maps, time_col, time_scale, gyro_bag, rate_hz,
                 segments_gyro):
    """Read and check the two recordings: ``(est, ref, warnings, partial_reasons)``."""
    maps = [parse_map_spec(m) if isinstance(m, str) else m for m in (maps or [])]
    est = load_estimate(estimate)
    if gyro_bag is not None:
        est.gyro.update(read_bag_gyro(gyro_bag))
    ref = read_reference(reference, reference_format, maps, time_col=time_col, time_scale=time_scale)
    warnings = list(est.warnings) + list(ref.warnings)
    partial_reasons = []
    try:
        inputs.check_inputs(est, ref, rate_hz, segments_gyro)
    except inputs.InputError as exc:
        raise CompareError(str(exc)) from None
    for series, what in ((est, "estimate"), (ref, "reference")):
        partial_reasons += inputs.unit_suspects(series, what, warnings)
    if not partial_reasons:
        partial_reasons += inputs.unit_mismatches(est, ref, warnings)
    for flag, partial in getattr(est, "recording_flags", ()):
        warnings.append(f"{est.source}: {flag}")
        if partial:
            partial_reasons.append(f"recording flagged: {flag}")
    return est, ref, warnings, partial_reasons


def _compared_joints(joints, est, ref, warnings, partial_reasons):
    """The joints to compare, each with valid samples in both: ``(joints, not_compared)``."""
    not_compared = {}
    if joints:
        joints = list(joints)
        for j in joints:
            if j not in JOINT_NAMES:
                raise CompareError(f"unknown joint {j!r}; expected one of {', '.join(JOINT_NAMES)}")
            if j not in est.angles:
                raise CompareError(f"{est.source}: no {j} in the estimate (has {', '.join(est.angles)})")
            if j not in ref.angles:
                raise CompareError(f"{ref.source}: no {j} in the reference (has {', '.join(ref.angles)})")
    else:
        joints = [j for j in JOINT_NAMES if j in est.angles and j in ref.angles]
        if not joints:
            raise CompareError(f"no joint in common: estimate {est.source} has {', '.join(est.angles)}; "
                               f"reference {ref.source} has {', '.join(ref.angles)}")
        not_compared = inputs.unmatched_joints(est, ref, warnings, partial_reasons)
    for j in list(joints):
        for s, name in ((est, "estimate"), (ref, "reference")):
            if not np.isfinite(s.angles[j]).any():
                warnings.append(f"{s.source}: {j} has no valid sample in the {name}; not compared")
                partial_reasons.append(f"{j}: no valid {name} sample")
                not_compared[j] = f"no valid {name} sample"
                joints.remove(j)
                break
    if not joints:
        raise CompareError("no joint has valid samples in both recordings")
    return joints, not_compared


def _lag_joints(lag_joints, joints):
    """The joints the lag search uses.

    Knee and hip flexion by default: the largest, most repeatable excursions of gait and
    the best measured by IMU and optical systems alike.
    """
    if lag_joints:
        lag_joints = [j for j in lag_joints if j in joints]
        if not lag_joints:
            raise CompareError("none of the lag joints is compared; pick them among " + ", ".join(joints))
        return lag_joints
    return [j for j in joints if j.startswith(("knee_flexion", "hip_flexion"))] or list(joints)


def _lag_from_starts(est, ref, estimate, gyro_bag, lag_s, warnings, partial_reasons):
    """The lag of a shared start trigger: ``(lag_s, estimate start s, what the start is)``."""
    if lag_s is not None:
        raise CompareError("give either a lag or align_starts, not both")
    try:
        est_start, start_what = inputs.estimate_start(est, estimate, gyro_bag)
    except inputs.InputError as exc:
        raise CompareError(str(exc)) from None
    if start_what.startswith("first row"):
        warnings.append(f"--align-starts: {est.source} holds no raw IMU sample, so its first joint angle "
                        f"(after the calibration) stands for the recording's start")
        partial_reasons.append("align-starts: the estimate's start is its first joint angle, not its first "
                               "raw sample")
    return float(est_start - ref.t[0]), est_start, start_what   # a shared trigger started both recordings


def _searched_clock(est, ref, lag_joints, rate, max_lag_s, drift_ppm, given_drift, anchor):
    """Search the lag (and the drift unless given): ``(ClockModel, lag info dict, LagResult)``."""
    # With a given drift the search runs on the reference's clock rescaled to the estimate's rate.
    ref_t_search = ref.t + given_drift * (ref.t - anchor)
    est_mat = np.column_stack([est.angles[j] for j in lag_joints])
    ref_mat = np.column_stack([ref.angles[j] for j in lag_joints])
    try:
        lag_res = estimate_lag(est.t, est_mat, ref_t_search, ref_mat, rate_hz=min(rate, 100.0),
                               max_lag_s=max_lag_s, joints=lag_joints)
    except LagSearchError as exc:
        raise CompareError(f"lag search between {est.source} and {ref.source}: {exc}") from None
    lag_at = None
    if not lag_res.clear and drift_ppm is None:
        # A drift that adds up to a good part of a stride over a long recording smears the
        # overall peak; a stretch of the reference short enough not to be smeared may
        # still find it, and the drift is then followed outward from there.
        chunk = _lag_from_reference_chunks(est, est_mat, ref, ref_mat, min(rate, 100.0), max_lag_s, lag_joints)
        if chunk is not None:
            lag_res, lag_at = chunk
    if not lag_res.clear:
        raise CompareError(f"lag search between {est.source} and {ref.source}: {lag_res.message}")
    lag_info = dict(lag_res.as_dict(), source="cross-correlation")
    if lag_at is not None:
        lag_info["message"] += f" (from the reference's {_fmt_span(lag_at - 0.5 * CHUNK_S, lag_at + 0.5 * CHUNK_S)})"
    if drift_ppm is None:
        clock = estimate_drift(est.t, est_mat, ref.t, ref_mat, rate_hz=min(rate, 100.0), lag_s=lag_res.lag_s,
                               anchor_s=anchor, lag_at_s=lag_at)
        lag_info["drift_source"] = "estimated" if clock.drift_estimated else "not estimated (0)"
    else:
        clock = ClockModel(lag_s=lag_res.lag_s, drift=given_drift, anchor_s=anchor,
                           message=f"drift {drift_ppm:+g} ppm given, not estimated")
        lag_info["drift_source"] = "given"
    return clock, lag_info, lag_res


def _clock(est, ref, lag_s, drift_ppm, lag_joints, rate, max_lag_s):
    """The reference clock on the estimate's: ``(ClockModel, lag info dict, LagResult or None)``."""
    if drift_ppm is not None and not math.isfinite(drift_ppm):
        raise CompareError(f"drift {drift_ppm} ppm: not a number")
    anchor = float(ref.t[0])
    given_drift = 0.0 if drift_ppm is None else 1e-6 * float(drift_ppm)
    if lag_s is None:
        return _searched_clock(est, ref, lag_joints, rate, max_lag_s, drift_ppm, given_drift, anchor)
    clock = ClockModel(lag_s=float(lag_s), drift=given_drift, anchor_s=anchor,
                       message=(f"drift {drift_ppm:+g} ppm given" if drift_ppm is not None
                                else "drift not estimated with a given lag (0 ppm; give --drift)"))
    lag_info = {"lag_s": clock.lag_s, "source": "given", "message": f"lag {clock.lag_s:.3f} s given, not searched",
                "drift_source": "given" if drift_ppm is not None else "not estimated (0)"}
    return clock, lag_info, None


def _complete_lag_info(lag_info, clock, ref, start):
    """Add the clock model (and the shared start, ``(estimate start s, what)`` or None) to ``lag_info``."""
    if start is not None:
        est_start, start_what = start
        lag_info["source"] = "starts"
        lag_info["message"] = (f"first samples taken as simultaneous (lag {clock.lag_s:.3f} s = estimate start "
                               f"({start_what}) − reference start), not searched")
        lag_info["estimate_start_s"] = est_start
    lag_info.update(clock.as_dict())
    lag_info["lag_s"] = clock.lag_s
    lag_info["lag_end_s"] = clock.lag_at(ref.t[-1])


def _common_grid(est, ref, ref_t, clock, rate, joints):
    """Both recordings resampled over their overlap: ``(span, grid, est_g, ref_g)``."""
    lag = clock.lag_s
    span = overlap_span(est.t, ref_t, 0.0)
    if span is None or span[1] - span[0] < MIN_OVERLAP_S:
        raise CompareError(f"no time overlap of at least {MIN_OVERLAP_S:g} s: estimate {est.source} spans "
                           f"{_fmt_span(est.t[0], est.t[-1])}, reference {ref.source} spans "
                           f"{_fmt_span(ref_t[0], ref_t[-1])} on the estimate's clock "
                           f"(lag {lag:.3f} s, drift {clock.drift_ppm:+.0f} ppm)")
    grid = uniform_grid(span[0], span[1], rate)
    gap_e = max(2.5 / est.rate_hz, 1.5 / rate)
    gap_r = max(2.5 / ref.rate_hz, 1.5 / rate)
    est_g = {j: resample(est.t, est.angles[j], grid, gap_e) for j in joints}
    ref_g = {j: resample(ref_t, ref.angles[j], grid, gap_r) for j in joints}
    return span, grid, est_g, ref_g


def _report_reference_gaps(ref, ref_t, span, joints, warnings, partial_reasons):
    """Warn of the reference's gaps, on the reference's own clock (that is how its user finds them)."""
    in_ref = (ref_t >= span[0]) & (ref_t <= span[1])
    for j in joints:
        gaps = nan_spans(ref.t[in_ref], ref.angles[j][in_ref])
        if gaps:
            total = sum(n for *_, n in gaps)
            shown = "; ".join(f"{a:.2f}–{b:.2f} s ({n} samples)" for a, b, n in gaps[:5])
            more = f" and {len(gaps) - 5} more" if len(gaps) > 5 else ""
            warnings.append(f"{ref.source}: {ref.columns.get(j, j)} missing {total} samples in the compared span "
                            f"(reference clock): {shown}{more}; those instants are excluded")
            partial_reasons.append(f"{j}: reference gaps excluded ({total} samples)")


def _events_per_side(est, joints, segments_gyro, grid, est_g, span, warnings):
    """The gait events of each compared side, strides within ``span``: ``{side: GaitEvents}``."""
    events = {}
    for side in sorted({j[-1] for j in joints}, key="rl".index):
        ev = _gait_events(est, side, segments_gyro, grid, est_g, span)
        ev.strides = [(a, b) for a, b in ev.strides if a >= span[0] and b <= span[1]]
        ev.ic_s = ev.ic_s[(ev.ic_s >= span[0]) & (ev.ic_s <= span[1])]
        events[side] = ev
        if not ev.strides:
            warnings.append(f"side {side}: no gait cycle found ({'; '.join(ev.notes) or ev.method}); "
                            f"no ROM per stride or cycle curves")
    return events


def _warn_agreement(j, m, ref, warnings, partial_reasons):
    """Warn of a joint's too few pairs, constant signal or opposite sign."""
    if m["n"] < 3:
        warnings.append(f"{j}: only {m['n']} valid pairs; metrics undefined")
        partial_reasons.append(f"{j}: fewer than 3 valid pairs")
    elif not np.isfinite(m["raw"]["r"]):
        warnings.append(f"{j}: one signal is constant over the compared span; r is undefined")
    elif m["raw"]["r"] < -0.5:
        warnings.append(f"{j}: estimate and reference are anti-correlated (r = {m['raw']['r']:.2f}): "
                        f"probably opposite sign conventions ({ref.columns.get(j, j)}); not flipped — "
                        f"map the reference with sign -1 if that is so")


def _add_cycles(entry, j, grid, est_j, ref_j, ev, plot_cycles):
    """Add a joint's ROM per stride, cycle curves and CMC to ``entry`` (its strides in ``ev``)."""
    idx = gait_mod.cycle_index_ranges(grid, ev.strides)
    entry["rom"] = rom_errors(est_j, ref_j, idx)
    ce = gait_mod.normalise_cycles(grid, np.degrees(est_j), ev.strides)
    cr = gait_mod.normalise_cycles(grid, np.degrees(ref_j), ev.strides)
    both = np.all(np.isfinite(ce), axis=1) & np.all(np.isfinite(cr), axis=1)
    entry["cycles"] = {"n_cycles": int(both.sum()), "gait_event_method": ev.method,
                       "percent": list(range(101))}
    if both.any():
        for key, arr in (("estimate", ce[both]), ("reference", cr[both])):
            entry["cycles"][f"{key}_mean_deg"] = arr.mean(axis=0).tolist()
            entry["cycles"][f"{key}_sd_deg"] = (arr.std(axis=0, ddof=1) if arr.shape[0] > 1
                                                else np.full(101, math.nan)).tolist()
        plot_cycles[j] = (ce[both], cr[both])
        entry["cmc"] = cmc(np.stack([ce[both], cr[both]], axis=1))   # (strides, 2 systems, 101)


def _joint_entry(j, est, ref, grid, est_g, ref_g, lag, ev, plot_cycles, warnings, partial_reasons):
    """One joint's metrics dict (``summary['joints'][j]``)."""
    m = agreement(est_g[j], ref_g[j])
    n_grid = int(np.isfinite(ref_g[j]).sum())
    agree = icc(np.degrees(np.column_stack([est_g[j], ref_g[j]])))
    entry = {"n": m["n"], "lag_s": lag, **m["raw"], "raw": m["raw"], "offset_removed": m["offset_removed"],
             "icc_2_1": agree["icc_2_1"], "icc": agree, "cmc": math.nan,
             "offset_deg": m["offset_deg"], "estimate_column": est.columns.get(j, j),
             "reference_column": ref.columns.get(j, j),
             "valid_fraction": m["n"] / grid.size, "estimate_invalid_samples": int(n_grid - m["n"])}
    _warn_agreement(j, m, ref, warnings, partial_reasons)
    if ev.strides:
        _add_cycles(entry, j, grid, est_g[j], ref_g[j], ev, plot_cycles)
    return entry


def run_compare(estimate, reference, out_dir, *, reference_format: str = "auto", lag_s: float | None = None,
                joints=None, segments_gyro=None, maps=None, max_lag_s: float | None = None,
                rate_hz: float | None = None, time_col=None, time_scale: float = 1.0,
                lag_joints=None, gyro_bag=None, align_starts: bool = False, figures: bool = True,
                drift_ppm: float | None = None) -> dict:
    """Compare an estimate with a reference and write the outputs into ``out_dir``.

    ``estimate``: bag directory / ``.mcap`` (``joint_angles``, rad) or angle CSV;
    ``reference``: a file in one of :data:`validation.references.FORMATS`
    (``reference_format='auto'`` guesses); ``lag_s``: the clock offset (s, see
    :mod:`validation.alignment`) instead of searching it; ``max_lag_s`` bounds the
    search to ``|lag| ≤ max_lag_s``; ``drift_ppm``: the reference clock's rate
    difference (ppm, ``t_est = t_ref + lag + drift·(t_ref − t_ref[0])``) instead of
    estimating it (0: a constant lag); estimated only when the lag is searched too,
    otherwise 0 unless given; ``lag_joints``: joints the search uses
    (default knee and hip flexion, else all compared); ``joints``: contract names
    to compare (default: all both provide); ``segments_gyro``: segment names whose gyroscope
    in the bag gives the gait events, or a dict ``segment → (t (K,) s, gyro (K,3)
    rad/s)`` for a CSV estimate; ``gyro_bag``: a bag whose shank/foot IMU topics give
    the gait events (e.g. the raw bag a CSV estimate was computed from);
    ``align_starts``: take the two first samples as simultaneous (a shared start
    trigger) instead of searching; ``maps``: ColumnMaps or ``--map`` strings for the
    reference; ``rate_hz``: the common rate (default the lower of the two).

    Returns the summary dict (also ``metrics.json``): ``joints[name]`` holds the
    raw metrics (``r``, ``rmse_deg``, ``mae_deg``, ``bias_deg``, ``loa_low_deg``,
    ``loa_high_deg``, ``icc_2_1`` of the samples on the common grid and ``cmc`` of the
    two systems' gait cycles, NaN without a cycle; :mod:`validation.metrics`), the
    same after offset removal under ``offset_removed``,
    ``n`` and ``lag_s``, plus per-stride ROM and cycle curves. Raises
    :class:`CompareError` / ``ReferenceFormatError`` on bad input.
    """
    est, ref, warnings, partial_reasons = _load_inputs(estimate, reference, reference_format, maps, time_col,
                                                       time_scale, gyro_bag, rate_hz, segments_gyro)
    joints, not_compared = _compared_joints(joints, est, ref, warnings, partial_reasons)
    rate = rate_hz or min(est.rate_hz, ref.rate_hz, MAX_COMMON_RATE_HZ)
    lag_joints = _lag_joints(lag_joints, joints)
    start = None                     # (estimate start s, what it is) with a shared start trigger
    if align_starts:
        lag_s, *start = _lag_from_starts(est, ref, estimate, gyro_bag, lag_s, warnings, partial_reasons)
    clock, lag_info, lag_res = _clock(est, ref, lag_s, drift_ppm, lag_joints, rate, max_lag_s)
    _complete_lag_info(lag_info, clock, ref, start)
    lag = clock.lag_s
    ref_t = clock.to_estimate_clock(ref.t)       # every reference instant on the estimate's clock

    span, grid, est_g, ref_g = _common_grid(est, ref, ref_t, clock, rate, joints)
    summary = {
        "estimate": str(est.source), "estimate_format": est.fmt,
        "reference": str(ref.source), "reference_format": ref.fmt,
        "rate_hz": rate, "overlap_s": [float(span[0]), float(span[1])],
        "duration_s": float(span[1] - span[0]), "lag": lag_info, "joints": {}, "gait": {},
        "difference": "estimate − reference",
        "offset_removed_means": "a constant (the mean difference) subtracted from the estimate before the metric",
    }
    _report_reference_gaps(ref, ref_t, span, joints, warnings, partial_reasons)
    events = _events_per_side(est, joints, segments_gyro, grid, est_g, span, warnings)
    summary["gait"] = {side: ev.as_dict() for side, ev in events.items()}

    plot = {"grid": grid, "estimate": est_g, "reference": ref_g, "cycles": {}, "lag": lag_res}
    for j in joints:
        summary["joints"][j] = _joint_entry(j, est, ref, grid, est_g, ref_g, lag, events[j[-1]], plot["cycles"],
                                            warnings, partial_reasons)

    summary["not_compared"] = not_compared
    summary["warnings"] = warnings
    summary["partial"] = bool(partial_reasons)
    summary["partial_reasons"] = partial_reasons
    try:
        inputs.write_outputs_or_none(out_dir, summary, plot, figures)
    except inputs.InputError as exc:
        raise CompareError(str(exc)) from None
    return summary


# --- CLI ---------------------------------------------------------------------------------

def _joint_list(text: str) -> list:
    """argparse type: distinct contract joint names, comma-separated."""
    import argparse
    names = [n.strip() for n in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"{text!r}: an empty joint name")
    unknown = [n for n in names if n not in JOINT_NAMES]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown joint {unknown[0]!r}; expected one of {', '.join(JOINT_NAMES)}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"{text!r}: a joint named twice")
    return names


def build_parser(prog="compare") -> cli_args.ArgumentParser:
    p = cli_args.ArgumentParser(prog=prog, description="Compare estimated joint angles with a reference system.")
    p.add_argument("estimate", help="bag directory / .mcap with joint_angles, or an angle CSV (stamp + joints, rad)")
    p.add_argument("reference", help="reference file (Vicon Nexus CSV, C3D, Xsens MVNX, Tech MCS CSV, "
                                     "ground-truth CSV, CSV)")
    p.add_argument("--out", required=True, help="output directory (created)")
    p.add_argument("--format", default="auto", choices=("auto",) + FORMATS, help="reference format")
    p.add_argument("--lag", type=cli_args.finite_float(-MAX_LAG_S, MAX_LAG_S, unit="s"), default=None,
                   help="clock offset in s (reference t + lag = estimate t); skips the search")
    p.add_argument("--align-starts", action="store_true",
                   help="the first samples of both recordings are simultaneous (shared trigger); no search")
    p.add_argument("--max-lag", type=cli_args.duration_s(MAX_LAG_S), default=None, help="search only |lag| <= this (s)")
    p.add_argument("--drift", type=cli_args.finite_float(-MAX_DRIFT_PPM, MAX_DRIFT_PPM, unit="ppm"), default=None,
                   metavar="PPM",
                   help="reference clock rate difference in ppm (0: constant lag); estimated when omitted "
                        "and the lag is searched")
    p.add_argument("--map", action="append", default=[], metavar="JOINT=COLUMN[:UNIT[:SIGN]]",
                   help="reference column mapping, repeatable (knee_flexion_r=RKneeFlex:deg:-1)")
    p.add_argument("--map-file", default=None, help="YAML mapping file (time and joints)")
    p.add_argument("--joints", type=_joint_list, default=None, help="comma-separated contract joint names to compare")
    p.add_argument("--lag-joints", type=_joint_list, default=None, help="comma-separated joints the lag search uses "
                                                      "(default: knee and hip flexion)")
    p.add_argument("--gait-segment", action="append", default=None, choices=SEGMENTS,
                   help="segment whose gyroscope gives gait events (default shank_<side>, then foot_<side>)")
    p.add_argument("--gyro-bag", default=None, help="bag with <segment>/imu/data_raw for gait events "
                                                    "(when the estimate is a CSV)")
    p.add_argument("--rate", type=cli_args.finite_float(inputs.MIN_RATE_HZ, inputs.MAX_RATE_HZ, unit="Hz"),
                   default=None,
                   help="common rate in Hz (default: the lower of the two; at most the faster one's)")
    p.add_argument("--no-figures", action="store_true", help="write summary.md and metrics.json only")
    return p


_EXPECTED = (CompareError, ReferenceFormatError, inputs.InputError)


def main(args=None) -> int:
    """The command. From the console (``args`` None) it runs under :func:`marcha_common.cli_args.run_cli`
    and exits (2: bad input, 130: Ctrl-C, ended within 0.5 s); called with ``args`` it returns the code."""
    if args is None:
        # Nothing to clean up but the report, removed on the way out: half a second is plenty.
        cli_args.run_cli(_console_main, None, expected=_EXPECTED, interrupt_grace_s=0.5)
    try:
        return _main(args)
    except KeyboardInterrupt:
        print("compare: interrupted", file=sys.stderr)
        return 130


def _console_main(args) -> int:
    try:
        return _main(args)
    except KeyboardInterrupt:
        # Leave at once: unwinding would free the input's millions of objects first, holding
        # the GIL (and the interrupt watchdog with it) for a second or more.
        print("interrupted", file=sys.stderr, flush=True)
        os._exit(130)


def _main(args) -> int:
    try:
        ns = build_parser().parse_args(args)
    except SystemExit as exc:  # usage error (one line, already printed) or --help
        return int(exc.code or 0)
    try:
        maps = [parse_map_spec(s) for s in ns.map]
        time_col, time_scale = None, 1.0
        if ns.map_file:
            file_maps, time_col, time_scale = load_map_file(ns.map_file)
            maps = file_maps + maps
        with cli_args.output_dir(ns.out, "--out"):     # checked before the work, removed if it fails
            summary = run_compare(ns.estimate, ns.reference, ns.out, reference_format=ns.format, lag_s=ns.lag,
                                  joints=ns.joints, segments_gyro=ns.gait_segment, maps=maps,
                                  max_lag_s=ns.max_lag, rate_hz=ns.rate, time_col=time_col,
                                  time_scale=time_scale, figures=not ns.no_figures, lag_joints=ns.lag_joints,
                                  gyro_bag=ns.gyro_bag, align_starts=ns.align_starts, drift_ppm=ns.drift)
    except _EXPECTED + (cli_args.CliError,) as exc:
        print(f"compare: error: {exc}", file=sys.stderr)
        return 2
    print(format_summary_table(summary))
    for w in summary["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {Path(ns.out) / 'summary.md'} and metrics.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
