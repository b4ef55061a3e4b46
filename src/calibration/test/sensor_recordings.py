"""Analytic calibration recordings of a board turned between still poses on a table (shared by the
sensor-calibration tests): the rolling routine, and a six-face routine that never turns about y."""
import numpy as np

from calibration.sensor_model import GRAVITY_M_S2
from marcha_common.rotations import Rotation

G = GRAVITY_M_S2
EX, EY, EZ = np.eye(3)
ROLLS = [np.pi / 2 * EX] * 4 + [np.pi / 2 * EY] * 5 + [np.pi / 2 * EZ] * 4      # the README's routine
# An old-style six-face routine whose turns never rotate about the board's y axis: z_up -(x)-> y_up
# -(z)-> x_up -(z)-> y_down -(z)-> x_down -(180° about (x+z)/√2)-> z_down.
NO_Y_TURN = [np.pi / 2 * EX, np.pi / 2 * EZ, np.pi / 2 * EZ, np.pi / 2 * EZ, np.pi * (EX + EZ) / np.sqrt(2)]


def min_jerk(n: int, dt: float):
    """Minimum-jerk profile of a turn sampled at ``n`` inner points ``dt`` s apart: the share
    of the turn done ``s`` (n,) and its rate ``ds`` (n,) 1/s."""
    u = np.arange(1, n + 1) / (n + 1)
    return u ** 3 * (10 + u * (-15 + 6 * u)), 30 * u ** 2 * (1 - u) ** 2 / ((n + 1) * dt)


def hold(quats, rates, pose, n: int) -> None:
    """Append ``n`` samples of the board still at ``pose`` to the trajectory blocks."""
    quats.append(np.repeat(pose.as_quat()[None], n, 0))
    rates.append(np.zeros((n, 3)))


def readings(quats, rates, dt, A, offset, Gm, bias, rng, accel_noise, gyro_noise):
    """What a board turned along ``quats`` (blocks of (n, 4) board-in-world quaternions) at the
    body rates ``rates`` (blocks of (n, 3) rad/s), sampled ``dt`` s apart, reads without
    calibration: ``(t, accel, gyro)`` with ``A``, ``offset``, ``Gm``, ``bias`` applied and
    white noise of ``accel_noise`` m/s² and ``gyro_noise`` rad/s."""
    board = Rotation.from_quat(np.vstack(quats))
    w_true = np.vstack(rates)
    t = np.arange(len(board)) * dt
    accel = board.inv().apply([0.0, 0.0, G]) @ A.T + offset + rng.normal(0, accel_noise, (t.size, 3))
    gyro = w_true @ Gm.T + bias + rng.normal(0, gyro_noise, w_true.shape)
    return t, accel, gyro


def board(rng):
    """A board at the datasheet limits: scales ±3 %, cross-axis ±2 % (accelerometer and gyro)."""
    off = ~np.eye(3, dtype=bool)
    A = np.diag(1 + rng.uniform(-0.03, 0.03, 3)) + rng.uniform(-0.02, 0.02, (3, 3)) * off
    Gm = np.diag(1 + rng.uniform(-0.03, 0.03, 3)) + rng.uniform(-0.02, 0.02, (3, 3)) * off
    return A, rng.uniform(-0.5, 0.5, 3), Gm, rng.uniform(-0.1, 0.1, 3)


def recording(body_turns, A, offset, Gm, bias, rng, tilt_deg=0.7, still_s=3.0, turn_s=1.5, rate=100.0,
               accel_noise=0.02, gyro_noise=0.001):
    """Board still, then turned by each body-frame rotation vector of ``body_turns`` in turn (constant
    axis, minimum-jerk profile), still after each; every still pose tilted ~``tilt_deg`` off its
    nominal one (random horizontal axis, a hand on a table). True rates are the analytic rates of the
    constant-axis turns between the tilted poses. Returns ``(t, accel, gyro)`` at nominal scale (the
    board's ``A``, ``offset``, ``Gm``, ``bias`` applied, white noise)."""
    nominal = [Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))]
    for rv in body_turns:
        nominal.append(nominal[-1] * Rotation.from_rotvec(rv))
    poses = [Rotation.from_rotvec(np.radians(tilt_deg) * np.append(rng.normal(size=2) / np.sqrt(2), 0.0)) * p
             for p in nominal]
    dt, n_still, n_turn = 1.0 / rate, int(still_s * rate), int(turn_s * rate)
    quats, rates = [], []
    for i, pose in enumerate(poses):
        hold(quats, rates, pose, n_still)
        if i + 1 < len(poses):
            rel = (pose.inv() * poses[i + 1]).as_rotvec()
            angle = np.linalg.norm(rel)
            if rel @ body_turns[i] < 0:                   # a half turn: keep the intended sense
                rel = rel * (angle - 2 * np.pi) / angle
            s, ds = min_jerk(n_turn, dt)
            quats.append((pose * Rotation.from_rotvec(np.outer(s, rel))).as_quat())
            rates.append(np.outer(ds, rel))
    return readings(quats, rates, dt, A, offset, Gm, bias, rng, accel_noise, gyro_noise)
