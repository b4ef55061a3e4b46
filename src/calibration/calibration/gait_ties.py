"""One leg's walking headings joined across the knee and ankle (:mod:`calibration.joint_constraint`)
and to the pelvis by its foot's strides (:mod:`calibration.stride_link`).

Plain numpy/scipy, no ROS; a step of the standing + walking calibration
(:mod:`calibration.recording_calibration`). Each sensor's orientation is tracked through the
recording by the EKF core (:mod:`ekf_fusion.filter`, the filter the EKF node runs, with its
defaults); the knee ties thigh to shank, the ankle shank to foot, the foot's strides against
the pelvis's yaw give the foot's standing heading, and the leg's headings are the
generalised least-squares fit of the own estimates (sharing one error from gait), the ties
and the link (:func:`calibration.joint_constraint.fuse_leg_headings`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from marcha_common.rotations import rotation_from_wxyz

from .gait_progression import foot_stances
from .joint_constraint import fuse_leg_headings, joint_tie, standing_relative_heading
from .stride_link import foot_heading_from_strides, yaw_of_g

__all__ = ["TieThresholds", "sensor_worlds", "tie_leg", "foot_stride_link"]


@dataclass(frozen=True)
class TieThresholds:
    """Joint-tie settings (units in the names)."""

    lowpass_hz: float = 5.0            # gait below it; soft-tissue ringing (10-20 Hz) above
    max_walking_s: float = 30.0        # walking used, from its start (each filter's heading drifts)
    heading_floor_deg: float = 1.0     # a tie's model error: tilt errors, soft tissue, a moving joint centre
    max_spread_deg: float = 10.0       # a tie whose jackknife spread is larger is not used
    own_common_sd_deg: float = 3.0     # the leg's mean axial rotation in gait against standing, shared by
                                       # its own walking estimates (hip and tibial rotation, toe-out)


def sensor_worlds(t, gyro, accel, segments) -> dict:
    """Track each sensor's orientation in its own filter world.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    gyro, accel : dict of str to ndarray, shape (N, 3)
        Sensor-frame rad/s and m/s² (NaN where missing).
    segments : sequence of str

    Returns
    -------
    dict of str to ndarray, shape (N, 3, 3)
        Segment → ``R_world_sensor`` per sample, NaN where the filter has none.
    """
    from ekf_fusion.filter import run_filter_batch
    out = {}
    for s in segments:
        res = run_filter_batch(np.asarray(t, float), gyro[s], accel[s], covariance=False)
        q = np.asarray(res.q, float)
        ok = np.asarray(res.valid, bool) & np.all(np.isfinite(q), axis=1)
        mats = np.full((len(t), 3, 3), np.nan)
        if np.any(ok):
            mats[ok] = rotation_from_wxyz(q[ok]).as_matrix()
        out[s] = mats
    return out


def _usable(tie, th: TieThresholds) -> bool:
    return tie is not None and bool(np.isfinite(tie.spread_deg)) and tie.spread_deg <= th.max_spread_deg


def _slide_or_rigid(slide, rigid, th: TieThresholds):
    """The knee tie with the thigh sensor's slide with flexion, unless the walking cannot carry it.

    The flexion is known within whole strides only, so a short recording leaves the slide's
    three extra unknowns few samples; a fit that then matches the two centre accelerations
    worse than the rigid model over more samples has found a wrong minimum.
    """
    if not _usable(slide, th):
        return rigid
    if _usable(rigid, th) and slide.residual_m_s2 > rigid.residual_m_s2:
        return rigid
    return slide


def tie_leg(side, segs, t, gyro, accel, bias, g_frames, worlds, reference_index, usable, bad, flexion,
            heads, unc, quality, th: TieThresholds = TieThresholds(), links=None) -> tuple:
    """Fuse one leg's own walking headings with its knee and ankle ties and its foot's stride link.

    Parameters
    ----------
    side : str
        ``"r"`` or ``"l"``.
    segs : sequence of str
        The leg's segments.
    t, gyro, accel, bias, g_frames
        The recording (sensor frame), gyro biases (rad/s) and ``q_G_sensor`` per segment.
    worlds : dict
        :func:`sensor_worlds`.
    reference_index : int
        The standing instant.
    usable : ndarray of bool, shape (N,)
        Straight walking.
    bad : dict of str to ndarray of bool
        NaN or clipped samples per segment.
    flexion : ndarray, shape (N,), or None
        The leg's knee flexion (rad), for the thigh sensor's slide with it.
    heads, unc : dict
        Own headings (rad) and 1-σ uncertainties (deg); updated for the fused segments.
    quality : dict
        Per-segment quality dicts; the ties' figures are added.
    th : TieThresholds, optional
    links : dict of str to (float, float), optional
        Further headings of the leg's segments (rad; 1 σ, deg): the foot's stride link
        (:func:`foot_stride_link`).

    Returns
    -------
    heads, unc : dict
        The leg's fused headings (rad) and uncertainties (deg); unchanged without a usable tie
        or link.
    """
    chain = [s for s in (f"thigh_{side}", f"shank_{side}", f"foot_{side}") if s in segs]
    dt = float(np.median(np.diff(t)))
    start = int(np.argmax(usable)) if np.any(usable) else 0
    window = usable.copy()
    window[start + int(round(th.max_walking_s / dt)):] = False
    ties = {}
    joints = ((f"thigh_{side}", f"shank_{side}"), (f"shank_{side}", f"foot_{side}"))
    for prox, dist in ((p, d) for p, d in joints if p in segs and d in segs):   # only segments that share a joint
        mask = window & ~bad[prox] & ~bad[dist]
        theta = flexion if (prox.startswith("thigh") and flexion is not None) else None
        sides = ((gyro[prox] - bias[prox], accel[prox], worlds[prox]),
                 (gyro[dist] - bias[dist], accel[dist], worlds[dist]))
        tie = joint_tie(t, *sides, mask, theta, th.lowpass_hz)
        if theta is not None:
            tie = _slide_or_rigid(tie, joint_tie(t, *sides, mask, None, th.lowpass_hz), th)
        joint = "knee" if prox.startswith("thigh") else "ankle"
        if not _usable(tie, th):
            quality[dist][f"walking_{joint}_tie"] = "not used: too little walking or too scattered"
            continue
        ref_p, ref_d = worlds[prox][reference_index], worlds[dist][reference_index]
        if not (np.all(np.isfinite(ref_p)) and np.all(np.isfinite(ref_d))):
            continue
        rel = standing_relative_heading(tie, float(yaw_of_g(ref_p, g_frames[prox])),
                                        float(yaw_of_g(ref_d, g_frames[dist])))
        sd = float(np.hypot(tie.spread_deg, th.heading_floor_deg))
        ties[(prox, dist)] = (rel, sd)
        quality[dist].update({f"walking_{joint}_tie_relative_heading_deg": float(np.degrees(rel)),
                              f"walking_{joint}_tie_uncertainty_deg": sd,
                              f"walking_{joint}_tie_residual_m_s2": tie.residual_m_s2,
                              f"walking_{joint}_centre_from_{prox}_m": [float(v) for v in tie.r_proximal],
                              f"walking_{joint}_centre_from_{dist}_m": [float(v) for v in tie.r_distal]})
    links = {s: v for s, v in (links or {}).items() if s in chain}
    if not ties and not links:
        return heads, unc
    members = sorted({s for pair in ties for s in pair} | set(links), key=chain.index)
    fused, fused_unc = fuse_leg_headings(members, {s: heads[s] for s in members}, {s: unc[s] for s in members},
                                         ties, links, th.own_common_sd_deg)
    for s in members:
        quality[s]["walking_own_heading_deg"] = float(np.degrees(heads[s]))
        parts = [quality[s].get("heading_from", "walking axis")]
        if ties:
            parts.append("joint ties")
        if links:
            parts.append("the foot's strides against the pelvis")
        quality[s]["heading_from"] = " + ".join(parts)
    heads.update(fused)
    unc.update(fused_unc)
    return heads, unc


def foot_stride_link(side, segs, t, gyro, accel, bias, g_frames, worlds, reference_index, usable, turn,
                     quality) -> dict:
    """The foot's standing heading from its strides against the pelvis's turn, as ``{foot: (rad, deg)}``.

    Arguments as :func:`tie_leg`; ``turn`` (N,) bool marks the turns. Empty without a foot, the
    pelvis's filter or enough strides (the reason goes into the foot's ``quality``).
    """
    foot = f"foot_{side}"
    if foot not in segs or "pelvis" not in worlds or "pelvis" not in g_frames:
        return {}
    stances = foot_stances(t, gyro[foot], accel[foot], bias[foot], usable)
    link = foot_heading_from_strides(t, accel[foot], worlds[foot], worlds["pelvis"], g_frames[foot],
                                     g_frames["pelvis"], reference_index, stances, usable, turn)
    if link is None:
        quality[foot]["walking_stride_link"] = "not used: too few strides"
        return {}
    quality[foot].update({"walking_stride_link_heading_deg": float(np.degrees(link.heading)),
                          "walking_stride_link_uncertainty_deg": link.uncertainty_deg,
                          "walking_stride_link_strides_used": link.strides_used,
                          "walking_stride_link_strides_before_turn": link.strides_before_turn,
                          "walking_stride_link_spread_deg": link.spread_deg})
    return {foot: (link.heading, link.uncertainty_deg)}
