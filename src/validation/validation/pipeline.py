"""The offline pipeline: raw IMU samples of a bag → calibration → orientations → joint angles.

It chains the same cores the live nodes call, in the order the nodes call them, so a
reprocessed bag reproduces the live graph:

* ``calibration.anatomical`` (``scan_protocol``/``calibrate``), on the calibration
  node's common time base (the first segment's stamps over the span every segment
  covers, the others interpolated), scanned every ``detection_period_s`` of sample time
  as the node's timer does, or on explicit windows;
* per segment the EKF node's update on every raw sample (``t`` = ``stamp_ns·1e-9``, as the
  node), in bulk through ``ekf_fusion.filter.run_filter_batch`` (the same compiled kernel),
  ``ekf_fusion.segment_frame.OrientationHistory`` and ``SegmentFrame`` resolved at the first
  sample after the calibration arrived;
* ``joint_angles.core.JointAngleEstimator`` (``update_batch_wxyz``: ``update_wxyz`` bit for
  bit) on instants paired by stamp with the joint-angle node's rule, the node's
  ``max_uncertainty_deg`` NaN rule after it.

Inputs are ``<segment>/imu/data_raw`` (sensor_msgs/Imu, sensor frame, rad/s, m/s²) and,
with ``use_recorded_calibration``, the recorded ``<segment>/calibration``
(geometry_msgs/TransformStamped ``q_segment_sensor``, stamped at the reference instant).
Outputs: ``<segment>/calibration``, ``<segment>/imu/data`` (orientation of the segment
in ``world``), ``joint_angles`` (sensor_msgs/JointState, rad) and ``joint_angles/uncertainty``
(1-sigma, rad), written by
:func:`run_pipeline` into a new bag next to a copy of the raw input topics.

Windows given by the user are seconds from the first ``imu/data_raw`` sample.
Every problem with the input raises :class:`PipelineError` (one line naming the bag).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from validation.bag_writer import discard_bag
from validation.pipeline_calibration import SessionCalibration, find_calibration
from validation.pipeline_config import PipelineConfig, PipelineError, ekf_parameters_for
from validation.pipeline_output import write_csv, write_output
from validation.pipeline_session import RawSession, apply_sensor_calibration, load_session

# --- orientations (per segment, the EKF node's loop) --------------------------------------------

@dataclass
class SegmentOrientations:
    """EKF node output of one segment over the bag: ``published`` (N,) bool, and for the
    published samples ``q_world_segment_xyzw`` (N, 4, ROS order as on the wire), angular rate
    and specific force in the segment frame (N, 3), orientation covariance (N, 9)."""
    segment: str
    published: np.ndarray
    q_xyzw: np.ndarray
    rate: np.ndarray
    accel: np.ndarray
    orientation_cov: np.ndarray
    counts: dict
    heading_offset: float
    reference_lookup: str
    stamp_ns: np.ndarray | None = None
    frame_of: np.ndarray | None = None   # (N,) index of the calibration in force, -1: not published


def filter_recording(stamp_ns, gyro, accel, params, smooth: bool = False):
    """``OrientationEkf`` over one recording: (q (N, 4) w,x,y,z, valid (N,) bool, bias (N, 3),
    attitude_cov_world (N, 3, 3), counts), ``valid`` = the samples the EKF node adds to its
    history and publishes (initialised, not rejected).  ``t`` = ``stamp_ns·1e-9`` as the node.

    The EKF core's batch kernel when it has one (``run_filter_batch``: the node's own compiled
    update over an array), else its per-sample ``update_values`` in a loop. ``smooth``: the
    acausal ``ekf_fusion.smoother.smooth_filter_batch`` instead (same outputs).
    """
    from ekf_fusion import filter as ekf_filter
    t = np.asarray(stamp_ns, np.int64).astype(np.float64) * 1e-9
    if smooth:
        from ekf_fusion.smoother import smooth_filter_batch
        res = smooth_filter_batch(t, gyro, accel, params)
        return res.q, np.asarray(res.valid, bool), res.bias, res.attitude_cov_world, dict(res.counts)
    batch = getattr(ekf_filter, "run_filter_batch", None)
    if batch is not None:
        res = batch(t, gyro, accel, params)
        return res.q, np.asarray(res.valid, bool), res.bias, res.attitude_cov_world, dict(res.counts)
    from ekf_fusion.filter import OrientationEkf, SampleStatus
    n = len(t)
    ekf = OrientationEkf(params)
    q_all = np.full((n, 4), np.nan)
    valid = np.zeros(n, bool)
    bias_all = np.zeros((n, 3))
    cov_all = np.zeros((n, 3, 3))
    rejected = (SampleStatus.NON_FINITE, SampleStatus.OUT_OF_ORDER)
    g, a, ts = np.asarray(gyro, float).tolist(), np.asarray(accel, float).tolist(), t.tolist()
    for i in range(n):
        q = ekf.update_values(ts[i], *g[i], *a[i])
        if ekf.status in rejected or not ekf.initialised:
            continue
        valid[i] = True
        q_all[i] = q
        bias_all[i] = ekf._b
        cov_all[i] = ekf.attitude_covariance_world()
    return q_all, valid, bias_all, cov_all, dict(ekf.counts)


def _history_at(t_s: np.ndarray, q: np.ndarray, valid: np.ndarray, upto: int, history_s: float):
    """The EKF node's ``OrientationHistory`` after it added the valid samples before ``upto``
    (its ring buffer: the last ``history_s`` seconds up to the newest entry)."""
    from ekf_fusion.segment_frame import OrientationHistory
    history = OrientationHistory(history_s)
    idx = np.flatnonzero(valid[:upto])
    if len(idx):
        newest = t_s[idx[-1]]
        # the deque drops entries more than history_s older than the newest one added
        idx = idx[~(newest - t_s[idx] > history_s)]
        for i in idx:
            history.add(float(t_s[i]), q[i])
    return history


def _variances(cov, n: int):
    """Per-axis variances (the diagonal) of (N, 9) covariance rows: (1, 3) for a broadcast row."""
    if cov is None:
        return None
    cov = np.asarray(cov)
    if cov.ndim == 2 and len(cov) and cov.strides[0] == 0:
        return cov[:1, [0, 4, 8]]
    return cov[:, [0, 4, 8]] if len(cov) == n else None


def run_segment(seg: str, stamp_ns, gyro, accel, params, history_s, calibrations,
                smooth: bool = False, gyro_cov=None, accel_cov=None) -> SegmentOrientations:
    """The EKF node over one recording, step for step.

    Every sample goes through the EKF (t = stamp_ns·1e-9, :func:`filter_recording`).
    ``calibrations``: list of ``(available_after_ns, q_segment_sensor Rotation, reference_ns)``
    in arrival order; each becomes the node's ``SegmentFrame`` before the first sample stamped
    after ``available_after_ns`` (resolved at once from the history if it holds an estimate,
    else at the next valid sample, as ``EkfNode._on_calibration``/``_on_imu``). A sample is
    published (``imu/data``) when it is valid (initialised, accepted) and a frame exists.
    """
    from ekf_fusion.segment_frame import SegmentFrame
    stamp_ns = np.asarray(stamp_ns, np.int64)
    n = len(stamp_ns)
    # axes the bridge flagged as clipped (full-scale variance) reach the filter at full scale,
    # as in the EKF node; the published rate and acceleration stay the measured ones
    from ekf_fusion.filter import at_full_scale_where_flagged
    var_g, var_a = _variances(gyro_cov, n), _variances(accel_cov, n)
    gyro_in = gyro if var_g is None else at_full_scale_where_flagged(gyro, var_g, params.gyro_range)
    accel_in = accel if var_a is None else at_full_scale_where_flagged(accel, var_a, params.accel_range)
    q_all, valid, bias_all, cov_all, counts = filter_recording(stamp_ns, gyro_in, accel_in, params, smooth)
    t_s = stamp_ns.astype(np.float64) * 1e-9
    pending = sorted(calibrations, key=lambda c: c[0])
    frames = []
    frame_of = np.full(n, -1, dtype=np.int64)
    valid_idx = np.flatnonzero(valid)
    for after, rot, ref_ns in pending:
        start = int(np.searchsorted(stamp_ns, after, "right"))   # first sample stamped after it
        if start >= n:
            break
        frame = SegmentFrame(rot, ref_ns * 1e-9)
        upto = start
        if ref_ns > stamp_ns[start]:
            # A calibration applied from before its own reference (offline, to the whole
            # recording): the heading offset comes from the estimate at the reference.
            upto = int(np.searchsorted(stamp_ns, ref_ns, "right")) + 1
        history = _history_at(t_s, q_all, valid, upto, history_s)
        if not len(history):
            # resolved at the next valid sample, from the history holding it
            j = int(np.searchsorted(valid_idx, start, "left"))
            if j < len(valid_idx):
                history = _history_at(t_s, q_all, valid, int(valid_idx[j]) + 1, history_s)
        if len(history):
            frame.resolve(history)
        frames.append((start, frame))
    for k, (start, _frame) in enumerate(frames):
        stop = frames[k + 1][0] if k + 1 < len(frames) else n
        frame_of[start:stop] = k
    frame_of[~valid] = -1
    frames = [f for _, f in frames]
    published = frame_of >= 0
    q_xyzw = np.zeros((n, 4))
    rate = np.zeros((n, 3))
    acc = np.zeros((n, 3))
    cov = np.zeros((n, 9))
    for k, fr in enumerate(frames):
        idx = np.flatnonzero(frame_of == k)
        if not idx.size:
            continue
        q_xyzw[idx] = fr.world_from_segment_array(q_all[idx])[:, [1, 2, 3, 0]]
        cov[idx] = _rotate_about_z(cov_all[idx], -fr.heading_offset)  # Rz(−h) C Rz(−h)ᵀ
        rate[idx] = fr.vectors_in_segment_array(gyro[idx] - bias_all[idx])
        acc[idx] = fr.vectors_in_segment_array(accel[idx])
    last = frames[-1] if frames else None
    return SegmentOrientations(seg, published, q_xyzw, rate, acc, cov, counts,
                               last.heading_offset if last is not None and last.resolved else math.nan,
                               last.lookup if last is not None else "no calibration arrived",
                               frame_of=frame_of)


def _rotate_about_z(c: np.ndarray, angle: float) -> np.ndarray:
    """``Rz(angle) · C · Rz(angle)ᵀ`` of (N, 3, 3) covariances, written out (a batched
    3×3 matmul costs ~10x more); returns (N, 9) row major."""
    from scipy.spatial.transform import Rotation
    r = Rotation.from_euler("z", angle).as_matrix()   # the matrix SegmentFrame uses
    rc = np.stack([r[i, 0] * c[:, 0, :] + r[i, 1] * c[:, 1, :] + r[i, 2] * c[:, 2, :] for i in range(3)], axis=1)
    out = np.empty((len(c), 9))
    for i in range(3):
        for j in range(3):
            out[:, 3 * i + j] = rc[:, i, 0] * r[j, 0] + rc[:, i, 1] * r[j, 1] + rc[:, i, 2] * r[j, 2]
    return out


def _run_segment_job(args):
    return run_segment(*args)


# --- joint angles (the joint-angle node's pairing and estimator) --------------------------------

@dataclass
class JointAngleSeries:
    """``stamps_ns`` (M,), ``names`` (J,), ``positions``/``sigma`` (M, J) rad (NaN: invalid),
    ``header_segment`` (M,) the segment whose header stamps each instant, ``log_ns`` (M,)."""
    stamps_ns: np.ndarray
    names: tuple
    positions: np.ndarray
    sigma: np.ndarray
    header_segment: list
    log_ns: np.ndarray


def pair_instants(orientations: dict, segments, tol_ns: int, log_ns: dict):
    """Group published samples into instants as the joint-angle node does (by stamp only,
    :func:`joint_angles.pairing.instant_for`), samples taken in stamp order; instants come
    out in stamp order. Returns list of (key_ns, {seg: (stamp_ns, i)})."""
    from joint_angles.pairing import PendingInstant, instant_for
    events = []
    for order, seg in enumerate(segments):
        o = orientations[seg]
        for i in np.flatnonzero(o.published):
            events.append((int(o.stamp_ns[i]), order, seg, int(i)))
    events.sort()
    instants = []
    pending = []  # open instants; stamps increase so only recent ones can match
    for st, _, seg, i in events:
        inst = instant_for(pending, st, seg, tol_ns, PendingInstant)
        if not inst.samples:
            instants.append(inst)
        inst.samples[seg] = (st, i)
        pending = [p for p in pending if st - p.key_ns <= tol_ns]
    return [(inst.key_ns, inst.samples) for inst in instants]


def _instants_by_clusters(orientations: dict, segments, tol_ns: int):
    """:func:`pair_instants` in bulk for the usual case (:func:`joint_angles.pairing.cluster_instants`
    over the published samples), or None where it does not apply. Returns (seg_index (E,),
    sample index (E,), instant of each event (E,), first event of each instant (M,)),
    events in the node's order.
    """
    from joint_angles.pairing import cluster_instants
    stamps, idx = [], []
    for seg in segments:
        o = orientations[seg]
        i = np.flatnonzero(o.published)
        stamps.append(o.stamp_ns[i])
        idx.append(i)
    return cluster_instants(stamps, idx, tol_ns)


def compute_joint_angles(orientations: dict, segments, joint_params: dict, log_ns: dict) -> JointAngleSeries:
    """The joint-angle node over the published orientations: instants paired by stamp
    (:func:`pair_instants`), ``JointAngleEstimator`` over them in stamp order (in bulk:
    ``update_batch_wxyz``, the same numbers as its per-instant ``update_wxyz``), then the
    node's ``max_uncertainty_deg`` NaN rule."""
    from joint_angles.core import HeadingCorrectionParameters, JointAngleEstimator
    from joint_angles.pairing import suppress_uncertain
    from marcha_common.rotations import xyzw_to_wxyz
    tol_ns = int(round(float(joint_params.get("sync_tolerance_s", 0.002)) * 1e9))
    est = JointAngleEstimator(segments, HeadingCorrectionParameters(
        enabled=bool(joint_params.get("heading_correction", True))),
        math.radians(float(joint_params.get("orientation_sigma_deg", 1.0))))
    max_sigma = math.radians(float(joint_params.get("max_uncertainty_deg", 15.0)))
    wxyz = {s: xyzw_to_wxyz(orientations[s].q_xyzw) for s in segments}
    bulk = _instants_by_clusters(orientations, segments, tol_ns)
    if bulk is None:  # jittered stamps that need the node's rule sample by sample
        instants = pair_instants(orientations, segments, tol_ns, log_ns)
        seg_of, idx, inst = [], [], []
        for k, (_, members) in enumerate(instants):
            for s, (_, i) in members.items():
                seg_of.append(segments.index(s))
                idx.append(i)
                inst.append(k)
        seg_of, idx, inst = np.array(seg_of, np.int64), np.array(idx, np.int64), np.array(inst, np.int64)
        m = len(instants)
    else:
        seg_of, idx, inst, first = bulk
        m = len(first)
    # per instant and segment: the sample index (-1: absent)
    member = np.full((m, len(segments)), -1, np.int64)
    member[inst, seg_of] = idx
    quats = {}
    stamps = np.zeros(m, np.int64)
    head_k = np.full(m, -1, np.int64)
    logs = np.full(m, np.iinfo(np.int64).min, np.int64)
    for k, seg in enumerate(reversed(segments)):
        col = len(segments) - 1 - k
        rows = member[:, col]
        have = rows >= 0
        q = np.full((m, 4), np.nan)
        q[have] = wxyz[seg][rows[have]]
        quats[seg] = q
        # the header stamp is the first segment's (in ``segments`` order) of the instant
        stamps[have] = orientations[seg].stamp_ns[rows[have]]
        head_k[have] = col
        logs[have] = np.maximum(logs[have], log_ns[seg][rows[have]])
    res = est.update_batch_wxyz(stamps * 1e-9, quats)
    a, e, _ = suppress_uncertain(res.angles, res.sigma, res.valid, max_sigma)
    head = [segments[k] for k in head_k.tolist()]
    return JointAngleSeries(stamps, tuple(est.names), a, e, head, logs)


