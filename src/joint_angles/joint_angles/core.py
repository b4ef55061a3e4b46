"""Joint angles from calibrated segment orientations, with heading-drift correction.

Plain numpy/scipy (no rclpy, no ``*_msgs``); the node and the offline tools call the same
:class:`JointAngleEstimator`, whose every instant (heading correction, joint decomposition,
rates, uncertainty) is the one compiled step of :mod:`joint_angles.instant`, so live and
reprocessed angles agree sample for sample.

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

from marcha_common.contract import SIDES, check_segment, joint_names, joint_rotation_to_angles, joint_segments
from marcha_common.rotations import Rotation, rotation_to_wxyz

from joint_angles import heading as _heading
from joint_angles import instant as _instant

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
_NAN3 = (math.nan,) * 3
_NAN4 = (math.nan,) * 4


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
        self._build_chain()

    def _build_chain(self) -> None:
        """The index arrays, state and scratch of :mod:`joint_angles.heading` and
        :mod:`joint_angles.instant` (see there)."""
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
        # Per published angle: its joint, component, segments, the column of its joint's flexion.
        joint_index = {(j[0], j[1]): k for k, j in enumerate(self._joints)}
        flex_col = {(e[1], e[2]): c for c, e in enumerate(self.layout) if e[3] == 0}
        out = np.zeros((len(self.layout), _instant.OUT_SIZE), np.int64)
        for c, (_name, kind, side, comp, prox, dist) in enumerate(self.layout):
            out[c, _instant.OUT_JOINT] = joint_index[(kind, side)]
            out[c, _instant.OUT_COMP] = comp
            out[c, _instant.OUT_PROX] = idx[prox]
            out[c, _instant.OUT_DIST] = idx[dist]
            out[c, _instant.OUT_FLEX] = flex_col[(kind, side)]
            out[c, _instant.OUT_HIP2] = kind == "hip" and prox != "pelvis"
        self._out = out
        self._joint_signs = self._contract_signs()
        # The live path's inputs and scratch, filled at every instant.
        n_joint = len(self._joints)
        self._raw_q = np.empty((n_seg, 4))
        self._incl = np.empty(n_seg)
        self._omega = np.empty((n_seg, 3))
        self._scratch = (np.empty((n_seg, 4)), np.empty(n_seg, np.bool_), np.empty((n_seg, 4)),
                         np.empty((n_joint, 4)), np.empty((n_joint, 3)), np.empty(n_seg))

    def _contract_signs(self) -> np.ndarray:
        """Per joint (K, 3), the contract's angles as signs times the y-x'-z'' Cardan angles.

        :mod:`joint_angles.instant` decomposes every joint into those Cardan angles; the
        signs that make them the contract's clinical angles are read off the contract
        itself on random rotations, and a contract that differs otherwise is refused.
        """
        probe = Rotation.from_euler("YXZ", np.random.default_rng(0).uniform(-1.0, 1.0, (8, 3)))
        cardan = probe.as_euler("YXZ")
        signs = np.empty((len(self._joints), 3))
        for k, (kind, side, _, _) in enumerate(self._joints):
            angles = joint_rotation_to_angles(kind, side, probe)
            signs[k] = np.sign(angles[0] * cardan[0])
            if not np.allclose(angles, signs[k] * cardan, atol=1e-12):
                raise RuntimeError(f"the contract's {kind} angles ({side}) are not signed y-x'-z'' Cardan angles: "
                                   f"joint_angles.instant decomposes no others")
        return signs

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
        """The current heading correction ``psi`` (rad) of ``segment`` relative to its proximal
        segment; 0 for a segment without correction (the pelvis)."""
        c = self._link_of.get(segment)
        return 0.0 if c is None else float(self._fstate[c, 0])

    def heading_updates(self, segment: str) -> int:
        """How many observations have corrected the heading of ``segment`` so far (0 for the pelvis)."""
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

        The node's hot path: the inputs go into preallocated arrays, then one call of the
        compiled step :func:`joint_angles.instant.instant`.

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
        raw_q, incl, omega = self._raw_q, self._incl, self._omega
        segments = self.segments
        given = [quats_wxyz.get(s) for s in segments]
        missing = [s for s, value in zip(segments, given) if value is None]
        try:
            # One conversion for all segments (None: NaN, not available).
            raw_q[:] = [_NAN4 if value is None else value for value in given]
        except (TypeError, ValueError):
            self._take_quats_one_by_one(given)
        sigmas = inclination_sigma or {}
        incl[:] = [sigmas.get(s) for s in segments]
        rates = angular_velocity or {}
        omega[:] = [_NAN3 if rates.get(s) is None else rates[s] for s in segments]
        n_out = len(self.layout)
        angles, sigma, velocity, valid = np.empty(n_out), np.empty(n_out), np.empty(n_out), np.empty(n_out, np.bool_)
        _instant.instant(float(stamp_s), raw_q, incl, omega, *self._step_args(), *self._angle_args(),
                         angles, sigma, valid, velocity)
        reasons = ("",) * n_out if valid.all() else self._reasons(valid, missing)
        return JointSample(float(stamp_s), self.names, angles, sigma, valid, reasons, velocity)

    def _take_quats_one_by_one(self, given: list) -> None:
        """Fill the quaternion inputs segment by segment (``given``: per segment its value or
        None): one that is no 4-vector of numbers stays NaN (not finite)."""
        for k, value in enumerate(given):
            try:
                self._raw_q[k] = _NAN4 if value is None else value
            except (TypeError, ValueError):
                self._raw_q[k] = _NAN4

    def _angle_args(self):
        return (self._joint_signs, self._out, self.orientation_sigma_rad ** 2) + self._scratch

    def _reasons(self, valid: np.ndarray, missing: list) -> tuple:
        """Why each invalid joint of the last instant is invalid (``''`` for valid ones)."""
        good = self._scratch[1]
        bad = {s: f"segment {s} missing" if s in missing else f"segment {s} orientation not finite"
               for k, s in enumerate(self.segments) if not good[k]}
        return tuple("" if valid[j] else "; ".join(bad[s] for s in (prox, dist) if s in bad)
                     for j, (_name, _kind, _side, _comp, prox, dist) in enumerate(self.layout))

    # --- offline -----------------------------------------------------------------------
    def update_batch_wxyz(self, stamps, quats_arrays: dict, inclination_sigma_arrays: dict | None = None,
                          angular_velocity_arrays: dict | None = None) -> BatchResult:
        """Run :meth:`update_wxyz` for N instants at once, continuing (and leaving) the same state.

        The same numbers as calling :meth:`update_wxyz` per instant: the compiled step of
        :mod:`joint_angles.instant`, looped. The offline path.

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
        raw_q = np.full((n, n_seg, 4), math.nan)
        incl = np.full((n, n_seg), math.nan)
        omega = np.full((n, n_seg, 3), math.nan)
        idx = {s: k for k, s in enumerate(self.segments)}
        for seg, value in quats_arrays.items():
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n, 4):
                raise ValueError(f"orientations of {seg}: shape {arr.shape}, expected ({n}, 4)")
            if seg in idx:
                raw_q[:, idx[seg]] = arr
        for seg, value in (inclination_sigma_arrays or {}).items():
            if seg in idx:
                incl[:, idx[seg]] = np.asarray(value, dtype=float)
        for seg, value in (angular_velocity_arrays or {}).items():
            if seg in idx:
                omega[:, idx[seg]] = np.asarray(value, dtype=float)
        n_out = len(self.layout)
        angles, sigma, velocity = np.empty((n, n_out)), np.empty((n, n_out)), np.empty((n, n_out))
        valid = np.empty((n, n_out), np.bool_)
        _instant.run_instants(stamps, raw_q, incl, omega, *self._step_args(), *self._angle_args(),
                              angles, sigma, valid, velocity)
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
