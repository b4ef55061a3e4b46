"""The offline pipeline's anatomical calibration: recorded, on given windows, or found
automatically as the calibration node scans its buffer."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from marcha_common import contract
from validation.pipeline_config import PipelineConfig, PipelineError, calibration_thresholds
from validation.pipeline_session import RawSession


def common_time_base(session: RawSession, segments, upto_ns=None, from_ns=None):
    """The calibration node's arrays (:func:`calibration.buffering.common_time_base`) over
    the session's samples, optionally only those with ``from_ns ≤ stamp ≤ upto_ns``.

    Returns (stamps_ns (N,), t (N,) s from stamps[0], gyro, accel) or None.
    """
    from calibration.buffering import common_time_base as node_time_base
    stamps, gyro, accel = {}, {}, {}
    for seg in segments:
        r = session.segments[seg]
        s = r.stamp_ns
        lo = 0 if from_ns is None else int(np.searchsorted(s, from_ns, "left"))
        hi = len(s) if upto_ns is None else int(np.searchsorted(s, upto_ns, "right"))
        stamps[seg], gyro[seg], accel[seg] = s[lo:hi], r.gyro[lo:hi], r.accel[lo:hi]
    return node_time_base(list(segments), stamps, gyro, accel)


@dataclass
class SessionCalibration:
    """Per segment ``q_segment_sensor`` (Rotation), reference stamp (ns), and the stamp (ns)
    after which the live graph had it (the EKF nodes start publishing after it).
    ``history``: seg → all calibrations in arrival order ``(available_after_ns, Rotation,
    reference_ns, log_ns or None)`` (a recorded session may have been recalibrated)."""
    segment_from_sensor: dict
    reference_ns: int
    available_after_ns: dict
    source: str
    phases: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    log_ns: dict = field(default_factory=dict)
    history: dict = field(default_factory=dict)
    method: dict = field(default_factory=dict)           # seg -> full | standing_walking | thesis
    uncertainty_deg: dict = field(default_factory=dict)  # seg -> heading uncertainty (deg, 1 SD)
    result: object = None                                # the AnatomicalCalibration, when computed

    def calibrations_of(self, seg: str) -> list:
        if seg in self.history:
            return [(a, rot, ref) for a, rot, ref, _ in self.history[seg]]
        return [(self.available_after_ns[seg], self.segment_from_sensor[seg], self.reference_ns)]


def _check_coverage(session, segments, stamps, phases):
    from calibration.buffering import check_coverage
    check_coverage(stamps, phases, {seg: session.segments[seg].stamp_ns for seg in segments})


def _windows_to_phases(session, segments, windows, stamps):
    from calibration.anatomical import PHASE_STATIC, PHASE_STATIC_END, required_phases
    from calibration.recording_calibration import thesis_phases
    needed = required_phases(segments)
    if not set(windows) - set(thesis_phases(segments)) - {"functional"}:
        needed = list(dict.fromkeys(needed + thesis_phases(segments)))
    functional = [p for p in needed if p not in (PHASE_STATIC, PHASE_STATIC_END)]
    phases = {}
    span = (stamps[-1] - session.start_ns) * 1e-9
    for name, (a, b) in windows.items():
        if name == "functional":
            if len(functional) != 1:
                raise PipelineError(f"{session.path}: --functional needs a phase name (NAME=START:END) "
                                    f"for these segments: one of {', '.join(functional)}")
            name = functional[0]
        if name not in needed:
            raise PipelineError(f"{session.path}: window for phase '{name}' but the protocol of "
                                f"{', '.join(segments)} is {', '.join(needed)}")
        if not (0.0 <= a < b <= span + 1e-9):
            raise PipelineError(f"{session.path}: window {name} {a:g}:{b:g} s is outside the data "
                                f"(0:{span:.3f} s from the first raw sample)")
        lo = session.start_ns + int(round(a * 1e9))
        hi = session.start_ns + int(round(b * 1e9))
        i0, i1 = int(np.searchsorted(stamps, lo, "left")), int(np.searchsorted(stamps, hi, "right"))
        if i1 - i0 < 2:
            raise PipelineError(f"{session.path}: window {name} {a:g}:{b:g} s holds fewer than 2 samples")
        phases[name] = (i0, i1)
    return phases


def find_calibration(session: RawSession, segments, config: PipelineConfig) -> SessionCalibration:
    """The session's anatomical calibration, from the recorded messages or computed.

    Computed automatically, the data are scanned as the calibration node scans its buffer
    (every ``detection_period_s`` of sample time, at most ``max_buffer_s`` back, restarting
    after a refused attempt); with windows, ``calibrate`` runs on them directly.
    """
    if config.use_recorded_calibration:
        return _recorded_calibration(session, segments)
    th = calibration_thresholds(config)
    if config.windows:
        return _windows_calibration(session, segments, config, th)
    return _automatic_calibration(session, segments, config, th)


def _recorded_calibration(session: RawSession, segments) -> SessionCalibration:
    """The calibrations the session recorded, each from when the live EKF node had it."""
    missing = [s for s in segments if s not in session.calibrations]
    if missing:
        raise PipelineError(f"{session.path}: --use-recorded-calibration but no valid "
                            f"{contract.TOPIC_CALIBRATION} recorded for {', '.join(missing)}")
    last = {s: session.calibrations[s][-1] for s in segments}
    history = {s: [(_arrival_stamp(session, s, lg), rot, st, lg) for lg, st, rot in session.calibrations[s]]
               for s in segments}
    for s in segments:
        if s in session.recorded_imu_first_ns:
            # the recorded imu/data says exactly where the live EKF node started publishing
            a, rot, st, lg = history[s][0]
            history[s][0] = (session.recorded_imu_first_ns[s] - 1, rot, st, lg)
    return SessionCalibration({s: last[s][2] for s in segments}, last[segments[0]][1],
                              {s: history[s][0][0] for s in segments}, "recorded",
                              log_ns={s: last[s][0] for s in segments}, history=history)


def _windows_calibration(session: RawSession, segments, config: PipelineConfig, th) -> SessionCalibration:
    """``calibrate`` on the windows the user gave (the phases not given found automatically)."""
    from calibration.anatomical import CalibrationError, calibrate
    data = common_time_base(session, segments)
    if data is None:
        raise PipelineError(f"{session.path}: the segments' samples do not overlap in time")
    stamps, t, gyro, accel = data
    phases = _windows_to_phases(session, segments, config.windows, stamps)
    from .offline_calibration import calibration_without_protocol, is_thesis_windows
    if is_thesis_windows(phases, segments):
        return calibration_without_protocol(session, segments, config, th, phases, data, "windows")
    try:
        from calibration.anatomical import detect_phases
        if set(phases) != set(_needed(segments)):
            try:
                auto = detect_phases(t, gyro, accel, segments, th)
            except CalibrationError as exc:
                missing = [p for p in _needed(segments) if p not in phases]
                raise PipelineError(f"{session.path}: windows given for {', '.join(phases)}; "
                                    f"finding {', '.join(missing)} automatically failed: {exc}") from None
            phases = {**auto, **phases}
        _check_coverage(session, segments, stamps, phases)
        res = calibrate(t, gyro, accel, segments, phases=phases, thresholds=th)
    except CalibrationError as exc:
        raise PipelineError(f"{session.path}: calibration refused: {exc}") from None
    ref = int(stamps[res.reference_index])
    done = int(stamps[max(i1 for _, i1 in phases.values()) - 1])
    return _session_calibration(res, ref, {s: done for s in segments}, "windows", segments, t, stamps)


def _automatic_calibration(session: RawSession, segments, config: PipelineConfig, th) -> SessionCalibration:
    """As the node: ticks of ``detection_period_s`` over the data received so far, the first
    complete protocol calibrated; a refused attempt clears the buffer and the scan goes on."""
    from calibration.anatomical import CalibrationError, calibrate, scan_protocol
    period_ns = int(config.detection_period_s * 1e9)
    buffer_ns = int(config.max_buffer_s * 1e9)
    first = session.start_ns
    last = max(int(s.stamp_ns[-1]) for s in session.segments.values() if s.segment in segments)
    ticks = np.arange(first + period_ns, last + period_ns, period_ns, dtype=np.int64)
    cleared_at = None
    reason = "protocol never completed"
    k = 0
    while k < len(ticks):
        def complete(i, cleared_at=cleared_at):
            lo = cleared_at if cleared_at is not None else max(first, int(ticks[i]) - buffer_ns)
            d = common_time_base(session, segments, upto_ns=int(ticks[i]), from_ns=lo)
            if d is None:
                return None, None
            try:
                found, nxt = scan_protocol(d[1], d[2], d[3], segments, th)
            except CalibrationError:
                return None, d
            return (found if nxt is None else None), d
        # The first complete tick: exponential then binary search (completion persists).
        lo_i, step = k, 1
        hi_i = None
        while lo_i < len(ticks):
            probe = min(len(ticks) - 1, k + step - 1)
            if complete(probe)[0] is not None:
                hi_i = probe
                break
            if probe == len(ticks) - 1:
                break
            lo_i = probe + 1
            step *= 2
        if hi_i is None:
            break
        a, b = lo_i, hi_i
        while a < b:
            mid = (a + b) // 2
            if complete(mid)[0] is not None:
                b = mid
            else:
                a = mid + 1
        found, d = complete(a)
        stamps, t, gyro, accel = d
        try:
            _check_coverage(session, segments, stamps, found)
            res = calibrate(t, gyro, accel, segments, phases=found, thresholds=th)
        except CalibrationError as exc:
            reason = f"calibration refused at {(int(ticks[a]) - first) * 1e-9:.1f} s: {exc}"
            cleared_at = int(ticks[a]) + 1  # the node clears its buffers and starts over
            k = a + 1
            continue
        ref = int(stamps[res.reference_index])
        return _session_calibration(res, ref, {s: int(ticks[a]) for s in segments}, "automatic", segments,
                                    t, stamps)
    if reason == "protocol never completed":
        data = common_time_base(session, segments)
        if data is not None:
            from .offline_calibration import calibration_without_protocol
            return calibration_without_protocol(session, segments, config, th, None, data, "automatic")
    raise PipelineError(f"{session.path}: no calibration: {reason} (give --static/--functional windows, or "
                        f"--use-recorded-calibration)")


def _needed(segments):
    from calibration.anatomical import required_phases
    return required_phases(segments)


def _session_calibration(res, ref_ns, after, source, segments, t, stamps):
    from calibration.recording_calibration import METHOD_FULL, annotate_full
    if not res.method:
        annotate_full(res)
    method = {s: res.method.get(s, METHOD_FULL) for s in segments}
    return SessionCalibration(dict(res.segment_from_sensor), ref_ns, after, source,
                              phases={k: v for k, v in res.phases.items()}, quality=res.quality,
                              method=method, uncertainty_deg=dict(res.uncertainty_deg), result=res)


def _arrival_stamp(session: RawSession, seg: str, log_ns: int) -> int:
    """Stamp of the last raw sample the recorder received before the calibration message:
    the EKF node had the calibration from the next sample on (approximately: the recorder
    and the EKF node are different subscribers)."""
    r = session.segments[seg]
    i = int(np.searchsorted(r.log_ns, log_ns, "right"))
    return int(r.stamp_ns[i - 1]) if i > 0 else int(r.stamp_ns[0]) - 1