# --- the whole pipeline --------------------------------------------------------------------------

@dataclass
class PipelineResult:
    segments: tuple
    calibration: SessionCalibration
    orientations: dict
    joint_angles: JointAngleSeries
    raw_samples: int
    seconds: dict
    session_span_s: float
    output: str | None = None
    notes: list = field(default_factory=list)   # warnings for the user (e.g. the live graph lost data)

    @property
    def realtime_factor(self) -> float:
        total = sum(self.seconds.values())
        return self.session_span_s / total if total > 0 else math.inf


def run_pipeline(raw_bag, out_bag=None, config: PipelineConfig | None = None, csv_path=None,
                 progress=None) -> PipelineResult:
    """Reprocess ``raw_bag`` (see module docstring); write ``out_bag`` and ``csv_path`` if given.

    ``progress(stage, fraction)`` is called now and then for a progress bar.
    Raises PipelineError for bad input (naming the file).
    """
    config = config or PipelineConfig()
    timing = {}
    t0 = time.perf_counter()
    if out_bag is not None and Path(out_bag).exists():
        raise PipelineError(f"{out_bag}: already exists; choose a new output bag")
    session = load_session(raw_bag, config.segments, progress, threads=config.jobs)
    if progress:
        progress("reading", 1.0)
    segments = tuple(config.segments or session.segments)
    if config.sensor_calibration_dir:
        apply_sensor_calibration(session, config.sensor_calibration_dir)
    timing["read"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    cal = find_calibration(session, segments, config)
    timing["calibration"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    jobs = []
    for seg in segments:
        r = session.segments[seg]
        params, history_s = ekf_parameters_for(config, seg)
        jobs.append((seg, r.stamp_ns, r.gyro, r.accel, params, history_s, cal.calibrations_of(seg), config.smooth,
                     r.gyro_cov, r.accel_cov))
    results = []
    if config.jobs > 1 and len(jobs) > 1:
        # Threads: the EKF kernel releases the GIL (numba nogil), the rest is numpy on arrays.
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(max_workers=min(config.jobs, len(jobs))) as pool:
            for k, res in enumerate(pool.map(_run_segment_job, jobs)):
                results.append(res)
                if progress:
                    progress("orientation", (k + 1) / len(jobs))
    else:
        for k, job in enumerate(jobs):
            results.append(run_segment(*job))
            if progress:
                progress("orientation", (k + 1) / len(jobs))
    orientations = {}
    for seg, res in zip(segments, results):
        res.stamp_ns = session.segments[seg].stamp_ns
        orientations[seg] = res
        if not res.published.any():
            raise PipelineError(f"{raw_bag}: segment {seg}: the EKF never produced an orientation after "
                                f"the calibration ({res.reference_lookup}; filter counts {res.counts})")
    timing["orientation"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    log_ns = {s: session.segments[s].log_ns for s in segments}
    ja = compute_joint_angles(orientations, segments, config.joint, log_ns)
    timing["joint_angles"] = time.perf_counter() - t0
    if progress:
        progress("joint angles", 1.0)
    t0 = time.perf_counter()
    if out_bag is not None:
        write_output(out_bag, session, segments, cal, orientations, ja, config, progress)
    if csv_path is not None:
        try:
            write_csv(csv_path, ja)
        except BaseException:
            if out_bag is not None:  # half the outputs asked for is not a result
                discard_bag(out_bag)
            raise
    timing["write"] = time.perf_counter() - t0
    span = max((s.stamp_ns[-1] - s.stamp_ns[0]) * 1e-9 for s in session.segments.values())
    return PipelineResult(segments, cal, orientations, ja, sum(len(s.stamp_ns) for s in session.segments.values()),
                          timing, float(span), str(out_bag) if out_bag else None,
                          live_differences(session, segments, orientations, ja))


def live_differences(session: RawSession, segments, orientations, ja) -> list:
    """Where the live graph (recorded imu/data, joint_angles) saw other samples than the bag holds:
    then it cannot be reproduced sample for sample (a queue overflowed, a deadline passed)."""
    notes = []
    for seg in segments:
        live = session.recorded_imu_stamps.get(seg)
        if live is None or not len(live):
            continue
        ours = orientations[seg].stamp_ns[orientations[seg].published]
        not_raw = np.setdiff1d(live, session.segments[seg].stamp_ns).size
        not_live = np.setdiff1d(ours[(ours >= live.min()) & (ours <= live.max())], live).size
        if not_raw or not_live:
            notes.append(f"{seg}: the live graph lost samples (the recorder missed {not_raw} raw samples the live "
                         f"EKF used; the live EKF missed {not_live} the bag holds): the reprocessed orientations "
                         f"differ from the live ones from the first loss on")
    if session.recorded_joint_angles is not None:
        live_st = session.recorded_joint_angles[0]
        inside = (ja.stamps_ns >= live_st.min()) & (ja.stamps_ns <= live_st.max())
        extra = np.setdiff1d(ja.stamps_ns[inside], live_st).size
        missing = np.setdiff1d(live_st, ja.stamps_ns).size
        if extra or missing:
            notes.append(f"joint_angles: {missing} live instants not reproduced, {extra} instants the live node "
                         f"did not publish (late or lost samples in the live graph)")
    return notes
