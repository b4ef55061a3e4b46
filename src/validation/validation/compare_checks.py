"""What ``compare`` checks so that a result it prints is the one asked for.

* a time base a comparison can use (:func:`check_time_base`): a plausible sample rate
  (stamps in milliseconds read as seconds give a 0.1 Hz "recording") and a span whose
  uniform grid stays bounded by the number of samples read, so memory is bounded by the
  input;
* the joints one side lacks (:func:`unmatched_joints`), said rather than dropped;
* a report written whole or not at all (:func:`write_outputs_or_none`);
* the recording's first raw sample (:func:`first_raw_sample_s`), the instant a shared
  start trigger marks, which comes before the first joint angle (the anatomical
  calibration takes the first seconds).

No rclpy here.
"""
from __future__ import annotations

from pathlib import Path

import math

import numpy as np

from marcha_common.contract import JOINT_NAMES, SEGMENTS, TOPIC_JOINT_ANGLES

MIN_RATE_HZ = 5.0          # below this, no gait cycle is resolved: the stamps are in another unit
MAX_RATE_HZ = 10_000.0     # above this, the stamps are in a larger unit than seconds (or repeated)
GRID_SAMPLES_PER_INPUT = 20  # a uniform grid may hold this many points per sample read (gaps)
GRID_FLOOR = 2_000_000       # ... or this many (16 MB a column), whichever is larger

__all__ = ["InputError", "check_inputs", "check_time_base", "check_common_rate",
           "first_raw_sample_s", "estimate_start", "recording_flags", "unmatched_joints", "write_outputs_or_none",
           "MIN_RATE_HZ", "MAX_RATE_HZ"]


class InputError(ValueError):
    """An input the comparison cannot honour; the message names the file or the option."""


def check_inputs(est, ref, rate_hz, segments_gyro) -> None:
    """Time bases, the common rate and the gait segments asked for; :class:`InputError` if unusable."""
    est_rate = check_time_base(est.t, est.source, "stamp")
    ref_rate = check_time_base(ref.t, ref.source, "time")
    if rate_hz is not None:
        check_common_rate(rate_hz, est_rate, ref_rate)
    if segments_gyro is not None and not isinstance(segments_gyro, dict):
        for seg in segments_gyro:
            if seg not in SEGMENTS:
                raise InputError(f"gait segment {seg!r}: not a segment; one of {', '.join(SEGMENTS)}")
            if seg not in est.gyro:
                raise InputError(f"gait segment {seg}: {est.source} has no gyroscope of it (has "
                                 f"{', '.join(sorted(est.gyro)) or 'none'}; --gyro-bag gives one to a CSV)")


MAX_JOINT_RANGE_DEG = 400.0   # no joint moves through more; a larger range is a unit mistake


def unit_suspects(series, what: str, warnings: list) -> list:
    """PARTIAL reasons for joints whose range (in degrees, as read) no joint can have: a
    column in degrees read as radians. The warning that says so is added to ``warnings``."""
    out = []
    for joint, x in series.angles.items():
        fin = x[np.isfinite(x)]
        if fin.size >= 10 and math.degrees(float(fin.max() - fin.min())) > MAX_JOINT_RANGE_DEG:
            rng = math.degrees(float(fin.max() - fin.min()))
            col = series.columns.get(joint, joint)
            warnings.append(f"{series.source}: {joint} ({col}) spans {rng:.0f}°, more than a joint can: its unit "
                            f"is probably wrong (give it: a '(deg)' header or --map JOINT=COLUMN:deg)")
            out.append(f"{joint}: {what} range {rng:.0f}° (unit mistake?)")
    return out



UNIT_RATIO = 20.0   # ranges this many times apart: one recording's unit is wrong (rad vs deg is 57.3)


def unit_mismatches(est, ref, warnings: list) -> list:
    """PARTIAL reasons for joints whose ranges in the two recordings differ by more than
    :data:`UNIT_RATIO` times (as read): one of them is in radians labelled degrees (or the
    other way round). The warning that says so is added to ``warnings``."""
    out = []
    for joint in sorted(set(est.angles) & set(ref.angles)):
        ranges = []
        for x in (est.angles[joint], ref.angles[joint]):
            fin = np.asarray(x)[np.isfinite(x)]
            ranges.append(math.degrees(float(fin.max() - fin.min())) if fin.size >= 10 else math.nan)
        r_est, r_ref = ranges
        if not (r_est > 0.1 and r_ref > 0.1) or max(r_est, r_ref) < UNIT_RATIO * min(r_est, r_ref):
            continue
        col = ref.columns.get(joint, joint)
        warnings.append(f"{ref.source}: {joint} ({col}) spans {r_ref:.2f}°, the estimate {r_est:.2f}°: one of "
                        f"the two units is probably wrong (a '(deg)' header on radians, or the reverse)")
        out.append(f"{joint}: reference range {r_ref:.2f}° against the estimate's {r_est:.2f}° (unit mistake?)")
    return out

