"""Joint angles from calibrated segment orientations, with heading-drift correction.

Plain numpy/scipy (no rclpy, no ``*_msgs``); the node and the offline tools call the
same :class:`JointAngleEstimator`, so live and reprocessed angles agree sample for sample.

Inputs are orientations of the *anatomical segment frames* in ``world``
(``q_world_segment``, the ``<seg>/imu/data`` orientation): x anterior, y left, z up
along the segment, all parallel to ``world`` at the calibration's reference instant.
The joint angle *definition* is :mod:`imu_driver.contract` (Grood & Suntay Cardan
y-x'-z'', clinical signs); this module only chooses which segment pairs to feed it and
corrects the relative heading that a 6-DOF (magnetometer-free) fusion lets drift.

Heading correction (see the package README for the measured effect):

* every segment except the pelvis carries a heading correction ``psi`` (rad, about
  world z): ``q_corrected = Rz(-psi) * q_world_segment``;
* ``psi`` of a distal segment is tracked relative to its (already corrected)
  proximal segment by a two-state Kalman filter (offset, drift rate) whose
  observation is the heading difference between the two segments' medio-lateral
  (y) axes, weighted by how horizontal both axes are;
* knee and ankle: near-hinge joints about the common y axis, so that heading
  difference is the heading error plus the (small, oscillating) off-hinge motion;
* hip (a ball joint, relative heading not observable from inclination alone): the
  assumption that the *mean* hip rotation over strides equals its value in the
  calibration posture (zero). Its residual error is the subject's true mean hip
  rotation in gait; ``hip_assumption_sigma_rad`` carries it into the published
  uncertainty.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from imu_driver.contract import (SIDES, check_segment, joint_names, joint_rotation_to_angles,
                                 joint_segments)
from imu_driver.rotations import Rotation, rotation_from_wxyz, rotation_to_wxyz

__all__ = ["HeadingCorrectionParameters", "JointSample", "BatchResult", "JointAngleEstimator",
           "joint_layout"]

_TWO_PI = 2.0 * math.pi


def _wrap(angle: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (angle + math.pi) % _TWO_PI - math.pi


@dataclass(frozen=True)
class HeadingCorrectionParameters:
    """Tuning of the per-segment heading-correction filters (SI units: rad, s).

    ``drift_rate_noise``: random-walk density of the heading drift rate,
    rad/s/sqrt(s) (how fast a fusion's heading bias may change).
    ``hinge_obs_sigma_rad`` / ``hip_obs_sigma_rad``: spread of the heading-difference
    observation about its mean (off-hinge knee/ankle motion; hip rotation in gait).
    ``obs_correlation_s``: correlation time of that spread (about a stride): the filter
    weights samples as if one independent observation arrived per correlation time.
    ``initial_sigma_rad`` / ``initial_rate_sigma``: uncertainty at the first sample
    (the fusion zeroes every heading at the calibration reference instant).
    ``hip_assumption_sigma_rad``: how far a subject's mean hip rotation in gait may be
    from the calibration posture (a floor on the hip heading uncertainty).
    ``gyro_scale_sigma``: relative gyro scale error (1-sigma): every radian a segment
    turns about the vertical adds ``gyro_scale_sigma * turned`` of heading error, so the
    heading variance grows by ``gyro_scale_sigma² · pi · |turned|`` (a full 180° turn
    then adds ``(gyro_scale_sigma · pi)²``) and the filter follows the step after a turn.
    ``max_gap_s``: a larger step between stamps is propagated as this long (a gap).
    """

    enabled: bool = True
    drift_rate_noise: float = math.radians(0.02)
    hinge_obs_sigma_rad: float = math.radians(6.0)
    hip_obs_sigma_rad: float = math.radians(8.0)
    obs_correlation_s: float = 1.0
    initial_sigma_rad: float = math.radians(2.0)
    initial_rate_sigma: float = math.radians(0.1)
    hip_assumption_sigma_rad: float = math.radians(3.0)
    min_axis_horizontal: float = 0.3
    gyro_scale_sigma: float = 0.01
    max_gap_s: float = 1.0


@dataclass(frozen=True)
class JointSample:
    """Joint angles of one instant.

    ``angles``/``sigma``: ``(J,)`` rad in the order of ``names`` (contract names);
    where ``valid`` is False both are NaN and ``reasons[j]`` says why.
    ``sigma`` is a 1-sigma uncertainty estimate of the angle (rad).
    """

    stamp_s: float
    names: tuple
    angles: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    reasons: tuple


@dataclass(frozen=True)
class BatchResult:
    """:meth:`JointAngleEstimator.compute_batch` output: ``(N, J)`` arrays, names as columns."""

    stamps: np.ndarray
    names: tuple
    angles: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray

    def as_dict(self) -> dict:
        """name -> (N,) angle array (rad), NaN where invalid."""
        return {n: self.angles[:, j] for j, n in enumerate(self.names)}


def joint_layout(segments) -> list:
    """Joints computable from ``segments``: list of (name, joint, side, component, prox, dist).

    In contract order (:func:`imu_driver.contract.joint_names` per side, right first);
    component 0 = flexion, 1 = adduction, 2 = rotation of the contract's angle triple.
    """
    segs = set(segments)
    layout = []
    for side in SIDES:
        for name in joint_names(side):
            kind = name.split("_")[0]
            component = 1 if "adduction" in name else 2 if "rotation" in name else 0
            prox, dist = joint_segments(kind, side)
            if prox in segs and dist in segs:
                layout.append((name, kind, side, component, prox, dist))
    return layout


class _HeadingFilter:
    """Two-state (heading offset psi rad, drift rate rad/s) Kalman filter, scalar obs."""

    __slots__ = ("psi", "rate", "p00", "p01", "p11", "q", "r_rate", "updates")

    def __init__(self, p: HeadingCorrectionParameters, obs_sigma: float):
        self.psi = 0.0
        self.rate = 0.0
        self.p00 = p.initial_sigma_rad ** 2
        self.p01 = 0.0
        self.p11 = p.initial_rate_sigma ** 2
        self.q = p.drift_rate_noise ** 2
        # Variance rate of the (correlated) observation: sigma^2 * correlation time.
        self.r_rate = obs_sigma ** 2 * p.obs_correlation_s
        self.updates = 0

    def predict(self, dt: float, turn_variance: float = 0.0) -> None:
        self.psi += self.rate * dt
        q = self.q
        p00 = self.p00 + dt * (2.0 * self.p01 + dt * self.p11) + q * dt ** 3 / 3.0 + turn_variance
        p01 = self.p01 + dt * self.p11 + q * dt ** 2 / 2.0
        self.p11 += q * dt
        self.p00, self.p01 = p00, p01

    def correct(self, innovation: float, dt: float, weight: float) -> None:
        # Per-sample variance of a correlated observation of variance rate r_rate.
        r = self.r_rate / (dt * weight * weight)
        s = self.p00 + r
        k0, k1 = self.p00 / s, self.p01 / s
        self.psi += k0 * innovation
        self.rate += k1 * innovation
        p00, p01, p11 = self.p00, self.p01, self.p11
        self.p00 = (1.0 - k0) * p00
        self.p01 = (1.0 - k0) * p01
        self.p11 = p11 - k1 * p01
        self.updates += 1


def _quat_mul(a, b) -> tuple:
    """Hamilton product of two w,x,y,z quaternions (sequences of 4 floats).

    Plain floats: on the per-instant path this is several times faster than numpy or
    a scipy Rotation (benchmarks/joint_angles_latency.py --profile).
    """
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def _y_axis(q: np.ndarray):
    """World components of the frame's y axis from a unit w,x,y,z quaternion."""
    w, x, y, z = q
    return 2.0 * (x * y - w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z + w * x)


class JointAngleEstimator:
    """Streaming joint angles for a set of worn segments.

    ``segments``: contract segment names (e.g. ``RIGHT_LEG_SEGMENTS``); the joints
    published are those whose two segments are both worn (:func:`joint_layout`).
    ``orientation_sigma_rad``: 1-sigma inclination error of each input orientation,
    used for the published uncertainty. Call :meth:`update` with increasing stamps.
    """

    def __init__(self, segments, heading: HeadingCorrectionParameters | None = None,
                 orientation_sigma_rad: float = math.radians(1.0)):
        segments = tuple(segments)
        for s in segments:
            check_segment(s)
        if len(set(segments)) != len(segments):
            raise ValueError(f"segments listed twice: {segments}")
        self.segments = segments
        self.layout = joint_layout(segments)
        if not self.layout:
            raise ValueError(f"segments {segments} form no joint (need e.g. pelvis+thigh_r)")
        self.names = tuple(entry[0] for entry in self.layout)
        self.heading = heading or HeadingCorrectionParameters()
        if not (orientation_sigma_rad >= 0.0 and math.isfinite(orientation_sigma_rad)):
            raise ValueError(f"orientation_sigma_rad must be finite and >= 0, got {orientation_sigma_rad}")
        self.orientation_sigma_rad = float(orientation_sigma_rad)
        # Joints (kind, side, prox, dist) with one Cardan decomposition each.
        self._joints = []
        for kind, side in [(e[1], e[2]) for e in self.layout]:
            if (kind, side) not in [(j[0], j[1]) for j in self._joints]:
                self._joints.append((kind, side) + joint_segments(kind, side))
        # Heading filters per distal segment, processed proximal first (pelvis is the reference).
        order = {"hip": 0, "knee": 1, "ankle": 2}
        self._chain = sorted(self._joints, key=lambda j: order[j[0]])
        self._filters = {}
        self._parent = {j[3]: (j[0], j[2]) for j in self._chain}  # dist -> (joint kind, prox)
        for kind, side, prox, dist in self._chain:
            sigma = self.heading.hip_obs_sigma_rad if kind == "hip" else self.heading.hinge_obs_sigma_rad
            self._filters[dist] = _HeadingFilter(self.heading, sigma)
        self._signs = self._contract_signs()
        self._last_stamp = None
        self._last_heading = {}   # seg -> heading (rad) of its y axis at the previous sample
        self.counters = {"samples": 0, "non_increasing_stamps": 0, "gaps": 0, "stamp_resets": 0}

    def _contract_signs(self):
        """Per joint, the contract's angles as signs times those of one reference joint.

        Decomposing every joint with one contract call per instant (instead of one per
        joint, ~40 us each) needs the joints to differ only in sign, which is checked
        here against the contract itself on random rotations; if a future contract
        differs otherwise, ``None`` makes :meth:`update_wxyz` call it per joint.
        """
        ref = self._joints[0][:2]
        probe = Rotation.from_euler("YXZ", np.random.default_rng(0).uniform(-1.0, 1.0, (8, 3)))
        base = joint_rotation_to_angles(*ref, probe)
        signs = {}
        for kind, side, _, _ in self._joints:
            angles = joint_rotation_to_angles(kind, side, probe)
            s = np.sign(angles[0] * base[0])
            if not np.allclose(angles, s * base, atol=1e-12):
                return None
            signs[(kind, side)] = s
        return ref, signs

    # --- state -------------------------------------------------------------------------
    def heading_correction(self, segment: str) -> float:
        """Current heading correction psi (rad) of ``segment`` relative to its proximal one."""
        f = self._filters.get(segment)
        return 0.0 if f is None else f.psi

    def heading_sigma(self, segment: str) -> float:
        """1-sigma uncertainty (rad) of the segment's heading relative to the pelvis."""
        var = 0.0
        s = segment
        while s in self._filters:
            var += self._filters[s].p00
            kind, s_prox = self._parent[s]
            if kind == "hip":
                var += self.heading.hip_assumption_sigma_rad ** 2
            s = s_prox
        return math.sqrt(var)

    # --- streaming ---------------------------------------------------------------------
    def update(self, stamp_s: float, orientations: dict, inclination_sigma: dict | None = None) -> JointSample:
        """Angles at ``stamp_s`` (s) from ``orientations``: segment -> Rotation (or None/absent).

        A missing segment or a non-finite/zero quaternion makes the joints that need
        it invalid (NaN, with the reason); the other joints are unaffected.
        ``inclination_sigma``: optional segment -> 1-sigma inclination error (rad) of that
        input (e.g. from the fusion's covariance); absent ones use ``orientation_sigma_rad``.
        """
        quats = {}
        for seg, rot in orientations.items():
            quats[seg] = None if rot is None else rotation_to_wxyz(rot)
        return self.update_wxyz(stamp_s, quats, inclination_sigma)

    def update_wxyz(self, stamp_s: float, quats_wxyz: dict, inclination_sigma: dict | None = None) -> JointSample:
        """As :meth:`update`, with ``segment -> (4,)`` quaternion w,x,y,z (any norm > 0).

        The node's hot path: no scipy Rotation per segment.
        """
        p = self.heading
        stamp_s = float(stamp_s)
        dt = 0.0
        if self._last_stamp is not None:
            dt = stamp_s - self._last_stamp
            if dt < -p.max_gap_s:
                # The clock jumped back (a board/bag restarted): continue from the new time
                # rather than refusing every later stamp.
                self.counters["stamp_resets"] += 1
                self._last_stamp = stamp_s
                dt = 0.0
            elif not dt > 0.0:  # also catches NaN
                self.counters["non_increasing_stamps"] += 1
                dt = 0.0
            elif dt > p.max_gap_s:
                self.counters["gaps"] += 1
                dt = p.max_gap_s
        if dt > 0.0 or self._last_stamp is None:
            self._last_stamp = stamp_s
        self.counters["samples"] += 1

        # Validate and normalise inputs.
        good = {}
        bad_reason = {}
        for seg in self.segments:
            q = quats_wxyz.get(seg)
            if q is None:
                bad_reason[seg] = f"segment {seg} missing"
                continue
            try:
                w, x, y, z = (float(v) for v in q)
            except (TypeError, ValueError):
                w = x = y = z = math.nan
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if not (math.isfinite(n) and n > 1e-6):
                bad_reason[seg] = f"segment {seg} orientation not finite"
                continue
            good[seg] = (w / n, x / n, y / n, z / n)

        # How far each segment turned about the vertical since the previous sample.
        turned = {}
        if p.enabled:
            for seg, q in good.items():
                yx, yy, _ = _y_axis(q)
                if math.hypot(yx, yy) > p.min_axis_horizontal:
                    h = math.atan2(yy, yx)
                    last = self._last_heading.get(seg)
                    if last is not None:
                        turned[seg] = abs(_wrap(h - last))
                    self._last_heading[seg] = h
        turn_gain = p.gyro_scale_sigma ** 2 * math.pi

        # Heading correction along the chain, proximal first.
        corrected = {}
        if "pelvis" in good:
            corrected["pelvis"] = good["pelvis"]
        for kind, side, prox, dist in self._chain:
            f = self._filters[dist]
            if dt > 0.0 and p.enabled:
                f.predict(dt, turn_gain * (turned.get(prox, 0.0) + turned.get(dist, 0.0)))
            if dist not in good:
                continue
            if p.enabled and dt > 0.0 and prox in corrected:
                yp = _y_axis(corrected[prox])
                yd = _y_axis(good[dist])
                hp = math.hypot(yp[0], yp[1])
                hd = math.hypot(yd[0], yd[1])
                if hp > p.min_axis_horizontal and hd > p.min_axis_horizontal:
                    observed = _wrap(math.atan2(yd[1], yd[0]) - math.atan2(yp[1], yp[0]))
                    f.correct(_wrap(observed - f.psi), dt, hp * hd)
                f.psi = _wrap(f.psi)
            if p.enabled:
                half = 0.5 * f.psi
                rz_inv = (math.cos(half), 0.0, 0.0, -math.sin(half))
                corrected[dist] = _quat_mul(rz_inv, good[dist])
            else:
                corrected[dist] = good[dist]

        # Relative rotations for every computable joint in one scipy call per joint.
        n_j = len(self.layout)
        angles = np.full(n_j, np.nan)
        sigma = np.full(n_j, np.nan)
        valid = np.zeros(n_j, dtype=bool)
        reasons = [""] * n_j
        triples = {}
        present = [j for j in self._joints if j[2] in corrected and j[3] in corrected]
        if present:
            rel = []
            for kind, side, prox, dist in present:
                w, x, y, z = corrected[prox]
                rel.append(_quat_mul((w, -x, -y, -z), corrected[dist]))
            # One Rotation for all joints, decomposed by the contract (see _contract_signs).
            rel_rot = rotation_from_wxyz(np.array(rel))
            if self._signs is not None:
                ref, signs = self._signs
                ref_angles = joint_rotation_to_angles(*ref, rel_rot)
                for i, (kind, side, prox, dist) in enumerate(present):
                    triples[(kind, side)] = (ref_angles[i] * signs[(kind, side)]).tolist()
            else:
                for i, (kind, side, prox, dist) in enumerate(present):
                    triples[(kind, side)] = joint_rotation_to_angles(kind, side, rel_rot)[i].tolist()
        default_var = self.orientation_sigma_rad ** 2
        for j, (name, kind, side, comp, prox, dist) in enumerate(self.layout):
            tri = triples.get((kind, side))
            if tri is None:
                reasons[j] = "; ".join(bad_reason[s] for s in (prox, dist) if s in bad_reason)
                continue
            angles[j] = tri[comp]
            s_incl2 = 0.0
            for seg in (prox, dist):
                sig = inclination_sigma.get(seg) if inclination_sigma else None
                s_incl2 += sig * sig if sig is not None and math.isfinite(sig) and sig >= 0.0 else default_var
            if comp == 0:
                sigma[j] = math.sqrt(s_incl2)
            else:
                # Relative heading error of distal vs proximal (both referenced to the pelvis).
                s_head = self.heading_sigma(dist) if p.enabled else float("inf")
                if kind == "hip" and prox != "pelvis":
                    s_head = math.hypot(s_head, self.heading_sigma(prox))
                # A heading error enters rotation ~1:1 and adduction ~ sin(flexion):1.
                gain = 1.0 if comp == 2 else abs(math.sin(tri[0]))
                sigma[j] = math.sqrt(s_incl2 + (gain * s_head) ** 2)
            valid[j] = True
        return JointSample(stamp_s, self.names, angles, sigma, valid, tuple(reasons))

    # --- offline -----------------------------------------------------------------------
    def compute_batch(self, stamps, orientations_arrays: dict, inclination_sigma_arrays: dict | None = None
                      ) -> BatchResult:
        """Loop :meth:`update` over a recording: identical to live, sample for sample.

        ``stamps``: ``(N,)`` s. ``orientations_arrays``: segment -> Rotation of N, or
        ``(N, 4)`` w,x,y,z array (NaN rows for samples that never arrived).
        ``inclination_sigma_arrays``: optional segment -> ``(N,)`` rad (NaN = not given).
        """
        stamps = np.asarray(stamps, dtype=float)
        arrays = {}
        for seg, value in orientations_arrays.items():
            arr = rotation_to_wxyz(value) if isinstance(value, Rotation) else np.asarray(value, dtype=float)
            if arr.shape != (len(stamps), 4):
                raise ValueError(f"orientations of {seg}: shape {arr.shape}, expected ({len(stamps)}, 4)")
            arrays[seg] = arr
        n_j = len(self.names)
        angles = np.empty((len(stamps), n_j))
        sigma = np.empty((len(stamps), n_j))
        valid = np.empty((len(stamps), n_j), dtype=bool)
        sigmas = {seg: np.asarray(v, dtype=float) for seg, v in (inclination_sigma_arrays or {}).items()}
        for i, t in enumerate(stamps):
            sig = {seg: float(v[i]) for seg, v in sigmas.items()} if sigmas else None
            sample = self.update_wxyz(t, {seg: arr[i] for seg, arr in arrays.items()}, sig)
            angles[i], sigma[i], valid[i] = sample.angles, sample.sigma, sample.valid
        return BatchResult(stamps, self.names, angles, sigma, valid)
