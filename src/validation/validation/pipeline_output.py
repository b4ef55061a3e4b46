"""The offline pipeline's outputs: the reprocessed bag (raw topics copied, calibration,
``imu/data``, ``joint_angles``) and the joint-angle CSV; neither is left half-written."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from marcha_common import contract
from marcha_common.cdr import encode_imu_batch, encode_joint_state_batch
from validation.bag_metadata import SESSION_METADATA_NAME, BagError, qos_dict
from validation.bag_payloads import PayloadBlock
from validation.bag_writer import BagWriter
from validation.pipeline_config import CALIBRATION_TYPE, IMU_TYPE, JOINT_STATE_TYPE, PipelineError

if TYPE_CHECKING:
    from validation.pipeline import JointAngleSeries
    from validation.pipeline_calibration import SessionCalibration
    from validation.pipeline_session import RawSession

def _rows_at(rows: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``rows[idx]``, kept a broadcast view when ``rows`` is one broadcast row."""
    if rows.ndim == 2 and rows.strides[0] == 0:
        return np.broadcast_to(rows[0], (len(idx), rows.shape[1]))
    return rows[idx]


def encode_transform(stamp_ns: int, frame_id: str, child: str, rot) -> bytes:
    from geometry_msgs.msg import TransformStamped
    from rclpy.serialization import serialize_message
    from marcha_common.messages import ns_to_stamp, rotation_to_quaternion_msg
    msg = TransformStamped()
    ns_to_stamp(stamp_ns, msg.header.stamp)
    msg.header.frame_id = frame_id
    msg.child_frame_id = child
    rotation_to_quaternion_msg(rot, msg.transform.rotation)
    return serialize_message(msg)


def write_output(out_bag, session: RawSession, segments, cal: SessionCalibration, orientations, ja, config,
                 progress=None):
    """The output bag; removed again if writing fails or is interrupted."""
    try:
        # zstd level 1: ~1.7x faster than the default 3 for a ratio within 1 % on IMU streams
        w = BagWriter(out_bag, compression="zstd", flush_period_s=1.0, fsync=False, live_metadata=False,
                      compression_level=1, salvageable=False, tool="validation reprocess", bulk=True)
        w.compression_threads = max(1, config.jobs)
    except BagError as exc:
        raise PipelineError(str(exc)) from None
    try:
        _write_output_streams(w, out_bag, session, segments, cal, orientations, ja, config, progress)
    except BaseException:
        w.discard()  # interrupted or failed: no partial output that could pass for a result
        raise


def _write_output_streams(w, out_bag, session: RawSession, segments, cal: SessionCalibration, orientations, ja,
                          config, progress):
    from validation.skeleton_bag import pelvis_series, skeleton_streams
    try:
        w.add_metadata("marcha_reprocess", {"source_bag": str(session.path), "calibration": cal.source,
                                            "segments": ",".join(segments)})
        if session.session_info:
            w.add_metadata(SESSION_METADATA_NAME, {"json": json.dumps(session.session_info)})
        streams = _raw_copy_streams(w, out_bag, session) if config.copy_raw else []
        calibration_streams = _calibration_streams(w, session, segments, cal)
        streams += calibration_streams
        streams += _orientation_streams(w, session, segments, cal, orientations)
        ja_topic = "/" + contract.TOPIC_JOINT_ANGLES
        w.add_topic(ja_topic, JOINT_STATE_TYPE, [qos_dict(depth=10)])
        # As the live node: angles (velocity empty offline, effort empty), their 1-sigma apart.
        no_values = np.zeros((len(ja.stamps_ns), 0))
        datas = PayloadBlock(encode_joint_state_batch(ja.stamps_ns, ja.header_segment, ja.names, ja.positions,
                                                     no_values))
        streams.append((ja_topic, ja.log_ns, datas))
        sigma_topic = "/" + contract.TOPIC_JOINT_ANGLES_UNCERTAINTY
        w.add_topic(sigma_topic, JOINT_STATE_TYPE, [qos_dict(depth=10)])
        streams.append((sigma_topic, ja.log_ns, PayloadBlock(encode_joint_state_batch(
            ja.stamps_ns, ja.header_segment, ja.names, ja.sigma, no_values))))
        cal_msgs = [(int(t), topic, d) for topic, ts, ds in calibration_streams for t, d in zip(ts, ds)]
        streams += skeleton_streams(w, cal_msgs, *pelvis_series(segments, session, orientations), ja)
        # merged by log time, ties in this order (calibration before the samples it applies to)
        w.write_streams(streams, progress=(lambda f: progress("writing", f)) if progress else None)
        w.close()
        if progress:
            progress("writing", 1.0)
    except BagError as exc:
        raise PipelineError(str(exc)) from None