def check_time_base(t, source: str, what: str) -> float:
    """Median sample rate (Hz) of the stamps ``t`` (s, (N,) increasing) of ``source``.

    Raises :class:`InputError` for a rate outside ``[MIN_RATE_HZ, MAX_RATE_HZ]`` (stamps
    in another unit) or a span so long for the samples it holds (a jump in the stamps)
    that resampling it would take memory out of proportion with the input.
    """
    from validation.alignment import median_rate_hz
    t = np.asarray(t, dtype=float)
    rate = median_rate_hz(t)
    step = 1.0 / rate
    if rate < MIN_RATE_HZ:
        raise InputError(f"{source}: {what} step {step:.6g} s is a {rate:.4g} Hz recording, below "
                         f"{MIN_RATE_HZ:g} Hz (stamps in milliseconds? they must be in seconds)")
    if rate > MAX_RATE_HZ:
        raise InputError(f"{source}: {what} step {step:.3g} s is a {rate:.4g} Hz recording, above "
                         f"{MAX_RATE_HZ:g} Hz (stamps in another unit than seconds?)")
    span = float(t[-1] - t[0])
    limit = max(GRID_SAMPLES_PER_INPUT * t.size, GRID_FLOOR)
    if span * min(rate, 100.0) > limit:
        i = int(np.argmax(np.diff(t)))
        raise InputError(f"{source}: {what} spans {span:.6g} s for {t.size} samples at {rate:.4g} Hz: a jump of "
                         f"{t[i + 1] - t[i]:.6g} s after row {i + 1} ({t[i]:.6g} s); the stamps are not one "
                         f"recording's clock")
    return rate


def check_common_rate(rate_hz: float, est_rate_hz: float, ref_rate_hz: float) -> None:
    """Refuse a common rate above the faster input's: it invents samples and grows memory without bound."""
    top = max(est_rate_hz, ref_rate_hz)
    if rate_hz > top * 1.05:
        raise InputError(f"--rate {rate_hz:g} Hz: above both recordings' rates (estimate {est_rate_hz:.4g} Hz, "
                         f"reference {ref_rate_hz:.4g} Hz); at most {top:.4g} Hz")


def first_raw_sample_s(bag) -> float | None:
    """``header.stamp`` (s) of the earliest ``<segment>/imu/data_raw`` sample of a bag, or None.

    The first message of each raw topic in log-time order is read, not the whole bag.
    """
    from marcha_common.contract import TOPIC_IMU_RAW
    from marcha_common.cdr import header_stamp_ns
    from validation.bag_metadata import BagError
    from validation.bag_reader import BagReader
    try:
        reader = BagReader(Path(bag))
        topics = {n for n, info in reader.topics.items()
                  if n.strip("/").endswith(TOPIC_IMU_RAW) and info.type == "sensor_msgs/msg/Imu" and info.message_count}
        if not topics:
            return None
        first, seen = None, set()
        for k, m in enumerate(reader.messages(topics=sorted(topics))):
            if m.topic not in seen and len(m.data) >= 12:
                seen.add(m.topic)
                s = header_stamp_ns(m.data) * 1e-9
                first = s if first is None else min(first, s)
            if seen == topics or k > 10_000:
                break
        return first
    except BagError as exc:
        raise InputError(str(exc)) from None


def unmatched_joints(est, ref, warnings, partial_reasons) -> dict:
    """Joints one side has and the other lacks: joint → reason. The estimate's joints missing
    from the reference make the result PARTIAL (they were measured and cannot be checked);
    the reference's joints missing from the estimate are the segments not worn."""
    out = {}
    for j in JOINT_NAMES:
        if j in est.angles and j not in ref.angles and np.isfinite(est.angles[j]).any():
            out[j] = "no reference column"
            warnings.append(f"{ref.source}: no column for {j}, which the estimate has; not compared")
            partial_reasons.append(f"{j}: not in the reference")
        elif j in ref.angles and j not in est.angles:
            out[j] = "not in the estimate"
    return out


def estimate_start(est, estimate, gyro_bag):
    """(s, description) of the instant a shared start trigger marks on the estimate's side:
    the recording's first raw IMU sample (a bag's, or ``gyro_bag``'s for a CSV), else the
    CSV's first row."""
    for bag in (estimate, gyro_bag):
        if bag is None or est.fmt != "bag" and bag is estimate:
            continue
        first = first_raw_sample_s(bag)
        if first is not None:
            return first, f"first raw IMU sample of {bag}"
    return float(est.t[0]), f"first row of {est.source}"


def write_outputs_or_none(out_dir, summary, plot, figures) -> None:
    """The report files, or none of them: a write that fails (full disk) removes what it began."""
    from validation import report
    out = Path(out_dir)
    before = {p.name for p in out.iterdir()} if out.is_dir() else set()
    try:
        report.write_compare_outputs(out, summary, plot, figures=figures)
    except BaseException as exc:   # a full disk, or Ctrl-C half-way: no half report
        for name in ("overlay.png", "bland_altman.png", "gait_cycles.png", "lag.png", "summary.md", "metrics.json"):
            p = out / name
            if name not in before and p.exists():
                p.unlink(missing_ok=True)
        if not isinstance(exc, OSError):
            raise
        raise InputError(f"--out {out}: cannot write the report ({exc.strerror or exc})") from None


def recording_flags(reader) -> list:
    """What the recorder flagged in a bag (:mod:`validation.record`): ``(line, partial)`` per flag.

    A second publisher of a stream, or stamps going backwards in ``joint_angles`` (what is
    compared), make the comparison PARTIAL; backwards stamps in a sensor stream are said
    only (the EKF rejects such a sample and counts it: the angles are not mixed)."""
    from validation.record import PUBLISHERS_FLAG_NAME, STAMPS_FLAG_NAME
    out = []
    for name, data in sorted(reader.mcap_metadata.items()):
        topic = data.get("topic", name.partition(":")[2])
        if name.startswith(PUBLISHERS_FLAG_NAME + ":"):
            gids = ", ".join(f"{v} (gid {k[4:]})" for k, v in data.items() if k.startswith("gid "))
            out.append((f"{topic} had {data.get('publishers', 'several')} publishers while recording ({gids}): "
                        f"two streams may be mixed", True))
        elif name.startswith(STAMPS_FLAG_NAME + ":"):
            out.append((f"{topic}: stamps went backwards while recording (first at {data.get('stamp_ns')} ns)",
                        topic.strip("/") == TOPIC_JOINT_ANGLES))
    return out

