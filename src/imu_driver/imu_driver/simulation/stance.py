"""The planted foot keeps its heading: the stance window and the heading it holds.

A foot flat on the floor does not turn about the vertical: the foot progression angle is
nearly constant through mid stance, its transverse rotation (a few degrees) happening at
heel strike and at push-off (Perry J, Burnfield JM, *Gait Analysis*, 2nd ed. 2010, ch. 4
and 7 on the foot rockers; Kadaba MP et al. 1990, *J Orthop Res* 8:383, foot progression
angle; Rebula JR et al. 2013, *Gait Posture* 38:974: the foot stationary in mid stance,
the basis of zero-velocity updates). The leg turns over it. Normative joint curves
chained one on another do not know this (their transverse angles are independent means),
so the simulator solves the stance knee's tibial rotation for the foot's heading to hold
(:meth:`.motion._Motion.hold_stance_heading`), with the helpers here. No rclpy or
``*_msgs`` import. Units: rad, cycles of the gait phase.
"""
from __future__ import annotations

import numpy as np

# The hold, in cycles of the leg's own gait phase (0 = initial contact): reached in
# terminal swing (knee nearly straight) through heel strike to foot flat (92 % → 10 %),
# held to heel-off (45 %), let go through push-off into early swing (45 % → 65 %); a turn
# re-aims the foot in swing.
HOLD_RAMP_UP = (-0.08, 0.10)
HOLD_RAMP_DOWN = (0.45, 0.65)
# The stance leg turns over the planted foot by at most about this much (smooth limit,
# rad): beyond it (a sharp turn pivoting on the stance foot) the foot turns too.
MAX_STANCE_CORRECTION_RAD = np.radians(30.0)


def _smoothstep(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


def hold_window(phase):
    """Weight (0-1, C2) of the heading hold and the stance it belongs to, by gait phase.

    Parameters
    ----------
    phase : ndarray (M,)
        The leg's gait phase (cycles, 0 = its initial contact; any real).

    Returns
    -------
    weight : ndarray (M,)
        1 from foot flat to heel-off, 0 in mid and late swing, smooth ramps between.
    stance : ndarray (M,) of int
        Index of the stance the sample's hold belongs to (changes where the weight is 0).
    """
    shifted = np.asarray(phase, dtype=float) - HOLD_RAMP_UP[0]
    stance = np.floor(shifted).astype(int)
    u = shifted - stance + HOLD_RAMP_UP[0]          # in [HOLD_RAMP_UP[0], 1 + HOLD_RAMP_UP[0])
    up = _smoothstep((u - HOLD_RAMP_UP[0]) / (HOLD_RAMP_UP[1] - HOLD_RAMP_UP[0]))
    down = 1.0 - _smoothstep((u - HOLD_RAMP_DOWN[0]) / (HOLD_RAMP_DOWN[1] - HOLD_RAMP_DOWN[0]))
    return np.minimum(up, down), stance


def held_heading(heading, phase, envelope, path=None):
    """The heading (rad) the foot should have: constant in each stance's hold, its own in swing.

    The held value is the walking direction over that stance (the weighted mean of
    ``path``): the foot is planted with the progression angle it has standing (the
    anatomical frames are those of the standing pose), not with the sum of the independent
    normative transverse curves, which would in-toe it by several degrees.

    Parameters
    ----------
    heading : ndarray (M,)
        The foot's heading in world (rad, unwrapped) as the joint curves alone put it.
    phase : ndarray (M,)
        The leg's gait phase (cycles).
    envelope : ndarray (M,)
        Gait intensity (0 standing … 1 walking): standing, nothing is held.
    path : ndarray (M,), optional
        The walking direction (rad, unwrapped; turns and curvature included). None: hold
        each stance's own mean of ``heading`` instead (the curves' mean foot rotation).

    Returns
    -------
    ndarray (M,)
        ``heading`` blended, by the hold weight, towards each stance's mean walking
        direction; the correction is smoothly limited to :data:`MAX_STANCE_CORRECTION_RAD`.
    """
    weight, stance = hold_window(phase)
    weight = weight * np.clip(envelope, 0.0, 1.0)
    idx = stance - stance.min()
    total = np.bincount(idx, weights=weight)
    mean = np.bincount(idx, weights=weight * (heading if path is None else path)) / np.maximum(total, 1e-12)
    correction = weight * (mean[idx] - heading)
    # A soft limit that is the identity well inside it (x / (1 + |x/L|^8)^(1/8), smooth).
    ratio = np.abs(correction) / MAX_STANCE_CORRECTION_RAD
    return heading + correction / (1.0 + ratio ** 8) ** 0.125
