"""``ros2 run validation reprocess RAW_BAG OUT_BAG``: rerun the graph offline on a recorded session.

From ``<segment>/imu/data_raw`` (and, with ``--use-recorded-calibration``, the recorded
``<segment>/calibration``) to ``<segment>/calibration``, ``<segment>/imu/data`` and
``joint_angles``, written to a new bag by the cores the nodes use
(:mod:`validation.pipeline`).  Calibration windows are seconds from the first raw
sample; when not given they are found as the calibration node finds them.

Bad input (missing/corrupt/truncated bag, missing topics, foreign types, windows
outside the data, a refused calibration) prints one line naming the file and the
problem on stderr and exits with code 2.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

from marcha_common import cli_args
from validation.pipeline import run_pipeline
from validation.pipeline_config import PipelineConfig, PipelineError, load_parameters_file


def parse_window(text: str):
    """``START:END`` or ``NAME=START:END`` (seconds) → (name or None, (start, end))."""
    name, sep, rest = text.partition("=")
    if not sep:
        name, rest = None, text
    a, sep, b = rest.partition(":")
    try:
        start, end = float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"window {text!r} is not [NAME=]START:END in seconds") from None
    if not (math.isfinite(start) and math.isfinite(end)) or start < 0 or end > MAX_WINDOW_S:
        raise argparse.ArgumentTypeError(f"window {text!r}: START and END must be finite seconds in "
                                         f"[0, {MAX_WINDOW_S:g}]")
    if not sep or not end > start:
        raise argparse.ArgumentTypeError(f"window {text!r}: END must be greater than START")
    return name, (start, end)


MAX_WINDOW_S = 1e6     # seconds from the first raw sample (~11 days)
MAX_JOBS = 64


def check_segments(segments) -> tuple:
    """``--segments``: contract names, each once, forming at least one joint."""
    from marcha_common import contract
    from joint_angles.core import joint_layout
    segs = tuple(segments)
    for s in segs:
        try:
            contract.check_segment(s)
        except ValueError as exc:
            raise PipelineError(f"--segments: {exc}") from None
    if len(set(segs)) != len(segs):
        raise PipelineError(f"--segments: a segment is listed twice in {' '.join(segs)}")
    if not joint_layout(segs):
        raise PipelineError(f"--segments {' '.join(segs)}: these segments form no joint "
                            f"(a joint needs both of its segments, e.g. pelvis thigh_r)")
    return segs


class ProgressBar:
    """A one-line progress bar on stderr (only when stderr is a terminal or forced)."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._last = 0.0

    def __call__(self, stage: str, fraction: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if fraction < 1.0 and now - self._last < 0.2:
            return
        self._last = now
        width = 30
        filled = int(round(width * min(1.0, max(0.0, fraction))))
        sys.stderr.write(f"\r{stage:<13} [{'#' * filled}{'.' * (width - filled)}] {fraction * 100:5.1f}%")
        if fraction >= 1.0:
            sys.stderr.write("\n")
        sys.stderr.flush()


def write_session_file(path: str, cal) -> None:
    """Write the calibration (``pipeline_calibration.SessionCalibration``) as a session file.

    Method and uncertainty included.
    """
    from calibration import session_file
    from calibration.anatomical import AnatomicalCalibration
    result = cal.result
    if result is None:   # recorded calibration messages: rotations and reference only
        result = AnatomicalCalibration(segment_from_sensor=dict(cal.segment_from_sensor), reference_time=0.0)
    session_file.save(path, result, reference_stamp_ns=int(cal.reference_ns))


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(prog="ros2 run validation reprocess", description=__doc__.split("\n\n")[0])
    ap.add_argument("raw_bag", help="recorded session bag (needs <segment>/imu/data_raw)")
    ap.add_argument("out_bag", help="new bag to write (must not exist)")
    ap.add_argument("--static", type=parse_window, metavar="START:END",
                    help="static posture window (s from the first raw sample)")
    ap.add_argument("--functional", type=parse_window, action="append", default=[], metavar="[PHASE=]START:END",
                    help="functional movement window; PHASE (abduction_r, abduction_l, trunk_bow, squat, "
                         "or walking) is needed when the segments need several; repeatable. --static with "
                         "abduction_r/abduction_l and/or walking is the thesis protocol (standing + abduction, "
                         "walking after it) or standing + walking")
    ap.add_argument("--static-end", type=parse_window, metavar="START:END", help="final still window")
    ap.add_argument("--sensor-calibration", metavar="DIR", type=_existing_dir,
                    help="directory of per-board sensor calibration YAML files to apply to the raw samples "
                         "(assumes they were recorded uncalibrated)")
    ap.add_argument("--params-file", metavar="YAML", type=cli_args.readable_text_file(),
                    help="ROS 2 parameters file as the nodes take it")
    ap.add_argument("--segments", nargs="+", help="segments to process (default: all with imu/data_raw)")
    ap.add_argument("--csv", metavar="FILE", type=cli_args.writable_file(),
                    help="also write joint angles as CSV (stamp s, then radians)")
    ap.add_argument("--use-recorded-calibration", action="store_true",
                    help="use the calibration recorded in the bag (reproduces the live joint_angles)")
    ap.add_argument("--live-timing", action="store_true",
                    help="calibrated without the full protocol (standing + walking, the thesis's): angles only "
                         "from where the live calibration node would have calibrated (default: the whole "
                         "recording, every stride)")
    ap.add_argument("--session-file", metavar="YAML", type=cli_args.writable_file(),
                    help="also write the calibration as a session file (calibration_node's session_file format)")
    ap.add_argument("--jobs", type=cli_args.bounded_int(1, MAX_JOBS), default=min(4, os.cpu_count() or 1),
                    help="threads for reading, the per-segment filters and compression "
                         "(default: the CPUs, at most 4)")
    ap.add_argument("--smooth", action="store_true",
                    help="acausal orientations (offline VQF inside the EKF's bad-input handling) instead of "
                         "the live EKF's: more accurate, but not what the live graph published")
    ap.add_argument("--no-raw-copy", action="store_true", help="do not copy imu/data_raw into the output")
    ap.add_argument("--progress", choices=("auto", "always", "never"), default="auto",
                    help="progress bar on stderr (auto: when stderr is a terminal)")
    ap.add_argument("--timing", action="store_true",
                    help="print the seconds spent in each stage on stderr (`timing: STAGE SECONDS`)")
    return ap


def _existing_dir(path):
    if not os.path.isdir(path):
        raise argparse.ArgumentTypeError(f"{path}: no such folder")
    return path


def main(args=None):
    """Console entry point (exits: 0, 2 for bad input, 130 interrupted)."""
    # The grace covers removing a partial output and joining the per-segment threads.
    cli_args.run_cli(_reprocess, args, expected=(PipelineError,), interrupt_grace_s=10.0)


def _reprocess(args):
    opts = build_parser().parse_args(args if args is not None else sys.argv[1:])
    config = PipelineConfig()
    try:
        cli_args.check_writable_dir(opts.out_bag, "output bag")
        segments = check_segments(opts.segments) if opts.segments else None
        if opts.params_file:
            # Checked by the nodes' own declarations first: what they would refuse, this refuses.
            from validation.params_check import check_parameters_file
            check_parameters_file(opts.params_file, segments)
            load_parameters_file(opts.params_file, config)
        if segments:
            config.segments = segments
        if opts.static:
            config.windows["static"] = opts.static[1]
        for name, win in opts.functional:
            config.windows[name or "functional"] = win
        if opts.static_end:
            config.windows["static_end"] = opts.static_end[1]
        if opts.use_recorded_calibration and config.windows:
            raise PipelineError("--use-recorded-calibration and calibration windows exclude each other")
        if opts.jobs < 1:
            raise PipelineError(f"--jobs must be >= 1, got {opts.jobs}")
        config.use_recorded_calibration = opts.use_recorded_calibration
        config.live_timing = opts.live_timing
        config.sensor_calibration_dir = opts.sensor_calibration
        config.jobs = opts.jobs
        config.copy_raw = not opts.no_raw_copy
        config.smooth = opts.smooth
        bar = ProgressBar(opts.progress == "always" or (opts.progress == "auto" and sys.stderr.isatty()))
        res = run_pipeline(opts.raw_bag, opts.out_bag, config, csv_path=opts.csv, progress=bar)
    except PipelineError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print(f"error: interrupted; nothing written (no partial {opts.out_bag} is left)", file=sys.stderr)
        sys.exit(130)
    for note in res.notes:
        print(f"warning: {note}", file=sys.stderr)
    cal = res.calibration
    for seg in res.segments:
        if seg in cal.method:
            print(f"calibration: {seg} method {cal.method[seg]}, heading uncertainty "
                  f"{cal.uncertainty_deg.get(seg, float('nan')):.1f} deg")
    if opts.session_file:
        try:
            write_session_file(opts.session_file, cal)
        except OSError as exc:
            print(f"error: {opts.session_file}: cannot write ({exc.strerror})", file=sys.stderr)
            sys.exit(2)
    if opts.timing:
        for stage, sec in res.seconds.items():
            print(f"timing: {stage} {sec:.3f}", file=sys.stderr)
    pos = res.joint_angles.positions
    n_valid = int(np.isfinite(pos).all(axis=1).sum())
    if not np.isfinite(pos).any():
        print(f"error: {opts.raw_bag}: no valid joint angle in {len(pos)} instants (written to {opts.out_bag} "
              f"for inspection; check the calibration and the orientations)", file=sys.stderr)
        sys.exit(2)
    print(f"{opts.out_bag}: {len(res.joint_angles.stamps_ns)} joint-angle instants ({n_valid} all valid) from "
          f"{res.raw_samples} raw samples of {', '.join(res.segments)}; calibration {res.calibration.source}; "
          f"{res.session_span_s:.1f} s of session in {sum(res.seconds.values()):.1f} s "
          f"({res.realtime_factor:.0f}x real time)")
    sys.exit(0)


if __name__ == "__main__":
    main()
