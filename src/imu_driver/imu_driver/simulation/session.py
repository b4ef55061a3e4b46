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
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation
from scipy.special import logsumexp, softmax

from marcha_common.contract import (RIGHT_LEG_SEGMENTS, SEGMENTS, check_segment,
                                    joint_angles_from_orientations, joint_rotation_to_angles, side_of)

from . import gait_curves
from .fastchain import intrinsic_quat, joint_quat, quat_apply, quat_conj, quat_mul, quat_to_rotvec
from .realism import GaitRealism, RealismDraws, impact_shape, swing_warp
from .stance import held_heading
from .subject import Subject

GRAVITY_MPS2 = 9.81
# Central differences for angular velocity and acceleration use samples ±1 ms apart.
DERIVATIVE_STEP_S = 0.001
# Grid of the pelvis trajectory integration (s⁻¹); the trajectory is smooth on 35 ms.
TRAJECTORY_RATE_HZ = 200.0
# Smooth-minimum temperature (m) for the foot contact: small against foot clearance
# (~1-2 cm) so only the loaded points carry the body, large enough to keep it smooth.
CONTACT_SOFTNESS_M = 0.003
# Time scale (s, Gaussian SD) of each load transfer between the feet. Horizontal: the
# braking impulse builds up over the loading response (heel pad, sole). Vertical: the
# centre of mass turns from falling to rising over the ~120 ms of double support (a
# 10-90 % transition of ~130 ms), not at a corner where the two legs' arcs meet.
CONTACT_COMPLIANCE_S = 0.035
VERTICAL_COMPLIANCE_S = 0.04
# The pelvis rides more smoothly than the rigid chain on mean curves implies: heel pad,
# shoe sole and the stance knee's and hip's soft tissue take up the difference. The pelvis
# height gets this much more smoothing (Gaussian SD, s; 70 ms in all with the contact's),
# and the loaded leg absorbs it in proportion to the depth down the leg (the stance foot
# stays on the ground): :func:`_leg_compression`. Without it the sacrum's vertical
# acceleration peaks at 6-10 m/s² in walking, where trunk accelerometry reports ±3-5.
PELVIS_VERTICAL_SMOOTHING_S = 0.057
TOE_OFF_PHASE = 0.62
# Within-step surges of the forward speed faster than this (Gaussian SD, s) are taken out
# by the stance-leg correction (:meth:`_Motion.smooth_progression`).
PROGRESSION_SMOOTHING_S = 0.2
PROGRESSION_ITERATIONS = 3
# Fixed-point iterations of the stance hip rotation that holds the planted foot's heading.
HEADING_HOLD_ITERATIONS = 3
STATIC_S = 5.0
STILL_AFTER_ABDUCTION_S = 2.0
STATIC_END_S = 2.0
STILL_AFTER_BOW_S = 2.0


@dataclass(frozen=True)
class Phase:
    """A labelled interval of the session, seconds from the session start."""
    name: str
    start_s: float
    end_s: float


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


# ---------------------------------------------------------------- smooth primitives

