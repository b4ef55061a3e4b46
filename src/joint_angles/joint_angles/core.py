"""Joint angles from calibrated segment orientations, with heading-drift correction.

Plain numpy/scipy (no rclpy, no ``*_msgs``); the node and the offline tools call the same
:class:`JointAngleEstimator`, whose per-instant heading correction is the one compiled step
of :mod:`joint_angles.heading`, so live and reprocessed angles agree sample for sample.

Inputs are orientations of the *anatomical segment frames* in ``world`` (``q_world_segment``,
the ``<seg>/imu/data`` orientation). The joint angle *definition* is
:mod:`marcha_common.contract` (Grood & Suntay Cardan y-x'-z'', clinical signs); this module
chooses the segment pairs and corrects the relative heading that a 6-DOF
(magnetometer-free) fusion lets drift:

* every segment except the pelvis carries a heading correction ``psi`` (rad, about world z):
  ``q_corrected = Rz(-psi) * q_world_segment``;
* ``psi`` of a distal segment is tracked relative to its (corrected) proximal segment by a
  two-state Kalman filter (offset, drift rate) observing the heading difference of the two
  segments' medio-lateral (y) axes, weighted by how horizontal both axes are;
* knee and ankle (near hinges about the common y axis): that difference is the heading error
  plus the small off-hinge motion; hip (a ball joint): the assumption that the *mean* hip
  rotation over strides is zero, its residual carried by ``hip_assumption_sigma_rad``.

The package README describes the method in full.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from marcha_common.contract import (SIDES, check_segment, joint_angle_rates_at, joint_names,
                                    joint_rotation_to_angles, joint_segments)
from marcha_common.rotations import Rotation, rotation_from_wxyz, rotation_to_wxyz

from joint_angles import heading as _heading

__all__ = ["HeadingCorrectionParameters", "JointSample", "BatchResult", "JointAngleEstimator",
           "joint_layout"]

@dataclass(frozen=True)
class HeadingCorrectionParameters:
    """Tune the per-segment heading-correction filters (SI units: rad, s).

    Attributes
    ----------
    enabled : bool
        Whether the heading is corrected at all.
    drift_rate_noise : float
        Random-walk density of the heading drift rate, rad/s/√s (how fast a fusion's heading
        bias may change).
    hinge_obs_sigma_rad, hip_obs_sigma_rad : float
        Spread of the heading-difference observation about its mean, rad (off-hinge knee/ankle
        motion; hip rotation in gait).
    obs_correlation_s : float
        Correlation time of that spread (about a stride), s: the filter weights samples as if
        one independent observation arrived per correlation time.
    initial_sigma_rad : float
        Heading uncertainty at the first sample, rad (the fusion zeroes every heading at the
        calibration reference instant).
    initial_rate_sigma : float
        Drift-rate uncertainty at the first sample, rad/s.
    hip_assumption_sigma_rad : float
        How far a subject's mean hip rotation in gait may be from the calibration posture, rad
        (a floor on the hip heading uncertainty).
    min_axis_horizontal : float
        Smallest horizontal share of both y axes for an observation to be used.
    gyro_scale_sigma : float
        Relative gyro scale error (1-sigma): every radian a segment turns about the vertical
        adds ``gyro_scale_sigma * turned`` of heading error, so the heading variance grows by
        ``gyro_scale_sigma² · pi · |turned|`` (a full 180° turn then adds
        ``(gyro_scale_sigma · pi)²``) and the filter follows the step after a turn.
    max_gap_s : float
        A larger step between stamps is propagated as this long (a gap), s.
    stale_after_s, stale_turn_rate : float
        A segment whose samples are more than ``stale_after_s`` (s) apart was not measured
        meanwhile: its heading relative to the others is off by what it turned in that time,
        so the variance of every heading filter it takes part in grows by
        ``min((stale_turn_rate · gap)², pi²)`` (``stale_turn_rate`` rad/s); the observations
        then pull it back.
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
    stale_after_s: float = 0.1
    stale_turn_rate: float = math.radians(30.0)


