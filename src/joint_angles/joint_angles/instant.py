"""One instant's joint angles, compiled: the step the live and offline paths share.

:func:`instant` takes one instant's segment quaternions (any norm), runs the heading step of
:mod:`joint_angles.heading`, then decomposes every joint, differentiates its angles and gives
each published angle its 1-sigma. The node calls it once per published instant
(:meth:`joint_angles.core.JointAngleEstimator.update_wxyz`), :func:`run_instants` calls it
over a recording, so live and reprocessed angles are the same numbers. Scalars and
preallocated arrays only: no numpy temporaries or ``Rotation`` per instant.

Conventions (the contract's, :mod:`marcha_common.contract`): a joint's rotation
``R = q_prox* ⊗ q_dist`` (distal frame in the proximal one) is the intrinsic y-x'-z''
Cardan sequence ``R = Ry(a) · Rx(b) · Rz(c)``, whose matrix entries are

* ``R02 = sin a cos b``, ``R22 = cos a cos b`` → ``a = atan2(R02, R22)``;
* ``R12 = -sin b`` and ``hypot(R02, R22) = cos b`` (``|b| <= 90°``) → ``b = atan2(-R12, cos b)``;
* ``R10 = cos b sin c``, ``R11 = cos b cos c`` → ``c = atan2(R10, R11)``;
* at gimbal lock (``cos b <= GIMBAL_COS``) only ``a ∓ c`` is defined: ``c = 0`` and
  ``a = atan2(-R20, R00)`` (as ``scipy``'s ``as_euler`` does).

The clinical angles are these times per-joint signs (``joint_signs``, derived from the
contract by :class:`joint_angles.core.JointAngleEstimator` and checked against it there).
Their rates follow from ``omega = a'·y + b'·Ry(a)·x + c'·Ry(a)·Rx(b)·z`` for the distal
segment's angular velocity ``omega`` relative to the proximal one, in the proximal frame:
``c' = (wx sin a + wz cos a) / cos b``, ``b' = wx cos a - wz sin a``, ``a' = wy + c' sin b``
(:func:`marcha_common.contract.joint_angle_rates`).

Compiled with ``numba.njit(cache=True)`` (IEEE semantics, no fastmath) when numba is
installed, else the same functions run as plain Python. The readable reference they are
tested against is ``test/angles_reference.py`` (the contract's own functions on scipy
Rotations, after the readable heading chain of ``test/heading_reference.py``).

Arrays besides those of :mod:`joint_angles.heading` (S segments, K joints, J published
angles): ``joint_signs`` (K, 3) float64, the contract's sign of a, b, c per joint; ``out``
(J, ``OUT_SIZE``) int64, per published angle the ``OUT_*`` columns; the scratch arrays
``q`` (S, 4), ``good`` (S,) bool, ``corrected`` (S, 4), ``rel`` (K, 4), ``w_rel`` (K, 3),
``head_var`` (S,), overwritten at every instant.
"""
from __future__ import annotations

import math

import numpy as np

from joint_angles import heading as _heading

__all__ = ["OUT_JOINT", "OUT_COMP", "OUT_PROX", "OUT_DIST", "OUT_FLEX", "OUT_HIP2", "OUT_SIZE",
           "GIMBAL_COS", "MIN_NORM", "cardan_yxz", "cardan_rates", "instant", "run_instants"]

# columns of ``out``
OUT_JOINT = 0   # the joint (row of ``rel``) the angle belongs to
OUT_COMP = 1    # 0 flexion (a), 1 adduction (b), 2 rotation (c)
OUT_PROX = 2    # proximal segment index
OUT_DIST = 3    # distal segment index
OUT_FLEX = 4    # the published column of the same joint's flexion
OUT_HIP2 = 5    # 1: a hip whose proximal segment is not the pelvis (both headings count)
OUT_SIZE = 6

GIMBAL_COS = 1e-7   # cos b at or below this: gimbal lock (|b| within ~1e-7 rad of 90°)
MIN_NORM = 1e-6     # a quaternion norm at or below this is no orientation

_jit = _heading.jit


