"""Anatomical calibration from whatever a recording holds: the full protocol, the thesis's, or standing + walking.

Plain numpy/scipy, no ROS. Inputs as :func:`calibration.anatomical.calibrate` (``t`` (N,) s;
``gyro``/``accel``: seg → (N, 3) rad/s, m/s², sensor frame). :func:`calibrate_recording`
chooses, in this order:

1. ``full``: the six-phase protocol when :func:`anatomical.scan_protocol` finds it complete;
2. ``thesis``: standing still, then hip abduction/adduction of a leg (eqs. 13-15), with
   walking after it where present (the walking axes then carry most of the weight, the
   abduction fixes the sign);
3. ``standing_walking``: at least ``min_static_s`` still, then walking (turns allowed;
   :mod:`calibration.gait_calibration`).

Every segment gets ``method[seg]`` and ``uncertainty_deg[seg]`` (heading, 1 SD, from the
data: the spread of per-stride estimates, or the disagreement of the protocol's two
estimates). A segment that cannot be resolved refuses the whole calibration with one
:class:`CalibrationError` naming it and what to record: nothing is half-calibrated.
"""
from __future__ import annotations

import numpy as np

from marcha_common.contract import side_of
from marcha_common.rotations import Rotation

from . import anatomical as an
from . import phase_detection as pd
from .anatomical import (PHASE_STATIC, AnatomicalCalibration, CalibrationError, CalibrationThresholds,
                         abduction_phase)
from .gait_calibration import (AxisEstimate, GaitThresholds, axis_at_extension, knee_flexion, find_strides,
                               foot_progression_heading, leg_heading, leg_signs, principal_horizontal_axis,
                               progression_heading, segment_axis, walking_data)
from .gait_ties import TieThresholds, foot_stride_link, sensor_worlds, tie_leg
from .pelvis_obliquity import combine_with_progression, obliquity_axis

METHOD_FULL = "full"
METHOD_STANDING_WALKING = "standing_walking"
METHOD_THESIS = "thesis"
METHODS = (METHOD_FULL, METHOD_THESIS, METHOD_STANDING_WALKING)
PHASE_WALKING = "walking"


def thesis_phases(segments) -> list:
    """List the phases an operator may mark for the thesis protocol (and standing + walking).

    Parameters
    ----------
    segments : iterable of str
        Worn segments; an abduction phase is listed for each side with a leg segment.

    Returns
    -------
    list of str
        ``static``, ``abduction_<side>`` per side, ``walking``.
    """
    sides = [side for side in ("r", "l") if any(side_of(s) == side for s in segments)]
    return [PHASE_STATIC] + [abduction_phase(side) for side in sides] + [PHASE_WALKING]


def annotate_full(result: AnatomicalCalibration) -> AnatomicalCalibration:
    """Add the method and heading uncertainty to a full-protocol result (:func:`anatomical.calibrate`).

    Legs with a squat: the weighted least-squares posterior of the knee axis and the
    abduction (``knee_axis_sd_deg``, ``abduction_axis_sd_deg``), inflated when the two
    disagree more than their spreads say; pelvis: half the hip line's gyro/accelerometer
    disagreement and its out-of-plane rms over a 1° floor; otherwise the abduction's prior.

    Parameters
    ----------
    result : AnatomicalCalibration
        Result of :func:`anatomical.calibrate`.

    Returns
    -------
    AnatomicalCalibration
        ``result``, with ``method`` and ``uncertainty_deg`` (degrees, 1 SD) filled per segment.
    """
    th = CalibrationThresholds()
    post = (th.knee_axis_sd_deg ** -2 + th.abduction_axis_sd_deg ** -2) ** -0.5
    expected = float(np.hypot(th.knee_axis_sd_deg, th.abduction_axis_sd_deg))
    for seg, q in result.quality.items():
        result.method[seg] = METHOD_FULL
        thigh = result.quality.get(f"thigh_{side_of(seg)}", {}) if side_of(seg) else {}
        if seg == "pelvis":
            unc = np.sqrt(1.0 + (0.5 * q.get("bow_hip_line_gyro_accel_disagreement_deg", 0.0)) ** 2
                          + max(q.get("bow_hip_line_tilt_rms_gyro_deg", 0.0),
                                q.get("bow_hip_line_tilt_rms_accel_deg", 0.0)) ** 2)
        elif "knee_abduction_disagreement_deg" in thigh:
            unc = post * max(1.0, thigh["knee_abduction_disagreement_deg"] / expected)
        else:
            unc = th.abduction_axis_sd_deg
        result.uncertainty_deg[seg] = float(unc)
    return result


