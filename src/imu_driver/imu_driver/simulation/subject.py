"""A simulated adult: body dimensions, sensor placement, gait and protocol habits.

Drawn per subject from adult ranges (see ``src/imu_driver/docs/simulation.md``):
segment lengths as Winter's ratios of body height (Winter DA, *Biomechanics and Motor
Control of Human Movement*, 4th ed. 2009, Fig. 4.1: thigh 0.245 H, shank 0.246 H, foot
length 0.152 H, ankle height 0.039 H), hip joint centres from the inter-ASIS distance
(Bell AL, Pedersen DR, Brand RA 1990, *J Biomech* 23:617: HJC 36 % of the ASIS breadth
from the midline), body height from adult stature distributions (mixed sexes, mean
1.70 m, SD 0.09 m). All lengths in metres, angles in radians, times in seconds.

Anatomical segment frames (contract): x anterior, y left, z up along the segment, all
parallel to ``world`` in the static posture. Segment origins: pelvis = midpoint of the
hip joint centres; thigh = hip joint centre; shank = knee joint centre; foot = ankle
joint centre. No rclpy or ``*_msgs`` import.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from marcha_common.contract import SEGMENTS, side_of

from . import gait_curves

# Winter 2009, Fig. 4.1 (fractions of body height H).
WINTER_THIGH = 0.245
WINTER_SHANK = 0.246
WINTER_FOOT_LENGTH = 0.152
WINTER_ANKLE_HEIGHT = 0.039
# Bell et al. 1990: HJC at 0.36 x inter-ASIS distance each side of the midline.
BELL_HJC_MEDIOLATERAL = 0.36
# Inter-ASIS distance ~0.145 H in adults (about 0.24-0.26 m at 1.70 m).
ASIS_BREADTH_RATIO = 0.145


def proper_axis_permutations() -> Rotation:
    """The 24 proper rotations that map axes onto (signed) axes (a board turned on a strap)."""
    mats = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = np.zeros((3, 3))
            for row, (col, sgn) in enumerate(zip(perm, signs)):
                m[row, col] = sgn
            if np.linalg.det(m) > 0:
                mats.append(m)
    return Rotation.from_matrix(np.array(mats))


@dataclass(frozen=True)
class Wobble:
    """Soft-tissue oscillation of a sensor on its segment after each initial contact.

    ``freq_hz`` natural frequency, ``damping`` ratio, ``angle_rad`` peak rotation of the
    sensor relative to the segment, ``accel_mps2`` peak linear acceleration of the sensor
    relative to the segment, ``axis``/``direction`` unit vectors in the segment frame.
    ``shock_mps2``/``shock_freq_hz``/``shock_direction``: the heel-strike shock wave
    reaching this segment (peak acceleration, mostly along the segment's long axis),
    attenuated up the body: shank 1.5-3 g, foot 2-4 g, thigh and pelvis much less
    (order of magnitude of Wosk J, Voloshin A, *J Biomech* 1981;14:261-267 and Whittle MW,
    *Gait Posture* 1999;10:264-275; the ranges are this model's choice).
    """
    freq_hz: float
    damping: float
    angle_rad: float
    accel_mps2: float
    axis: np.ndarray
    direction: np.ndarray
    shock_mps2: float = 0.0
    shock_freq_hz: float = 30.0
    shock_direction: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))


@dataclass(frozen=True)
class GaitStyle:
    """How this subject walks.

    ``stride_time_s`` mean stride (one full cycle of one leg); ``stride_time_cv``
    stride-to-stride coefficient of variation; ``scale``/``offset`` per (curve, side):
    the subject's amplitude factor and offset (rad) on the normative curve;
    ``stride_scale_sd``/``stride_offset_sd`` stride-to-stride variation of those.
    """
    stride_time_s: float
    stride_time_cv: float
    scale: dict
    offset: dict
    stride_scale_sd: float
    stride_offset_sd: float
    walkway_m: float
    lengths_per_bout: int
    stand_s: tuple
    turn_strides: float


@dataclass(frozen=True)
class ProtocolStyle:
    """How this subject performs the calibration protocol (imperfectly).

    Abduction: peak abduction (rad), repetition time (s), share of flexion and rotation
    mixed in, knee flexion left in the "straight" knee (rad), weight shift (rad of lean of
    the stance leg). Trunk bow: peak pelvis tilt (rad), repetition time, twist and
    obliquity (rad at peak). Sway: RMS (rad) antero-posterior / medio-lateral / twist.

    Squat (heels down, feet flat and still, 3 repetitions of ``squat_rep_s``): nominal
    peak knee flexion (rad), the share of it done by the shank tilting forward over the
    foot (ankle dorsiflexion; the thigh does the rest), pelvis anterior tilt as a share
    of the thigh's forward tilt (trunk lean), and the habits a real squat has: knees
    drifting out (+) or in (-) (swivel of the knee about the hip-ankle line, rad per rad
    of knee flexion), each leg's own deviation from it (right, left), pelvic obliquity
    and twist at the bottom (rad; with the feet down, obliquity makes one knee bend
    more than the other). The knee is not a perfect hinge: tibial
    internal rotation and varus per unit knee flexion (rad/rad) are coupled to it, as in
    weight-bearing knee flexion in vivo (tibial rotation of the order of 0.1°/°, a few
    degrees of varus; Johal et al. 2005, J Biomech 38:269; Moro-oka et al. 2008,
    J Orthop Res 26:428).
    """
    abduction_rad: float
    abduction_rep_s: float
    abduction_flexion_share: float
    abduction_rotation_share: float
    abduction_knee_rad: float
    weight_shift_rad: float
    bow_rad: float
    bow_rep_s: float
    bow_twist_rad: float
    bow_obliquity_rad: float
    sway_ap_rad: float
    sway_ml_rad: float
    sway_twist_rad: float
    squat_knee_rad: float = 1.1
    squat_rep_s: float = 2.3
    squat_shank_share: float = 0.4
    squat_pelvis_share: float = 0.35
    squat_knees_out_share: float = 0.05
    squat_leg_deviation: tuple = (0.0, 0.0)  # knees-out share of the right, left leg on top
    squat_pelvis_obliquity_rad: float = 0.0
    squat_pelvis_twist_rad: float = 0.0
    knee_tibial_rotation_share: float = 0.1
    knee_varus_share: float = 0.01


@dataclass(frozen=True)
class Subject:
    """One simulated person with sensors strapped on.

    ``lengths``: thigh/shank (joint centre to joint centre), foot (heel to toe tip),
    ``hip_half_width`` (HJC to the pelvis origin), ``ankle_height``; ``heel`` and
    ``toe`` (metatarsal heads, the forefoot rocker) contact points in the foot frame;
    ``lever_arm[seg]`` sensor position in the segment frame (m); ``mounting[seg]`` the
    board's orientation in the segment frame (``q_segment_sensor``, truth of calibration);
    ``wobble[seg]`` soft-tissue parameters.
    """
    seed: int
    height_m: float
    lengths: dict
    hip_half_width: float
    ankle_height: float
    heel: np.ndarray
    toe: np.ndarray
    lever_arm: dict
    mounting: dict
    wobble: dict
    gait: GaitStyle
    protocol: ProtocolStyle
    notes: dict = field(default_factory=dict)


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def draw_subject(seed: int, max_mounting_tilt_deg: float = 30.0) -> Subject:
    """Draw one adult subject (dimensions, sensor placement and mounting, gait, habits).

    ``seed`` seeds a private ``numpy.random.Generator`` (no global state): the same seed
    gives the same subject. ``max_mounting_tilt_deg`` bounds the per-axis rotation of
    each board on top of a random axis-aligned orientation (one of 24).
    """
    # One generator, drawn in a fixed order (body, lever arms, mountings, wobble, gait,
    # protocol): every seed's subject depends on that order.
    rng = np.random.default_rng([int(seed), 0x5B])
    height, lengths, hip_half, ankle_h = _draw_anthropometry(rng)
    # Ankle joint centre lies ~22 % of foot length in front of the heel; the metatarsal
    # heads (forefoot rocker) ~72 % (so ~0.50 foot lengths ahead of the ankle).
    heel = np.array([-0.22 * lengths["foot"], 0.0, -ankle_h])
    toe = np.array([0.50 * lengths["foot"], 0.0, -ankle_h])
    lever = _draw_lever_arms(rng, lengths, ankle_h)
    mounting = _draw_mountings(rng, max_mounting_tilt_deg)
    wobble = _draw_wobbles(rng)
    gait, cadence = _draw_gait_style(rng)
    protocol = _draw_protocol_style(rng)
    return Subject(seed=int(seed), height_m=height, lengths=lengths,
                   hip_half_width=hip_half, ankle_height=ankle_h, heel=heel, toe=toe,
                   lever_arm=lever, mounting=mounting, wobble=wobble, gait=gait, protocol=protocol,
                   notes={"cadence_steps_per_min": cadence})


def _draw_anthropometry(rng):
    """Draw body height and segment dimensions (Winter's ratios, Bell's hip centres), m.

    Returns ``(height, {"thigh", "shank", "foot"} lengths, hip half width, ankle height)``.
    """
    height = float(np.clip(rng.normal(1.70, 0.09), 1.50, 1.95))

    def ratio(r, cv=0.03):
        return height * r * float(np.clip(rng.normal(1.0, cv), 1 - 3 * cv, 1 + 3 * cv))

    thigh, shank = ratio(WINTER_THIGH), ratio(WINTER_SHANK)
    foot = ratio(WINTER_FOOT_LENGTH)
    ankle_h = ratio(WINTER_ANKLE_HEIGHT, 0.08)
    hip_half = BELL_HJC_MEDIOLATERAL * ratio(ASIS_BREADTH_RATIO, 0.06)
    return height, {"thigh": thigh, "shank": shank, "foot": foot}, hip_half, ankle_h


def _draw_lever_arms(rng, lengths, ankle_h):
    """Draw each sensor's position in its segment frame (m), per segment of ``SEGMENTS``."""
    lever = {}
    for seg in SEGMENTS:
        side = side_of(seg)
        lat = -1.0 if side == "r" else 1.0  # lateral direction along y
        if seg == "pelvis":  # on the sacrum, between the posterior superior iliac spines
            lever[seg] = np.array([rng.normal(-0.11, 0.015), rng.normal(0, 0.01), rng.normal(0.07, 0.02)])
        elif seg.startswith("thigh"):  # lateral mid-thigh, on the skin
            lever[seg] = np.array([rng.normal(0.01, 0.02), lat * rng.normal(0.075, 0.01),
                                   -rng.uniform(0.35, 0.65) * lengths["thigh"]])
        elif seg.startswith("shank"):  # antero-lateral, upper/mid shank
            lever[seg] = np.array([rng.normal(0.02, 0.015), lat * rng.normal(0.05, 0.008),
                                   -rng.uniform(0.25, 0.55) * lengths["shank"]])
        else:  # dorsum of the foot / shoe instep
            lever[seg] = np.array([rng.uniform(0.12, 0.30) * lengths["foot"], rng.normal(0, 0.01),
                                   -ankle_h + rng.uniform(0.045, 0.07)])
    return lever


def _draw_mountings(rng, max_mounting_tilt_deg):
    """Draw each board's ``q_segment_sensor``: one of the 24 axis-aligned turns, then a tilt."""
    perms = proper_axis_permutations()
    tilt = np.radians(max_mounting_tilt_deg)
    mounting = {}
    for seg in SEGMENTS:
        base = perms[int(rng.integers(0, 24))]
        mounting[seg] = base * Rotation.from_euler("xyz", rng.uniform(-tilt, tilt, 3))
    return mounting


def _draw_wobbles(rng):
    """Draw each segment's soft-tissue wobble and heel-strike shock (:class:`Wobble`)."""
    wobble = {}
    for seg in SEGMENTS:
        # (wobble Hz, wobble peak deg, wobble peak m/s², heel-strike shock peak m/s², shock Hz)
        if seg == "pelvis":
            f, ang, acc, shock, fs = (rng.uniform(10, 14), rng.uniform(0.1, 0.2), rng.uniform(0.2, 0.4),
                                      rng.uniform(1.5, 3), rng.uniform(15, 22))
        elif seg.startswith("thigh"):
            f, ang, acc, shock, fs = (rng.uniform(10, 15), rng.uniform(0.25, 0.5), rng.uniform(0.4, 0.7),
                                      rng.uniform(4, 8), rng.uniform(15, 25))
        elif seg.startswith("shank"):
            f, ang, acc, shock, fs = (rng.uniform(13, 19), rng.uniform(0.2, 0.45), rng.uniform(0.4, 0.7),
                                      rng.uniform(15, 30), rng.uniform(18, 28))
        else:  # shoe: stiffer, higher frequency, smaller wobble, the largest shock
            f, ang, acc, shock, fs = (rng.uniform(16, 20), rng.uniform(0.1, 0.2), rng.uniform(0.3, 0.5),
                                      rng.uniform(20, 40), rng.uniform(20, 30))
        wobble[seg] = Wobble(freq_hz=float(f), damping=float(rng.uniform(0.2, 0.35)),
                             angle_rad=float(np.radians(ang)), accel_mps2=float(acc),
                             axis=_unit(rng.normal(size=3)), direction=_unit(rng.normal(size=3)),
                             shock_mps2=float(shock), shock_freq_hz=float(fs),
                             shock_direction=_unit(np.array([0.0, 0.0, 1.0]) + rng.normal(0.0, 0.3, 3)))
    return wobble


def _draw_gait_style(rng):
    """Draw how the subject walks: cadence, per-curve scale and offset, walkway habits.

    Returns the :class:`GaitStyle` and the cadence (steps/min).
    """
    # Cadence (steps/min) of adults at self-selected speed ~ 100-120.
    cadence = float(np.clip(rng.normal(108.0, 7.0), 92.0, 125.0))
    scale, offset = {}, {}
    for name in gait_curves.CURVE_NAMES:
        sagittal = name in ("hip_flexion", "knee_flexion", "ankle_dorsiflexion")
        subj_scale = rng.normal(1.0, 0.08 if sagittal else 0.15)
        sd_off = np.radians(2.5 if sagittal else 1.5)
        subj_off = np.clip(rng.normal(0.0, sd_off), -2 * sd_off, 2 * sd_off)
        for side in ("r", "l"):
            scale[(name, side)] = float(np.clip(subj_scale + rng.normal(0, 0.03), 0.6, 1.4))
            offset[(name, side)] = float(subj_off + rng.normal(0, np.radians(0.8)))
    # Feet stay flat on the ground in mid stance: the ankle's offset follows the sagittal
    # offsets above it (foot pitch = pelvis tilt - hip flexion + knee flexion - dorsiflexion).
    tilt = 0.5 * (offset[("pelvis_tilt", "r")] + offset[("pelvis_tilt", "l")])
    for side in ("r", "l"):
        offset[("ankle_dorsiflexion", side)] = float(
            tilt - offset[("hip_flexion", side)] + offset[("knee_flexion", side)] + rng.normal(0, np.radians(0.5)))
    gait = GaitStyle(stride_time_s=120.0 / cadence, stride_time_cv=float(rng.uniform(0.015, 0.03)),
                     scale=scale, offset=offset, stride_scale_sd=float(rng.uniform(0.02, 0.04)),
                     stride_offset_sd=float(np.radians(rng.uniform(0.4, 1.0))),
                     walkway_m=float(rng.uniform(8.0, 12.0)), lengths_per_bout=int(rng.integers(2, 5)),
                     stand_s=(3.0, 6.0), turn_strides=float(rng.uniform(1.5, 2.2)))
    return gait, cadence


def _draw_protocol_style(rng):
    """Draw how the subject performs the calibration protocol (:class:`ProtocolStyle`)."""
    return ProtocolStyle(
        abduction_rad=float(np.radians(rng.uniform(18, 32))),
        abduction_rep_s=float(rng.uniform(1.5, 1.9)),
        abduction_flexion_share=float(rng.uniform(0.03, 0.2)),
        abduction_rotation_share=float(rng.uniform(-0.15, 0.15)),
        abduction_knee_rad=float(np.radians(rng.uniform(1, 5))),
        weight_shift_rad=float(np.radians(rng.uniform(2, 4))),
        bow_rad=float(np.radians(rng.uniform(30, 50))),
        bow_rep_s=float(rng.uniform(1.7, 2.1)),
        bow_twist_rad=float(np.radians(rng.uniform(-4, 4))),
        # With both feet down, knees straight and the thighs still, the pelvis can only turn
        # about the line through the hip centres; obliquity δ lifts one hip by ~0.09 m·δ,
        # which only unlocking one knee allows (leg shortening ~ l_t·l_s·k²/(2L): 1.4 mm at
        # 6°), so a straight-knee bow has |δ| ≲ 0.6° (±2° lifted a foot 5 mm off the floor).
        bow_obliquity_rad=float(np.radians(0.3 * rng.uniform(-2, 2))),
        sway_ap_rad=float(np.radians(rng.uniform(0.2, 0.4))),
        sway_ml_rad=float(np.radians(rng.uniform(0.1, 0.25))),
        sway_twist_rad=float(np.radians(rng.uniform(0.1, 0.3))),
        # Squat habits (drawn last, so every earlier draw of a seed is unchanged).
        squat_knee_rad=float(np.radians(rng.uniform(50, 80))),
        squat_rep_s=float(rng.uniform(2.0, 2.6)),
        squat_shank_share=float(rng.uniform(0.33, 0.45)),
        squat_pelvis_share=float(rng.uniform(0.2, 0.5)),
        squat_knees_out_share=float(rng.uniform(-0.1, 0.25)),
        squat_leg_deviation=tuple(float(v) for v in rng.normal(0.0, 0.05, 2)),
        squat_pelvis_obliquity_rad=float(np.radians(rng.uniform(-2, 2))),
        squat_pelvis_twist_rad=float(np.radians(rng.uniform(-3, 3))),
        knee_tibial_rotation_share=float(rng.uniform(0.05, 0.15)),
        knee_varus_share=float(rng.uniform(-0.01, 0.03)),
    )
