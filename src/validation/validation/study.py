"""A validation study over many trials: ``ros2 run validation study DIR``.

Trials are found by a naming rule or listed in a manifest:

* **Naming rule**: every sub-directory of ``DIR`` called ``<subject>_<trial>`` (the
  subject is the part before the first ``_``) holding one estimate — a bag
  directory (``metadata.yaml`` or ``*.mcap`` inside) or ``estimate.csv`` (angle
  CSV) — and one reference file ``reference.<ext>`` (any format of
  :mod:`validation.references`, detected). An optional ``compare.yaml`` in the trial
  directory gives that trial's options (``format``, ``lag``, ``max_lag``, ``drift``
  (ppm), ``map``, ``joints``, ``gyro_bag``, ``lag_joints``).
* **Manifest** (``DIR/study.yaml`` if present, or ``--manifest FILE``)::

      trials:
        - {subject: S01, trial: T1, estimate: S01/T1/bag, reference: S01/T1/vicon.csv,
           format: vicon, lag: null, map: ["knee_flexion_r=RKneeAngles:X:deg:1"]}

  paths relative to the manifest's directory.

Every trial is compared in parallel (``concurrent.futures.ProcessPoolExecutor``, one
worker per core unless ``--jobs``), each into ``OUT/trials/<subject>_<trial>/``.
Then, per subject and joint, mean ± SD over the subject's trials of r, RMSE (raw and
offset removed), MAE, bias, the limits of agreement, CMC and ICC(2,1)
(:func:`validation.metrics.cmc`, :func:`validation.metrics.icc`), and across subjects mean ± SD
of the subject means (each subject weighs the same; r is averaged as is, like the
thesis's tables). Output: ``OUT/study.md``, ``OUT/study.json``, ``OUT/study.png``.

Exit codes: 0 every trial compared; 1 some trials failed (the summaries say
PARTIAL and list them); 2 bad input (no such directory, no trial, bad manifest, or
no trial could be compared), with one line on stderr.
"""
from __future__ import annotations

import contextlib
import math
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from marcha_common import cli_args

__all__ = ["StudyError", "Trial", "discover_trials", "load_manifest", "run_study", "aggregate", "main"]

METRIC_KEYS = ("r", "rmse_deg", "rmse_offset_removed_deg", "mae_deg", "bias_deg", "loa_low_deg", "loa_high_deg",
               "cmc", "icc_2_1")
DEFAULT_OUT_NAME = "study-report"  # no '_': never mistaken for a <subject>_<trial> directory
_OPTION_KEYS = {"format", "lag", "max_lag", "drift", "map", "joints", "gyro_bag", "lag_joints"}


class StudyError(ValueError):
    """The study cannot run as asked; the message names the directory or file."""


@dataclass
class Trial:
    """One trial: where its estimate and reference are and how to compare them."""

    subject: str
    trial: str
    estimate: Path
    reference: Path
    options: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return f"{self.subject}_{self.trial}"


def _is_bag(p: Path) -> bool:
    return p.is_dir() and ((p / "metadata.yaml").is_file() or any(p.glob("*.mcap")))


def _options(doc: dict, where: str) -> dict:
    """A trial's compare options, each checked as ``compare`` checks its own (range, type)."""
    from validation.compare import MAX_DRIFT_PPM, MAX_LAG_S
    from validation.references import FORMATS
    unknown = set(doc) - _OPTION_KEYS
    if unknown:
        raise StudyError(f"{where}: unknown option(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(sorted(_OPTION_KEYS))}")
    ranges = {"lag": dict(lo=-MAX_LAG_S, hi=MAX_LAG_S, unit="s"),
              "max_lag": dict(lo=0.0, hi=MAX_LAG_S, lo_open=True, unit="s"),
              "drift": dict(lo=-MAX_DRIFT_PPM, hi=MAX_DRIFT_PPM, unit="ppm")}
    out = dict(doc)
    for key, rng in ranges.items():
        value = out.get(key)
        if value is None:
            continue
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise StudyError(f"{where}: {key} {value!r} is not a number")
        try:
            out[key] = cli_args.check_range(float(value), what=key, **rng)
        except cli_args.CliError as exc:
            raise StudyError(f"{where}: {exc}") from None
    if out.get("format") is not None and out["format"] not in ("auto",) + FORMATS:
        raise StudyError(f"{where}: format {out['format']!r} not one of auto, {', '.join(FORMATS)}")
    for key in ("map", "joints", "lag_joints"):
        value = out.get(key)
        if value is not None and not (isinstance(value, list) and all(isinstance(v, str) for v in value)):
            raise StudyError(f"{where}: {key} must be a list of strings, got {value!r}")
    return out