def calibrate_recording(t, gyro, accel, segments, thresholds: CalibrationThresholds = CalibrationThresholds(),
                        gait: GaitThresholds = GaitThresholds(), methods=METHODS,
                        require_walking: bool = False) -> AnatomicalCalibration:
    """Calibrate every segment of ``segments`` from what the data hold (see the module docstring).

    Parameters
    ----------
    t, gyro, accel, segments
        The recording, as in :func:`calibration.anatomical.calibrate`.
    thresholds : CalibrationThresholds, optional
    gait : GaitThresholds, optional
    methods : sequence of str, optional
        Methods allowed, tried in :data:`METHODS` order.
    require_walking : bool, optional
        Use the thesis method only with walking after the abduction (live: the full protocol
        may still be under way).

    Returns
    -------
    AnatomicalCalibration
        Sensor-to-segment rotations with ``method`` and ``uncertainty_deg`` per segment.

    Raises
    ------
    CalibrationError
        Its reason names the segment and what to record; ``redo`` lists the phases.
    """
    th = thresholds
    t, gyro, accel, segments = an._as_inputs(t, gyro, accel, segments)
    full_error = None
    if METHOD_FULL in methods:
        phases, nxt = an.scan_protocol(t, gyro, accel, segments, th)
        if nxt is None:
            try:
                return annotate_full(an.calibrate(t, gyro, accel, segments, phases=phases, thresholds=th))
            except CalibrationError as exc:
                full_error = exc
    others = [m for m in methods if m != METHOD_FULL]
    if not others:
        raise full_error or CalibrationError("protocol incomplete", redo=an.required_phases(segments))
    try:
        return calibrate_without_protocol(t, gyro, accel, segments, th, gait, others, require_walking)
    except CalibrationError as exc:
        if full_error is None:
            raise
        raise full_error from exc


def _still_mask(t, gyro, accel, segments, th):
    still = np.ones(t.size, dtype=bool)
    for seg in segments:
        still &= an.stillness(t, gyro[seg], accel[seg], th)
    return still


def _first_static(t, still, th):
    dt = float(np.median(np.diff(t)))
    for s, e, v in pd._runs(still):
        if v and (e - s) * dt >= th.min_static_s:
            return s, e
    return None


def standing_start(t, gyro, accel, segments, th: CalibrationThresholds = CalibrationThresholds()):
    """Find the first ``min_static_s`` of still standing (all sensors).

    Parameters
    ----------
    t, gyro, accel, segments, th
        The recording and its thresholds, as in :func:`calibration.phase_detection.scan_protocol`.

    Returns
    -------
    int or None
        Index of the first sample of the standing, or None.
    """
    static = _first_static(t, _still_mask(t, gyro, accel, segments, th), th)
    return None if static is None else static[0]


def phase_indices(result: AnatomicalCalibration, t) -> dict:
    """Convert a result's phases (times on ``t``) to index windows into ``t``.

    Parameters
    ----------
    result : AnatomicalCalibration
        Result whose ``phases`` map name → (start, end) in s.
    t : ndarray, shape (N,)
        Sample times, s.

    Returns
    -------
    dict of str to (int, int)
        Phase name → index window ``(i0, i1)``.
    """
    return {k: (int(np.searchsorted(t, a, "left")), int(np.searchsorted(t, b, "right")))
            for k, (a, b) in result.phases.items()}


def _movement_blocks(t, still, after, th):
    """[(i0, i1)] moving blocks after ``after``, pauses shorter than ``merge_gap_s`` merged."""
    dt = float(np.median(np.diff(t)))
    blocks = []
    for s, e, v in pd._runs(still[after:]):
        s, e = s + after, e + after
        if v and (e - s) * dt >= th.merge_gap_s:
            continue
        if blocks and s - blocks[-1][1] <= int(th.merge_gap_s / dt) + 1:
            blocks[-1] = (blocks[-1][0], e)
        else:
            blocks.append((s, e))
    return [b for b in blocks if (b[1] - b[0]) * dt >= th.min_movement_s]


