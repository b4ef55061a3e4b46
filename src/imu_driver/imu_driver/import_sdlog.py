"""``import_sdlog``: the thesis's per-board SD-card logs (data.txt) → a rosbag2 MCAP bag.

    ros2 run imu_driver import_sdlog --out bags/thesis_s1 \
        --board pelvis=pelvis/data.txt --board thigh_r=thigh/data.txt \
        --board shank_r=shank/data.txt --board foot_r=foot/data.txt --rate 100 --align auto

Input format (the 2019 firmware): first line empty, then one sample a line,
tab-separated ``AX AY AZ GX GY GZ``, accelerations in m/s² scaled with g = 9.8,
angular rates in deg/s, no timestamps. Output: ``/<segment>/imu/data_raw``
(sensor_msgs/Imu, m/s² with g = 9.80665, rad/s, ``orientation_covariance[0] = -1``,
frame ``<segment>_imu``), message definitions embedded (rosbags MCAP writer).

Time: the boards were not synchronised and paced with ``pyb.delay``, so each board
gets its own rate (``--rate`` for all, or ``--duration SEG=SECONDS`` measured with a
stopwatch/video → rate = samples / duration) and its own offset: given
(``--offset SEG=SECONDS``) or estimated (``--align auto``) by cross-correlating the
gyro-norm of each board against the reference board over a shared motion event
(e.g. the subject stamping or jumping at the start; ``--align-window`` seconds).
Malformed lines are reported with file and line number, counted, and leave a gap
(their time slot is kept); ``--strict`` refuses the import instead. The bag is written
under a temporary name beside ``--out`` and renamed when complete (:func:`write_bag`,
shared with ``import_xsens``).
"""
from __future__ import annotations

import contextlib
import math
import os
import shutil
import sys
import tempfile
from dataclasses import dataclass, field

import numpy as np

from marcha_common import cli_args, contract
from marcha_common.cdr import encode_imu

SD_GRAVITY = 9.8          # the firmware's scale for g
G = 9.80665
# Physical limits of an MPU-6050 at its largest ranges: beyond them a value is garbage.
ACCEL_LIMIT_MPS2 = 16 * SD_GRAVITY * 1.01
GYRO_LIMIT_DPS = 2000 * 1.01


class SdLogError(ValueError):
    """An SD log that cannot be imported (unreadable, empty, or --strict with bad lines)."""


@dataclass
class SdLog:
    """One board's log. ``accel`` (N, 3) m/s² (g = 9.80665), ``gyro`` (N, 3) rad/s,
    sensor frame; rows of malformed lines are NaN and ``valid`` False."""
    path: str
    accel: np.ndarray
    gyro: np.ndarray
    valid: np.ndarray
    problems: list = field(default_factory=list)      # (line number, reason)

    @property
    def n_samples(self) -> int:
        return len(self.valid)