def discover_trials(root) -> list:
    """``(trials, problems)`` of ``root`` by the naming rule (see the module docstring).

    A directory that looks like a trial but lacks its files is a problem (reported);
    when nothing but problems is found, StudyError names the first.
    """
    import yaml
    root = Path(root)
    trials, problems = [], []
    for d in sorted(p for p in root.iterdir() if p.is_dir()):
        if "_" not in d.name or d.name.startswith(("_", ".")):
            continue
        subject, trial = d.name.split("_", 1)
        bags = [p for p in sorted(d.iterdir()) if _is_bag(p)] + ([d] if _is_bag(d) else [])
        csvs = [d / "estimate.csv"] if (d / "estimate.csv").is_file() else []
        refs = sorted(p for p in d.glob("reference.*") if p.is_file())
        estimates = bags + csvs
        if len(estimates) != 1 or len(refs) != 1:
            problems.append(f"{d}: expected one estimate (a bag or estimate.csv) and one reference.*, found "
                            f"{len(estimates)} and {len(refs)}")
            continue
        options = {}
        if (d / "compare.yaml").is_file():
            where = str(d / "compare.yaml")
            try:
                doc = yaml.safe_load(cli_args.read_text_file(where, "options file")) or {}
            except cli_args.CliError as exc:
                raise StudyError(str(exc)) from None
            except yaml.YAMLError as exc:
                raise StudyError(f"{where}: not YAML ({' '.join(str(exc).split())})") from None
            if not isinstance(doc, dict):
                raise StudyError(f"{where}: expected a mapping of compare options")
            options = _options(doc, where)
        trials.append(Trial(subject, trial, estimates[0], refs[0], options))
    if problems and not trials:
        raise StudyError(problems[0])
    return trials, problems