def calibrate_without_protocol(t, gyro, accel, segments, th: CalibrationThresholds, gait: GaitThresholds,
                               methods=(METHOD_THESIS, METHOD_STANDING_WALKING),
                               require_walking: bool = False, windows=None) -> AnatomicalCalibration:
    """Calibrate from standing + walking, or the thesis's standing + abduction (+ walking).

    See the module docstring for the choice of method.

    Parameters
    ----------
    t, gyro, accel, segments
        The recording, as in :func:`calibration.anatomical.calibrate`.
    th : CalibrationThresholds
    gait : GaitThresholds
    methods : sequence of str, optional
        Methods allowed.
    require_walking : bool, optional
        Use the thesis method only with walking after the abduction.
    windows : dict of str to (int, int), optional
        Phase name (``static``, ``abduction_r``/``abduction_l``, ``walking``) → index window
        given by the operator, used instead of detecting them.

    Returns
    -------
    AnatomicalCalibration

    Raises
    ------
    CalibrationError
        Naming the segment that cannot be resolved and what to record.
    """
    dt = float(np.median(np.diff(t)))
    windows = dict(windows or {})
    still = _still_mask(t, gyro, accel, segments, th)
    if PHASE_STATIC in windows:
        i0, i1 = windows[PHASE_STATIC]
        static = an._longest_still_run(still, i0, i1)
        if (static[1] - static[0]) * dt < th.min_static_s:
            raise CalibrationError(f"'static' still for only {(static[1] - static[0]) * dt:.1f} s (need "
                                   f"{th.min_static_s:g} s): stand still {th.min_static_s:g} s first",
                                   redo=[PHASE_STATIC])
    else:
        static = _first_static(t, still, th)
    if static is None:
        raise CalibrationError(f"no still standing found (all sensors still for {th.min_static_s:g} s): "
                               f"stand still {th.min_static_s:g} s first, then walk", redo=[PHASE_STATIC])
    s0, s1 = static
    result = AnatomicalCalibration(segment_from_sensor={}, reference_time=0.0)
    g_frames, headings = {}, {}
    for seg in segments:
        g_frames[seg], result.gyro_bias[seg], result.quality[seg] = an._gravity_part(
            seg, gyro[seg], accel[seg], static, th)
    gyro_g = {}
    for s in segments:
        # NaN and saturated samples (heel strikes) are left out of every sum, not refused.
        bad = an._bad_samples(gyro[s], accel[s], th)
        gyro_g[s] = g_frames[s].apply(np.where(bad[:, None], 0.0, gyro[s]) - result.gyro_bias[s])
        gyro_g[s][bad] = np.nan
    abductions, protocol_blocks = _protocol_movements(t, gyro, still, s1, segments, result.gyro_bias, th, methods)
    given = {k: v for k, v in windows.items() if k.startswith("abduction")}
    if given:
        abductions, protocol_blocks = given, list(given.values())
    walk_still = still
    if PHASE_WALKING in windows:
        w0, w1 = windows[PHASE_WALKING]
        walk_still = still.copy()
        walk_still[:w0] = True
        walk_still[w1:] = True
    walking = walking_data(t, gyro_g, walk_still, s1, protocol_blocks, gait)
    if walking is None and (not abductions or require_walking):
        raise CalibrationError("no walking found after standing still: walk a few strides (at least "
                               f"{gait.min_strides} per leg, straight at first)", redo=[PHASE_WALKING])
    if walking is not None:
        _check_worn(segments, gyro_g, walking, dt)
    ref = (s0 + s1 - 1) // 2
    stop, worlds = _walking_worlds(t, gyro, accel, segments, walking)
    links = _foot_links(t, gyro, accel, segments, g_frames, result, walking, ref, stop, worlds)
    strides, flexion = {}, {}
    for side in ("r", "l"):
        segs = [s for s in segments if side_of(s) == side]
        if not segs:
            continue
        h, unc, method, strides[side], flexion[side] = _leg(side, segs, t, gyro, accel, gyro_g, g_frames, result,
                                                            walking, abductions, th, gait, links)
        headings.update(h)
        result.uncertainty_deg.update(unc)
        result.method.update(method)
    _tie_legs(t, gyro, accel, segments, g_frames, result, walking, ref, flexion, headings, th, stop, worlds, links)
    if "pelvis" in segments:
        headings["pelvis"] = _pelvis(t, gyro, accel, g_frames, result, walking, strides, gait)
    for seg in segments:
        result.segment_from_sensor[seg] = an._message_stable(Rotation.from_euler("z", -headings[seg]) * g_frames[seg])
        result.quality[seg]["method"] = result.method[seg]
        result.quality[seg]["heading_in_gravity_frame_deg"] = float(np.degrees(headings[seg]))
        result.quality[seg]["heading_uncertainty_deg"] = result.uncertainty_deg[seg]
    result.reference_index, result.reference_time = int(ref), float(t[ref])
    result.phases = {PHASE_STATIC: (float(t[s0]), float(t[s1 - 1]))}
    for name, (a, b) in abductions.items():
        result.phases[name] = (float(t[a]), float(t[b - 1]))
    if walking is not None:
        result.phases[PHASE_WALKING] = (float(t[walking.blocks[0][0]]), float(t[walking.blocks[-1][1] - 1]))
    return result


