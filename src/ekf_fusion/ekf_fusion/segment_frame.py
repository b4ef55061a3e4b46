"""From the EKF's sensor orientation to the anatomical segment's orientation in ``world``.

The EKF estimates ``q_ekfworld_sensor``: gravity-aligned, heading arbitrary (zero at its own
start). The calibration gives ``q_segment_sensor`` (sensor in the segment frame) and the
reference instant ``t_ref`` at which every segment frame is parallel to ``world``. So::

    q_world_segment = Rz(−h) · q_ekfworld_sensor · q_segment_sensor⁻¹

with ``h`` the heading of ``q_ekfworld_sensor(t_ref) · q_segment_sensor⁻¹`` (the segment's
heading in the EKF world at the reference instant): at ``t_ref`` the result has zero
heading, as ``world`` requires. ``q_ekfworld_sensor(t_ref)`` comes from a bounded history
of the filter's own estimates (:class:`OrientationHistory`); a reference instant before the
history or after its newest entry uses the nearest entry and is flagged.

Plain numpy/scipy; rotations are scipy ``Rotation`` or (4,) w,x,y,z arrays as in
:mod:`marcha_common.rotations`.
"""
from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from ekf_fusion._algebra import qmul as _qmul
from ekf_fusion.filter import quat_multiply
from marcha_common.rotations import heading_of, rotation_from_wxyz, rotation_to_wxyz

__all__ = ["OrientationHistory", "SegmentFrame", "ReferenceLookup", "covariances_in_segment"]


class ReferenceLookup:
    """Name how the reference instant was found in the history (stable strings for diagnostics)."""
    INTERPOLATED = "interpolated"
    BEFORE_HISTORY = "reference older than the history: nearest (oldest) estimate used"
    IN_FUTURE = "reference newer than the latest estimate: nearest (latest) estimate used"
    EMPTY = "no estimate in the history yet"


def _stamp_of(entry):
    return entry[0]


class OrientationHistory:
    """Ring buffer of ``(stamp, q_wxyz)`` estimates covering the last ``duration_s`` seconds.

    Parameters
    ----------
    duration_s : float, optional
        Time span kept, s.
    """

    def __init__(self, duration_s: float = 120.0):
        if not duration_s > 0.0:
            raise ValueError(f"history duration must be > 0 s, got {duration_s!r}")
        self.duration_s = float(duration_s)
        self._entries = deque()

    def __len__(self):
        return len(self._entries)

    def add(self, stamp_s: float, q_wxyz: np.ndarray) -> None:
        """Append an estimate; stamps must increase (older or equal ones are ignored).

        Parameters
        ----------
        stamp_s : float
            Sample time, s.
        q_wxyz : ndarray, shape (4,)
            ``q_ekfworld_sensor``, w,x,y,z.
        """
        if self._entries and stamp_s <= self._entries[-1][0]:
            return
        # A tuple: the node adds one per sample and numpy costs ~1 µs per small array.
        self._entries.append((float(stamp_s), tuple(q_wxyz)))
        while self._entries and stamp_s - self._entries[0][0] > self.duration_s:
            self._entries.popleft()

    @property
    def span(self):
        """Return the ``(oldest, newest)`` stamp in s, or None when empty."""
        return (self._entries[0][0], self._entries[-1][0]) if self._entries else None

    def lookup(self, stamp_s: float):
        """Look up the estimate at a stamp: slerp between neighbours, or the nearest end, flagged.

        Parameters
        ----------
        stamp_s : float
            Time, s.

        Returns
        -------
        rotation : Rotation or None
            ``q_ekfworld_sensor`` at ``stamp_s``; None when the history is empty.
        how : str
            A :class:`ReferenceLookup` string.
        """
        if not self._entries:
            return None, ReferenceLookup.EMPTY
        oldest, newest = self.span
        if stamp_s < oldest:
            return rotation_from_wxyz(np.array(self._entries[0][1])), ReferenceLookup.BEFORE_HISTORY
        if stamp_s > newest:
            return rotation_from_wxyz(np.array(self._entries[-1][1])), ReferenceLookup.IN_FUTURE
        # Bisection on the deque itself: copying two minutes of stamps into an array cost
        # ~1.3 ms per sensor, on the executor, just as the calibration arrives.
        i = bisect_left(self._entries, stamp_s, key=_stamp_of)
        after = self._entries[i]
        if after[0] == stamp_s or i == 0:
            return rotation_from_wxyz(np.array(after[1])), ReferenceLookup.INTERPOLATED
        before = self._entries[i - 1]
        pair = rotation_from_wxyz(np.stack([before[1], after[1]]))
        return Slerp([before[0], after[0]], pair)([stamp_s])[0], ReferenceLookup.INTERPOLATED


