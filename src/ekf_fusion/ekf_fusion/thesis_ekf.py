"""The thesis's ``EKF_QUATERNION`` (Anexos, MATLAB listing) reproduced as published.

For the benchmark's reference row only; do not use it for anything else. Kept as written:

* ``H`` is the third *column* of ``R(q)`` while ``A`` (``q̇ = ½ q ⊗ (0, ω)``) makes ``q``
  rotate sensor → world, whose gravity direction in the sensor frame is the third *row*:
  every correction pulls towards the mirror-image tilt;
* ``J`` is the Jacobian of that ``H`` (as in the listing, which differs in row 2 from the
  printed text);
* ``r`` is multiplied by 1000 when the sensor looks *still* (the opposite of the usual
  intent), and that test compares ``|Acc|`` with 1 before converting to g, so with m/s²
  input it never fires;
* first-order prediction ``A = I + dt/2·Ω(ω)``, ``P = (I − KJ)P``, ``GRAVITY = 9.78``.

The listing takes ``X, P, q, r, TH_GYRO, TH_ACC`` as inputs and the thesis does not state
the values used; the defaults here (identity start, ``P = I``, ``q = 1e-4``,
``r = 1e-2``, thresholds 0.05 rad/s and 0.05) are stated choices, not the thesis's.
Gyro in rad/s, accelerometer in m/s² (what the listing's unit conversion expects).
"""
from __future__ import annotations

import numpy as np

__all__ = ["ThesisEkf", "run_thesis_filter", "ekf_quaternion"]


def ekf_quaternion(gyro, acc, x, p, dt, q, r, th_gyro, th_acc):
    """One call of the listing's ``[X,P] = EKF_QUATERNION(Gyro,Acc,X,P,dt,q,r,TH_GYRO,TH_ACC)``.

    ``x`` (4,) w,x,y,z; ``p`` (4,4). Returns the new ``(x, p)``.
    """
    gravity = 9.78  # Mexico City
    gyro = np.asarray(gyro, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if np.linalg.norm(gyro) < th_gyro and abs(np.linalg.norm(acc) - 1.0) < th_acc:
        r = r * 1000.0
    acc = acc / gravity
    wx, wy, wz = gyro
    a = (dt / 2.0) * np.array([[2.0 / dt, -wx, -wy, -wz],
                               [wx, 2.0 / dt, wz, -wy],
                               [wy, -wz, 2.0 / dt, wx],
                               [wz, wy, -wx, 2.0 / dt]])
    qm = q * np.eye(4)
    x = a @ x
    p = a @ p @ a.T + qm
    q0, q1, q2, q3 = x
    z = acc
    h = np.array([2 * q1 * q3 + 2 * q0 * q2,
                  2 * q2 * q3 - 2 * q0 * q1,
                  q0 ** 2 - q1 ** 2 - q2 ** 2 + q3 ** 2])
    j = np.array([[2 * q2, 2 * q3, 2 * q0, 2 * q1],
                  [-2 * q1, -2 * q0, 2 * q3, 2 * q2],
                  [2 * q0, -2 * q1, -2 * q2, 2 * q3]])
    y = z - h
    rm = r * np.eye(3)
    s = j @ p @ j.T + rm
    k = np.linalg.solve(s.T, (p @ j.T).T).T  # (P*J')/S
    p = (np.eye(4) - k @ j) @ p
    x = x + k @ y
    x = x / np.linalg.norm(x)
    return x, p


class ThesisEkf:
    """Stateful wrapper: ``update(t_s, gyro, accel) -> q_wxyz`` with dt from the stamps."""

    def __init__(self, q=1e-4, r=1e-2, th_gyro=0.05, th_acc=0.05, nominal_dt=0.01):
        self.q, self.r, self.th_gyro, self.th_acc = q, r, th_gyro, th_acc
        self.nominal_dt = nominal_dt
        self.x = np.array([1.0, 0.0, 0.0, 0.0])
        self.p = np.eye(4)
        self.last_t = None

    def update(self, t_s, gyro, accel):
        dt = self.nominal_dt if self.last_t is None else t_s - self.last_t
        self.last_t = t_s
        if not dt > 0.0:  # the listing has no guard; keep it from dividing by zero
            return self.x.copy()
        self.x, self.p = ekf_quaternion(gyro, accel, self.x, self.p, dt, self.q, self.r,
                                        self.th_gyro, self.th_acc)
        return self.x.copy()


def run_thesis_filter(t, gyro, accel, **kwargs):
    """(N,4) w,x,y,z from the listing's filter run over a recording (see :class:`ThesisEkf`)."""
    t = np.asarray(t, dtype=float)
    f = ThesisEkf(nominal_dt=float(np.median(np.diff(t))) if len(t) > 1 else 0.01, **kwargs)
    out = np.empty((len(t), 4))
    for i in range(len(t)):
        out[i] = f.update(t[i], gyro[i], accel[i])
    return out
