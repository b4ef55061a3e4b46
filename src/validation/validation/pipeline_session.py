"""Reading the raw session of a bag for the offline pipeline: ``<segment>/imu/data_raw``
decoded in bulk, the recorded calibrations and outputs, the topics copied to the output.
Every problem raises :class:`validation.pipeline_config.PipelineError` naming the bag."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from marcha_common import contract
from marcha_common.cdr import ImuArrays, decode_imu_batch, header_stamps_ns
from validation.bag_metadata import SESSION_INFO_TOPIC, BagError
from validation.bag_reader import BagReader
from validation.bag_types import decode_messages
from validation.pipeline_config import CALIBRATION_TYPE, IMU_TYPE, JOINT_STATE_TYPE, PipelineError


@dataclass
class RawSegment(ImuArrays):
    """One segment's raw samples (:class:`marcha_common.cdr.ImuArrays`, sensor frame) with the
    ``segment`` name and ``log_ns`` (N,) recorder receive times."""
    segment: str = ""
    log_ns: np.ndarray | None = None


@dataclass
class RawSession:
    path: str
    segments: dict                      # seg -> RawSegment
    calibrations: dict                  # seg -> list of (log_ns, stamp_ns, Rotation)
    recorded_imu_first_ns: dict         # seg -> first recorded imu/data stamp
    recorded_joint_angles: tuple | None  # (stamps_ns (M,), names, positions (M, J)) or None
    session_info: dict
    passthrough: list                   # (topic, type, qos, TopicMessages) copied to the output
    start_ns: int = 0                   # first raw sample stamp
    recorded_imu_stamps: dict = field(default_factory=dict)  # seg -> stamps of the recorded imu/data
    verbatim: object = None             # bag_reader.VerbatimChunks: raw chunks the output may copy whole


def _raw_topic(seg):
    return f"/{seg}/{contract.TOPIC_IMU_RAW}"


def load_session(path, segments=None, progress=None, threads: int = 1) -> RawSession:
    """Read the raw IMU streams (and recorded calibration/outputs) of a bag
    (``threads``: chunks decompressed in parallel).

    Raises PipelineError naming the bag for a bad/truncated bag, missing topics or foreign types.
    """
    try:
        reader = BagReader(path)
    except BagError as exc:
        raise PipelineError(str(exc)) from None
    reader.threads = max(1, int(threads))
    topics = reader.topics
    segments = _check_topics(path, topics, segments)
    cal_topics = {f"/{s}/{contract.TOPIC_CALIBRATION}": s for s in segments}
    imu_topics = {f"/{s}/{contract.TOPIC_IMU}": s for s in segments}
    ja_topic = "/" + contract.TOPIC_JOINT_ANGLES
    raw_topic_seg = {_raw_topic(s): s for s in segments}
    copy_topics = set(raw_topic_seg) | {SESSION_INFO_TOPIC}
    wanted = set(raw_topic_seg) | set(cal_topics) | {SESSION_INFO_TOPIC}
    wanted |= {t for t in imu_topics if t in topics and topics[t].type == IMU_TYPE}
    if ja_topic in topics and topics[ja_topic].type == JOINT_STATE_TYPE:
        wanted.add(ja_topic)
    try:
        # per-topic file order is kept; the raw streams are sorted by stamp below
        got = reader.read_topics([t for t in wanted if t in topics],
                                 progress=(lambda f: progress("reading", f)) if progress else None,
                                 verbatim=copy_topics, decode={t: _decode_chunk for t in raw_topic_seg},
                                 drop_verbatim=True)
    except BagError as exc:
        raise PipelineError(str(exc)) from None
    imu_stamps = {imu_topics[t]: header_stamps_ns(got[t].payloads) for t in imu_topics if t in got}
    cal_data = {s: list(zip(got[t].log_ns.tolist(), got[t].payloads.payloads())) if t in got else []
                for t, s in cal_topics.items()}
    ja = got[ja_topic].payloads.payloads() if ja_topic in got else []
    segs = {seg: _raw_segment(path, seg, got[_raw_topic(seg)]) for seg in segments}
    pt = [(t, topics[t].type, topics[t].offered_qos_profiles, got[t]) for t in copy_topics if t in got and len(got[t])]
    start = min(int(s.stamp_ns[0]) for s in segs.values())
    imu_first = {s: int(v.min()) for s, v in imu_stamps.items() if len(v)}
    rs = RawSession(str(path), segs, _recorded_calibrations(cal_data), imu_first, _recorded_joint_angles(ja),
                    reader.session_info(), pt, start)
    rs.recorded_imu_stamps = {s: np.asarray(v, np.int64) for s, v in imu_stamps.items()}
    rs.verbatim = reader.verbatim_chunks
    return rs


def _check_topics(path, topics: dict, segments) -> tuple:
    """The segments to read (given, or every contract segment with a raw topic), each with
    an Imu raw topic of two messages at least, and calibration topics of the right type."""
    if segments is None:
        segments = tuple(s for s in contract.SEGMENTS if _raw_topic(s) in topics)
    if not segments:
        raw = [t for t in topics if t.endswith("/" + contract.TOPIC_IMU_RAW)]
        raise PipelineError(f"{path}: no <segment>/{contract.TOPIC_IMU_RAW} topic of a contract segment "
                            f"(topics: {', '.join(sorted(topics)) or 'none'}"
                            + (f"; unknown segments {', '.join(raw)}" if raw else "") + ")")
    for seg in segments:
        try:
            contract.check_segment(seg)
        except ValueError as exc:
            raise PipelineError(f"{path}: {exc}") from None
        info = topics.get(_raw_topic(seg))
        if info is None:
            raise PipelineError(f"{path}: no topic {_raw_topic(seg)} (segment {seg} requested)")
        if info.type != IMU_TYPE:
            raise PipelineError(f"{path}: {_raw_topic(seg)} has type {info.type}, expected {IMU_TYPE}")
        if info.message_count < 2:
            raise PipelineError(f"{path}: {_raw_topic(seg)} has {info.message_count} message(s)")
    for s in segments:
        t = f"/{s}/{contract.TOPIC_CALIBRATION}"
        if t in topics and topics[t].type != CALIBRATION_TYPE:
            raise PipelineError(f"{path}: {t} has type {topics[t].type}, expected {CALIBRATION_TYPE}")
    return tuple(segments)


def _raw_segment(path, seg: str, msgs) -> RawSegment:
    """One segment's decoded raw stream, in stamp order unless the bag holds it reordered."""
    problems = [d for d in msgs.decoded if isinstance(d, str)]
    if problems:
        raise PipelineError(f"{path}: {_raw_topic(seg)}: undecodable Imu payload ({problems[0]})")
    arr = _concat_imu(msgs.decoded)
    order = np.argsort(arr.stamp_ns, kind="stable")
    if np.any(np.diff(order) < 0):
        # The bridge publishes in stamp order; a reordered bag is replayed as the node saw it.
        order = np.arange(len(order))
    if np.array_equal(order, np.arange(len(order))):
        return RawSegment(arr.stamp_ns, arr.orientation_xyzw, arr.gyro, arr.accel, arr.frame_id, arr.gyro_cov,
                          arr.accel_cov, segment=seg, log_ns=msgs.log_ns)
    return RawSegment(arr.stamp_ns[order], arr.orientation_xyzw[order], arr.gyro[order], arr.accel[order],
                      arr.frame_id, arr.gyro_cov[order], arr.accel_cov[order], segment=seg, log_ns=msgs.log_ns[order])