@_jit
def cardan_yxz(w, x, y, z):
    """Intrinsic y-x'-z'' Cardan angles (a, b, c), rad, of the unit quaternion w,x,y,z.

    ``R = Ry(a) Rx(b) Rz(c)``, ``|b| <= pi/2``; at gimbal lock ``c = 0`` (module docstring).
    """
    r02 = 2.0 * (x * z + w * y)
    r22 = 1.0 - 2.0 * (x * x + y * y)
    r12 = 2.0 * (y * z - w * x)
    cos_b = math.hypot(r02, r22)
    b = math.atan2(-r12, cos_b)
    if cos_b <= GIMBAL_COS:
        r00 = 1.0 - 2.0 * (y * y + z * z)
        r20 = 2.0 * (x * z - w * y)
        return math.atan2(-r20, r00), b, 0.0
    r10 = 2.0 * (x * y + w * z)
    r11 = 1.0 - 2.0 * (x * x + z * z)
    return math.atan2(r02, r22), b, math.atan2(r10, r11)


@_jit
def cardan_rates(a, b, wx, wy, wz):
    """Rates (a', b', c'), rad/s, of the Cardan angles ``a``, ``b`` (rad) for the relative
    angular velocity ``wx, wy, wz`` (rad/s, proximal frame); cos b is never exactly 0 for a
    float ``|b| <= pi/2``, so near gimbal lock c' is large, not a division error."""
    ca, sa = math.cos(a), math.sin(a)
    dc = (wx * sa + wz * ca) / math.cos(b)
    db = wx * ca - wz * sa
    da = wy + dc * math.sin(b)
    return da, db, dc


@_jit
def _normalise(raw_q, q, good):
    """Unit quaternions ``q`` (S, 4) of ``raw_q`` (S, 4, any norm) and which are usable (``good``):
    a finite norm above ``MIN_NORM``."""
    for s in range(raw_q.shape[0]):
        w, x, y, z = raw_q[s, 0], raw_q[s, 1], raw_q[s, 2], raw_q[s, 3]
        n = math.sqrt(w * w + x * x + y * y + z * z)
        good[s] = math.isfinite(n) and n > MIN_NORM
        if good[s]:
            q[s, 0], q[s, 1], q[s, 2], q[s, 3] = w / n, x / n, y / n, z / n
        else:
            q[s, :] = 0.0


@_jit
def _angle_sigma(j, angles, incl, head_var, out, default_var, enabled):
    """1-sigma (rad) of the valid published angle ``j``: the inputs' inclination errors
    (``incl`` rad, NaN or negative: ``default_var`` rad²) and, off the flexion, the relative
    heading error, which enters rotation ~1:1 and adduction ~sin(flexion):1."""
    s_incl2 = 0.0
    for seg in (out[j, OUT_PROX], out[j, OUT_DIST]):
        v = incl[seg]
        s_incl2 += v * v if math.isfinite(v) and v >= 0.0 else default_var
    comp = out[j, OUT_COMP]
    if comp == 0:
        return math.sqrt(s_incl2)
    # Heading error of distal vs proximal (both referenced to the pelvis); off: unknown.
    s_head = math.sqrt(head_var[out[j, OUT_DIST]]) if enabled else math.inf
    if out[j, OUT_HIP2] != 0:
        s_head = math.hypot(s_head, math.sqrt(head_var[out[j, OUT_PROX]]))
    gain = 1.0 if comp == 2 else abs(math.sin(angles[out[j, OUT_FLEX]]))
    x = gain * s_head
    return math.sqrt(s_incl2 + x * x)


