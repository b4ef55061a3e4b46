"""Figures (matplotlib, Agg), Markdown and JSON outputs of compare and study.

Written files (compare): ``overlay.png`` (both signals over time; the central 20 s of
a session longer than 30 s), ``bland_altman.png``
(difference vs mean with bias and 95 % limits), ``gait_cycles.png`` (mean ± SD over
0–100 % of the gait cycle beside the normative curve), ``lag.png`` (the
cross-correlation searched), ``summary.md`` (for a clinician) and ``metrics.json``
(every number; NaN written as null).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from validation.gait import NORMATIVE_SOURCE, normative_curve

__all__ = ["to_jsonable", "write_json", "write_compare_outputs", "compare_markdown", "write_study_outputs",
           "format_summary_table", "JOINT_LABELS"]

OVERLAY_WINDOW_S = 20.0

JOINT_LABELS = {
    "hip_flexion": "Hip flexion", "hip_adduction": "Hip adduction", "hip_rotation": "Hip internal rotation",
    "knee_flexion": "Knee flexion", "ankle_dorsiflexion": "Ankle dorsiflexion",
}


def label(joint: str) -> str:
    side = {"r": "right", "l": "left"}.get(joint[-1], "")
    return f"{JOINT_LABELS.get(joint[:-2], joint)} ({side})"


def to_jsonable(obj):
    """Recursively convert numpy types and NaN/inf (→ None) for strict JSON."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    return obj


def write_json(path, obj) -> None:
    Path(path).write_text(json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _layout(fig):
    # Fixed margins (in inches, so they hold for any number of rows): tight_layout costs
    # more than drawing the figure itself.
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.08, right=0.98, bottom=0.55 / h, top=1 - 0.35 / h, hspace=0.6, wspace=0.25)