def _recorded_calibrations(cal_data: dict) -> dict:
    """seg -> [(log_ns, stamp_ns, Rotation)] of the recorded calibration messages the EKF
    node would accept (its frames, a valid quaternion)."""
    from marcha_common.messages import quaternion_msg_to_rotation, stamp_to_ns
    cals = {}
    for seg, items in cal_data.items():
        out = []
        for log_ns, msg in zip([i[0] for i in items], decode_messages(CALIBRATION_TYPE, [i[1] for i in items])):
            if msg.header.frame_id != seg or msg.child_frame_id != contract.imu_frame(seg):
                continue  # the EKF node rejects these too
            try:
                rot = quaternion_msg_to_rotation(msg.transform.rotation)
            except ValueError:
                continue
            out.append((log_ns, stamp_to_ns(msg.header.stamp), rot))
        if out:
            cals[seg] = out
    return cals


def _recorded_joint_angles(payloads: list):
    """(stamps_ns (M,), names, positions (M, J)) of the recorded joint_angles, or None."""
    if not payloads:
        return None
    from marcha_common.messages import stamp_to_ns
    msgs = decode_messages(JOINT_STATE_TYPE, payloads)
    names = tuple(msgs[0].name)
    return (np.array([stamp_to_ns(m.header.stamp) for m in msgs], np.int64), names,
            np.array([list(m.position) if tuple(m.name) == names and len(m.position) == len(names)
                      else [np.nan] * len(names) for m in msgs]))