def load_manifest(path) -> list:
    """Trials listed in a manifest YAML (see the module docstring)."""
    import yaml
    path = Path(path)
    try:
        doc = yaml.safe_load(cli_args.read_text_file(path, "manifest"))
    except cli_args.CliError as exc:
        raise StudyError(str(exc)) from None
    except yaml.YAMLError as exc:
        raise StudyError(f"{path}: not a YAML manifest ({' '.join(str(exc).split())})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("trials"), list) or not doc["trials"]:
        raise StudyError(f"{path}: a manifest needs a non-empty 'trials:' list")
    trials, seen = [], set()
    for i, item in enumerate(doc["trials"]):
        where = f"{path}: trial {i + 1}"
        if not isinstance(item, dict):
            raise StudyError(f"{where}: expected a mapping")
        missing = [k for k in ("subject", "trial", "estimate", "reference") if not item.get(k)]
        if missing:
            raise StudyError(f"{where}: missing {', '.join(missing)}")
        t = Trial(str(item["subject"]), str(item["trial"]), path.parent / str(item["estimate"]),
                  path.parent / str(item["reference"]),
                  _options({k: v for k, v in item.items() if k not in ("subject", "trial", "estimate",
                                                                          "reference")}, where))
        if t.name in seen:
            raise StudyError(f"{where}: {t.name} listed twice")
        seen.add(t.name)
        if "gyro_bag" in t.options and t.options["gyro_bag"]:
            t.options["gyro_bag"] = str(path.parent / str(t.options["gyro_bag"]))
        trials.append(t)
    return trials


def _compare_trial(trial: Trial, out_dir: str, figures: bool) -> dict:
    """Worker: compare one trial, return what the study needs (or the error)."""
    from validation.compare import CompareError, run_compare
    from validation.references import ReferenceFormatError
    o = trial.options
    base = {"name": trial.name, "subject": trial.subject, "trial": trial.trial,
            "estimate": str(trial.estimate), "reference": str(trial.reference), "out_dir": out_dir}
    try:
        s = run_compare(trial.estimate, trial.reference, out_dir, reference_format=o.get("format") or "auto",
                        lag_s=o.get("lag"), max_lag_s=o.get("max_lag"), maps=o.get("map") or None,
                        joints=o.get("joints"), gyro_bag=o.get("gyro_bag"), lag_joints=o.get("lag_joints"),
                        drift_ppm=o.get("drift"), figures=figures)
    except (CompareError, ReferenceFormatError, ValueError, OSError) as exc:
        return dict(base, ok=False, error=str(exc))
    joints = {}
    for j, e in s["joints"].items():
        joints[j] = {"r": e["r"], "rmse_deg": e["rmse_deg"], "mae_deg": e["mae_deg"], "bias_deg": e["bias_deg"],
                     "loa_low_deg": e["loa_low_deg"], "loa_high_deg": e["loa_high_deg"],
                     "rmse_offset_removed_deg": e["offset_removed"]["rmse_deg"], "cmc": e["cmc"],
                     "icc_2_1": e["icc_2_1"], "n": e["n"]}
    return dict(base, ok=True, partial=s["partial"], partial_reasons=s["partial_reasons"],
                lag_s=s["lag"]["lag_s"], drift_ppm=s["lag"].get("drift_ppm"),
                drift_source=s["lag"].get("drift_source"), warnings=s["warnings"], joints=joints)


def _mean_sd(values) -> tuple:
    v = np.array([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(v.mean()), float(v.std(ddof=1)) if v.size > 1 else math.nan, int(v.size)


def aggregate(results: list) -> tuple:
    """``(per subject → joint → stats, across subjects → joint → stats)`` from trial results.

    Stats: ``<metric>_mean``, ``<metric>_sd`` for :data:`METRIC_KEYS` and ``n``
    (trials per subject; subjects across). SD uses N−1 (NaN for one value).
    """
    from marcha_common.contract import JOINT_NAMES
    ok = [r for r in results if r.get("ok")]
    subjects = sorted({r["subject"] for r in ok})
    per_subject = {}
    for s in subjects:
        mine = [r for r in ok if r["subject"] == s]
        per_subject[s] = {}
        for j in [j for j in JOINT_NAMES if any(j in r["joints"] for r in mine)]:
            rows = [r["joints"][j] for r in mine if j in r["joints"]]
            stats = {"n": len(rows)}
            for k in METRIC_KEYS:
                m, sd, _ = _mean_sd([row.get(k) for row in rows])
                stats[f"{k}_mean"], stats[f"{k}_sd"] = m, sd
            per_subject[s][j] = stats
    across = {}
    for j in [j for j in JOINT_NAMES if any(j in per_subject[s] for s in subjects)]:
        subs = [per_subject[s][j] for s in subjects if j in per_subject[s]]
        stats = {"n": len(subs)}
        for k in METRIC_KEYS:
            m, sd, _ = _mean_sd([x[f"{k}_mean"] for x in subs])
            stats[f"{k}_mean"], stats[f"{k}_sd"] = m, sd
        across[j] = stats
    return per_subject, across


def _run_trials(trials, out: Path, jobs: int, figures: bool, progress) -> list:
    """Compare every trial in a pool of worker processes; results in completion order."""
    results = []
    ctx = multiprocessing.get_context("spawn")  # no fork of a caller's threads (an rclpy executor)
    # The workers ignore the terminal's SIGINT: the parent alone stops, and ends them at once.
    pool = ProcessPoolExecutor(max_workers=min(jobs, len(trials)), mp_context=ctx,
                               initializer=cli_args.ignore_sigint)
    try:
        futures = {pool.submit(_compare_trial, t, str(out / "trials" / t.name), figures): t for t in trials}
        for fut in as_completed(futures):
            t = futures[fut]
            try:
                res = fut.result()
            except Exception as exc:  # a worker that died (memory, signal) fails its trial only
                res = {"name": t.name, "subject": t.subject, "trial": t.trial, "estimate": str(t.estimate),
                       "reference": str(t.reference), "ok": False,
                       "error": f"worker failed ({exc.__class__.__name__}: {exc})"}
            results.append(res)
            if progress:
                progress(len(results), len(trials), res)
    except BaseException:
        for proc in list(getattr(pool, "_processes", {}).values()):  # no public handle on the workers
            proc.terminate()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results


def run_study(root, out_dir=None, *, manifest=None, jobs=None, figures=True, trial_figures=None,
              progress=None) -> dict:
    """Compare every trial of ``root`` in parallel and summarise; returns the study dict.

    ``figures``: the study figure (and, unless ``trial_figures`` says otherwise, each
    trial's); ``progress(done, total, result)`` is called as each trial finishes.
    """
    trial_figures = figures if trial_figures is None else trial_figures
    from validation import report
    root = Path(root)
    if not root.is_dir():
        raise StudyError(f"{root}: no such directory")
    out = Path(out_dir) if out_dir else root / DEFAULT_OUT_NAME
    problems = []
    if manifest is None and (root / "study.yaml").is_file():
        manifest = root / "study.yaml"
    if manifest is not None:
        trials = load_manifest(manifest)
    else:
        trials, problems = discover_trials(root)
        trials = [t for t in trials if out.resolve() not in (t.estimate.resolve(), *t.estimate.resolve().parents)]
    if not trials:
        raise StudyError(f"{root}: no trial found (sub-directories <subject>_<trial>/ with a bag or estimate.csv "
                         f"and reference.*, or a study.yaml manifest)")
    jobs = max(1, int(jobs or os.cpu_count() or 1))
    t0 = time.perf_counter()
    results = _run_trials(trials, out, jobs, trial_figures, progress)
    results.sort(key=lambda r: r["name"])
    for r in results:
        r["out_dir_rel"] = os.path.relpath(r["out_dir"], out) if r.get("out_dir") else ""
    per_subject, across = aggregate(results)
    failed = [r for r in results if not r.get("ok")]
    study = {"root": str(root), "out_dir": str(out), "n_trials": len(results), "n_ok": len(results) - len(failed),
             "n_failed": len(failed), "discovery_problems": problems, "subjects": per_subject,
             "across_subjects": across, "joints": list(across), "trials": results,
             "elapsed_s": time.perf_counter() - t0, "jobs": jobs,
             "partial": bool(failed or problems)}
    report.write_study_outputs(out, study, figures=figures)
    return study


def _print_progress(done, total, res):
    if res.get("ok"):
        knee = next((f"{j} r={e['r']:.3f}" for j, e in res["joints"].items()
                     if j.startswith("knee") and e["r"] is not None and np.isfinite(e["r"])), "")
        status = ("partial" if res.get("partial") else "ok") + (f" ({knee})" if knee else "")
    else:
        status = f"FAILED: {res['error']}"
    print(f"[{done}/{total}] {res['name']}: {status}", file=sys.stderr, flush=True)


def main(args=None) -> int:
    """The command. From the console (``args`` None) it runs under :func:`marcha_common.cli_args.run_cli`
    and exits (2: bad input, 130: Ctrl-C); called with ``args`` it returns the exit code."""
    if args is None:
        cli_args.run_cli(_main, None, expected=(StudyError,), interrupt_grace_s=0.5)
    return _main(args)


def _main(args) -> int:
    p = cli_args.ArgumentParser(prog="study", description="Compare every trial of a study directory and summarise.")
    p.add_argument("dir", help="study directory (<subject>_<trial>/ sub-directories or study.yaml)")
    p.add_argument("--out", default=None, help=f"output directory (default DIR/{DEFAULT_OUT_NAME})")
    p.add_argument("--manifest", default=None, help="manifest YAML listing the trials")
    p.add_argument("--jobs", type=cli_args.bounded_int(1, 256), default=None,
                   help="parallel workers (default: one per core)")
    p.add_argument("--no-figures", action="store_true", help="no PNG figures (faster)")
    try:
        ns = p.parse_args(args)
    except SystemExit as exc:
        return int(exc.code or 0)
    try:
        out = cli_args.output_dir(ns.out, "--out") if ns.out is not None else contextlib.nullcontext()
        with out:                                      # checked before the work, removed if it fails
            study = run_study(ns.dir, ns.out, manifest=ns.manifest, jobs=ns.jobs, figures=not ns.no_figures,
                              progress=_print_progress)
    except (StudyError, cli_args.CliError) as exc:
        print(f"study: error: {exc}", file=sys.stderr)
        return 2
    if study["n_ok"] == 0:
        first = study["trials"][0]["error"] if study["trials"] else "no trial"
        print(f"study: error: no trial could be compared (first: {first})", file=sys.stderr)
        return 2
    for prob in study["discovery_problems"]:
        print(f"warning: {prob}", file=sys.stderr)
    print(f"{study['n_ok']}/{study['n_trials']} trials compared in {study['elapsed_s']:.1f} s "
          f"with {study['jobs']} workers; wrote {Path(study['out_dir']) / 'study.md'}")
    head = (f"{'joint':<22} {'subjects':>8} {'r':>14} {'RMSE °':>13} {'bias °':>13} {'CMC':>14} "
            f"{'ICC(2,1)':>14}")
    print(head)
    for j, d in study["across_subjects"].items():
        def ms(k, digits, d=d):
            m, s = d[f"{k}_mean"], d[f"{k}_sd"]
            if not np.isfinite(m):
                return "n/a"
            return f"{m:.{digits}f} ± {s:.{digits}f}" if np.isfinite(s) else f"{m:.{digits}f}"
        print(f"{j:<22} {d['n']:>8} {ms('r', 3):>14} {ms('rmse_deg', 1):>13} {ms('bias_deg', 1):>13} "
              f"{ms('cmc', 3):>14} {ms('icc_2_1', 3):>14}")
    return 1 if study["n_failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