@dataclass(frozen=True)
class JointSample:
    """Hold the joint angles of one instant.

    Attributes
    ----------
    stamp_s : float
        Sample time, s.
    names : tuple of str
        Contract joint names, the order of the arrays.
    angles : ndarray, shape (J,)
        Joint angles, rad; NaN where not ``valid``.
    sigma : ndarray, shape (J,)
        1-sigma uncertainty of each angle, rad; NaN where not ``valid``.
    valid : ndarray of bool, shape (J,)
    reasons : tuple of str
        Why each invalid joint is invalid (``''`` for valid ones).
    velocity : ndarray, shape (J,)
        The angles' rates from the segments' angular velocities, rad/s
        (:func:`marcha_common.contract.joint_angle_rates`); NaN where invalid or not given.
    """

    stamp_s: float
    names: tuple
    angles: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    reasons: tuple
    velocity: np.ndarray = None


@dataclass(frozen=True)
class BatchResult:
    """Hold the output of :meth:`JointAngleEstimator.compute_batch`: names as columns.

    Attributes
    ----------
    stamps : ndarray, shape (N,)
        Sample times, s.
    names : tuple of str
        Contract joint names, the columns.
    angles, sigma : ndarray, shape (N, J)
        Joint angles and their 1-sigma uncertainty, rad.
    valid : ndarray of bool, shape (N, J)
    velocity : ndarray, shape (N, J)
        Angle rates, rad/s; NaN where not computable.
    """

    stamps: np.ndarray
    names: tuple
    angles: np.ndarray
    sigma: np.ndarray
    valid: np.ndarray
    velocity: np.ndarray = None

    def as_dict(self) -> dict:
        """Return name → angle array.

        Returns
        -------
        dict of str to ndarray, shape (N,)
            Angles, rad, NaN where invalid.
        """
        return {n: self.angles[:, j] for j, n in enumerate(self.names)}


