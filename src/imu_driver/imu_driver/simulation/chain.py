"""The simulated body's kinematic chain and its contact with the ground.

:func:`_orientations` chains pelvis → thigh → shank → foot from joint angles (the
contract's definition); :func:`_pelvis_trajectory` places the pelvis so the lowest foot
point touches the ground and the loaded contact points do not slide;
:func:`_leg_compression` lets the loaded leg absorb the pelvis's extra vertical
smoothing. Used by :mod:`.motion` and :mod:`.session`.

No rclpy or ``*_msgs`` import. Units: s, m, rad.
"""
from __future__ import annotations

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.ndimage import gaussian_filter1d
from scipy.special import logsumexp, softmax

from .fastchain import intrinsic_quat, joint_quat, quat_apply, quat_mul
from .subject import Subject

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