def read_sdlog(path) -> SdLog:
    """Parse a data.txt; never skips a line silently (see module docstring)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            lines = f.read().split("\n")
    except OSError as exc:
        raise SdLogError(f"cannot read {path}: {exc.strerror}") from None
    problems = []
    if lines and lines[0].strip():
        problems.append((1, "first line is not empty (thesis format starts with an empty line); read as data"))
        body = list(enumerate(lines, start=1))
    else:
        body = list(enumerate(lines[1:], start=2))
    if body and body[-1][1].strip() == "":
        body = body[:-1]            # a trailing newline ends the file; it is not a sample
    n = len(body)
    data = np.full((n, 6), np.nan)
    valid = np.zeros(n, dtype=bool)
    for i, (line_no, text) in enumerate(body):
        fields = text.strip().replace(",", ".").split()
        if len(fields) != 6:
            problems.append((line_no, f"{len(fields)} fields, expected 6"))
            continue
        try:
            vals = [float(v) for v in fields]
        except ValueError:
            problems.append((line_no, f"not a number: {text.strip()[:60]!r}"))
            continue
        if not all(math.isfinite(v) for v in vals):
            problems.append((line_no, "non-finite value"))
            continue
        if max(abs(v) for v in vals[:3]) > ACCEL_LIMIT_MPS2 or max(abs(v) for v in vals[3:]) > GYRO_LIMIT_DPS:
            problems.append((line_no, "value beyond the sensor's largest full scale"))
            continue
        data[i] = vals
        valid[i] = True
    if not valid.any():
        raise SdLogError(f"{path}: no valid sample in {n} lines")
    accel = data[:, :3] * (G / SD_GRAVITY)
    gyro = np.radians(data[:, 3:])
    return SdLog(str(path), accel, gyro, valid, problems)


def motion_signal(log: SdLog, rate_hz: float, out_rate_hz: float, duration_s: float) -> np.ndarray:
    """Gyro norm (rad/s, mounting-independent) resampled on a common ``out_rate_hz`` grid,
    mean removed, invalid samples as 0. Shape (round(duration_s·out_rate_hz),)."""
    t = np.arange(log.n_samples) / rate_hz
    g = np.linalg.norm(np.nan_to_num(log.gyro), axis=1)
    g[~log.valid] = np.nan
    grid = np.arange(int(round(duration_s * out_rate_hz))) / out_rate_hz
    ok = log.valid
    x = np.interp(grid, t[ok], g[ok], left=np.nan, right=np.nan)
    x = x - np.nanmean(x)
    return np.nan_to_num(x)


def estimate_offset(reference: np.ndarray, other: np.ndarray, rate_hz: float, max_lag_s: float) -> tuple:
    """Lag (s) such that ``other(t + lag)`` matches ``reference(t)``, by normalised
    cross-correlation within ±``max_lag_s`` (parabolic sub-sample peak). Returns
    (lag_s, peak correlation in [-1, 1])."""
    n = min(len(reference), len(other))
    a, b = reference[:n], other[:n]
    max_lag = int(round(max_lag_s * rate_hz))
    best, best_lag, corr = -np.inf, 0, {}
    for lag in range(-max_lag, max_lag + 1):
        if lag >= 0:
            x, y = a[:n - lag], b[lag:]
        else:
            x, y = a[-lag:], b[:n + lag]
        den = np.linalg.norm(x) * np.linalg.norm(y)
        c = float(np.dot(x, y) / den) if den > 0 else 0.0
        corr[lag] = c
        if c > best:
            best, best_lag = c, lag
    frac = 0.0
    if -max_lag < best_lag < max_lag:
        c0, cm, cp = corr[best_lag], corr[best_lag - 1], corr[best_lag + 1]
        den = cm - 2 * c0 + cp
        frac = 0.5 * (cm - cp) / den if den < 0 else 0.0
    return (best_lag + frac) / rate_hz, best


def _imu_cdr(stamp_ns, frame_id, accel, gyro, accel_var, gyro_var) -> bytes:
    """One serialized sensor_msgs/Imu (no orientation: ``orientation_covariance[0] = -1``)."""
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    values = ([0.0, 0.0, 0.0, 1.0, -1.0] + [0.0] * 8
              + [float(v) for v in gyro] + [gyro_var, 0.0, 0.0, 0.0, gyro_var, 0.0, 0.0, 0.0, gyro_var]
              + [float(v) for v in accel] + [accel_var, 0.0, 0.0, 0.0, accel_var, 0.0, 0.0, 0.0, accel_var])
    return encode_imu(sec, nsec, frame_id.encode(), values)


def default_variances() -> tuple:
    """Per-axis (accel (m/s²)², gyro (rad/s)²) variances of an SD-log sample: the thesis
    firmware ran ±2 g/±250 °/s, uncalibrated (the logs carry no range)."""
    from imu_driver.bridge_core import noise_variances
    from imu_driver.firmware import mpu6050
    return noise_variances(2, 250, mpu6050.dlpf_for_rate(100), calibrated=False)


@contextlib.contextmanager
def bag_being_written(out_dir):
    """Yield a temporary directory beside ``out_dir``; renamed to ``out_dir`` only when the
    block completes, removed otherwise, so a failed import leaves nothing half-written."""
    out_dir = os.path.abspath(os.fspath(out_dir))
    parent = os.path.dirname(out_dir) or "."
    tmp_parent = tempfile.mkdtemp(prefix=f".{os.path.basename(out_dir)}.", suffix=".partial", dir=parent)
    tmp = os.path.join(tmp_parent, "bag")
    try:
        yield tmp
        if os.path.exists(out_dir):
            raise SdLogError(f"{out_dir} appeared while writing; the new bag was not moved there")
        os.rename(tmp, out_dir)
    finally:
        shutil.rmtree(tmp_parent, ignore_errors=True)


def write_bag(out_dir, logs: dict, rates: dict, offsets: dict, start_time_s: float,
              variances: tuple | None = None) -> dict:
    """Write ``/<seg>/imu/data_raw`` for every log; sample i of ``seg`` is stamped
    ``start_time_s + i / rates[seg] - offsets[seg]``; invalid samples are not written
    (a gap, never filled in). ``variances``: per-axis (accel (m/s²)², gyro (rad/s)²)
    of one sample (default :func:`default_variances`). The bag appears at ``out_dir``
    only once complete. Returns seg -> messages written."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    typestore = get_typestore(Stores.ROS2_JAZZY)
    counts = {seg: 0 for seg in logs}
    var_a, var_g = variances if variances is not None else default_variances()
    events = []
    base_ns = int(round(start_time_s * 1e9))     # integer ns: slot k is exactly k periods on
    for seg, log in logs.items():
        rel = np.rint((np.arange(log.n_samples) / rates[seg] - offsets.get(seg, 0.0)) * 1e9).astype(np.int64)
        stamps = base_ns + rel[np.flatnonzero(log.valid)]
        if stamps.size and stamps.min() < 0:
            # A stamp before the epoch cannot be written: refused, never dropped.
            raise SdLogError(f"{seg}: {int(np.count_nonzero(stamps < 0))} samples would be stamped before "
                             f"1970 (start time {start_time_s:g} s, offset {offsets.get(seg, 0.0):g} s): "
                             f"give a later --start-time")
        events.extend((int(st), seg, int(i)) for st, i in zip(stamps, np.flatnonzero(log.valid)))
    events.sort()
    with bag_being_written(out_dir) as tmp, \
            Writer(tmp, version=contract.ROSBAG2_VERSION, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {seg: writer.add_connection(f"/{seg}/{contract.TOPIC_IMU_RAW}", "sensor_msgs/msg/Imu",
                                            typestore=typestore) for seg in logs}
        frames = {seg: contract.imu_frame(seg) for seg in logs}
        for stamp_ns, seg, i in events:
            log = logs[seg]
            writer.write(conns[seg], stamp_ns, _imu_cdr(stamp_ns, frames[seg], log.accel[i], log.gyro[i],
                                                        var_a, var_g))
            counts[seg] += 1
    return counts


def report_problems(path, problems, limit: int = 20) -> None:
    """Name the malformed lines of one file on stderr (``path:line: reason``), the first
    ``limit`` of them, then how many more."""
    for line_no, reason in problems[:limit]:
        print(f"  {path}:{line_no}: {reason}", file=sys.stderr)
    if len(problems) > limit:
        print(f"  ... and {len(problems) - limit} more in {path}", file=sys.stderr)


def report_written(out_dir, counts: dict) -> None:
    print(f"wrote {out_dir}: " + ", ".join(f"/{s}/{contract.TOPIC_IMU_RAW} {n}" for s, n in counts.items()))


# Bounds of the arguments: the MPU-6050's fastest output rate, a day of recording, epoch
# seconds up to 2100 (stamps are int64 ns), and a log's size (~14 h of 6 fields at 100 Hz).
MAX_RATE_HZ = 1000.0
MAX_DURATION_S = 24 * 3600.0
MAX_START_TIME_S = 4_102_444_800.0
MAX_LOG_BYTES = 256 * 1024 * 1024
MAX_LAG_S = 60.0
ALIGN_GRID_HZ = 100.0


def _pairs(items, what) -> dict:
    """``[(segment, value)]`` from :func:`cli_args.keyed` → dict; a segment given twice is refused."""
    out = {}
    for seg, val in items or []:
        if seg in out:
            raise SdLogError(f"--{what}: {seg} given twice")
        out[seg] = val
    return out


def build_parser():
    seg = cli_args.keyed(str, check_key=contract.check_segment)
    ap = cli_args.ArgumentParser(prog="import_sdlog", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=cli_args.writable_dir(),
                    help="output bag directory (must not exist; its folder must be writable)")
    ap.add_argument("--board", action="append", required=True, type=seg, metavar="SEG=PATH",
                    help="a board's data.txt")
    ap.add_argument("--rate", type=cli_args.rate_hz(hi=MAX_RATE_HZ), default=100.0,
                    help=f"sample rate of every board, Hz, (0, {MAX_RATE_HZ:g}] (default 100)")
    ap.add_argument("--duration", action="append", metavar="SEG=SECONDS",
                    type=cli_args.keyed(cli_args.duration_s(MAX_DURATION_S), check_key=contract.check_segment),
                    help="measured recording length of a board: its rate = samples / duration")
    ap.add_argument("--offset", action="append", metavar="SEG=SECONDS",
                    type=cli_args.keyed(cli_args.finite_float(-MAX_DURATION_S, MAX_DURATION_S, unit="s"),
                                        check_key=contract.check_segment),
                    help="given time offset of a board")
    ap.add_argument("--align", choices=("auto", "none"), default="none",
                    help="auto: estimate offsets by cross-correlating gyro norms against --reference")
    ap.add_argument("--reference", default="", choices=("",) + contract.SEGMENTS,
                    help="reference board for --align auto (default: first --board)")
    ap.add_argument("--align-window", type=cli_args.finite_float(1.0, 3600.0, unit="s"), default=20.0,
                    help="seconds from the start used for alignment, [1, 3600] (at most the longest log)")
    ap.add_argument("--max-lag", type=cli_args.finite_float(0.0, MAX_LAG_S, unit="s"), default=5.0,
                    help=f"largest offset searched, s, [0, {MAX_LAG_S:g}]")
    ap.add_argument("--start-time", type=cli_args.finite_float(0.0, MAX_START_TIME_S, unit="s"), default=None,
                    help="epoch seconds of the reference's first sample (default: the file's mtime minus its length)")
    ap.add_argument("--strict", action="store_true", help="refuse the import when any line is malformed")
    return ap


def _read_logs(paths) -> dict:
    logs = {}
    for seg, path in paths.items():
        try:
            cli_args.check_readable_file(path, f"--board {seg}", MAX_LOG_BYTES)
        except cli_args.CliError as exc:
            raise SdLogError(str(exc)) from None
        with open(path, "rb") as f:
            if b"\0" in f.read(65536):
                raise SdLogError(f"--board {seg} {path}: is a binary file, not an SD log (data.txt)")
        logs[seg] = read_sdlog(path)
    return logs


def _report_logs(logs) -> int:
    total_bad = 0
    for seg, log in logs.items():
        bad = [p for p in log.problems if not p[1].startswith("first line")]
        total_bad += len(bad)
        print(f"{seg}: {log.path}: {log.n_samples} lines, {int(log.valid.sum())} valid samples, "
              f"{len(bad)} malformed")
        report_problems(log.path, log.problems)
    return total_bad


def _rates(logs, durations, rate) -> dict:
    rates = {}
    for seg, log in logs.items():
        rates[seg] = log.n_samples / durations[seg] if seg in durations else rate
        if seg in durations and not 0.0 < rates[seg] <= MAX_RATE_HZ:
            raise SdLogError(f"--duration {seg}={durations[seg]:g}: {log.n_samples} samples in it is "
                             f"{rates[seg]:g} Hz, outside (0, {MAX_RATE_HZ:g}] Hz")
        # A rate so low that the log would last beyond a day gives stamps past int64 ns: refused,
        # not written as a few samples.
        if log.n_samples / rates[seg] > MAX_DURATION_S:
            raise SdLogError(f"--rate {rates[seg]:g}: {seg}'s {log.n_samples} samples would last "
                             f"{log.n_samples / rates[seg]:g} s, longer than a day ({MAX_DURATION_S:g} s)")
        print(f"{seg}: rate {rates[seg]:.3f} Hz ({'from --duration' if seg in durations else 'stated'})")
    return rates


def _align(o, logs, rates, offsets, ref) -> None:
    # The window never exceeds the longest log: memory and time stay bounded by the input.
    longest_s = max(log.n_samples / rates[seg] for seg, log in logs.items())
    window = min(o.align_window, longest_s)
    if o.max_lag >= window:
        raise SdLogError(f"--max-lag {o.max_lag:g} s must be shorter than the alignment window "
                         f"({window:g} s: --align-window, at most the longest log)")
    sig = {seg: motion_signal(log, rates[seg], ALIGN_GRID_HZ, window) for seg, log in logs.items()}
    for seg in logs:
        if seg == ref or seg in offsets:
            continue
        lag, peak = estimate_offset(sig[ref], sig[seg], ALIGN_GRID_HZ, o.max_lag)
        offsets[seg] = lag
        flag = "" if peak > 0.5 else "  (weak: check that the boards share a motion event)"
        print(f"{seg}: offset {lag * 1e3:+.1f} ms vs {ref} (correlation {peak:.2f}){flag}")


def _write(out, logs, rates, offsets, start) -> dict:
    """Write the bag; on any failure (full disk, Ctrl-C) nothing is left at ``out``."""
    try:
        return write_bag(out, logs, rates, offsets, start)
    except OSError as exc:     # a full disk, a quota: named, not a bare errno
        shutil.rmtree(out, ignore_errors=True)
        raise cli_args.CliError(f"--out {out}: cannot write the bag ({exc.strerror or exc}); "
                                f"nothing is left there") from None
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise


def _run(argv) -> int:
    o = build_parser().parse_args(argv)
    paths = _pairs(o.board, "board")
    durations = _pairs(o.duration, "duration")
    offsets = _pairs(o.offset, "offset")
    for seg in list(durations) + list(offsets) + [o.reference or next(iter(paths))]:
        if seg not in paths:
            raise SdLogError(f"{seg} has no --board")
    ref = o.reference or next(iter(paths))
    logs = _read_logs(paths)
    if _report_logs(logs) and o.strict:
        raise SdLogError(f"{sum(1 for g in logs.values() for p in g.problems if not p[1].startswith('first line'))} "
                         f"malformed lines and --strict given; nothing written")
    rates = _rates(logs, durations, o.rate)
    if o.align == "auto":
        _align(o, logs, rates, offsets, ref)
    start = o.start_time
    if start is None:
        start = os.path.getmtime(paths[ref]) - logs[ref].n_samples / rates[ref]
        print(f"start time {start:.3f} (from {paths[ref]}'s modification time; use --start-time to state it)")
    cli_args.check_writable_dir(o.out, "--out")   # again: it may have appeared meanwhile
    counts = _write(o.out, logs, rates, offsets, start)
    report_written(o.out, counts)
    return 0


def main(argv=None) -> int:
    """Console entry point; the exit code (0, 2 for bad input, 130 interrupted)."""
    return cli_args.run_cli(_run, argv, expected=(SdLogError,), exit_process=False)


if __name__ == "__main__":
    sys.exit(main())