class SegmentFrame:
    """Compute the heading offset and ``q_world_segment`` for one calibrated sensor.

    Call :meth:`resolve` once the history can answer, then :meth:`world_from_segment` per estimate.

    Parameters
    ----------
    segment_from_sensor : Rotation or array_like, shape (4,)
        ``q_segment_sensor`` from the calibration (Rotation or w,x,y,z).
    reference_time : float
        Reference instant of the calibration, s, on the clock of the sample stamps.
    """

    def __init__(self, segment_from_sensor, reference_time: float):
        if not isinstance(segment_from_sensor, Rotation):  # (4,) w,x,y,z
            segment_from_sensor = rotation_from_wxyz(np.asarray(segment_from_sensor, dtype=float))
        self.segment_from_sensor = segment_from_sensor
        self.sensor_from_segment = segment_from_sensor.inv()
        self.segment_from_sensor_matrix = segment_from_sensor.as_matrix()  # 3×3, sensor → segment
        self._segment_from_sensor_rows = tuple(map(tuple, self.segment_from_sensor_matrix.tolist()))
        self.reference_time = float(reference_time)
        self.heading_offset = None  # rad
        self.lookup = ReferenceLookup.EMPTY
        self._correction = None

    @property
    def resolved(self) -> bool:
        """Whether the heading offset is known."""
        return self.heading_offset is not None

    @property
    def reference_flagged(self) -> bool:
        """True when the reference instant was outside the history (nearest estimate used)."""
        return self.resolved and self.lookup != ReferenceLookup.INTERPOLATED

    def resolve(self, history: OrientationHistory) -> bool:
        """Fix the heading offset from the history's estimate at the reference instant.

        Parameters
        ----------
        history : OrientationHistory
            This sensor's recent EKF estimates.

        Returns
        -------
        bool
            False if the history is empty.
        """
        ekfworld_from_sensor, how = history.lookup(self.reference_time)
        self.lookup = how
        if ekfworld_from_sensor is None:
            return False
        self.resolve_with(ekfworld_from_sensor, how)
        return True

    def resolve_with(self, ekfworld_from_sensor_at_reference: Rotation,
                     how: str = ReferenceLookup.INTERPOLATED) -> None:
        """Fix the heading offset from a given estimate at the reference instant.

        Parameters
        ----------
        ekfworld_from_sensor_at_reference : Rotation
            ``q_ekfworld_sensor`` at the reference instant.
        how : str, optional
            How it was found, a :class:`ReferenceLookup` string.
        """
        segment_in_ekfworld = ekfworld_from_sensor_at_reference * self.sensor_from_segment
        self.heading_offset = float(heading_of(segment_in_ekfworld))
        self.lookup = how
        self._correction = Rotation.from_euler("z", -self.heading_offset)
        # Per-sample fast path (the node calls it at the sample rate; scipy costs ~10 µs a call).
        self._correction_wxyz = rotation_to_wxyz(self._correction)
        self._sensor_from_segment_wxyz = rotation_to_wxyz(self.sensor_from_segment)
        self._correction_matrix = self._correction.as_matrix()
        self._correction_tuple = tuple(self._correction_wxyz.tolist())
        self._sensor_from_segment_tuple = tuple(self._sensor_from_segment_wxyz.tolist())
        self._correction_rows = tuple(map(tuple, self._correction_matrix.tolist()))

    @property
    def correction_matrix(self) -> np.ndarray:
        """Return ``Rz(−h)``, the rotation from EKF-world axes to ``world`` axes.

        Returns
        -------
        ndarray, shape (3, 3)
        """
        if not self.resolved:
            raise RuntimeError("SegmentFrame.resolve() has not found the reference estimate yet")
        return self._correction_matrix

    def world_from_segment(self, ekfworld_from_sensor) -> Rotation:
        """Compute ``q_world_segment = Rz(−h) · q_ekfworld_sensor · q_segment_sensor⁻¹``.

        Parameters
        ----------
        ekfworld_from_sensor : Rotation, single or N
            ``q_ekfworld_sensor``.

        Returns
        -------
        Rotation, single or N
            ``q_world_segment``.
        """
        if not self.resolved:
            raise RuntimeError("SegmentFrame.resolve() has not found the reference estimate yet")
        if not isinstance(ekfworld_from_sensor, Rotation):
            ekfworld_from_sensor = rotation_from_wxyz(ekfworld_from_sensor)
        return self._correction * ekfworld_from_sensor * self.sensor_from_segment

    def world_from_segment_wxyz(self, q_ekfworld_sensor_wxyz) -> np.ndarray:
        """Compute :meth:`world_from_segment` for one w,x,y,z quaternion.

        Parameters
        ----------
        q_ekfworld_sensor_wxyz : array_like, shape (4,)

        Returns
        -------
        ndarray, shape (4,)
            ``q_world_segment``, w,x,y,z, w ≥ 0.
        """
        if not self.resolved:
            raise RuntimeError("SegmentFrame.resolve() has not found the reference estimate yet")
        q = quat_multiply(quat_multiply(self._correction_wxyz, np.asarray(q_ekfworld_sensor_wxyz, dtype=float)),
                          self._sensor_from_segment_wxyz)
        q /= np.sqrt(q @ q)
        return -q if q[0] < 0.0 else q

    def world_from_segment_values(self, w: float, x: float, y: float, z: float) -> tuple:
        """Compute :meth:`world_from_segment_wxyz` on plain floats (the node's per-sample path).

        Parameters
        ----------
        w, x, y, z : float
            ``q_ekfworld_sensor``.

        Returns
        -------
        tuple of 4 float
            ``q_world_segment``, w,x,y,z, w ≥ 0.
        """
        if not self.resolved:
            raise RuntimeError("SegmentFrame.resolve() has not found the reference estimate yet")
        qw, qx, qy, qz = _qmul(*_qmul(*self._correction_tuple, w, x, y, z), *self._sensor_from_segment_tuple)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if qw < 0.0:
            n = -n
        return qw / n, qx / n, qy / n, qz / n

    def world_from_segment_array(self, q_ekfworld_sensor_wxyz: np.ndarray) -> np.ndarray:
        """Compute :meth:`world_from_segment_values` over many estimates.

        The same float operations in the same order, so the same bits as the per-sample path
        (offline reprocessing must reproduce the node exactly).

        Parameters
        ----------
        q_ekfworld_sensor_wxyz : ndarray, shape (N, 4)

        Returns
        -------
        ndarray, shape (N, 4)
            ``q_world_segment``, w,x,y,z, w ≥ 0.
        """
        if not self.resolved:
            raise RuntimeError("SegmentFrame.resolve() has not found the reference estimate yet")
        q_in = np.asarray(q_ekfworld_sensor_wxyz, dtype=float)
        q = quat_multiply(quat_multiply(np.broadcast_to(self._correction_wxyz, q_in.shape), q_in),
                       np.broadcast_to(self._sensor_from_segment_wxyz, q_in.shape))
        w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
        n = np.sqrt(w * w + x * x + y * y + z * z)
        n = np.where(w < 0.0, -n, n)
        return np.stack([w / n, x / n, y / n, z / n], axis=1)

    def ekfworld_to_world_matrix(self, w: float, x: float, y: float, z: float) -> np.ndarray:
        """Return ``Rz(−h) · R(q_ekfworld_sensor)``, which maps sensor-frame attitude errors to ``world`` axes.

        Parameters
        ----------
        w, x, y, z
            See :meth:`world_from_segment_values`.

        Returns
        -------
        ndarray, shape (3, 3)
        """
        (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = self._correction_rows
        r00, r01, r02 = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
        r10, r11, r12 = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
        r20, r21, r22 = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
        return np.array([[c00 * r00 + c01 * r10 + c02 * r20, c00 * r01 + c01 * r11 + c02 * r21,
                          c00 * r02 + c01 * r12 + c02 * r22],
                         [c10 * r00 + c11 * r10 + c12 * r20, c10 * r01 + c11 * r11 + c12 * r21,
                          c10 * r02 + c11 * r12 + c12 * r22],
                         [c20 * r00 + c21 * r10 + c22 * r20, c20 * r01 + c21 * r11 + c22 * r21,
                          c20 * r02 + c21 * r12 + c22 * r22]])

    def vector_in_segment_values(self, vx: float, vy: float, vz: float) -> tuple:
        """Compute :meth:`vector_in_segment` on plain floats.

        Parameters
        ----------
        vx, vy, vz : float
            Vector in the sensor frame.

        Returns
        -------
        tuple of 3 float
            The vector in the segment frame, same unit.
        """
        (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = self._segment_from_sensor_rows
        return (m00 * vx + m01 * vy + m02 * vz, m10 * vx + m11 * vy + m12 * vz, m20 * vx + m21 * vy + m22 * vz)

    def vectors_in_segment_array(self, v_sensor: np.ndarray) -> np.ndarray:
        """Compute :meth:`vector_in_segment_values` over many vectors (same operations).

        Parameters
        ----------
        v_sensor : ndarray, shape (N, 3)
            Vectors in the sensor frame.

        Returns
        -------
        ndarray, shape (N, 3)
            The vectors in the segment frame, same unit.
        """
        m = self.segment_from_sensor_matrix
        v = np.asarray(v_sensor, dtype=float)
        vx, vy, vz = v[:, 0], v[:, 1], v[:, 2]
        return np.stack([m[r, 0] * vx + m[r, 1] * vy + m[r, 2] * vz for r in range(3)], axis=1)

    def covariance_in_world(self, attitude_cov_ekfworld: np.ndarray) -> np.ndarray:
        """Rotate an attitude covariance about EKF-world axes to ``world`` axes.

        Parameters
        ----------
        attitude_cov_ekfworld : ndarray, shape (3, 3)
            rad².

        Returns
        -------
        ndarray, shape (3, 3)
            rad².
        """
        rz = self._correction_matrix
        return rz @ attitude_cov_ekfworld @ rz.T

    def vector_in_segment(self, v_sensor: np.ndarray) -> np.ndarray:
        """Express a sensor-frame vector (e.g. rate, specific force) in the segment frame.

        Parameters
        ----------
        v_sensor : array_like, shape (3,)
            Vector in the sensor frame.

        Returns
        -------
        ndarray, shape (3,)
            ``segment_from_sensor_matrix @ v_sensor``, same unit.
        """
        return self.segment_from_sensor_matrix @ np.asarray(v_sensor, dtype=float)


def covariances_in_segment(cov9, segment_from_sensor_matrix: np.ndarray) -> np.ndarray:
    """Rotate row-major 3×3 covariances from the sensor into the segment frame, ``R C Rᵀ``.

    ``R`` is :attr:`SegmentFrame.segment_from_sensor_matrix`. A row marked unknown
    (``[0] < 0``, sensor_msgs/Imu's −1) or holding a non-finite value is kept as it is. A
    bridge sends one covariance per sensor, so each distinct row is rotated once.

    Parameters
    ----------
    cov9 : ndarray, shape (N, 9) or (9,)
        Covariances, sensor frame, in the quantity's unit squared.
    segment_from_sensor_matrix : ndarray, shape (3, 3)

    Returns
    -------
    ndarray of float64, shape of ``cov9``
        Rotated covariances (a row-broadcast input gives a broadcast, read-only result).
    """
    r = segment_from_sensor_matrix
    cov9 = np.asarray(cov9, dtype=float)
    if cov9.ndim == 1:
        return covariances_in_segment(cov9.reshape(1, 9), r)[0]
    if cov9.ndim == 2 and cov9.strides[0] == 0 and len(cov9):
        return np.broadcast_to(covariances_in_segment(cov9[:1].copy(), r)[0], cov9.shape)
    cov9 = cov9.reshape(-1, 9)
    if not len(cov9):
        return cov9.copy()
    if np.all(cov9 == cov9[0]):
        uniq, inverse = cov9[:1], np.zeros(len(cov9), np.int64)
    else:
        uniq, inverse = np.unique(cov9, axis=0, return_inverse=True)
    c = uniq.reshape(-1, 3, 3)
    out = (r @ c @ r.T).reshape(-1, 9)
    keep = (c[:, 0, 0] < 0.0) | ~np.all(np.isfinite(uniq), axis=1)
    out[keep] = uniq[keep]
    return out[np.asarray(inverse).reshape(-1)]