def _walking_worlds(t, gyro, accel, segments, walking):
    """Each leg sensor's and the pelvis's filter world, as far as the ties and links look: (stop, worlds)."""
    if walking is None:
        return 0, {}
    usable = walking.mask & ~walking.turn
    # The filters run only as far as the ties look (a long recording is not tracked to its end).
    dt = float(np.median(np.diff(t)))
    stop = min(t.size, int(np.argmax(usable)) + int(round((TieThresholds().max_walking_s + 1.0) / dt)))
    tracked = [s for s in segments if side_of(s) in ("r", "l") or s == "pelvis"]
    return stop, sensor_worlds(t[:stop], {s: gyro[s][:stop] for s in tracked},
                               {s: accel[s][:stop] for s in tracked}, tracked)


def _foot_links(t, gyro, accel, segments, g_frames, result, walking, ref, stop, worlds):
    """Each foot's standing heading from its strides against the pelvis (:func:`gait_ties.foot_stride_link`)."""
    if walking is None or "pelvis" not in worlds:
        return {}
    usable, turn = (walking.mask & ~walking.turn)[:stop], walking.turn[:stop]
    links = {}
    for side in ("r", "l"):
        segs = [s for s in segments if side_of(s) == side]
        gyro_c, accel_c = {s: gyro[s][:stop] for s in segs}, {s: accel[s][:stop] for s in segs}
        links.update(foot_stride_link(side, segs, t[:stop], gyro_c, accel_c, result.gyro_bias, g_frames, worlds, ref,
                                      usable, turn, result.quality))
    return links


def _tie_legs(t, gyro, accel, segments, g_frames, result, walking, ref, flexion, headings, th, stop, worlds, links):
    """Join each standing + walking leg across its knee and ankle, and to the pelvis by its foot's strides."""
    if walking is None:
        return
    legs = {side: [s for s in segments if side_of(s) == side and result.method.get(s) == METHOD_STANDING_WALKING]
            for side in ("r", "l")}
    legs = {side: segs for side, segs in legs.items() if len(segs) > 1 or f"foot_{side}" in links}
    if not legs:
        return
    usable = walking.mask & ~walking.turn
    members = [s for segs in legs.values() for s in segs]
    t_c, gyro_c, accel_c = t[:stop], {s: gyro[s][:stop] for s in members}, {s: accel[s][:stop] for s in members}
    bad = {s: an._bad_samples(gyro_c[s], accel_c[s], th) for s in members}
    for side, segs in legs.items():
        heads = {s: headings[s] for s in segs}
        unc = {s: result.uncertainty_deg[s] for s in segs}
        knee = flexion.get(side)
        heads, unc = tie_leg(side, segs, t_c, gyro_c, accel_c, result.gyro_bias, g_frames, worlds, ref,
                             usable[:stop], bad, None if knee is None else knee[:stop], heads, unc, result.quality,
                             links=links)
        headings.update(heads)
        result.uncertainty_deg.update(unc)


def _check_worn(segments, gyro_g, walking, dt, min_valid=0.5, min_rate_rad_s=0.3):
    """Refuse a segment whose sensor sent little valid data, or did not move, while walking."""
    for s in segments:
        w = gyro_g[s][walking.mask]
        valid = np.all(np.isfinite(w), axis=1)
        share = float(np.mean(valid)) if w.size else 0.0
        if share < min_valid:
            raise CalibrationError(f"segment {s}: {100 * (1 - share):.0f}% of its samples while walking are missing "
                                   f"or saturated: sensor not sending? check it, then stand still "
                                   f"3 s and walk again", redo=[PHASE_STATIC, PHASE_WALKING])
        rate = np.linalg.norm(w[valid], axis=1)
        if s != "pelvis" and float(np.percentile(rate, 90)) < min_rate_rad_s:
            raise CalibrationError(f"segment {s}: did not move while the others walked "
                                   f"({float(np.percentile(rate, 90)):.2f} rad/s): sensor not worn on the leg? "
                                   f"strap it on, then stand still 3 s and walk again",
                                   redo=[PHASE_STATIC, PHASE_WALKING])


