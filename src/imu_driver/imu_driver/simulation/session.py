"""A recorded session of the simulated subject: calibration protocol, then walking.

:func:`simulate_session` builds:

1. joint angles (contract definition, rad) and pelvis angles as smooth functions of
   time: the calibration protocol of ``docs/architecture.md`` performed imperfectly, then
   walking from the normative curves of :mod:`.gait_curves` (legs half a cycle apart,
   stride-to-stride variability, gait initiation/termination, turns at the walkway ends,
   standing between bouts), plus postural sway everywhere;
2. segment orientations in ``world`` FROM those angles with
   :func:`marcha_common.contract.angles_to_joint_rotation`, chained pelvis → thigh → shank
   → foot, so ground truth and the contract's definition agree by construction;
3. segment positions from the chain, with the pelvis placed so that the lowest foot
   point (heel or metatarsal heads) touches the ground (smooth minimum) and moving
   horizontally so that the loaded contact points do not slide (integrated on a 200 Hz
   grid; each load transfer spread over the loading response / double support), after a
   small stance-leg correction that gives the body a realistically smooth progression;
4. each sensor at its lever arm with its mounting rotation and a damped soft-tissue
   oscillation after every initial contact; true angular velocity (sensor frame, from
   orientations ±1 ms around each sample) and specific force (second difference of the
   sensor position over ±1 ms, minus gravity, sensor frame) at each ``rate_hz`` sample.

No rclpy or ``*_msgs`` import. Units: s, m, rad, rad/s, m/s².
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from marcha_common.contract import (RIGHT_LEG_SEGMENTS, SEGMENTS, check_segment,
                                    joint_angles_from_orientations, side_of)

from .chain import _leg_compression, _orientations, _pelvis_trajectory
from .fastchain import quat_apply, quat_conj, quat_mul, quat_to_rotvec
from .motion import PROTOCOLS, STATIC_S, Phase, _load_share_r, _Motion, stride_length_m
from .realism import GaitRealism, RealismDraws, impact_shape
from .subject import Subject

GRAVITY_MPS2 = 9.81
# Central differences for angular velocity and acceleration use samples ±1 ms apart.
DERIVATIVE_STEP_S = 0.001
# Grid of the pelvis trajectory integration (s⁻¹); the trajectory is smooth on 35 ms.
TRAJECTORY_RATE_HZ = 200.0
TOE_OFF_PHASE = 0.62


@dataclass
class Session:
    """Ground truth and true inertial signals of one simulated session.

    ``t`` (N,) s uniform at ``rate_hz``; ``orientation[seg]`` Rotation (N) anatomical
    segment frame in world; ``sensor_orientation[seg]`` Rotation (N) sensor frame in
    world (includes the soft-tissue wobble); ``mounting[seg]`` q_segment_sensor;
    ``gyro``/``accel`` (N, 3) true angular velocity (rad/s) and specific force (m/s²) in
    the sensor frame; ``joint_angles[name]`` (N,) rad for the contract joint names whose
    segments are simulated; ``joint_angles_3d[(joint, side)]`` (N, 3) every joint's
    flexion/adduction/rotation (knee and ankle included); ``position[seg]`` (N, 3)
    segment origin in world (m); ``sensor_position[seg]`` (N, 3);
    ``events['initial_contact_r'|'initial_contact_l'|'toe_off_r'|'toe_off_l']`` times (s)
    while walking (gait intensity above one half).

    ``phases``: the calibration phases in order ('static', 'abduction_r', 'still',
    ['abduction_l', 'still'], 'trunk_bow', 'still', 'squat', 'static_end'), then 'walk' (everything after
    static_end), then its sub-phases 'straight', 'turn', 'stand' in start order.
    """
    t: np.ndarray
    rate_hz: float
    segments: tuple
    phases: list
    orientation: dict
    sensor_orientation: dict
    mounting: dict
    gyro: dict
    accel: dict
    joint_angles: dict
    joint_angles_3d: dict
    position: dict
    sensor_position: dict
    events: dict
    subject: Subject
    seed: int
    gravity_mps2: float = GRAVITY_MPS2
    info: dict = field(default_factory=dict)

    def phase(self, name: str) -> Phase:
        """The first phase called ``name`` (KeyError if none)."""
        for p in self.phases:
            if p.name == name:
                return p
        raise KeyError(f"no phase {name!r} in this session")

    def indices(self, phase: Phase) -> np.ndarray:
        """Sample indices with ``phase.start_s <= t < phase.end_s``."""
        return np.flatnonzero((self.t >= phase.start_s) & (self.t < phase.end_s))


def simulate_session(subject: Subject, rate_hz: float = 100.0, segments=RIGHT_LEG_SEGMENTS,
                     walk_s: float = 30.0, seed: int = 0, gravity_mps2: float = GRAVITY_MPS2,
                     realism: GaitRealism | None = None, protocol: str = "full") -> Session:
    """Simulate the calibration protocol followed by ``walk_s`` seconds of walking.

    ``protocol`` (:data:`PROTOCOLS`): ``full`` the six-phase protocol; ``standing_walking``
    only standing still (``static``) before walking; ``thesis`` standing and the hip
    abductions. The random draws do not depend on it: a seed walks the same way after any.

    ``segments``: contract segment names carrying a sensor (the whole body is always
    simulated; ``abduction_l`` is performed when a left segment is worn). ``seed`` seeds
    this session's variability (stride-to-stride, sway, wobble); the body and the
    mountings come from ``subject``. Returns a :class:`Session` sampled at ``rate_hz``.

    The pelvis trajectory is integrated on a 200 Hz grid (it is smooth on a 35 ms scale);
    every output sample's orientations, angular velocity and specific force come from
    the exact chain evaluated at the sample time and ±:data:`DERIVATIVE_STEP_S`.

    ``realism``: a :class:`~.realism.GaitRealism` (soft tissue, impacts, fast swings, knee
    coupling, curved walking); None or all off gives exactly the session without it.
    """
    segments = tuple(check_segment(s) for s in segments)
    _check_arguments(rate_hz, walk_s, realism)
    rng = np.random.default_rng([int(seed), int(subject.seed), 0x5E55])
    left_worn = any(side_of(s) == "l" for s in segments)
    draws = RealismDraws(realism, subject.seed, seed) if realism is not None and realism.enabled else None
    motion = _Motion(subject, walk_s, left_worn, rng, draws, protocol)
    total_s = motion.total_s
    n_out = int(round(total_s * rate_hz)) + 1
    out_t = np.arange(n_out) / rate_hz

    tc, env_c, phase_c, pelvis_pos, compression = _pelvis_path(subject, motion)
    events, strength = _gait_events(tc, env_c, phase_c, total_s)

    # Exact chain at each sample and ±h for the derivatives.
    h = min(DERIVATIVE_STEP_S, 0.25 / rate_hz)
    ts = np.concatenate([out_t - h, out_t, out_t + h])
    pelvis_s, joints_s, _, _ = motion.at(ts)
    rot, rel = _orientations(subject, pelvis_s, joints_s)
    chain = {"ts": ts, "h": h, "n": n_out, "rot": rot, "rel": rel, "joints": joints_s,
             "p_pelvis": pelvis_pos(ts), "compression": compression(ts),
             "g_world": np.array([0.0, 0.0, gravity_mps2])}
    outputs = {k: {} for k in ("orientation", "sensor_orientation", "gyro", "accel", "position",
                               "sensor_position", "mounting")}
    for seg in segments:
        signals = _sensor_signals(subject, seg, chain, strength, events, rng, draws, realism)
        for k, v in signals.items():
            outputs[k][seg] = v
    joint_angles, joint_angles_3d = _joint_angle_outputs(segments, outputs["orientation"], joints_s, n_out)

    info = {"trajectory_rate_hz": TRAJECTORY_RATE_HZ, "derivative_step_s": h,
            "stride_time_s": subject.gait.stride_time_s, "expected_speed_mps": motion.speed_estimate}
    if draws is not None:
        info["realism"] = draws.summary(segments)
    walk = (tc >= motion.walk_start) & (tc <= total_s)
    if walk_s > 0 and np.count_nonzero(walk) > 1:
        p = pelvis_pos(tc[walk])
        info["mean_walk_speed_mps"] = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)) / walk_s)
    return Session(t=out_t, rate_hz=float(rate_hz), segments=segments, phases=motion.phases,
                   joint_angles=joint_angles, joint_angles_3d=joint_angles_3d, events=events,
                   subject=subject, seed=int(seed), gravity_mps2=float(gravity_mps2), info=info, **outputs)


def _check_arguments(rate_hz, walk_s, realism):
    """Refuse a non-positive rate, a negative walk or a realism that is not a :class:`GaitRealism`."""
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if not walk_s >= 0 or not math.isfinite(walk_s):
        raise ValueError(f"walk_s must be a finite number >= 0, got {walk_s!r}")
    if realism is not None and not isinstance(realism, GaitRealism):
        raise ValueError(f"realism must be a GaitRealism or None, got {type(realism).__name__}")


def _pelvis_path(subject, motion):
    """Integrate the pelvis trajectory on the :data:`TRAJECTORY_RATE_HZ` grid.

    Returns the grid ``tc`` (s), the gait intensity and right-leg gait phase on it, and
    splines of the pelvis position (m, world) and of the leg compression (m) with the
    right load share.
    """
    dt_c = 1.0 / TRAJECTORY_RATE_HZ
    tc = np.arange(-0.5, motion.total_s + 0.5 + dt_c, dt_c)
    motion.hold_stance_heading(tc, dt_c)
    motion.smooth_progression(tc, dt_c)
    motion.hold_stance_heading(tc, dt_c)
    pelvis_c, joints_c, env_c, phase_c = motion.at(tc)
    rot_c, rel_c = _orientations(subject, pelvis_c, joints_c)
    traj_c = _pelvis_trajectory(subject, rot_c, rel_c, dt_c, _load_share_r(phase_c), np.clip(env_c, 0.0, 1.0),
                                compliance=True)
    pelvis_pos = CubicSpline(tc, traj_c[:, :3], axis=0)
    compression = CubicSpline(tc, traj_c[:, 3:], axis=0)   # leg compression (m), right load share
    return tc, env_c, phase_c, pelvis_pos, compression


def _gait_events(tc, env_c, phase_c, total_s):
    """Initial contacts and toe offs while walking, from the gait phase on the grid ``tc`` (s).

    Initial contact at phase 0, toe off at :data:`TOE_OFF_PHASE` of each leg's cycle (Perry &
    Burnfield: stance 0-62 %), the left leg half a cycle after the right. Returns the event
    times per ``'{name}_{side}'`` (s) and, per side, the initial contacts' times (s) with the
    gait intensity at each.
    """
    dt_c = 1.0 / TRAJECTORY_RATE_HZ
    events, strength = {}, {}
    for side, ph in (("r", phase_c), ("l", phase_c + 0.5)):
        for name, shift in (("initial_contact", 0.0), ("toe_off", -TOE_OFF_PHASE)):
            p = ph + shift
            k = np.flatnonzero((np.diff(np.floor(p)) > 0) & (env_c[1:] > 0.5))
            frac = (np.floor(p[k + 1]) - p[k]) / np.maximum(p[k + 1] - p[k], 1e-12)
            t_event = tc[k] + frac * dt_c
            keep = (t_event >= 0.0) & (t_event <= total_s)
            events[f"{name}_{side}"] = t_event[keep]
            if name == "initial_contact":
                strength[side] = (t_event[keep], env_c[k + 1][keep])
    return events, strength


def _sensor_signals(subject, seg, chain, strength, events, rng, draws, realism):
    """One sensor's pose and true signals from the chain at each sample and ±h.

    ``chain`` holds the times ``ts`` (3N: samples − h, samples, samples + h), ``h`` (s),
    ``n`` (N), the segment orientations ``rot`` (scalar-last quaternions, world) and
    origins ``rel`` relative to the pelvis, the joint angles, the pelvis position
    ``p_pelvis``, the leg ``compression`` and gravity ``g_world`` (m/s², world). Returns the
    segment's orientation, sensor orientation, gyro (rad/s) and accel (m/s², sensor frame),
    segment origin and sensor position (m, world) and mounting at the N samples.
    """
    ts, h, n, rot, rel = chain["ts"], chain["h"], chain["n"], chain["rot"], chain["rel"]
    p_pelvis, compress_s = chain["p_pelvis"], chain["compression"]
    delta, disp_soft, disp_shock = _wobble(subject, seg, ts, strength, rng)
    if draws is not None and (realism.soft_tissue or realism.impacts):
        knee = {side: chain["joints"][side]["knee"][:, 0] for side in ("r", "l")}
        delta, disp = draws.sensor_on_segment(seg, ts, strength, events, knee, delta, disp_soft, disp_shock)
    else:
        disp = disp_soft + disp_shock
    q_sensor = quat_mul(quat_mul(rot[seg], Rotation.from_rotvec(delta).as_quat()),
                        subject.mounting[seg].as_quat())
    p_sensor = p_pelvis + rel[seg] + quat_apply(rot[seg], subject.lever_arm[seg] + disp)
    p_origin = p_pelvis + rel[seg]
    if side_of(seg) is not None:
        p_sensor[:, 2] -= _leg_compression(side_of(seg), p_sensor - p_pelvis, rel, compress_s)
        p_origin[:, 2] -= _leg_compression(side_of(seg), rel[seg], rel, compress_s)
    q_prev, q_now, q_next = q_sensor[:n], q_sensor[n:2 * n], q_sensor[2 * n:]
    acc_world = (p_sensor[2 * n:] - 2.0 * p_sensor[n:2 * n] + p_sensor[:n]) / (h * h)
    return {"gyro": quat_to_rotvec(quat_mul(quat_conj(q_prev), q_next)) / (2.0 * h),
            "accel": quat_apply(quat_conj(q_now), acc_world + chain["g_world"]),
            "orientation": Rotation.from_quat(rot[seg][n:2 * n]),
            "sensor_orientation": Rotation.from_quat(q_now),
            "position": p_origin[n:2 * n],
            "sensor_position": p_sensor[n:2 * n],
            "mounting": subject.mounting[seg]}


def _joint_angle_outputs(segments, orientation, joints_s, n):
    """The contract joint angles the worn ``segments`` give (rad, (N,)) and every joint's 3 angles (N, 3).

    ``joints_s`` holds the joint angles at the 3N chain times; the samples are the middle N.
    """
    names_present = joint_angles_from_orientations({s: orientation[s][:1] for s in segments})
    cols = {"hip_flexion": ("hip", 0), "hip_adduction": ("hip", 1), "hip_rotation": ("hip", 2),
            "knee_flexion": ("knee", 0), "ankle_dorsiflexion": ("ankle", 0)}
    joint_angles = {}
    for name in names_present:
        joint, k = cols[name[:-2]]
        joint_angles[name] = joints_s[name[-1]][joint][n:2 * n, k].copy()
    joint_angles_3d = {(j, s): joints_s[s][j][n:2 * n].copy() for s in ("r", "l") for j in ("hip", "knee", "ankle")}
    return joint_angles, joint_angles_3d


def _wobble(subject, seg, ts, strength, rng):
    """Sensor motion on its segment after each initial contact, at times ``ts`` (s).

    Soft-tissue wobble (rotation ``angle_rad`` about ``axis`` and acceleration
    ``accel_mps2`` along ``direction``, ~10-20 Hz) plus the heel-strike shock travelling
    up the leg (``shock_mps2`` along ``shock_direction``, 15-30 Hz, heavily damped).
    Returns the rotation vector (rad), the wobble's and the shock's displacements (m), in
    the segment frame.
    """
    wb = subject.wobble[seg]
    side = side_of(seg)
    sides = ("r", "l") if side is None else (side,)
    # Onset a quarter period: the impact is as brief as the tissue's own response, so
    # the acceleration peak is the oscillation's, not a sub-millisecond spike.
    soft = impact_shape(wb.freq_hz, wb.damping, 0.25 / wb.freq_hz)
    shock = impact_shape(wb.shock_freq_hz, 0.5, 0.25 / wb.shock_freq_hz)
    order = np.argsort(ts)
    ts_sorted = ts[order]
    level_soft, level_shock = np.zeros(ts.size), np.zeros(ts.size)
    for s in sides:
        t_events, env = strength[s]
        for t_e, a in zip(t_events, env):
            gain = a * rng.normal(1.0, 0.2, 2)
            for level, (duration, shape, _, _), k in ((level_soft, soft, 0), (level_shock, shock, 1)):
                lo, hi = np.searchsorted(ts_sorted, [t_e, t_e + duration])
                if hi > lo:
                    level[order[lo:hi]] += gain[k] * shape(ts_sorted[lo:hi] - t_e)
    delta = np.outer(level_soft / soft[2], wb.axis) * wb.angle_rad
    disp_soft = np.outer(level_soft / soft[3], wb.direction) * wb.accel_mps2
    disp_shock = np.outer(level_shock / shock[3], wb.shock_direction) * wb.shock_mps2
    return delta, disp_soft, disp_shock


__all__ = ["Phase", "Session", "simulate_session", "stride_length_m", "GRAVITY_MPS2", "SEGMENTS", "PROTOCOLS",
           "STATIC_S"]
