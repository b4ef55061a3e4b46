"""Readable reference of one instant's published angles, rates and 1-sigma.

The contract's own functions on scipy Rotations, joint by joint, after the heading-corrected
orientations of ``heading_reference.py``. :mod:`joint_angles.instant` is the compiled form;
``test_instant.py`` checks it against this, instant by instant.
"""
import math

import numpy as np

from marcha_common.contract import joint_angle_rates_at, joint_rotation_to_angles
from marcha_common.rotations import rotation_from_wxyz


def reference_instant(est, corrected: dict, omega: dict, incl: dict, heading_var):
    """Angles, 1-sigma, validity and rates of ``est``'s published angles (its ``layout``).

    ``corrected``: segment -> heading-corrected unit w,x,y,z (absent: not available);
    ``omega``: segment -> body-frame angular velocity (3,) rad/s (absent: no gyro);
    ``incl``: segment -> 1-sigma inclination error, rad (absent, NaN or negative: the
    estimator's ``orientation_sigma_rad``); ``heading_var(segment)``: heading variance
    relative to the pelvis, rad².
    """
    n = len(est.layout)
    angles, sigma, velocity = np.full(n, math.nan), np.full(n, math.nan), np.full(n, math.nan)
    valid = np.zeros(n, bool)
    enabled = est.heading.enabled
    for j, (_name, kind, side, comp, prox, dist) in enumerate(est.layout):
        if prox not in corrected or dist not in corrected:
            continue
        rel = rotation_from_wxyz(np.array(corrected[prox])).inv() * rotation_from_wxyz(np.array(corrected[dist]))
        triple = joint_rotation_to_angles(kind, side, rel)
        valid[j] = True
        angles[j] = triple[comp]
        if prox in omega and dist in omega:
            w_rel = rel.apply(omega[dist]) - np.asarray(omega[prox])
            velocity[j] = joint_angle_rates_at(kind, side, triple, w_rel)[comp]
        var_incl = 0.0
        for seg in (prox, dist):
            s = incl.get(seg, math.nan)
            var_incl += s * s if math.isfinite(s) and s >= 0.0 else est.orientation_sigma_rad ** 2
        if comp == 0:
            sigma[j] = math.sqrt(var_incl)
            continue
        s_head = math.sqrt(heading_var(dist)) if enabled else math.inf
        if kind == "hip" and prox != "pelvis":
            s_head = math.hypot(s_head, math.sqrt(heading_var(prox)))
        gain = 1.0 if comp == 2 else abs(math.sin(triple[0]))   # rotation 1:1, adduction sin(flexion):1
        sigma[j] = math.sqrt(var_incl + (gain * s_head) ** 2)
    return angles, sigma, valid, velocity