def _pelvis(t, gyro, accel, g_frames, result, walking, strides, gait):
    """The pelvis's heading from the direction of progression; method and uncertainty into ``result``."""
    if walking is None:
        raise CalibrationError("segment pelvis: its forward direction needs walking: after the abduction, "
                               "walk a few strides straight", redo=[PHASE_WALKING])
    leg_strides = max(strides.values(), key=len) if strides else []
    heading, unc, m = progression_heading(t, gyro["pelvis"], accel["pelvis"], result.gyro_bias["pelvis"],
                                          g_frames["pelvis"], walking, leg_strides, gait)
    q = result.quality["pelvis"]
    q.update({f"walking_{k}": v for k, v in m.items()})
    q["heading_from"] = "direction of progression"
    axis = obliquity_axis(t, gyro["pelvis"], result.gyro_bias["pelvis"], g_frames["pelvis"], walking, leg_strides,
                          gait)
    if axis is not None:
        q.update({"walking_progression_heading_deg": float(np.degrees(heading)),
                  "walking_progression_uncertainty_deg": unc, "walking_obliquity_share": axis.share,
                  "walking_obliquity_spread_deg": axis.spread_deg, "walking_obliquity_strides_used": axis.strides_used,
                  "walking_obliquity_uncertainty_deg": axis.uncertainty_deg})
        heading, unc, h_axis, used = combine_with_progression(heading, unc, axis)
        q["walking_obliquity_heading_deg"] = float(np.degrees(h_axis))
        if used:
            q["heading_from"] = "direction of progression + pelvic list"
        else:
            q["walking_obliquity"] = "not used: disagrees with the direction of progression"
    result.uncertainty_deg["pelvis"] = unc
    result.method["pelvis"] = METHOD_STANDING_WALKING
    return heading


def _protocol_movements(t, gyro, still, after, segments, bias, th, methods):
    """Protocol movements after the standing: ({abduction phase: (i0, i1)}, [(i0, i1) of any])."""
    dt = float(np.median(np.diff(t)))
    abductions, protocol_blocks = {}, []
    for a, b in _movement_blocks(t, still, after, th):
        if (b - a) * dt > th.max_movement_s or _is_gait(t, gyro, bias, segments, a, b):
            continue
        kind = pd._classify_movement({s: pd._activity(t, gyro[s], bias[s], a, b) for s in segments}, th)
        if kind is not None:
            protocol_blocks.append((a, b))
            if kind.startswith("abduction") and METHOD_THESIS in methods:
                abductions.setdefault(kind, (a, b))
    return abductions, protocol_blocks


def _is_gait(t, gyro, bias, segments, a, b, min_strides: int = 4) -> bool:
    """Whether the block ``[a, b)`` is walking: a leg segment swings at least ``min_strides`` times
    at a stride's period about one axis (a protocol movement's few repetitions do not). With few
    sensors worn, one leg's walk can otherwise pass for an abduction of it."""
    usable = np.zeros(t.size, dtype=bool)
    usable[a:b] = True
    for seg in (s for name in ("shank", "thigh", "foot") for s in segments if s.startswith(name)):
        w = gyro[seg][a:b] - bias[seg]
        w = w[np.all(np.isfinite(w), axis=1)]
        if w.shape[0] < 10:
            continue
        axis = np.linalg.eigh(w.T @ w)[1][:, -1]        # the dominant rotation axis, sensor frame
        rate = np.where(usable, np.nan_to_num(gyro[seg] - bias[seg]) @ axis, 0.0)
        if len(find_strides(t, rate, usable)) >= min_strides:
            return True
    return False