@_jit
def _joint_outputs(rel, w_rel, head_var, incl, joint_signs, out, default_var, enabled,
                   angles, sigma, valid, velocity):
    """The published angles, rates, validity and 1-sigma of one instant from the joints'
    relative rotations ``rel`` (NaN rows: not computable) and angular velocities ``w_rel``."""
    n_joint = rel.shape[0]
    triple = np.empty((n_joint, 3))
    rate = np.empty((n_joint, 3))
    for k in range(n_joint):
        if rel[k, 0] != rel[k, 0]:
            triple[k, :] = math.nan
            rate[k, :] = math.nan
            continue
        a, b, c = cardan_yxz(rel[k, 0], rel[k, 1], rel[k, 2], rel[k, 3])
        da, db, dc = cardan_rates(a, b, w_rel[k, 0], w_rel[k, 1], w_rel[k, 2])
        triple[k, 0], triple[k, 1], triple[k, 2] = joint_signs[k, 0] * a, joint_signs[k, 1] * b, joint_signs[k, 2] * c
        rate[k, 0], rate[k, 1], rate[k, 2] = joint_signs[k, 0] * da, joint_signs[k, 1] * db, joint_signs[k, 2] * dc
    for j in range(out.shape[0]):
        k, comp = out[j, OUT_JOINT], out[j, OUT_COMP]
        angles[j] = triple[k, comp]
        velocity[j] = rate[k, comp]
        valid[j] = rel[k, 0] == rel[k, 0]
    for j in range(out.shape[0]):
        sigma[j] = _angle_sigma(j, angles, incl, head_var, out, default_var, enabled) if valid[j] else math.nan


@_jit
def instant(stamp_s, raw_q, incl, omega, fstate, fparams, seg_heading, clock, counters, last_good,
            link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis, cfg,
            joint_signs, out, default_var, q, good, corrected, rel, w_rel, head_var,
            angles, sigma, valid, velocity):
    """Compute one instant: heading-correct the segments, then every published angle.

    Parameters
    ----------
    stamp_s : float
        Sample time, s.
    raw_q : ndarray of float64, shape (S, 4)
        ``q_world_segment`` per segment, w,x,y,z, any norm; NaN (or a norm <= ``MIN_NORM``):
        not available.
    incl : ndarray of float64, shape (S,)
        1-sigma inclination error (rad) of each input; NaN or negative: ``default_var``.
    omega : ndarray of float64, shape (S, 3)
        Angular velocity (rad/s) of each segment in its own frame (NaN: not known).
    fstate, fparams, seg_heading, clock, counters, last_good, link_prox, link_dist, link_parent, link_hip,
    seg_link, joint_prox, joint_dist, pelvis, cfg
        The heading filters' state (updated in place), the chain and the settings, as
        :func:`joint_angles.heading.instant_step` takes them.
    joint_signs : ndarray of float64, shape (K, 3)
        The contract's sign of each Cardan angle per joint.
    out : ndarray of int64, shape (J, OUT_SIZE)
        The published angles (``OUT_*`` columns).
    default_var : float
        Inclination variance (rad²) of an input without its own.
    q, good, corrected, rel, w_rel, head_var
        Scratch (module docstring), overwritten.
    angles, sigma, velocity : ndarray of float64, shape (J,)
        Out: angles (rad), their 1-sigma (rad) and rates (rad/s, NaN: no gyro); NaN where not
        valid.
    valid : ndarray of bool, shape (J,)
        Out: both segments of the angle's joint available.
    """
    _normalise(raw_q, q, good)
    _heading.instant_step(stamp_s, q, good, omega, fstate, fparams, seg_heading, clock, counters, last_good,
                          link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis,
                          cfg, corrected, rel, w_rel, head_var)
    _joint_outputs(rel, w_rel, head_var, incl, joint_signs, out, default_var, cfg[_heading.CFG_ENABLED] != 0.0,
                   angles, sigma, valid, velocity)


@_jit
def run_instants(stamps, raw_q, incl, omega, fstate, fparams, seg_heading, clock, counters, last_good,
                 link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis, cfg,
                 joint_signs, out, default_var, q, good, corrected, rel, w_rel, head_var,
                 angles, sigma, valid, velocity):
    """Run :func:`instant` over N instants (the same arguments with a leading N axis on
    ``stamps``, ``raw_q``, ``incl``, ``omega`` and on the outputs ``angles``, ``sigma``,
    ``valid``, ``velocity``; one set of scratch arrays)."""
    for i in range(stamps.shape[0]):
        instant(stamps[i], raw_q[i], incl[i], omega[i], fstate, fparams, seg_heading, clock, counters, last_good,
                link_prox, link_dist, link_parent, link_hip, seg_link, joint_prox, joint_dist, pelvis, cfg,
                joint_signs, out, default_var, q, good, corrected, rel, w_rel, head_var,
                angles[i], sigma[i], valid[i], velocity[i])
