"""Analytic calibration protocol for tests and examples (plain numpy, no simulator needed).

Every segment rotates about a fixed world axis through its proximal joint centre, so
angular velocity and specific force are exact closed forms: the leg segments about
world x (hip abduction, knee straight, ankle locked), the pelvis about world y through
the hip centres (trunk bow). The static posture has every segment frame parallel to
world (z up, x forward). Units: s, rad, rad/s, m/s², m. Sensor frames are given by
``mounting[seg]`` = ``q_segment_sensor``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from imu_driver.rotations import Rotation

from .anatomical import GRAVITY_M_S2, PHASE_STATIC, PHASE_STATIC_END, PHASE_TRUNK_BOW, abduction_phase

# Sensor position relative to the joint centre the segment rotates about (m, segment frame).
SENSOR_OFFSET_M = {
    "pelvis": np.array([-0.12, 0.0, 0.10]),
    "thigh_r": np.array([0.06, -0.05, -0.20]), "thigh_l": np.array([0.06, 0.05, -0.20]),
    "shank_r": np.array([0.05, -0.02, -0.65]), "shank_l": np.array([0.05, 0.02, -0.65]),
    "foot_r": np.array([0.10, 0.0, -0.88]), "foot_l": np.array([0.10, 0.0, -0.88]),
}


@dataclass
class SyntheticProtocol:
    t: np.ndarray
    segments: tuple
    gyro: dict
    accel: dict
    mounting: dict
    phases: dict = field(default_factory=dict)   # name -> (start_s, end_s) of the movement itself
    rate_hz: float = 100.0


def random_mounting(rng, max_angle_deg=30.0, permute=True) -> Rotation:
    """A random q_segment_sensor: axis permutation/sign flip times ±max_angle_deg per axis."""
    small = Rotation.from_euler("xyz", rng.uniform(-max_angle_deg, max_angle_deg, 3), degrees=True)
    if not permute:
        return small
    base = Rotation.from_matrix(_random_signed_permutation(rng))
    return base * small


def _random_signed_permutation(rng):
    while True:
        m = np.zeros((3, 3))
        m[np.arange(3), rng.permutation(3)] = rng.choice([-1.0, 1.0], 3)
        if np.linalg.det(m) > 0:
            return m


def _one_sided(tau, duration, reps, amplitude):
    """Angle, rate, acceleration of amplitude*(1-cos)/2 with ``reps`` cycles over ``duration``."""
    w = 2.0 * np.pi * reps / duration
    inside = (tau >= 0) & (tau <= duration)
    ang = np.where(inside, amplitude * (1 - np.cos(w * tau)) / 2, 0.0)
    rate = np.where(inside, amplitude * w * np.sin(w * tau) / 2, 0.0)
    acc = np.where(inside, amplitude * w * w * np.cos(w * tau) / 2, 0.0)
    return ang, rate, acc


def make_protocol(segments, mounting: dict, rate_hz=100.0, static_s=5.0, move_s=6.0, pause_s=2.0,
                  end_s=3.0, abduction_deg=25.0, bow_deg=40.0, reps=3, gyro_noise=0.0, accel_noise=0.0,
                  gyro_bias=None, seed=0, order=None) -> SyntheticProtocol:
    """Exact sensor signals for the protocol ``static, abduction_r, abduction_l, trunk_bow, static_end``.

    ``gyro_noise`` (rad/s) and ``accel_noise`` (m/s²) are white-noise standard
    deviations; ``gyro_bias`` seg → (3,) rad/s constant bias. ``order`` overrides
    the order of the functional phases.
    """
    rng = np.random.default_rng(seed)
    segments = tuple(segments)
    movements = order or [p for p in (abduction_phase("r"), abduction_phase("l"), PHASE_TRUNK_BOW)
                          if (p == PHASE_TRUNK_BOW and "pelvis" in segments)
                          or (p != PHASE_TRUNK_BOW and any(s.endswith(p[-2:]) for s in segments))]
    total = static_s + len(movements) * (move_s + pause_s) + end_s
    t = np.arange(int(round(total * rate_hz))) / rate_hz
    phases = {PHASE_STATIC: (0.0, static_s)}
    start = {}
    t0 = static_s
    for name in movements:
        start[name] = t0
        phases[name] = (t0, t0 + move_s)
        t0 += move_s + pause_s
    phases[PHASE_STATIC_END] = (t0, total)
    up = np.array([0.0, 0.0, 1.0])
    out = SyntheticProtocol(t=t, segments=segments, gyro={}, accel={}, mounting=dict(mounting),
                            phases=phases, rate_hz=rate_hz)
    for seg in segments:
        if seg == "pelvis":
            name, axis, amp = PHASE_TRUNK_BOW, np.array([0.0, 1.0, 0.0]), np.radians(bow_deg)
        else:
            side = seg[-1]
            name, axis = abduction_phase(side), np.array([1.0, 0.0, 0.0])
            amp = np.radians(abduction_deg) * (-1.0 if side == "r" else 1.0)
        if name in start:
            ang, rate, acc = _one_sided(t - start[name], move_s, reps, amp)
        else:
            ang = rate = acc = np.zeros_like(t)
        world_seg = Rotation.from_rotvec(ang[:, None] * axis)
        p = world_seg.apply(SENSOR_OFFSET_M[seg])               # sensor position from the joint
        k_x_p = np.cross(axis, p)
        a_world = acc[:, None] * k_x_p + (rate ** 2)[:, None] * np.cross(axis, k_x_p)
        f_world = a_world + GRAVITY_M_S2 * up
        sensor_world = (world_seg * mounting[seg]).inv()
        out.accel[seg] = sensor_world.apply(f_world)
        out.gyro[seg] = mounting[seg].inv().apply(rate[:, None] * axis)   # fixed axis: body rate = rate*axis
        if gyro_noise:
            out.gyro[seg] = out.gyro[seg] + rng.normal(0.0, gyro_noise, out.gyro[seg].shape)
        if accel_noise:
            out.accel[seg] = out.accel[seg] + rng.normal(0.0, accel_noise, out.accel[seg].shape)
        if gyro_bias is not None and seg in gyro_bias:
            out.gyro[seg] = out.gyro[seg] + np.asarray(gyro_bias[seg])
    return out