def _leg(side, segs, t, gyro, accel, gyro_g, g_frames, result, walking, abductions, th, gait, links):
    """Headings, uncertainties and methods of one leg's segments, and its strides."""
    abd = abductions.get(abduction_phase(side))
    walk_h, walk_unc, strides, flexion = {}, {}, [], None
    if walking is not None:
        try:
            walk_h, walk_unc, strides, flexion = _leg_from_walking(side, segs, t, gyro, accel, result.gyro_bias,
                                                                   g_frames, gyro_g, walking, result.quality, gait)
        except CalibrationError:
            if abd is None:
                raise
    if abd is None:
        return walk_h, walk_unc, {s: METHOD_STANDING_WALKING for s in segs}, strides, flexion
    abd_h = _leg_from_abduction(side, segs, t, gyro, accel, g_frames, result, abd, th)
    heads, unc, methods = _thesis_leg(side, segs, walk_h, walk_unc, abd_h, result, th, links)
    return heads, unc, methods, strides, flexion


def _thesis_leg(side, segs, walk_h, walk_unc, abd_h, result, th, links):
    """The thesis's leg: its shape from the abduction, its forward direction from walking and the abduction.

    In the abduction the straight leg turns as one piece, so the headings of shank and foot
    relative to the thigh (eqs. 14-15) are exact to a fraction of a degree; the abduction's own
    axis is tilted by the hip flexion mixed into it (σ ``abduction_axis_sd_deg``), and tells
    forward without doubt. The leg's common heading is the weighted mean of the thigh's and
    shank's walking axes (less their relative headings; together one estimate, with the leg's
    common error in gait), the abduction axis and the foot's stride link
    (:func:`calibration.gait_ties.foot_stride_link`); the foot's walking estimate carries the
    foot's own turn-out in gait, so it counts only alone."""
    thigh = f"thigh_{side}"
    ref = thigh if thigh in abd_h else segs[0]
    delta = {s: an._wrap(abd_h[s] - abd_h[ref]) for s in segs}
    walkers = [s for s in segs if s in walk_h and not s.startswith("foot")] or [s for s in segs if s in walk_h]
    heads, weights = [abd_h[ref]], [th.abduction_axis_sd_deg ** -2]
    walk_heads, walk_weights = [], []
    for s in walkers:
        h_w = walk_h[s]
        if abs(an._wrap(h_w - abd_h[s])) > np.pi / 2:   # the abduction's sign prevails
            h_w = an._wrap(h_w + np.pi)
            result.quality[s]["walking_sign_from"] = "abduction"
        result.quality[s]["walking_abduction_disagreement_deg"] = float(np.degrees(abs(an._wrap(h_w - abd_h[s]))))
        walk_heads.append(an._wrap(h_w - delta[s]))
        walk_weights.append(walk_unc[s] ** -2)
    if walk_heads:
        # The walking axes share the leg's mean axial rotation in gait: one estimate, its σ
        # widened by that common error (as in the joined legs' fit).
        heads.append(an._weighted_heading(walk_heads, walk_weights))
        weights.append(1.0 / (1.0 / float(np.sum(walk_weights)) + TieThresholds().own_common_sd_deg ** 2))
    linked = [s for s in segs if s in links]
    for s in linked:
        heads.append(an._wrap(links[s][0] - delta[s]))
        weights.append(links[s][1] ** -2)
    for s in segs if linked else ():
        result.quality[s]["heading_from"] = "abduction + walking axes + the foot's strides against the pelvis"
    common = an._weighted_heading(heads, weights)
    unc = float(np.sum(weights) ** -0.5)
    return ({s: an._wrap(common + delta[s]) for s in segs}, {s: unc for s in segs},
            {s: METHOD_THESIS for s in segs})


def _leg_from_abduction(side, segs, t, gyro, accel, g_frames, result, window, th):
    """The thesis's headings (eqs. 14-15): the thigh's abduction axis carried down the leg."""
    name = abduction_phase(side)
    a0, a1 = window
    heads = {}
    for s in segs:
        heads[s], q = an._functional_heading(s, name, g_frames[s], result.gyro_bias[s], gyro[s], accel[s],
                                             window, th)
        result.quality[s].update(q)
    thigh = f"thigh_{side}"
    if thigh in segs and len(segs) > 1:
        delta = an.leg_relative_headings(t[a0:a1], {s: gyro[s][a0:a1] - result.gyro_bias[s] for s in segs},
                                         g_frames, thigh, name, result.quality, th)
        heads.update({s: an._wrap(heads[thigh] + d) for s, d in delta.items()})
    return heads