def _raw_copy_streams(w, out_bag, session: RawSession) -> list:
    """The raw topics copied: the chunks holding only them byte for byte (no decode, no
    compression), the streams of their other messages returned for the merge."""
    plan = session.verbatim
    ids = plan.channel_ids if plan is not None else {}
    for topic, type_name, qos, _msgs in sorted(session.passthrough, key=lambda p: ids.get(p[0], 1 << 20)):
        w.add_topic(topic, type_name, qos, channel_id=ids.get(topic))
    copied = w.copy_chunks(plan) if plan is not None and plan.chunks else 0
    if plan is not None and plan.chunks and not copied:
        raise PipelineError(f"{out_bag}: could not copy the raw chunks of {session.path} (internal)")
    streams = []
    for topic, _type_name, _qos, msgs in session.passthrough:
        if msgs.verbatim is not None and msgs.verbatim.any():
            # the payloads of copied chunks were not kept: payloads = the other messages
            keep = np.flatnonzero(~msgs.verbatim)
            if len(msgs.payloads) == len(msgs):
                streams.append((topic, msgs.log_ns[keep], msgs.payloads.take(keep)))
            else:
                streams.append((topic, msgs.log_ns[keep], msgs.payloads))
        else:
            streams.append((topic, msgs.log_ns, msgs.payloads))
    return streams


def _calibration_streams(w, session: RawSession, segments, cal: SessionCalibration) -> list:
    """``<segment>/calibration``, logged when the live graph had each calibration."""
    cal_msgs = []
    for seg in segments:
        topic = f"/{seg}/{contract.TOPIC_CALIBRATION}"
        w.add_topic(topic, CALIBRATION_TYPE, [qos_dict(depth=1, durability="transient_local")])
        r = session.segments[seg]
        for k, (after, rot, ref_ns) in enumerate(cal.calibrations_of(seg)):
            lt = cal.history[seg][k][3] if seg in cal.history else None
            if lt is None:
                i = int(np.searchsorted(r.stamp_ns, after, "right"))
                lt = int(r.log_ns[min(i, len(r.log_ns) - 1)])
            cal_msgs.append((lt, topic, encode_transform(ref_ns, seg, contract.imu_frame(seg), rot)))
    streams = []
    for seg in segments:
        topic = f"/{seg}/{contract.TOPIC_CALIBRATION}"
        mine = [m for m in cal_msgs if m[1] == topic]
        streams.append((topic, np.array([m[0] for m in mine], np.int64), [m[2] for m in mine]))
    return streams


def _orientation_streams(w, session: RawSession, segments, cal: SessionCalibration, orientations) -> list:
    """``<segment>/imu/data`` of the published samples, covariances in the segment frame,
    encoded chunk by chunk as the writer asks (not 2.5 M rows at once)."""
    from ekf_fusion.segment_frame import covariances_in_segment
    streams = []
    for seg in segments:
        topic = f"/{seg}/{contract.TOPIC_IMU}"
        w.add_topic(topic, IMU_TYPE, [qos_dict(depth=200)])
        o = orientations[seg]
        r = session.segments[seg]
        idx = np.flatnonzero(o.published)
        gyro_cov = np.zeros((len(idx), 9))
        accel_cov = np.zeros((len(idx), 9))
        for k, (_, rot, _) in enumerate(cal.calibrations_of(seg)):
            sel = np.flatnonzero(o.frame_of[idx] == k)
            m = rot.as_matrix()
            gyro_cov[sel] = covariances_in_segment(_rows_at(r.gyro_cov, idx[sel]), m)
            accel_cov[sel] = covariances_in_segment(_rows_at(r.accel_cov, idx[sel]), m)

        def encode_rows(rows, idx=idx, seg=seg, o=o, r=r, gyro_cov=gyro_cov, accel_cov=accel_cov):
            k = idx[rows]
            return encode_imu_batch(r.stamp_ns[k], seg, o.q_xyzw[k], o.orientation_cov[k], o.rate[k],
                                    gyro_cov[rows], o.accel[k], accel_cov[rows])
        width = encode_imu_batch(r.stamp_ns[:1], seg, *(np.zeros((1, n)) for n in (4, 9, 3, 9, 3, 9))).shape[1]
        streams.append((topic, r.log_ns[idx], PayloadBlock.lazy(len(idx), width, encode_rows)))
    return streams


def write_csv(path, ja: JointAngleSeries) -> None:
    """``stamp`` (s of sample time) then one column per joint name, radians (NaN: invalid).
    Written to ``<path>.partial`` first and renamed when complete: a write that fails or is
    interrupted leaves no file that could pass for the result."""
    partial = Path(str(path) + ".partial")
    try:
        _write_csv_rows(partial, ja, path)
        try:
            os.replace(partial, path)
        except OSError as exc:
            raise PipelineError(f"{path}: cannot write CSV: {exc.strerror}") from None
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def _write_csv_rows(path, ja: JointAngleSeries, name) -> None:
    try:
        with open(path, "w", encoding="utf8") as f:
            f.write(",".join(("stamp",) + tuple(ja.names)) + "\n")
            stamps = ja.stamps_ns // 1_000_000_000
            for k in range(len(ja.stamps_ns)):
                s = f"{int(stamps[k])}.{int(ja.stamps_ns[k] % 1_000_000_000):09d}"
                f.write(s + "," + ",".join(repr(float(v)) for v in ja.positions[k]) + "\n")
    except OSError as exc:
        raise PipelineError(f"{name}: cannot write CSV: {exc.strerror}") from None
