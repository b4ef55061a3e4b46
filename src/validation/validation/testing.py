"""Synthetic walking signals with known answers, for tests and benchmarks (numpy only).

Not a body model (``imu_driver.simulation`` is): sagittal angles follow the normative
curves of :func:`validation.gait.normative_curve` stride by stride, with stride
duration and amplitude varying from stride to stride (so a one-stride shift is a
worse match than the true alignment, as in real gait), after a standing start.
The shank's sagittal angular velocity is the derivative of its inclination
``hip_flexion − knee_flexion`` (pelvis upright), seen by a gyroscope mounted with an
arbitrary rotation.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from validation.gait import normative_curve

__all__ = ["SyntheticWalk", "synthetic_walk"]


class SyntheticWalk:
    """``t`` (N,) s; ``angles`` joint → (N,) rad; ``ic_s`` true initial contacts per side;
    ``gyro`` segment → (N, 3) rad/s in the sensor frame."""

    def __init__(self, t, angles, ic_s, gyro):
        self.t, self.angles, self.ic_s, self.gyro = t, angles, ic_s, gyro


def synthetic_walk(*, rate_hz=100.0, stand_s=3.0, strides=20, stride_s=1.1, stride_sd_s=0.04,
                   amplitude_sd=0.06, t0=0.0, seed=0) -> SyntheticWalk:
    """A standing start then ``strides`` strides of both legs (left half a stride later)."""
    rng = np.random.default_rng(seed)
    durations = np.clip(rng.normal(stride_s, stride_sd_s, strides + 1), 0.7 * stride_s, 1.3 * stride_s)
    amps = np.clip(rng.normal(1.0, amplitude_sd, (strides + 1, 5)), 0.7, 1.3)
    ic_r = t0 + stand_s + np.concatenate([[0.0], np.cumsum(durations[:-1])])
    total = ic_r[-1] + durations[-1] + 1.0
    t = t0 + np.arange(int(round((total - t0) * rate_hz))) / rate_hz
    angles, ics = {}, {}
    for side, shift in (("r", 0.0), ("l", 0.5)):
        ic = ic_r[:-1] + shift * durations[:-1]
        ics[side] = np.append(ic, ic[-1] + durations[len(ic) - 1])  # the walk ends on a contact too
        k = np.clip(np.searchsorted(ic, t, side="right") - 1, 0, len(ic) - 1)
        dur = durations[k]
        phase = (t - ic[k]) / dur * 100.0
        walking = (t >= ic[0]) & (t < ic[-1] + dur[-1])
        # Before the first contact: standing, each joint at its 0 % value (blend over 0.3 s).
        phase = np.where(walking, np.clip(phase, 0, 100), 0.0)
        for c, name in enumerate(("hip_flexion", "knee_flexion", "ankle_dorsiflexion")):
            _, deg = normative_curve(name, phase)
            base = normative_curve(name, np.zeros(1))[1][0]
            deg = base + (deg - base) * amps[k, c]
            angles[f"{name}_{side}"] = np.radians(np.where(walking, deg, base))
        ph = 2 * np.pi * phase / 100.0
        angles[f"hip_adduction_{side}"] = np.radians(np.where(walking, 5.0 * amps[k, 3] * np.sin(ph + 0.3), 0.0))
        angles[f"hip_rotation_{side}"] = np.radians(np.where(walking, 4.0 * amps[k, 4] * np.sin(ph - 0.8), 0.0))
    gyro = {}
    for side in ("r", "l"):
        incl = angles[f"hip_flexion_{side}"] - angles[f"knee_flexion_{side}"]
        omega = np.gradient(incl, t)
        mount = Rotation.from_rotvec(rng.normal(0, 1.0, 3))
        # Segment frame: y left, forward shank rotation (distal end forward) is about −y.
        body = np.column_stack([np.zeros_like(omega), -omega, np.zeros_like(omega)])
        gyro[f"shank_{side}"] = mount.inv().apply(body) + rng.normal(0, 0.02, (t.size, 3))
    return SyntheticWalk(t, angles, ics, gyro)