def _decode_chunk(payloads):
    """decode_imu_batch of one chunk's payloads, or the problem as a string (raised by the caller)."""
    try:
        return decode_imu_batch(payloads)
    except Exception as exc:
        return str(exc) or type(exc).__name__


def _concat_rows(parts) -> np.ndarray:
    """Concatenate (k, 9) covariance rows; one read-only broadcast row when they are all the
    same (a bridge sends its sensor's constant covariance: 2.5 M identical rows an hour)."""
    n = sum(len(p) for p in parts)
    first = next((p[0] for p in parts if len(p)), None)
    if first is not None and all(np.array_equal(p, np.broadcast_to(first, p.shape)) for p in parts):
        return np.broadcast_to(first.copy(), (n, len(first)))
    return np.concatenate(parts) if parts else np.zeros((0, 9))


def _concat_imu(parts):
    parts = [p for p in parts if len(p.stamp_ns)]
    if not parts:
        return decode_imu_batch([])
    return ImuArrays(np.concatenate([p.stamp_ns for p in parts]), np.concatenate([p.orientation_xyzw for p in parts]),
                     np.concatenate([p.gyro for p in parts]), np.concatenate([p.accel for p in parts]),
                     parts[0].frame_id, _concat_rows([p.gyro_cov for p in parts]),
                     _concat_rows([p.accel_cov for p in parts]))


def apply_sensor_calibration(session: RawSession, directory) -> dict:
    """Apply per-board sensor calibration files (marcha_common.sensor_calibration YAML) to the raw
    samples, assuming they were recorded with nominal scaling (bridge without a calibration file).

    Files are matched to segments by their ``segment`` field, else by ``board_id`` through the
    session's rig configuration.  Returns seg → file used; raises PipelineError on a bad file.
    """
    from marcha_common.sensor_calibration import CalibrationFileError, load_sensor_calibration
    d = Path(directory)
    if not d.is_dir():
        raise PipelineError(f"{d}: sensor calibration directory does not exist")
    board_seg = {r.get("board_id"): r.get("segment") for r in session.session_info.get("rig", [])}
    used = {}
    for f in sorted(d.glob("*.y*ml")):
        try:
            cal = load_sensor_calibration(f)
        except (CalibrationFileError, OSError) as exc:
            raise PipelineError(f"{f}: {exc}") from None
        seg = cal.segment or board_seg.get(cal.board_id)
        if seg in session.segments:
            raw = session.segments[seg]
            raw.accel, raw.gyro = cal.apply(raw.accel, raw.gyro)
            used[seg] = str(f)
    if not used:
        raise PipelineError(f"{d}: no sensor calibration file matches a segment of {session.path}")
    return used