def _leg_from_walking(side, segs, t, gyro, accel, bias, g_frames, gyro_g, walking, quality, gait):
    """Headings of one leg's segments from its strides, with their uncertainties (deg)."""
    usable = walking.mask & ~walking.turn
    ref = next(s for name in ("shank", "foot", "thigh") for s in segs if s.startswith(name))
    psi0, _ = principal_horizontal_axis(gyro_g[ref][usable])
    rate = gyro_g[ref][:, :2] @ np.array([np.cos(psi0), np.sin(psi0)])
    # Strides in a turn count too (a leg still swings about its medio-lateral axis; the turn's
    # yaw is about the long axis, projected out): the per-stride gate drops the odd one.
    strides = find_strides(t, rate, walking.mask, gait)
    axes = {s: segment_axis(s, gyro_g[s], strides, gait) for s in segs}
    signs, evidence = leg_signs(t, {s: gyro_g[s] for s in segs}, axes, walking, gait)
    heads, unc = {}, {}
    extension, flexion = _axes_at_extension(side, segs, t, gyro_g, axes, signs, strides, quality, gait)
    for s in segs:
        heads[s] = leg_heading(axes[s], signs[s])
        unc[s] = axes[s].uncertainty_deg
        if s in extension:
            quality[s]["walking_axis_heading_deg"] = float(np.degrees(heads[s]))
            heads[s] = leg_heading(AxisEstimate(extension[s].psi, 0, 0, 0.0, 0.0, 0.0), signs[s])
            unc[s] = extension[s].uncertainty_deg
        elif s.startswith("foot"):
            # Without the knee angle (no thigh or shank), the foot's own axis carries the
            # knee's and ankle's axial rotations; its strides' direction does not: used when
            # enough stances are found.
            quality[s]["walking_axis_heading_deg"] = float(np.degrees(heads[s]))
            try:
                h, u, m = foot_progression_heading(t, gyro[s], accel[s], bias[s], g_frames[s], usable, gait, s)
            except CalibrationError as exc:
                quality[s]["walking_zupt_refused"] = exc.reason
                quality[s]["heading_from"] = "walking axis"
                continue
            quality[s].update({f"walking_zupt_{k}": v for k, v in m.items()})
            quality[s]["heading_from"] = "direction of its strides"
            heads[s], unc[s] = h, u
        quality[s].update({"walking_strides_used": axes[s].strides_used,
                           "walking_strides_found": axes[s].strides_found,
                           "walking_per_stride_spread_deg": axes[s].spread_deg,
                           "walking_sagittal_share": axes[s].plane_share})
        quality[s].setdefault("heading_from", "walking axis")
        quality[s].update({f"walking_{k}": v for k, v in evidence.items()})
    return heads, unc, strides, flexion


def _axes_at_extension(side, segs, t, gyro_g, axes, signs, strides, quality, gait):
    """Each of a leg's segments' axes at zero knee flexion (needs thigh and shank): seg → ExtensionAxis.

    The knee flexion comes from the two segments' signed sagittal rates. The thigh's axis
    is fitted over the stance range of flexion only (``thigh_max_flexion_deg``: in swing
    the hip's axial rotation changes with the flexion and would read as a turn of the
    axis); shank and foot over the whole stride. A segment whose fit fails keeps its
    pooled axis."""
    thigh, shank = f"thigh_{side}", f"shank_{side}"
    if thigh not in segs or shank not in segs:
        return {}, None
    y_rate = {s: signs[s] * gyro_g[s][:, :2] @ np.array([np.cos(axes[s].psi), np.sin(axes[s].psi)])
              for s in (thigh, shank)}
    theta = knee_flexion(t, y_rate[thigh], y_rate[shank], strides)
    out = {}
    for s in segs:
        th_s = np.where(theta <= np.radians(gait.thigh_max_flexion_deg), theta, np.nan) if s == thigh else theta
        ext = axis_at_extension(gyro_g[s], axes[s], th_s, strides, gait)
        if ext is None:
            quality[s]["walking_extension_refused"] = "too few strides with enough knee flexion"
            continue
        out[s] = ext
        quality[s].update({"heading_from": "walking axis at knee extension",
                           "walking_extension_turn_per_flexion": ext.slope,
                           "walking_extension_correction_deg": ext.correction_deg,
                           "walking_extension_spread_deg": ext.spread_deg,
                           "walking_extension_strides_used": ext.strides_used})
    return out, theta