def _smoothstep(u):
    """Quintic smoothstep: 0→1 on [0, 1] with zero 1st and 2nd derivatives at both ends (C2)."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def _keyframes(t, times, values):
    """C2 piecewise-quintic interpolation through (time, value) keyframes, held outside."""
    times = np.asarray(times, dtype=float)
    values = np.asarray(values, dtype=float)
    i = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    span = np.maximum(times[i + 1] - times[i], 1e-9)
    return values[i] + (values[i + 1] - values[i]) * _smoothstep((t - times[i]) / span)


def _repetitions(t, start, rep_s, n_reps, peaks):
    """``n_reps`` C2 humps (0 → peak → 0), each ``rep_s`` long, from ``start`` (s)."""
    out = np.zeros_like(t)
    for r in range(n_reps):
        u = (t - start - r * rep_s) / rep_s
        inside = (u > 0.0) & (u < 1.0)
        up = _smoothstep(2.0 * u[inside])
        down = _smoothstep(2.0 - 2.0 * u[inside])
        out[inside] = peaks[r] * np.where(u[inside] < 0.5, up, down)
    return out


# ---------------------------------------------------------------- kinematic chain

def _orientations(subject: Subject, pelvis_zxy, joints):
    """Segment orientations in world and segment origins relative to the pelvis origin.

    ``pelvis_zxy`` (M, 3): the pelvis in world as intrinsic z-x'-y'' angles (heading +
    rotation, obliquity with the left side up +, anterior tilt +); ``joints[side][joint]``
    (M, 3) contract angles (flexion, adduction, rotation; rad), chained with the
    contract's :func:`marcha_common.contract.angles_to_joint_rotation` (vectorised by
    :func:`.fastchain.joint_quat`). Returns scalar-last quaternion arrays (M, 4) and
    offsets in world axes (m).
    """
    rot = {"pelvis": intrinsic_quat("ZXY", pelvis_zxy)}
    rel = {"pelvis": np.zeros((len(pelvis_zxy), 3))}
    for side in ("r", "l"):
        th, sh, ft = f"thigh_{side}", f"shank_{side}", f"foot_{side}"
        rot[th] = quat_mul(rot["pelvis"], joint_quat("hip", side, joints[side]["hip"]))
        rot[sh] = quat_mul(rot[th], joint_quat("knee", side, joints[side]["knee"]))
        rot[ft] = quat_mul(rot[sh], joint_quat("ankle", side, joints[side]["ankle"]))
        y = -subject.hip_half_width if side == "r" else subject.hip_half_width
        rel[th] = quat_apply(rot["pelvis"], [0.0, y, 0.0])
        rel[sh] = rel[th] + quat_apply(rot[th], [0.0, 0.0, -subject.lengths["thigh"]])
        rel[ft] = rel[sh] + quat_apply(rot[sh], [0.0, 0.0, -subject.lengths["shank"]])
    return rot, rel


def _pelvis_trajectory(subject: Subject, rot, rel, dt, load_r, walking, velocity=False, compliance=False):
    """Pelvis origin in world (M, 3) on a uniform grid of step ``dt`` (s).

    Vertical: the lowest foot point (heel or metatarsal heads, either foot) is on the
    ground (smooth minimum). Horizontal: the loaded contact points do not slide, so the
    pelvis moves opposite to their motion relative to it. While walking (weight
    ``walking`` in [0, 1]) the load passes between the feet by the gait phase
    (``load_r`` = share on the right foot), within a foot the lower of heel and
    metatarsal heads is the pivot (heel and forefoot rockers); standing, the lower
    foot carries the body. Each load transfer is spread over the loading response
    (Gaussian, :data:`CONTACT_COMPLIANCE_S`, :data:`VERTICAL_COMPLIANCE_S`).

    ``compliance``: the pelvis height smoothed further (:data:`PELVIS_VERTICAL_SMOOTHING_S`)
    and two more columns: the leg compression to absorb (m, smoothed pelvis height minus the
    height the feet's contact asks for) and the share of the load on the right foot.
    """
    contacts = []
    for side in ("r", "l"):
        ft = f"foot_{side}"
        contacts.append(rel[ft] + quat_apply(rot[ft], subject.heel))
        contacts.append(rel[ft] + quat_apply(rot[ft], subject.toe))
    c = np.stack(contacts, axis=1)  # (M, 4, 3): heel_r, toe_r, heel_l, toe_l
    cz = c[:, :, 2] / CONTACT_SOFTNESS_M
    z_pelvis = CONTACT_SOFTNESS_M * logsumexp(-cz, axis=1)
    w = softmax(-cz, axis=1)
    share_r = walking * load_r + (1.0 - walking) * (w[:, 0] + w[:, 1])
    w = np.hstack([share_r[:, None] * softmax(-cz[:, :2], axis=1),
                   (1.0 - share_r)[:, None] * softmax(-cz[:, 2:], axis=1)])
    dc = np.gradient(c[:, :, :2], dt, axis=0)
    v_xy = -np.einsum("mc,mcd->md", w, dc)
    z_pelvis = gaussian_filter1d(z_pelvis, VERTICAL_COMPLIANCE_S / dt, mode="nearest")
    v_xy = gaussian_filter1d(v_xy, CONTACT_COMPLIANCE_S / dt, axis=0, mode="nearest")
    if velocity:
        return v_xy
    p_xy = cumulative_trapezoid(v_xy, dx=dt, axis=0, initial=0.0)
    if not compliance:
        return np.column_stack([p_xy, z_pelvis])
    z_smooth = (gaussian_filter1d(z_pelvis, PELVIS_VERTICAL_SMOOTHING_S / dt, mode="nearest")
                if PELVIS_VERTICAL_SMOOTHING_S > 0 else z_pelvis)
    return np.column_stack([p_xy, z_smooth, z_smooth - z_pelvis, share_r])


def _stance_load(phase):
    """Load on a leg (0-1) by its gait phase: loading response 0-12 %, pre-swing 50-62 % (Perry)."""
    u = np.mod(phase, 1.0)
    return np.where(u < 0.5, _smoothstep(u / 0.12), 1.0 - _smoothstep((u - 0.5) / 0.12))


def _load_share_r(phase_r):
    """Share of the body weight on the right foot while walking."""
    lr, ll = _stance_load(phase_r), _stance_load(phase_r + 0.5)
    return lr / np.maximum(lr + ll, 1e-9)


def _zero_joints(m):
    return {side: {j: np.zeros((m, 3)) for j in ("hip", "knee", "ankle")} for side in ("r", "l")}


_GAIT_PLAN = {"hip": ("hip_flexion", "hip_adduction", "hip_rotation"),
              "knee": ("knee_flexion", "knee_adduction", "knee_rotation"),
              "ankle": ("ankle_dorsiflexion", "ankle_inversion", "ankle_rotation")}


class _Gait:
    """Walking angles: normative curves with the subject's and each stride's variation.

    All random draws happen here, so :meth:`add` gives the same motion at any set of times.
    """

    def __init__(self, subject: Subject, n_cycles: int, rng, variability: bool = True,
                 realism: RealismDraws | None = None):
        g = subject.gait
        self.subject = subject
        self.realism = realism  # fast swing, knee coupling (None: the normative curves as they are)
        knots = np.arange(-3, n_cycles + 4) + 0.5  # one knot per stride (cycle midpoints)
        n = len(gait_curves.CURVE_NAMES)
        # Per side: columns 0..n-1 stride amplitude factors, n..2n-1 stride offsets (rad).
        self.stride = {}
        for side in ("r", "l"):
            draws = np.hstack([rng.normal(0.0, g.stride_scale_sd, (knots.size, n)),
                               rng.normal(0.0, g.stride_offset_sd, (knots.size, n))])
            self.stride[side] = CubicSpline(knots, draws if variability else 0.0 * draws, axis=0)
        self.column = {name: i for i, name in enumerate(gait_curves.CURVE_NAMES)}

    def _varied(self, name, side, envelope, base, stride):
        g = self.subject.gait
        i = self.column[name]
        mean = gait_curves.mean_value(name)
        val = g.scale[(name, side)] * (1.0 + stride[:, i]) * (base - mean) + mean
        return envelope * (val + g.offset[(name, side)] + stride[:, len(self.column) + i])

    def add(self, phase_r, envelope, pelvis, joints):
        """Add the walking angles at gait phase ``phase_r`` (cycles of the right leg) in place."""
        walking = envelope != 0.0  # standing still: nothing to add
        env = envelope[walking]
        phases = {"r": phase_r[walking], "l": phase_r[walking] + 0.5}
        base = {s: gait_curves.evaluate_all(ph) for s, ph in phases.items()}
        stride = {s: self.stride[s](ph) for s, ph in phases.items()}
        legs = base
        if self.realism is not None and self.realism.realism.fast_swing:
            scale = self.realism.realism.swing_speed_scale
            legs = {s: gait_curves.evaluate_all(swing_warp(ph, scale)) for s, ph in phases.items()}
        for side in ("r", "l"):
            for joint, names in _GAIT_PLAN.items():
                for k, name in enumerate(names):
                    joints[side][joint][walking, k] += self._varied(name, side, env, legs[side][name], stride[side])
            if self.realism is not None and self.realism.realism.knee_coupling:
                c_add, c_rot = self.realism.knee[side]
                flexion = self._varied("knee_flexion", side, env, legs[side]["knee_flexion"], stride[side])
                joints[side]["knee"][walking, 1] += c_add * flexion
                joints[side]["knee"][walking, 2] += c_rot * flexion
        # Pelvis: the mean of each leg's contribution in its own phase; curves are "this
        # side up / forward", world angles are left side up / right side forward.
        v = {(n, s): self._varied(f"pelvis_{n}", s, env, base[s][f"pelvis_{n}"], stride[s])
             for n in ("rotation", "obliquity", "tilt") for s in ("r", "l")}
        pelvis[walking, 0] += 0.5 * (v["rotation", "r"] - v["rotation", "l"])
        pelvis[walking, 1] += 0.5 * (v["obliquity", "l"] - v["obliquity", "r"])
        pelvis[walking, 2] += 0.5 * (v["tilt", "r"] + v["tilt", "l"])


def _lean_legs(joints, sel, lean):
    """Lean both legs sideways by ``lean`` (rad, Rx in world) keeping pelvis and feet level.

    The parallelogram of frontal-plane sway and weight shift: adduction of one hip,
    abduction of the other, the opposite at the ankles.
    """
    joints["r"]["hip"][sel, 1] += lean
    joints["l"]["hip"][sel, 1] -= lean
    joints["r"]["ankle"][sel, 1] -= lean
    joints["l"]["ankle"][sel, 1] += lean


def stride_length_m(subject: Subject, internal_rate_hz=200.0) -> float:
    """Stride length (m) of the subject's mean gait (no variability), from the chain kinematics."""
    t0 = subject.gait.stride_time_s
    dt = 1.0 / internal_rate_hz
    t = np.arange(0.0, 3.0 * t0, dt)
    pelvis = np.zeros((t.size, 3))
    joints = _zero_joints(t.size)
    gait = _Gait(subject, 4, np.random.default_rng(0), variability=False)
    gait.add(t / t0, np.ones_like(t), pelvis, joints)
    rot, rel = _orientations(subject, pelvis, joints)
    pos = _pelvis_trajectory(subject, rot, rel, dt, _load_share_r(t / t0), np.ones_like(t))
    i0, i1 = np.searchsorted(t, [t0, 2.0 * t0])
    return float(np.linalg.norm(pos[i1, :2] - pos[i0, :2]))


def _walk_plan(subject: Subject, walk_s: float, speed: float, rng, turn_angle=None):
    """Keyframes of the gait envelope and heading, and the walking sub-phases (s from walk start).

    ``turn_angle()``: the next turn's angle (rad); None: every turn is 180°.
    """
    g = subject.gait
    t0 = g.stride_time_s
    a_keys, h_keys, phases = [(0.0, 0.0), (t0, 1.0)], [(0.0, 0.0)], []
    heading, cursor, lengths = 0.0, t0, 0
    while cursor < walk_s:
        straight = g.walkway_m / max(speed, 0.3)
        phases.append(("straight", cursor, cursor + straight))
        cursor += straight
        turn = g.turn_strides * t0 * rng.uniform(0.9, 1.1)
        h_keys.append((cursor, heading))
        angle = np.pi if turn_angle is None else turn_angle()
        turn *= 0.5 + 0.5 * angle / np.pi   # a smaller turn takes fewer steps
        heading += angle * (1.0 if rng.random() < 0.5 else -1.0)
        h_keys.append((cursor + turn, heading))
        # Shorter, slower steps in the turn.
        a_keys += [(cursor, 1.0), (cursor + 0.5 * turn, rng.uniform(0.75, 0.9)), (cursor + turn, 1.0)]
        phases.append(("turn", cursor, cursor + turn))
        cursor += turn
        lengths += 1
        if lengths % g.lengths_per_bout == 0:
            stand = rng.uniform(*g.stand_s)
            a_keys += [(cursor + t0, 0.0), (cursor + t0 + stand, 0.0), (cursor + 2 * t0 + stand, 1.0)]
            phases.append(("stand", cursor + t0, cursor + t0 + stand))
            cursor += 2 * t0 + stand
    a_keys.append((max(cursor, walk_s) + 1.0, a_keys[-1][1]))
    h_keys.append((max(cursor, walk_s) + 1.0, heading))
    phases = [(n, s, min(e, walk_s)) for n, s, e in phases if s < walk_s]
    return a_keys, h_keys, phases


PROTOCOLS = ("full", "standing_walking", "thesis")


def _calibration_phases(pr, left_worn: bool, protocol: str) -> list:
    """(name, duration_s) of what the subject does before walking.

    ``full``: the six-phase protocol; ``standing_walking``: standing still only (N-pose,
    then walk); ``thesis``: standing, then hip abduction/adduction of each worn leg.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    cal = [("static", STATIC_S)]
    if protocol == "standing_walking":
        return cal
    ab_s = 0.6 + 3 * pr.abduction_rep_s + 0.6
    cal += [("abduction_r", ab_s), ("still", STILL_AFTER_ABDUCTION_S)]
    if left_worn:
        cal += [("abduction_l", ab_s), ("still", STILL_AFTER_ABDUCTION_S)]
    if protocol == "thesis":
        return cal
    return cal + [("trunk_bow", 3 * pr.bow_rep_s), ("still", STILL_AFTER_BOW_S),
                  ("squat", 3 * pr.squat_rep_s), ("static_end", STATIC_END_S)]


class _Motion:
    """The whole session's movement as a deterministic function of time.

    Random draws (sway, repetition peaks, stride variability, walk plan) are made once in
    the constructor; :meth:`at` evaluates pelvis and joint angles at any times, so the
    coarse grid (pelvis trajectory) and the fine stencils (derivatives) see one motion.
    """

    def __init__(self, subject: Subject, walk_s: float, left_worn: bool, rng, realism: RealismDraws | None = None,
                 protocol: str = "full"):
        self.subject = subject
        self.realism = realism
        pr = subject.protocol
        cal = _calibration_phases(pr, left_worn, protocol)
        self.phases, cursor = [], 0.0
        for name, d in cal:
            self.phases.append(Phase(name, cursor, cursor + d))
            cursor += d
        self.walk_start = cursor
        self.total_s = cursor + walk_s
        self.walk_s = walk_s
        self.sway = [self._sway_params(rms, rng) for rms in (pr.sway_ap_rad, pr.sway_ml_rad, pr.sway_twist_rad)]
        # Drawn for the full protocol whatever is performed: the same seed walks the same way.
        self.abduction_peaks = {name: pr.abduction_rad * rng.normal(1.0, 0.08, 3)
                                for name, _ in _calibration_phases(pr, left_worn, "full")
                                if name.startswith("abduction")}
        self.bow_peaks = pr.bow_rad * rng.normal(1.0, 0.08, 3)
        # Squat depths from a child generator: the draws above and below stay as they were.
        squat_rng = np.random.default_rng(rng.bit_generator.seed_seq.spawn(1)[0])
        self.squat_depths = squat_rng.normal(1.0, 0.08, 3)
        t0 = subject.gait.stride_time_s
        self.speed_estimate = stride_length_m(subject) / t0
        turn_angle = None if realism is None or realism.realism.turn_angles_deg == (180.0,) else realism.turn_angle_rad
        self.a_keys, self.h_keys, walk_phases = _walk_plan(subject, walk_s, self.speed_estimate, rng, turn_angle)
        knots = np.arange(-2.0 * t0, walk_s + 3 * t0, t0)
        freq = CubicSpline(knots, (1.0 / t0) * (1.0 + subject.gait.stride_time_cv * rng.standard_normal(knots.size)))
        self.cycles = freq.antiderivative()
        self.gait = _Gait(subject, int(np.ceil(walk_s / t0 * 1.2)) + 4, rng, realism=realism)
        self.heading_drift = None
        if realism is not None and realism.realism.curved_walking and walk_s > 0:
            knots = np.arange(-2.0, walk_s + 2.0, 0.05)
            env = np.where(knots > 0, _keyframes(knots, *zip(*self.a_keys)), 0.0)
            self.heading_drift = realism.heading_drift(knots, env, self.speed_estimate)
        self.phases.append(Phase("walk", self.walk_start, self.total_s))
        self.phases += [Phase(n, self.walk_start + s, self.walk_start + e) for n, s, e in walk_phases]
        self.progression = None  # stance-leg correction (rad), set by smooth_progression()
        self.stance_yaw = None   # stance hip and knee rotation per side (rad), set by hold_stance_heading()

    def hold_stance_heading(self, t, dt, iterations=HEADING_HOLD_ITERATIONS):
        """Rotate each stance leg so the planted foot keeps its heading (:mod:`.stance`).

        The foot's heading in world (its x axis on the floor) as the chain puts it is
        blended towards a constant from foot flat to heel-off, the walking direction over
        that stance (:func:`.stance.held_heading`). The curves' transverse rotation within
        the stance (its variation about the stance's mean) is taken up by the stance hip,
        whose internal/external rotation is solved by a few fixed-point iterations on the
        uniform grid ``t`` (s, step ``dt``): a hip rotation turns the whole leg below it
        about the thigh's long axis, the foot with it nearly one to one, and the pelvis
        keeps turning over the stance leg, as in a real body. The stance's mean offset
        from the walking direction (the independent curves' summed mean rotation, which
        would in-toe the foot) is taken out at the knee's tibial rotation, so thigh, shank
        and foot keep, on average, their standing-pose headings. The joint angles carry
        both corrections, so the ground truth includes them.
        """
        if self.walk_s <= 0:
            return
        zero = np.zeros(t.size)
        hip, knee = {s: zero for s in ("r", "l")}, {s: zero for s in ("r", "l")}
        target = None
        for _ in range(iterations + 1):
            self.stance_yaw = {s: (CubicSpline(t, hip[s]), CubicSpline(t, knee[s])) for s in ("r", "l")}
            pelvis, joints, env, phase_r = self.at(t)
            rot, _ = _orientations(self.subject, pelvis, joints)
            heading = {}
            for side in ("r", "l"):
                x = quat_apply(rot[f"foot_{side}"], [1.0, 0.0, 0.0])
                heading[side] = np.unwrap(np.arctan2(x[:, 1], x[:, 0]))
            # Internal rotation turns the right foot to the left (+z), the left to the right.
            sign = {"r": 1.0, "l": -1.0}
            if target is None:   # from the joint curves alone
                path = self.heading(t)
                target, own = {}, {}
                for s in ("r", "l"):
                    ph = phase_r + (0.0 if s == "r" else 0.5)
                    target[s] = held_heading(heading[s], ph, env, path)
                    own[s] = held_heading(heading[s], ph, env)
                    knee[s] = sign[s] * (target[s] - own[s])
                continue
            for s in ("r", "l"):
                hip[s] = hip[s] + sign[s] * (target[s] - heading[s])
        self.stance_yaw = {s: (CubicSpline(t, hip[s]), CubicSpline(t, knee[s])) for s in ("r", "l")}

    def smooth_progression(self, t, dt, iterations=PROGRESSION_ITERATIONS):
        """Correct the stance legs so the body progresses as smoothly as a real one.

        Mean normative curves driven rigidly through the chain make the pelvis surge and
        stall within each step (its forward speed varying by ±40 %, where a real centre
        of mass varies by ~±10 %). Rotating the loaded leg about its ankle by a small angle
        (ankle dorsiflexion +δ, hip flexion -δ: the foot stays put, the knee keeps its
        angle) moves the hip by ~leg length x δ, so δ(t) is chosen to take out the
        within-step surge (above ~1 Hz) of the forward speed; a few fixed-point iterations
        on the uniform grid ``t`` (step ``dt``). δ stays within a few degrees, inside the
        normative spread, and the ground truth includes it (angles are built first).
        """
        if self.walk_s <= 0:
            return
        leg = self.subject.lengths["thigh"] + self.subject.lengths["shank"]
        delta = np.zeros(t.size)
        for _ in range(iterations):
            self.progression = CubicSpline(t, delta)
            pelvis, joints, env, phase_r = self.at(t)
            rot, rel = _orientations(self.subject, pelvis, joints)
            v_xy = _pelvis_trajectory(self.subject, rot, rel, dt, _load_share_r(phase_r),
                                      np.clip(env, 0.0, 1.0), velocity=True)
            heading = self.heading(t)
            forward = v_xy[:, 0] * np.cos(heading) + v_xy[:, 1] * np.sin(heading)
            surge = forward - gaussian_filter1d(forward, PROGRESSION_SMOOTHING_S / dt, mode="nearest")
            drift = cumulative_trapezoid(surge, dx=dt, initial=0.0)
            drift -= gaussian_filter1d(drift, 2.0 * PROGRESSION_SMOOTHING_S / dt, mode="nearest")
            delta = delta - np.clip(env, 0.0, 1.0) * drift / leg
        self.progression = CubicSpline(t, delta)

    def heading(self, t):
        """Walking heading (rad) at ``t``: the turns, plus the path's curvature and meander."""
        h = _keyframes(t - self.walk_start, *zip(*self.h_keys))
        return h if self.heading_drift is None else h + self.heading_drift(t - self.walk_start)

    @staticmethod
    def _sway_params(rms, rng, n=24, f_lo=0.05, f_hi=1.2):
        """Band-limited postural sway: sinusoids with a 1/f amplitude spectrum, ``rms`` rad."""
        f = np.exp(rng.uniform(np.log(f_lo), np.log(f_hi), n))
        amp = 1.0 / f
        amp *= rms * math.sqrt(2.0) / np.sqrt(np.sum(amp ** 2))
        return {"f": f, "amp": amp, "phase": rng.uniform(0, 2 * np.pi, n)}

    def _sway(self, t, params):
        """Sway (rad) at ``t``: the sinusoid sum through 20 Hz knots, C2 cubic spline between."""
        if "spline" not in params:
            f, amp, ph = params["f"], params["amp"], params["phase"]
            knots = np.arange(-2.0, self.total_s + 2.0, 0.05)
            params["spline"] = CubicSpline(knots, np.sin(2 * np.pi * np.outer(knots, f) + ph) @ amp)
        return params["spline"](t)

    def envelope_and_phase(self, t):
        """Gait envelope (0 standing … 1 walking) and right-leg gait phase (cycles) at ``t``."""
        tw = t - self.walk_start
        if self.walk_s <= 0:
            return np.zeros_like(t), np.zeros_like(t)
        env = np.where(tw > 0, _keyframes(tw, *zip(*self.a_keys)), 0.0)
        phase_r = np.maximum(self.cycles(tw) - self.cycles(0.0), 0.0)
        return env, phase_r

    def at(self, t):
        """Pelvis z-x'-y'' angles (M, 3), joint angles, envelope and right phase at times ``t`` (s)."""
        t = np.asarray(t, dtype=float)
        m = t.size
        pelvis = np.zeros((m, 3))
        joints = _zero_joints(m)
        # Postural sway everywhere: ankle strategy (AP), parallelogram (ML), twist.
        ap, ml, tw = (self._sway(t, p) for p in self.sway)
        pelvis[:, 2] += ap
        joints["r"]["ankle"][:, 0] += ap
        joints["l"]["ankle"][:, 0] += ap
        _lean_legs(joints, slice(None), ml)
        pelvis[:, 0] += tw
        joints["r"]["hip"][:, 2] -= tw
        joints["l"]["hip"][:, 2] += tw
        for ph in self.phases:
            if ph.name.startswith("abduction"):
                self._abduction(t, ph, joints)
            elif ph.name == "trunk_bow":
                self._bow(t, ph, pelvis, joints)
            elif ph.name == "squat":
                self._squat(t, ph, pelvis, joints)
        env, phase_r = self.envelope_and_phase(t)
        if self.walk_s > 0:
            self.gait.add(phase_r, env, pelvis, joints)
            if self.progression is not None:
                delta = self.progression(t)
                share_r = _load_share_r(phase_r)
                for side, share in (("r", share_r), ("l", 1.0 - share_r)):
                    joints[side]["ankle"][:, 0] += share * delta
                    joints[side]["hip"][:, 0] -= share * delta
            if self.stance_yaw is not None:
                for side in ("r", "l"):
                    hip, knee = self.stance_yaw[side]
                    joints[side]["hip"][:, 2] += hip(t)
                    joints[side]["knee"][:, 2] += knee(t)
            pelvis[:, 0] += self.heading(t)
        return pelvis, joints, env, phase_r

    def _abduction(self, t, ph, joints):
        """Hip abduction, knee nearly straight, the stance leg leaning to carry the weight."""
        pr = self.subject.protocol
        side = ph.name[-1]
        sel = np.flatnonzero((t >= ph.start_s) & (t <= ph.end_s))
        if sel.size == 0:
            return
        ts = t[sel]
        shift = _keyframes(ts, [ph.start_s, ph.start_s + 0.6, ph.end_s - 0.6, ph.end_s], [0, 1, 1, 0])
        sgn = 1.0 if side == "r" else -1.0
        _lean_legs(joints, sel, -sgn * pr.weight_shift_rad * shift)  # towards the stance side
        peaks = self.abduction_peaks[ph.name]
        hump = _repetitions(ts, ph.start_s + 0.6, pr.abduction_rep_s, 3, peaks)
        lag = _repetitions(ts, ph.start_s + 0.65, pr.abduction_rep_s, 3, peaks)
        joints[side]["hip"][sel, 1] -= hump  # abduction is negative adduction
        joints[side]["hip"][sel, 0] += pr.abduction_flexion_share * lag
        joints[side]["hip"][sel, 2] += pr.abduction_rotation_share * hump
        joints[side]["knee"][sel, 0] += pr.abduction_knee_rad * shift
        joints[side]["ankle"][sel, 0] -= 0.5 * pr.abduction_knee_rad * shift

    def _squat(self, t, ph, pelvis, joints):
        """Squat, heels down: knees bend, the shanks tilt forward over the still, flat feet.

        Closed chain, solved from the feet up so the feet neither slide nor lift: the
        pelvis drops and moves back as the nominal leg (shank tilt ``shank_share``·K,
        thigh tilt the rest of knee flexion K) puts the hips, and tilts anteriorly by
        ``pelvis_share`` of the thigh tilt (trunk lean), with the habits' obliquity and
        twist. Each knee then sits where thigh and shank lengths put it between hip and
        ankle, swivelled about the hip-ankle line by the knees-out habit (so obliquity
        bends one knee more); the hinge axis is normal to the hip-knee-ankle plane. On
        that hinge the knee's coupled tibial internal rotation and varus ride along. The
        ankle angles are solved so each foot keeps its orientation (flat on the floor).
        """
        pr = self.subject.protocol
        sub = self.subject
        sel = np.flatnonzero((t >= ph.start_s) & (t <= ph.end_s))
        if sel.size == 0:
            return
        hump = _repetitions(t[sel], ph.start_s, pr.squat_rep_s, 3, self.squat_depths)
        l_t, l_s = sub.lengths["thigh"], sub.lengths["shank"]
        rot0, rel0 = _orientations(sub, pelvis[sel], {side: {j: a[sel] for j, a in js.items()}
                                                      for side, js in joints.items()})
        k_nom = pr.squat_knee_rad * hump
        phi_s = pr.squat_shank_share * k_nom
        phi_t = k_nom - phi_s
        # Hip centre relative to the ankle of the nominal leg, in the plane of the standing
        # legs' direction (sway tilts them a little) and the feet's forward direction: any
        # other plane would, to first order in K, ask a leg to be longer than straight.
        e_up = sum(rel0[f"thigh_{s}"] - rel0[f"shank_{s}"] + quat_apply(rot0[f"shank_{s}"], [0.0, 0.0, l_s])
                   for s in ("r", "l"))
        e_up /= np.linalg.norm(e_up, axis=1, keepdims=True)
        e_fwd = sum(quat_apply(rot0[f"foot_{s}"], [1.0, 0.0, 0.0]) for s in ("r", "l"))
        e_fwd -= np.sum(e_fwd * e_up, axis=1, keepdims=True) * e_up
        e_fwd /= np.linalg.norm(e_fwd, axis=1, keepdims=True)
        x_h = l_s * np.sin(phi_s) - l_t * np.sin(phi_t)
        z_h = l_s * np.cos(phi_s) + l_t * np.cos(phi_t)
        drop = x_h[:, None] * e_fwd + (z_h - (l_s + l_t))[:, None] * e_up
        # Obliquity and twist grow with the depth (the drop), not the knee angle: near the
        # top a hip raised linearly in K would ask the leg to be longer than straight.
        depth = (z_h - (l_s + l_t)) / min(float(np.min(z_h - (l_s + l_t))), -1e-9)
        pelvis[sel, 0] += pr.squat_pelvis_twist_rad * depth
        pelvis[sel, 1] += pr.squat_pelvis_obliquity_rad * depth
        pelvis[sel, 2] += pr.squat_pelvis_share * phi_t
        q_pelvis = intrinsic_quat("ZXY", pelvis[sel])
        for side, dev in zip(("r", "l"), pr.squat_leg_deviation):
            y_hip = -sub.hip_half_width if side == "r" else sub.hip_half_width
            ankle = rel0[f"shank_{side}"] + quat_apply(rot0[f"shank_{side}"], [0.0, 0.0, -l_s])
            hip = drop + quat_apply(q_pelvis, [0.0, y_hip, 0.0])   # pelvis origin moved by `drop`
            v = hip - ankle
            dist = np.linalg.norm(v, axis=1, keepdims=True)
            v_hat = v / dist
            # Knee: distance along v from the ankle and out of the line (law of cosines).
            along = (l_s ** 2 - l_t ** 2 + dist ** 2) / (2.0 * dist)
            off = np.sqrt(np.maximum(l_s ** 2 - along ** 2, 0.0))
            fwd = quat_apply(rot0[f"foot_{side}"], [1.0, 0.0, 0.0])
            fwd = fwd - np.sum(fwd * v_hat, axis=1, keepdims=True) * v_hat
            fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
            lateral = np.cross(v_hat, fwd) * (1.0 if side == "l" else -1.0)   # towards this side
            swivel = ((pr.squat_knees_out_share + dev) * k_nom)[:, None]
            out = np.cos(swivel) * fwd + np.sin(swivel) * lateral
            knee_pos = ankle + along * v_hat + off * out
            z_t = (hip - knee_pos) / l_t
            z_s = (knee_pos - ankle) / l_s
            y_hinge = np.cross(v_hat, out)
            def frame(z, y_hinge=y_hinge):
                x = np.cross(y_hinge, z)
                x /= np.linalg.norm(x, axis=1, keepdims=True)
                return Rotation.from_matrix(np.stack([x, np.cross(z, x), z], axis=-1))
            q_thigh, q_shank = frame(z_t).as_quat(), frame(z_s).as_quat()
            joints[side]["hip"][sel] = joint_rotation_to_angles(
                "hip", side, Rotation.from_quat(quat_mul(quat_conj(q_pelvis), q_thigh)))
            knee = joint_rotation_to_angles("knee", side, Rotation.from_quat(quat_mul(quat_conj(q_thigh), q_shank)))
            knee[:, 1] += pr.knee_varus_share * knee[:, 0]
            knee[:, 2] += pr.knee_tibial_rotation_share * knee[:, 0]
            joints[side]["knee"][sel] = knee
            shank = quat_mul(q_thigh, joint_quat("knee", side, knee))
            r_ankle = Rotation.from_quat(quat_mul(quat_conj(shank), rot0[f"foot_{side}"]))
            joints[side]["ankle"][sel] = joint_rotation_to_angles("ankle", side, r_ankle)

    def _bow(self, t, ph, pelvis, joints):
        """Trunk bow: the pelvis pitches about its medio-lateral axis, legs still in world."""
        pr = self.subject.protocol
        sel = np.flatnonzero((t >= ph.start_s) & (t <= ph.end_s))
        if sel.size == 0:
            return
        hump = _repetitions(t[sel], ph.start_s, pr.bow_rep_s, 3, self.bow_peaks) / pr.bow_rad
        bow_zxy = np.column_stack([pr.bow_twist_rad * hump, pr.bow_obliquity_rad * hump, pr.bow_rad * hump])
        pelvis[sel] += bow_zxy
        r_bow_inv = Rotation.from_euler("ZXY", bow_zxy).inv()  # hip rotation keeping thighs still
        for side in ("r", "l"):
            joints[side]["hip"][sel] += joint_rotation_to_angles("hip", side, r_bow_inv)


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
    if not rate_hz > 0 or not math.isfinite(rate_hz):
        raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
    if not walk_s >= 0 or not math.isfinite(walk_s):
        raise ValueError(f"walk_s must be a finite number >= 0, got {walk_s!r}")
    rng = np.random.default_rng([int(seed), int(subject.seed), 0x5E55])
    left_worn = any(side_of(s) == "l" for s in segments)
    if realism is not None and not isinstance(realism, GaitRealism):
        raise ValueError(f"realism must be a GaitRealism or None, got {type(realism).__name__}")
    draws = RealismDraws(realism, subject.seed, seed) if realism is not None and realism.enabled else None
    motion = _Motion(subject, walk_s, left_worn, rng, draws, protocol)
    total_s = motion.total_s
    n_out = int(round(total_s * rate_hz)) + 1
    out_t = np.arange(n_out) / rate_hz

    # Pelvis trajectory on the coarse grid.
    dt_c = 1.0 / TRAJECTORY_RATE_HZ
    tc = np.arange(-0.5, total_s + 0.5 + dt_c, dt_c)
    motion.hold_stance_heading(tc, dt_c)
    motion.smooth_progression(tc, dt_c)
    motion.hold_stance_heading(tc, dt_c)
    pelvis_c, joints_c, env_c, phase_c = motion.at(tc)
    rot_c, rel_c = _orientations(subject, pelvis_c, joints_c)
    traj_c = _pelvis_trajectory(subject, rot_c, rel_c, dt_c, _load_share_r(phase_c), np.clip(env_c, 0.0, 1.0),
                                compliance=True)
    pelvis_pos = CubicSpline(tc, traj_c[:, :3], axis=0)
    compression = CubicSpline(tc, traj_c[:, 3:], axis=0)   # leg compression (m), right load share

    # Gait events while walking: initial contact at phase 0, toe off at TOE_OFF_PHASE of
    # each leg's cycle (Perry & Burnfield: stance 0-62 %).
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

    # Exact chain at each sample and ±h for the derivatives.
    h = min(DERIVATIVE_STEP_S, 0.25 / rate_hz)
    ts = np.concatenate([out_t - h, out_t, out_t + h])
    pelvis_s, joints_s, _, _ = motion.at(ts)
    rot, rel = _orientations(subject, pelvis_s, joints_s)
    p_pelvis = pelvis_pos(ts)
    compress_s = compression(ts)
    n = n_out
    orientation, sensor_orientation, gyro, accel, position, sensor_position, mounting = {}, {}, {}, {}, {}, {}, {}
    g_world = np.array([0.0, 0.0, gravity_mps2])
    for seg in segments:
        delta, disp_soft, disp_shock = _wobble(subject, seg, ts, strength, rng)
        if draws is not None and (realism.soft_tissue or realism.impacts):
            knee = {side: joints_s[side]["knee"][:, 0] for side in ("r", "l")}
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
        gyro[seg] = quat_to_rotvec(quat_mul(quat_conj(q_prev), q_next)) / (2.0 * h)
        acc_world = (p_sensor[2 * n:] - 2.0 * p_sensor[n:2 * n] + p_sensor[:n]) / (h * h)
        accel[seg] = quat_apply(quat_conj(q_now), acc_world + g_world)
        orientation[seg] = Rotation.from_quat(rot[seg][n:2 * n])
        sensor_orientation[seg] = Rotation.from_quat(q_now)
        position[seg] = p_origin[n:2 * n]
        sensor_position[seg] = p_sensor[n:2 * n]
        mounting[seg] = subject.mounting[seg]

    names_present = joint_angles_from_orientations({s: orientation[s][:1] for s in segments})
    cols = {"hip_flexion": ("hip", 0), "hip_adduction": ("hip", 1), "hip_rotation": ("hip", 2),
            "knee_flexion": ("knee", 0), "ankle_dorsiflexion": ("ankle", 0)}
    joint_angles = {}
    for name in names_present:
        joint, k = cols[name[:-2]]
        joint_angles[name] = joints_s[name[-1]][joint][n:2 * n, k].copy()
    joint_angles_3d = {(j, s): joints_s[s][j][n:2 * n].copy() for s in ("r", "l") for j in ("hip", "knee", "ankle")}

    info = {"trajectory_rate_hz": TRAJECTORY_RATE_HZ, "derivative_step_s": h,
            "stride_time_s": subject.gait.stride_time_s, "expected_speed_mps": motion.speed_estimate}
    if draws is not None:
        info["realism"] = draws.summary(segments)
    walk = (tc >= motion.walk_start) & (tc <= total_s)
    if walk_s > 0 and np.count_nonzero(walk) > 1:
        p = pelvis_pos(tc[walk])
        info["mean_walk_speed_mps"] = float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)) / walk_s)
    return Session(t=out_t, rate_hz=float(rate_hz), segments=segments, phases=motion.phases,
                   orientation=orientation, sensor_orientation=sensor_orientation, mounting=mounting,
                   gyro=gyro, accel=accel, joint_angles=joint_angles, joint_angles_3d=joint_angles_3d,
                   position=position, sensor_position=sensor_position, events=events,
                   subject=subject, seed=int(seed), gravity_mps2=float(gravity_mps2), info=info)


def _leg_compression(side, point_rel, rel, compress):
    """Vertical shift (m, down) of a point of leg ``side`` that absorbs the leg compression.

    ``point_rel`` (M, 3): the point relative to the pelvis origin; ``compress`` (M, 2):
    compression (m) and right-foot load share (:func:`_pelvis_trajectory` with
    ``compliance``). The loaded leg takes it up in proportion to the point's depth between
    hip (none) and ankle (all, so the stance foot stays where the contact put it); the
    unloaded leg hangs from the pelvis.
    """
    load = np.clip(compress[:, 1] if side == "r" else 1.0 - compress[:, 1], 0.0, 1.0)
    z_hip, z_ankle = rel[f"thigh_{side}"][:, 2], rel[f"foot_{side}"][:, 2]
    span = np.minimum(z_ankle - z_hip, -0.1)   # the ankle is well below the hip
    depth = np.clip((point_rel[:, 2] - z_hip) / span, 0.0, 1.0)
    return load * depth * compress[:, 0]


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


__all__ = ["Phase", "Session", "simulate_session", "stride_length_m", "GRAVITY_MPS2", "SEGMENTS"]