def _grid_axes(plt, n, width=11.0, height=2.6):
    cols = 1 if n <= 3 else 2
    rows = int(math.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(width, height * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()


def _overlay_figure(path, summary, plot):
    plt = _plt()
    joints = list(summary["joints"])
    fig, axes = _grid_axes(plt, len(joints))
    t = plot["grid"] - plot["grid"][0]
    # A long session is unreadable whole: show its central OVERLAY_WINDOW_S, and say so.
    sel = np.ones(t.size, bool)
    window = ""
    if t[-1] > 1.5 * OVERLAY_WINDOW_S:
        mid = t[-1] / 2
        sel = (t >= mid - OVERLAY_WINDOW_S / 2) & (t <= mid + OVERLAY_WINDOW_S / 2)
        window = f" [{OVERLAY_WINDOW_S:.0f} s of {t[-1]:.0f} s shown]"
    for ax, j in zip(axes, joints):
        ax.plot(t[sel], np.degrees(plot["reference"][j][sel]), lw=1.0, label="reference", color="k")
        ax.plot(t[sel], np.degrees(plot["estimate"][j][sel]), lw=1.0, label="estimate (IMU)", color="tab:red",
                alpha=0.8)
        e = summary["joints"][j]
        ax.set_title(f"{label(j)}: r = {_n(e['r'], 3)}, RMSE = {_n(e['rmse_deg'])}°{window}", fontsize=9)
        ax.set_ylabel("deg")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    for ax in axes[len(joints) - 2 if len(joints) > 3 else len(joints) - 1:len(joints)]:
        ax.set_xlabel(f"time from {summary['overlap_s'][0]:.2f} s (estimate clock), s")
    _layout(fig)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _bland_altman_figure(path, summary, plot):
    plt = _plt()
    joints = list(summary["joints"])
    fig, axes = _grid_axes(plt, len(joints), height=3.0)
    for ax, j in zip(axes, joints):
        e = np.degrees(plot["estimate"][j])
        r = np.degrees(plot["reference"][j])
        ok = np.isfinite(e) & np.isfinite(r)
        mean, diff = (e[ok] + r[ok]) / 2, e[ok] - r[ok]
        step = max(1, mean.size // 4000)  # keep the PNG small; statistics use every pair
        ax.scatter(mean[::step], diff[::step], s=3, alpha=0.3, color="tab:blue", lw=0)
        s = summary["joints"][j]
        for y, style, text in ((s["bias_deg"], "-", "bias"), (s["loa_low_deg"], "--", "−1.96 SD"),
                               (s["loa_high_deg"], "--", "+1.96 SD")):
            if y is not None and np.isfinite(y):
                ax.axhline(y, color="k", ls=style, lw=1)
                ax.annotate(f"{text} {y:.1f}°", (1.0, y), xycoords=("axes fraction", "data"), fontsize=7,
                            ha="right", va="bottom")
        ax.set_title(label(j), fontsize=9)
        ax.set_xlabel("mean of the two, deg")
        ax.set_ylabel("estimate − reference, deg")
        ax.grid(alpha=0.3)
    _layout(fig)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _cycles_figure(path, summary, plot):
    plt = _plt()
    joints = [j for j in summary["joints"] if j in plot["cycles"]]
    if not joints:
        return False
    fig, axes = _grid_axes(plt, len(joints), height=3.0)
    pct = np.arange(101)
    for ax, j in zip(axes, joints):
        ce, cr = plot["cycles"][j]
        for arr, color, name in ((cr, "k", "reference"), (ce, "tab:red", "estimate (IMU)")):
            m = arr.mean(axis=0)
            sd = arr.std(axis=0, ddof=1) if arr.shape[0] > 1 else np.zeros(101)
            ax.plot(pct, m, color=color, lw=1.5, label=f"{name} mean ± SD")
            ax.fill_between(pct, m - sd, m + sd, color=color, alpha=0.15, lw=0)
        norm = normative_curve(j)
        if norm is not None:
            ax.plot(*norm, color="tab:green", ls="--", lw=1.2, label="normative (approx.)")
        n = summary["joints"][j]["cycles"]["n_cycles"]
        ax.set_title(f"{label(j)}: {n} strides", fontsize=9)
        ax.set_xlabel("% gait cycle (0 = initial contact)")
        ax.set_ylabel("deg")
        ax.set_xlim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="best")
    _layout(fig)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _lag_figure(path, summary, lag_res):
    if lag_res is None or lag_res.lags_s.size == 0:
        return False
    plt = _plt()
    windows = [w for w in summary["lag"].get("windows", []) if w.get("used")]
    fig, axes = plt.subplots(1, 2 if windows else 1, figsize=(11 if windows else 8, 3), squeeze=False)
    ax = axes[0, 0]
    # Epoch-sized lags (a bag against a motion-capture export starting at 0) are drawn
    # relative to a whole number of seconds, so the axis stays readable.
    base = float(np.floor(lag_res.lag_s)) if abs(lag_res.lag_s) > 1000 else 0.0
    ax.plot(lag_res.lags_s - base, lag_res.curve_r, lw=1)
    ax.axvline(lag_res.lag_s - base, color="tab:red", lw=1, label=f"lag {lag_res.lag_s:.3f} s")
    if np.isfinite(lag_res.competitor_lag_s):
        ax.axvline(lag_res.competitor_lag_s - base, color="0.5", ls="--", lw=1,
                   label=f"next peak {lag_res.competitor_lag_s:.3f} s")
    ax.set_xlabel("lag (reference t + lag = estimate t), s" + (f", minus {base:.0f} s" if base else ""))
    ax.set_ylabel("normalised cross-correlation")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    if windows:
        lag = summary["lag"]
        ax = axes[0, 1]
        t0 = lag["anchor_s"]
        tc = np.array([w["t_ref_s"] for w in windows]) - t0
        ax.plot(tc, 1e3 * (np.array([w["lag_s"] for w in windows]) - lag["lag_s"]), "o", ms=4, label="windows")
        line = np.array([0.0, max(tc.max(), 1e-9)])
        drift = lag["drift_ppm"] if lag.get("drift_ppm") is not None else 0.0
        ax.plot(line, 1e3 * 1e-6 * drift * line, "-", color="tab:red", lw=1, label=f"drift {drift:+.0f} ppm")
        ax.set_xlabel("reference time from its start, s")
        ax.set_ylabel("lag − lag at start, ms")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    _layout(fig)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _n(x, digits=1):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def compare_markdown(summary: dict, figures: dict) -> str:
    """The clinician-readable report of one comparison."""
    lag = summary["lag"]
    out = ["# Joint angle validation", "",
           f"- **Estimate** (IMU system): `{summary['estimate']}`",
           f"- **Reference**: `{summary['reference']}` (format: {summary['reference_format']})",
           f"- **Compared**: {summary['duration_s']:.1f} s at {summary['rate_hz']:.0f} Hz "
           f"(the span both systems recorded)",
           f"- **Time alignment**: {lag['message']}" + (" (from cross-correlation)" if lag["source"] != "given"
                                                         else ""),
           f"- **Clock drift**: {lag.get('drift_message') or 'not modelled'}", ""]
    if summary.get("partial"):
        out += ["> **PARTIAL RESULT** — " + "; ".join(summary["partial_reasons"]), ""]
    out += ["## Agreement per joint", "",
            "Differences are *estimate − reference*. *r* is Pearson's correlation (shape agreement, 1 = "
            "identical shape). *RMSE* and *MAE* are the typical size of the error. *Bias* is the mean "
            "difference and the *95 % limits of agreement* (LoA, Bland-Altman: bias ± 1.96 SD) are the "
            "range in which 95 % of the differences fall. *CMC* is the coefficient of multiple correlation "
            "of the two systems' gait cycles (Ferrari et al. 2010; 1 = identical waveforms, n/a without "
            "cycles or when undefined) and *ICC(2,1)* the intraclass correlation of the samples (Shrout & "
            "Fleiss 1979, absolute agreement, single measure).", "",
            "| joint | r | RMSE ° | MAE ° | bias ° | 95 % LoA ° | CMC | ICC(2,1) | samples |",
            "|---|---|---|---|---|---|---|---|---|"]
    for j, e in summary["joints"].items():
        out.append(f"| {label(j)} | {_n(e['r'], 3)} | {_n(e['rmse_deg'])} | {_n(e['mae_deg'])} | "
                   f"{_n(e['bias_deg'])} | {_n(e['loa_low_deg'])} to {_n(e['loa_high_deg'])} | "
                   f"{_n(e.get('cmc'), 3)} | {_n(e.get('icc_2_1'), 3)} | {e['n']} |")
    out += ["", "### With a constant offset removed", "",
            "The same after subtracting the mean difference (a constant offset such as a sensor placement or "
            "static-posture difference); what remains is the error of the *movement*.", "",
            "| joint | offset removed ° | r | RMSE ° | MAE ° | 95 % LoA ° |", "|---|---|---|---|---|---|"]
    for j, e in summary["joints"].items():
        o = e["offset_removed"]
        out.append(f"| {label(j)} | {_n(e['offset_deg'])} | {_n(o['r'], 3)} | {_n(o['rmse_deg'])} | "
                   f"{_n(o['mae_deg'])} | {_n(o['loa_low_deg'])} to {_n(o['loa_high_deg'])} |")
    rom_rows = [(j, e["rom"]) for j, e in summary["joints"].items() if e.get("rom") and e["rom"]["n_cycles"]]
    out += ["", "## Range of motion per stride", ""]
    for side, g in summary["gait"].items():
        out.append(f"- {'Right' if side == 'r' else 'Left'} side: {g['n_strides']} strides "
                   f"(mean {_n(g['stride_mean_s'], 2)} s), gait events from {g['method']}"
                   + (f", {g['rejected_strides']} rejected" if g["rejected_strides"] else "")
                   + (f"; {'; '.join(g['notes'])}" if g["notes"] else ""))
    if rom_rows:
        out += ["", "| joint | strides | ROM estimate ° | ROM reference ° | ROM error ° (mean ± SD) | ROM MAE ° |",
                "|---|---|---|---|---|---|"]
        for j, r in rom_rows:
            out.append(f"| {label(j)} | {r['n_cycles']} | {_n(r['rom_estimate_mean_deg'])} | "
                       f"{_n(r['rom_reference_mean_deg'])} | {_n(r['rom_error_mean_deg'])} ± "
                       f"{_n(r['rom_error_sd_deg'])} | {_n(r['rom_error_mae_deg'])} |")
    else:
        out += ["", "No gait cycle was found, so no range of motion per stride."]
    if summary["warnings"]:
        out += ["", "## Warnings", ""] + [f"- {w}" for w in summary["warnings"]]
    out += ["", "## Figures", ""]
    captions = {"overlay": "Both signals over time", "bland_altman": "Bland-Altman plots",
                "gait_cycles": f"Gait-cycle curves (mean ± SD) beside the normative mean ({NORMATIVE_SOURCE})",
                "lag": "Cross-correlation searched for the time alignment (and the lag per window: clock drift)"}
    for key, name in figures.items():
        out += [f"**{captions[key]}**", "", f"![{captions[key]}]({name})", ""]
    out += ["", "All numbers: `metrics.json`. Method: Pearson r by eq. 17 of the founding thesis; "
            "Bland & Altman (1986); CMC after Ferrari et al. (2010) and Kadaba et al. (1989); ICC(2,1) after "
            "Shrout & Fleiss (1979) and McGraw & Wong (1996); initial contact from the shank gyroscope "
            "(strides after Aminian 2002 and "
            "Salarian 2004, the contact at the heel-strike transient's onset)."]
    return "\n".join(out) + "\n"


def write_compare_outputs(out_dir, summary: dict, plot: dict, *, figures: bool = True) -> dict:
    """Write figures, ``summary.md`` and ``metrics.json``; return name → file written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = {}
    if figures:
        _overlay_figure(out / "overlay.png", summary, plot)
        written["overlay"] = "overlay.png"
        _bland_altman_figure(out / "bland_altman.png", summary, plot)
        written["bland_altman"] = "bland_altman.png"
        if _cycles_figure(out / "gait_cycles.png", summary, plot):
            written["gait_cycles"] = "gait_cycles.png"
        if _lag_figure(out / "lag.png", summary, plot.get("lag")):
            written["lag"] = "lag.png"
    for stale in ("overlay", "bland_altman", "gait_cycles", "lag"):  # from an earlier run into the same DIR
        if stale not in written and (out / f"{stale}.png").is_file():
            (out / f"{stale}.png").unlink()
    summary["files"] = dict(written, summary="summary.md", metrics="metrics.json")
    (out / "summary.md").write_text(compare_markdown(summary, written))
    write_json(out / "metrics.json", summary)
    return written


def _fmt_value(x, fmt="{:.2f}"):
    return "—" if x is None or not np.isfinite(x) else fmt.format(x)


def format_summary_table(summary: dict) -> str:
    """Per-joint console table: joint, r, RMSE °, bias °, 95 % LoA ° (raw), offset-removed RMSE, CMC, ICC(2,1)."""
    head = (f"{'joint':<22} {'r':>6} {'RMSE °':>8} {'bias °':>8} {'95% LoA °':>17} {'RMSE−off °':>11} "
            f"{'CMC':>6} {'ICC2,1':>6} {'n':>7}")
    lines = [head, "-" * len(head)]
    for j, e in summary["joints"].items():
        loa = f"[{_fmt_value(e['loa_low_deg'], '{:.1f}')}, {_fmt_value(e['loa_high_deg'], '{:.1f}')}]"
        lines.append(f"{j:<22} {_fmt_value(e['r'], '{:.3f}'):>6} {_fmt_value(e['rmse_deg']):>8} "
                     f"{_fmt_value(e['bias_deg']):>8} {loa:>17} {_fmt_value(e['offset_removed']['rmse_deg']):>11} "
                     f"{_fmt_value(e.get('cmc', math.nan), '{:.3f}'):>6} "
                     f"{_fmt_value(e.get('icc_2_1', math.nan), '{:.3f}'):>6} {e['n']:>7}")
    lag = summary["lag"]
    drift = lag.get("drift_ppm")
    drift_txt = (f", drift {drift:+.0f} ppm ({lag.get('drift_source', '')})"
                 if drift is not None and np.isfinite(drift) and lag.get("drift_source", "").startswith(("est", "giv"))
                 else "")
    lines.append(f"lag {lag['lag_s']:.3f} s ({lag['source']}){drift_txt}; {summary['duration_s']:.1f} s compared at "
                 f"{summary['rate_hz']:.0f} Hz" + ("; PARTIAL: " + "; ".join(summary["partial_reasons"])
                                                   if summary.get("partial") else ""))
    return "\n".join(lines)


# --- study -----------------------------------------------------------------------------------

def _study_figure(path, study: dict) -> bool:
    plt = _plt()
    joints = list(study["joints"])
    if not joints:
        return False
    fig, axes = plt.subplots(1, 3, figsize=(13, 0.45 * len(joints) + 2.0), squeeze=False, sharey=True)
    subjects = list(study["subjects"])
    for ax, (key, name) in zip(axes[0], (("r", "Pearson r"), ("rmse_deg", "RMSE, deg"), ("bias_deg", "bias, deg"))):
        for si, s in enumerate(subjects):
            for ji, j in enumerate(joints):
                vals = [tr["joints"][j][key] for tr in study["trials"]
                        if tr.get("ok") and tr["subject"] == s and j in tr["joints"]
                        and tr["joints"][j][key] is not None and np.isfinite(tr["joints"][j][key])]
                y = ji + (si - (len(subjects) - 1) / 2) * 0.8 / max(len(subjects), 1)
                ax.scatter(vals, [y] * len(vals), s=14, label=s if ji == 0 else None,
                           color=f"C{si % 10}")
        ax.set_xlabel(name)
        ax.grid(alpha=0.3)
    axes[0][0].set_yticks(range(len(joints)))
    axes[0][0].set_yticklabels([label(j) for j in joints], fontsize=8)
    axes[0][0].legend(fontsize=7, title="subject", title_fontsize=7)
    fig.suptitle("Per-trial agreement by joint and subject", fontsize=10)
    h = fig.get_figheight()
    fig.subplots_adjust(left=0.17, right=0.98, wspace=0.08, bottom=0.6 / h, top=1 - 0.45 / h)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def _ms(d, key, digits):
    m, s = d.get(f"{key}_mean"), d.get(f"{key}_sd")
    return f"{_n(m, digits)} ± {_n(s, digits)}"


def study_markdown(study: dict, figure: str | None) -> str:
    out = ["# Validation study", "", f"- Directory: `{study['root']}`",
           f"- Trials: {study['n_trials']} ({study['n_ok']} compared, {study['n_failed']} failed), "
           f"{len(study['subjects'])} subjects", ""]
    if study["n_failed"]:
        out += ["> **PARTIAL**: failed trials are left out of every summary below.", ""]
    out += ["Values are mean ± SD; per subject over its trials, across subjects over the subject means "
            "(each subject weighs the same). Differences are estimate − reference, metrics without offset "
            "removal (offset-removed RMSE in its own column). CMC: coefficient of multiple correlation of the "
            "two systems' gait cycles (Ferrari et al. 2010); ICC(2,1): intraclass correlation, absolute "
            "agreement (Shrout & Fleiss 1979).", "", "## Across subjects", "",
            "| joint | subjects | r | RMSE ° | RMSE (offset removed) ° | bias ° | LoA low ° | LoA high ° "
            "| CMC | ICC(2,1) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for j, d in study["across_subjects"].items():
        out.append(f"| {label(j)} | {d['n']} | {_ms(d, 'r', 3)} | {_ms(d, 'rmse_deg', 1)} | "
                   f"{_ms(d, 'rmse_offset_removed_deg', 1)} | {_ms(d, 'bias_deg', 1)} | "
                   f"{_ms(d, 'loa_low_deg', 1)} | {_ms(d, 'loa_high_deg', 1)} | {_ms(d, 'cmc', 3)} | "
                   f"{_ms(d, 'icc_2_1', 3)} |")
    out += ["", "## Per subject", "",
            "| subject | joint | trials | r | RMSE ° | bias ° | LoA low ° | LoA high ° | CMC | ICC(2,1) |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for s, per_joint in study["subjects"].items():
        for j, d in per_joint.items():
            out.append(f"| {s} | {label(j)} | {d['n']} | {_ms(d, 'r', 3)} | {_ms(d, 'rmse_deg', 1)} | "
                       f"{_ms(d, 'bias_deg', 1)} | {_ms(d, 'loa_low_deg', 1)} | {_ms(d, 'loa_high_deg', 1)} | "
                       f"{_ms(d, 'cmc', 3)} | {_ms(d, 'icc_2_1', 3)} |")
    out += ["", "## Trials", "", "| trial | subject | status | lag s | drift ppm | report |",
            "|---|---|---|---|---|---|"]
    for tr in study["trials"]:
        status = ("partial" if tr.get("partial") else "ok") if tr.get("ok") else f"FAILED: {tr['error']}"
        lag = _n(tr.get("lag_s"), 3) if tr.get("ok") else ""
        rep = f"[summary]({tr['out_dir_rel']}/summary.md)" if tr.get("ok") else ""
        drift = (_n(tr.get("drift_ppm"), 0) + ("" if tr.get("drift_source") == "estimated" else " (fixed)")
                 if tr.get("ok") else "")
        out.append(f"| {tr['name']} | {tr['subject']} | {status} | {lag} | {drift} | {rep} |")
    if figure:
        out += ["", f"![Per-trial agreement]({figure})"]
    return "\n".join(out) + "\n"


def write_study_outputs(out_dir, study: dict, *, figures: bool = True) -> None:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fig = "study.png" if figures and _study_figure(out / "study.png", study) else None
    (out / "study.md").write_text(study_markdown(study, fig))
    write_json(out / "study.json", study)
