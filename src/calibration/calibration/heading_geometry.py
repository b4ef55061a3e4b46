"""Rotation geometry of the calibration: gravity alignment, horizontal axes, gyro integration, heading means.

Plain numpy/scipy.
"""
from __future__ import annotations

import numpy as np

from marcha_common.rotations import Rotation, align_vectors, quat_mul_values


def gravity_alignment(accel_window: np.ndarray) -> tuple:
    """Compute the minimal rotation (eq. 13) taking the mean accelerometer direction to z.

    The heading of the resulting gravity-aligned frame ``G`` is that of the sensor.

    Parameters
    ----------
    accel_window : ndarray, shape (M, 3)
        Specific force of a still sensor in the sensor frame, m/s².

    Returns
    -------
    q_G_sensor : Rotation
        Orientation of the sensor in ``G``.
    f : ndarray, shape (3,)
        Mean of the unit accelerometer vectors, sensor frame.
    """
    u = accel_window / np.linalg.norm(accel_window, axis=1, keepdims=True)
    f = u.mean(axis=0)
    f /= np.linalg.norm(f)
    return align_vectors(np.array([0.0, 0.0, 1.0]), f), f


def horizontal_axis(omega_g: np.ndarray) -> tuple:
    """Find the axis of a back-and-forth rotation from angular velocity in a gravity-aligned frame.

    Projects on xy, weights each sample with ``‖ω_xy‖`` (eq. 15) and averages the doubled
    angles as unit vectors (the axis sign flips with the direction of motion).

    Parameters
    ----------
    omega_g : ndarray, shape (M, 3)
        Angular velocity in ``G``, rad/s.

    Returns
    -------
    psi : float
        Axis angle from the ``G`` x axis, rad, modulo π.
    consistency : float
        Weighted resultant length, in [0, 1].
    """
    v = omega_g[:, :2]
    w = np.linalg.norm(v, axis=1)
    theta = np.arctan2(v[:, 1], v[:, 0])
    z = np.sum(w * np.exp(2j * theta))
    total = float(np.sum(w))
    if total <= 0.0:
        return 0.0, 0.0
    return float(np.angle(z) / 2.0), float(np.abs(z) / total)


def _axis_elevation_deg(omega_g):
    """Elevation (deg) above the horizontal of the principal axis of ω (weighted by |ω|²)."""
    s = omega_g.T @ omega_g
    vals, vecs = np.linalg.eigh(s)
    axis = vecs[:, -1]
    return float(np.degrees(np.arcsin(min(1.0, abs(axis[2])))))


def relative_heading(omega_g_proximal: np.ndarray, omega_g_distal: np.ndarray, gate_deg: float = 10.0) -> tuple:
    """Compute the heading of the distal ``G`` frame relative to the proximal one (thesis eqs. 14-15, Favre 2009).

    Per sample the signed angle from the proximal's horizontal ω to the distal's (eq. 14) is
    averaged with eq. 15's weight, the proximal's ``‖ω_xy‖``, as unit vectors (no mean of
    signed angles); samples more than ``gate_deg`` from that mean (one joint moving on its
    own) are then left out and the mean taken again.

    Parameters
    ----------
    omega_g_proximal, omega_g_distal : ndarray, shape (M, 3)
        Each sensor's angular velocity in its own gravity-aligned frame, rad/s, while the two
        segments turn together (knee straight).
    gate_deg : float, optional
        Largest deviation from the first mean of a sample kept, degrees.

    Returns
    -------
    delta : float
        Distal heading minus proximal heading, rad (``h_distal = h_proximal + delta``).
    consistency : float
        Weighted resultant length over all samples, in [0, 1].
    """
    a = omega_g_proximal[:, 0] + 1j * omega_g_proximal[:, 1]
    b = omega_g_distal[:, 0] + 1j * omega_g_distal[:, 1]
    ok = (np.abs(a) > 0) & (np.abs(b) > 0)
    a, b = a[ok], b[ok]
    if a.size == 0:
        return 0.0, 0.0
    unit = (b * np.conj(a)) / (np.abs(b) * np.abs(a))
    w = np.abs(a)
    z = np.sum(w * unit)
    # Samples where the distal segment turns on its own (the knee or ankle settling while
    # the hip is nearly still) give angles far from the rest: drop them and average again.
    for _ in range(2):
        keep = np.abs(np.angle(unit * np.exp(-1j * np.angle(z)))) <= np.radians(gate_deg)
        if not np.any(keep):
            break
        z = np.sum(w[keep] * unit[keep])
    return float(np.angle(z)), float(np.abs(np.sum(w * unit)) / np.sum(w))


def spatial_rates(t, omega) -> tuple:
    """Express the angular velocity in the frame the sensor had at the window start.

    Two segments that turn together have the same angular velocity in a common fixed frame,
    whatever their relative orientation: comparing body rates instead assumes that relative
    orientation is the static one, which a bent knee, the stance leg's lean carried into the
    foot or the hip rotation mixed into an abduction break at second order.

    Parameters
    ----------
    t : ndarray, shape (M,)
        Sample times, s.
    omega : ndarray, shape (M, 3)
        Bias-corrected angular velocity in the sensor frame, rad/s, over a movement that
        starts and ends in the same pose (:func:`_integrate_gyro`).

    Returns
    -------
    rates : ndarray, shape (M, 3)
        Angular velocity in the start frame, rad/s.
    orientation : Rotation, M
        Orientation history, start frame from sensor.
    """
    r = _integrate_gyro(t, omega)
    return r.apply(omega), r


def _integrate_gyro(t, omega, returns=True):
    """Orientation (Rotation, M) of a sensor relative to its first sample from body rates (M, 3) rad/s.

    With ``returns`` the movement is taken to end in the pose it started from (the
    protocol's movements start and end standing still): the residual bias that would
    leave the integrated end pose off the start pose (rotation vector / duration) is
    removed and the rates integrated again.
    """
    if returns and t.size > 2:
        drift = _integrate_gyro(t, omega, returns=False)[-1].as_rotvec() / (t[-1] - t[0])
        omega = omega - drift
    dt = np.diff(t)
    mid = 0.5 * (omega[1:] + omega[:-1])
    steps = Rotation.from_rotvec(mid * dt[:, None]).as_quat()
    q = np.empty((t.size, 4))
    q[0] = (0.0, 0.0, 0.0, 1.0)
    x, y, z, w = 0.0, 0.0, 0.0, 1.0
    for k in range(t.size - 1):
        bx, by, bz, bw = steps[k]
        w, x, y, z = quat_mul_values((w, x, y, z), (bw, bx, by, bz))
        q[k + 1] = (x, y, z, w)
    return Rotation.from_quat(q)


def _wrap(a):
    return float(np.angle(np.exp(1j * a)))


def _weighted_heading(headings, weights):
    """Weighted least-squares heading (rad) of several estimates: the weighted mean of unit vectors."""
    return float(np.angle(np.sum(np.asarray(weights) * np.exp(1j * np.asarray(headings)))))
