"""The simulated subject's movement: calibration protocol, then walking.

:class:`_Motion` is the whole session's movement as a deterministic function of time:
the calibration protocol of ``docs/architecture.md`` performed imperfectly, then walking
from the normative curves of :mod:`.gait_curves` (:class:`_Gait`: legs half a cycle
apart, stride-to-stride variability; :func:`_walk_plan`: gait initiation/termination,
turns at the walkway ends, standing between bouts), plus postural sway everywhere. It
gives pelvis angles (intrinsic z-x'-y'') and contract joint angles; :mod:`.session`
turns them into segment orientations, positions and inertial signals.

No rclpy or ``*_msgs`` import. Units: s, m, rad.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from marcha_common.contract import joint_rotation_to_angles

from . import gait_curves
from .chain import _orientations, _pelvis_trajectory
from .fastchain import intrinsic_quat, joint_quat, quat_apply, quat_conj, quat_mul
from .realism import RealismDraws, swing_warp
from .stance import held_heading
from .subject import Subject

# Within-step surges of the forward speed faster than this (Gaussian SD, s) are taken out
# by the stance-leg correction (:meth:`_Motion.smooth_progression`).
PROGRESSION_SMOOTHING_S = 0.2
PROGRESSION_ITERATIONS = 3
# Fixed-point iterations of the stance knee rotation that holds the planted foot's heading.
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
        self.stance_yaw = None   # stance knee rotation (turn, mean offset) per side (rad), set by hold_stance_heading()

    def hold_stance_heading(self, t, dt, iterations=HEADING_HOLD_ITERATIONS):
        """Rotate each stance leg so the planted foot keeps its heading (:mod:`.stance`).

        The foot's heading in world (its x axis on the floor) as the chain puts it is
        blended towards a constant from foot flat to heel-off, the walking direction over
        that stance (:func:`.stance.held_heading`), by the knee's tibial rotation: the
        rotation of the shank about its own long axis, which leaves the ankle where it is
        and turns the foot with the shank. The curves' transverse rotation within the
        stance (its variation about the stance's mean) is solved by a few fixed-point
        iterations on the uniform grid ``t`` (s, step ``dt``): the thigh turns over the
        planted shank and foot (the stance knee's axial rotation, which real knees couple
        to flexion), while pelvis and thigh move exactly as the curves say. A hip rotation
        instead would swing the flexed stance leg about the thigh's long axis and throw the
        pelvis sideways three times a stride. The stance's mean offset from the walking
        direction (the independent curves' summed mean rotation, which would in-toe the
        foot) is taken out the same way, so thigh, shank and foot keep, on average, their
        standing-pose headings. The joint angles carry both corrections, so the ground
        truth includes them.
        """
        if self.walk_s <= 0:
            return
        zero = np.zeros(t.size)
        turn, offset = {s: zero for s in ("r", "l")}, {s: zero for s in ("r", "l")}
        target = None
        for _ in range(iterations + 1):
            self.stance_yaw = {s: (CubicSpline(t, turn[s]), CubicSpline(t, offset[s])) for s in ("r", "l")}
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
                    offset[s] = sign[s] * (target[s] - own[s])
                continue
            for s in ("r", "l"):
                turn[s] = turn[s] + sign[s] * (target[s] - heading[s])
        self.stance_yaw = {s: (CubicSpline(t, turn[s]), CubicSpline(t, offset[s])) for s in ("r", "l")}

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
                    turn, offset = self.stance_yaw[side]
                    joints[side]["knee"][:, 2] += turn(t)
                    joints[side]["knee"][:, 2] += offset(t)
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