def joint_layout(segments) -> list:
    """List the joints computable from ``segments``, in contract order.

    Contract order is :func:`marcha_common.contract.joint_names` per side, right first.

    Parameters
    ----------
    segments : iterable of str
        Worn segments.

    Returns
    -------
    list of tuple
        ``(name, joint, side, component, proximal, distal)``; ``component`` 0 = flexion,
        1 = adduction, 2 = rotation of the contract's angle triple.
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


_COUNTER_NAMES = ("samples", "non_increasing_stamps", "gaps", "stamp_resets")


class JointAngleEstimator:
    """Estimate joint angles, streaming, for a set of worn segments.

    The joints published are those whose two segments are both worn (:func:`joint_layout`).
    Call :meth:`update` with increasing stamps.

    Parameters
    ----------
    segments : iterable of str
        Contract segment names (e.g. ``RIGHT_LEG_SEGMENTS``), each once.
    heading : HeadingCorrectionParameters, optional
    orientation_sigma_rad : float, optional
        1-sigma inclination error of each input orientation, rad, for the published
        uncertainty where no per-sample value is given.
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
        self._signs = self._contract_signs()
        self._build_chain()

    def _build_chain(self) -> None:
        """The index arrays and the state of :mod:`joint_angles.heading` (see there)."""
        p = self.heading
        idx = {s: k for k, s in enumerate(self.segments)}
        # Heading filters per distal segment, processed proximal first (pelvis is the reference).
        order = {"hip": 0, "knee": 1, "ankle": 2}
        chain = sorted(self._joints, key=lambda j: order[j[0]])
        dists = [c[3] for c in chain]
        self._link_of = {d: c for c, d in enumerate(dists)}
        self._link_prox = np.array([idx[c[2]] for c in chain], np.int64)
        self._link_dist = np.array([idx[c[3]] for c in chain], np.int64)
        self._link_parent = np.array([dists.index(c[2]) if c[2] in dists else -1 for c in chain], np.int64)
        self._link_hip = np.array([c[0] == "hip" for c in chain], np.bool_)
        self._seg_link = np.array([self._link_of.get(s, -1) for s in self.segments], np.int64)
        self._joint_prox = np.array([idx[j[2]] for j in self._joints], np.int64)
        self._joint_dist = np.array([idx[j[3]] for j in self._joints], np.int64)
        self._pelvis = idx.get("pelvis", -1)
        cfg = np.zeros(_heading.CFG_SIZE)
        cfg[_heading.CFG_ENABLED] = 1.0 if p.enabled else 0.0
        cfg[_heading.CFG_MAX_GAP] = p.max_gap_s
        cfg[_heading.CFG_MIN_HORIZONTAL] = p.min_axis_horizontal
        cfg[_heading.CFG_TURN_GAIN] = p.gyro_scale_sigma ** 2 * math.pi
        cfg[_heading.CFG_STALE_AFTER] = p.stale_after_s
        cfg[_heading.CFG_STALE_RATE] = p.stale_turn_rate
        cfg[_heading.CFG_HIP_VAR] = p.hip_assumption_sigma_rad ** 2
        self._cfg = cfg
        obs = [p.hip_obs_sigma_rad if c[0] == "hip" else p.hinge_obs_sigma_rad for c in chain]
        # Variance rate of the (correlated) observation: sigma^2 * correlation time.
        self._fparams = np.array([[p.drift_rate_noise ** 2, o ** 2 * p.obs_correlation_s] for o in obs],
                                 float).reshape(-1, 2)
        self._fstate = np.zeros((len(chain), 6))
        self._fstate[:, 2] = p.initial_sigma_rad ** 2
        self._fstate[:, 4] = p.initial_rate_sigma ** 2
        n_seg = len(self.segments)
        self._seg_heading = np.zeros((n_seg, 2))
        self._clock = np.zeros(2)
        self._counters = np.zeros(len(_COUNTER_NAMES), np.int64)
        self._last_good = np.full(n_seg, math.nan)
        # Per output column: segments, component, the column of its joint's flexion.
        joint_index = {(j[0], j[1]): k for k, j in enumerate(self._joints)}
        flex_col = {(e[1], e[2]): c for c, e in enumerate(self.layout) if e[3] == 0}
        self._out_joint = np.array([joint_index[(e[1], e[2])] for e in self.layout], np.int64)
        self._out_comp = np.array([e[3] for e in self.layout], np.int64)
        self._out_prox = np.array([idx[e[4]] for e in self.layout], np.int64)
        self._out_dist = np.array([idx[e[5]] for e in self.layout], np.int64)
        self._out_flex = np.array([flex_col[(e[1], e[2])] for e in self.layout], np.int64)
        self._out_hip2 = np.array([e[1] == "hip" and e[4] != "pelvis" for e in self.layout], np.bool_)

    def _contract_signs(self):
        """Per joint, the contract's angles as signs times those of one reference joint.

        Decomposing every joint with one contract call per instant (instead of one per
        joint, ~40 us each) needs the joints to differ only in sign, which is checked
        here against the contract itself on random rotations; if a future contract
        differs otherwise, ``None`` makes :meth:`_angles` call it per joint.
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
    @property
    def counters(self) -> dict:
        """Return the stamp counters: samples, non_increasing_stamps, gaps, stamp_resets.

        Returns
        -------
        dict of str to int
        """
        return dict(zip(_COUNTER_NAMES, (int(v) for v in self._counters)))

    def heading_correction(self, segment: str) -> float:
        """Return the current heading correction ``psi`` of ``segment`` relative to its proximal one.

        Parameters
        ----------
        segment : str

        Returns
        -------
        float
            rad; 0 for a segment without correction (pelvis).
        """
        c = self._link_of.get(segment)
        return 0.0 if c is None else float(self._fstate[c, 0])

    def heading_updates(self, segment: str) -> int:
        """Count the observations that have corrected the heading of ``segment`` so far.

        Parameters
        ----------
        segment : str

        Returns
        -------
        int
        """
        c = self._link_of.get(segment)
        return 0 if c is None else int(self._fstate[c, 5])

    def heading_sigma(self, segment: str) -> float:
        """Return the 1-sigma uncertainty of the segment's heading relative to the pelvis.

        Parameters
        ----------
        segment : str

        Returns
        -------
        float
            rad.
        """
        var = 0.0
        c = self._link_of.get(segment, -1)
        while c >= 0:
            var += self._fstate[c, 2]
            if self._link_hip[c]:
                var += self._cfg[_heading.CFG_HIP_VAR]
            c = self._link_parent[c]
        return math.sqrt(var)

    def _step_args(self):
        return (self._fstate, self._fparams, self._seg_heading, self._clock, self._counters, self._last_good,
                self._link_prox, self._link_dist, self._link_parent, self._link_hip, self._seg_link,
                self._joint_prox, self._joint_dist, self._pelvis, self._cfg)

    # --- streaming ---------------------------------------------------------------------
    def update(self, stamp_s: float, orientations: dict, inclination_sigma: dict | None = None,
               angular_velocity: dict | None = None) -> JointSample:
        """Compute the angles at one instant from segment orientations.

        A missing segment or a non-finite/zero quaternion makes the joints that need it invalid
        (NaN, with the reason); the other joints are unaffected.

        Parameters
        ----------
        stamp_s : float
            Sample time, s.
        orientations : dict of str to Rotation or None
            Segment → ``q_world_segment`` (None or absent: missing).
        inclination_sigma : dict of str to float, optional
            Segment → 1-sigma inclination error of that input, rad (e.g. from the fusion's
            covariance); absent ones use ``orientation_sigma_rad``.
        angular_velocity : dict of str to array_like, shape (3,), optional
            Segment → angular velocity in that segment's frame, rad/s (the ``imu/data``
            angular_velocity), for the angles' rates.

        Returns
        -------
        JointSample
        """
        quats = {}
        for seg, rot in orientations.items():
            quats[seg] = None if rot is None else rotation_to_wxyz(rot)
        return self.update_wxyz(stamp_s, quats, inclination_sigma, angular_velocity)

    def update_wxyz(self, stamp_s: float, quats_wxyz: dict, inclination_sigma: dict | None = None,
                    angular_velocity: dict | None = None) -> JointSample:
        """Compute the angles at one instant from w,x,y,z quaternions (as :meth:`update`).

        The node's hot path: no scipy Rotation per segment; one call of the compiled step.

        Parameters
        ----------
        stamp_s : float
            Sample time, s.
        quats_wxyz : dict of str to array_like, shape (4,)
            Segment → ``q_world_segment``, w,x,y,z, any norm > 0.
        inclination_sigma : dict of str to float, optional
            Segment → 1-sigma inclination error, rad.
        angular_velocity : dict of str to array_like, shape (3,), optional
            Segment → angular velocity in the segment frame, rad/s.

        Returns
        -------
        JointSample
        """
        n_seg = len(self.segments)
        q = np.zeros((n_seg, 4))
        good = np.zeros(n_seg, np.bool_)
        incl = np.full((1, n_seg), math.nan)
        omega = np.full((1, n_seg, 3), math.nan)
        bad_reason = {}
        for k, seg in enumerate(self.segments):
            value = quats_wxyz.get(seg)
            if value is None:
                bad_reason[seg] = f"segment {seg} missing"
                continue
            try:
                w, x, y, z = (float(v) for v in value)
            except (TypeError, ValueError):
                w = x = y = z = math.nan
            n = math.sqrt(w * w + x * x + y * y + z * z)
            if not (math.isfinite(n) and n > 1e-6):
                bad_reason[seg] = f"segment {seg} orientation not finite"
                continue
            q[k] = (w / n, x / n, y / n, z / n)
            good[k] = True
            sig = inclination_sigma.get(seg) if inclination_sigma else None
            if sig is not None:
                incl[0, k] = float(sig)
            rate = angular_velocity.get(seg) if angular_velocity else None
            if rate is not None:
                omega[0, k] = rate
        corrected = np.empty((n_seg, 4))
        rel = np.empty((1, len(self._joints), 4))
        w_rel = np.empty((1, len(self._joints), 3))
        head_var = np.empty((1, n_seg))
        _heading.instant_step(float(stamp_s), q, good, omega[0], *self._step_args(), corrected, rel[0], w_rel[0],
                              head_var[0])
        angles, sigma, valid, velocity = self._angles_and_sigma(rel, w_rel, head_var, incl)
        reasons = [""] * len(self.layout)
        for j, (_name, _kind, _side, _comp, prox, dist) in enumerate(self.layout):
            if not valid[0, j]:
                reasons[j] = "; ".join(bad_reason[s] for s in (prox, dist) if s in bad_reason)
        return JointSample(float(stamp_s), self.names, angles[0], sigma[0], valid[0], tuple(reasons), velocity[0])

    def _angles_and_sigma(self, rel: np.ndarray, w_rel: np.ndarray, head_var: np.ndarray, incl_sigma: np.ndarray):
        """Angles, 1-sigma, validity and rates ``(N, J)`` from the joints' relative rotations
        ``rel`` (N, K, 4) (NaN rows: not computable) and relative angular velocities ``w_rel``
        (N, K, 3) rad/s (proximal frame, NaN: unknown), heading variances ``head_var`` (N, S)
        rad² and inclination sigmas ``incl_sigma`` (N, S) rad (NaN: ``orientation_sigma_rad``)."""
        n = rel.shape[0]
        ok = ~np.isnan(rel[:, :, 0])                      # (N, K)
        triples = np.full(rel.shape[:2] + (3,), math.nan)
        rates = np.full(rel.shape[:2] + (3,), math.nan)
        # Rates from the relative angular velocity (the heading correction's own slow changes
        # are left out: not a joint motion).
        if self._signs is not None:
            # One Rotation for all joints, decomposed by the contract (see _contract_signs).
            ref, signs = self._signs
            if ok.any():
                triples[ok] = joint_rotation_to_angles(*ref, rotation_from_wxyz(rel[ok]))
                rates[ok] = joint_angle_rates_at(*ref, triples[ok], w_rel[ok])
            for k, (kind, side, _, _) in enumerate(self._joints):
                triples[:, k] *= signs[(kind, side)]
                rates[:, k] *= signs[(kind, side)]
        else:
            for k, (kind, side, _, _) in enumerate(self._joints):
                sel = ok[:, k]
                if sel.any():
                    triples[sel, k] = joint_rotation_to_angles(kind, side, rotation_from_wxyz(rel[sel, k]))
                    rates[sel, k] = joint_angle_rates_at(kind, side, triples[sel, k], w_rel[sel, k])
        angles = triples[:, self._out_joint, self._out_comp]  # (N, J)
        velocity = rates[:, self._out_joint, self._out_comp]
        valid = ok[:, self._out_joint]
        sigma = np.empty((n, len(self.layout)))
        _heading.joint_sigma(angles, valid, incl_sigma, head_var, self._out_prox, self._out_dist, self._out_comp,
                             self._out_flex, self._out_hip2, self.orientation_sigma_rad ** 2,
                             bool(self.heading.enabled), sigma)
        return angles, sigma, valid, velocity

    # --- offline -----------------------------------------------------------------------
    def update_batch_wxyz(self, stamps, quats_arrays: dict, inclination_sigma_arrays: dict | None = None,
                          angular_velocity_arrays: dict | None = None) -> BatchResult:
        """Run :meth:`update_wxyz` for N instants at once, continuing (and leaving) the same state.

        The same numbers as calling :meth:`update_wxyz` per instant: the compiled step of
        :mod:`joint_angles.heading`, looped. The offline path.

        Parameters
        ----------
        stamps : ndarray, shape (N,)
            Sample times, s.
        quats_arrays : dict of str to ndarray, shape (N, 4)
            Segment → ``q_world_segment``, w,x,y,z, any norm; NaN rows: the segment is missing at
            that instant.
        inclination_sigma_arrays : dict of str to ndarray, shape (N,), optional
            Segment → 1-sigma inclination error, rad.
        angular_velocity_arrays : dict of str to ndarray, shape (N, 3), optional
            Segment → angular velocity in the segment frame, rad/s.

        Returns
        -------
        BatchResult
        """
        stamps = np.asarray(stamps, dtype=float)
        n = len(stamps)
        n_seg = len(self.segments)
        q = np.zeros((n, n_seg, 4))
        good = np.zeros((n, n_seg), np.bool_)
        incl = np.full((n, n_seg), math.nan)
        idx = {s: k for k, s in enumerate(self.segments)}
        for seg, value in quats_arrays.items():
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n, 4):
                raise ValueError(f"orientations of {seg}: shape {arr.shape}, expected ({n}, 4)")
            if seg not in idx:
                continue
            w, x, y, z = arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]
            with np.errstate(invalid="ignore", divide="ignore"):
                norm = np.sqrt(w * w + x * x + y * y + z * z)
                ok = np.isfinite(norm) & (norm > 1e-6)
                q[ok, idx[seg]] = arr[ok] / norm[ok, None]
            good[:, idx[seg]] = ok
        for seg, value in (inclination_sigma_arrays or {}).items():
            if seg in idx:
                incl[:, idx[seg]] = np.asarray(value, dtype=float)
        omega = np.full((n, n_seg, 3), math.nan)
        for seg, value in (angular_velocity_arrays or {}).items():
            if seg in idx:
                omega[:, idx[seg]] = np.asarray(value, dtype=float)
        w_rel = np.empty((n, len(self._joints), 3))
        corrected = np.empty((n, n_seg, 4))
        rel = np.empty((n, len(self._joints), 4))
        head_var = np.empty((n, n_seg))
        _heading.run_steps(stamps, q, good, omega, *self._step_args(), corrected, rel, w_rel, head_var)
        angles, sigma, valid, velocity = self._angles_and_sigma(rel, w_rel, head_var, incl)
        return BatchResult(stamps, self.names, angles, sigma, valid, velocity)

    def compute_batch(self, stamps, orientations_arrays: dict, inclination_sigma_arrays: dict | None = None
                      ) -> BatchResult:
        """Run :meth:`update_batch_wxyz` from Rotations: identical to live, sample for sample.

        Parameters
        ----------
        stamps : ndarray, shape (N,)
            Sample times, s.
        orientations_arrays : dict of str to Rotation or ndarray
            Segment → ``q_world_segment`` as a Rotation of N, or an (N, 4) w,x,y,z array (NaN rows
            for samples that never arrived).
        inclination_sigma_arrays : dict of str to ndarray, shape (N,), optional
            Segment → 1-sigma inclination error, rad (NaN = not given).

        Returns
        -------
        BatchResult
        """
        stamps = np.asarray(stamps, dtype=float)
        arrays = {}
        for seg, value in orientations_arrays.items():
            arr = rotation_to_wxyz(value) if isinstance(value, Rotation) else np.asarray(value, dtype=float)
            if arr.shape != (len(stamps), 4):
                raise ValueError(f"orientations of {seg}: shape {arr.shape}, expected ({len(stamps)}, 4)")
            arrays[seg] = arr
        return self.update_batch_wxyz(stamps, arrays, inclination_sigma_arrays)
