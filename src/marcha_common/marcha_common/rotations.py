"""The one place that owns quaternion order and conversions.

Core modules use ``scipy.spatial.transform.Rotation`` objects, or numpy arrays of
quaternions in **w, x, y, z** order (suffix ``_wxyz``).  ROS messages carry
**x, y, z, w** (suffix ``_xyzw``).  Nothing else in the workspace reorders
quaternion components by hand: call these functions.

Every rotation here is *active* and maps vectors of the child frame into the parent
frame: ``world_from_sensor.apply(v_sensor) == v_world``.  A quaternion called
``q_world_sensor`` is the orientation of ``sensor`` in ``world`` (as tf reads a
transform with ``frame_id=world`` and ``child_frame_id=sensor``).

No rclpy or ``*_msgs`` import here.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "Rotation",
    "rotation_from_wxyz",
    "rotation_to_wxyz",
    "rotation_from_xyzw",
    "rotation_to_xyzw",
    "wxyz_to_xyzw",
    "xyzw_to_wxyz",
    "xyzw_values_to_wxyz",
    "quat_multiply_wxyz",
    "quat_mul_values",
    "quat_conj_values",
    "quat_rotate_values",
    "heading_of",
    "without_heading",
    "inclination_heading_error_deg",
    "align_vectors",
]


def _permuted(q, order: list) -> np.ndarray:
    """Reorder the components (last axis) of quaternion(s).

    Parameters
    ----------
    q : array_like, shape (..., 4)
        Quaternion(s).
    order : list of 4 int
        For each output component, the index of the input component it takes.

    Returns
    -------
    ndarray, shape (..., 4)
        ``q[..., order]`` as floats (a new array).
    """
    return np.asarray(q, dtype=float)[..., order]


def wxyz_to_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    """Reorder quaternion(s) of shape ``(..., 4)`` from w,x,y,z to x,y,z,w (see :func:`_permuted`)."""
    return _permuted(q_wxyz, [1, 2, 3, 0])


def xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    """Reorder quaternion(s) of shape ``(..., 4)`` from x,y,z,w to w,x,y,z (see :func:`_permuted`)."""
    return _permuted(q_xyzw, [3, 0, 1, 2])


def xyzw_values_to_wxyz(q_xyzw) -> tuple:
    """Reorder one quaternion of 4 floats from x,y,z,w (a ROS message's order) to a w,x,y,z tuple.

    :func:`xyzw_to_wxyz` without building an array, for per-message paths where building an
    array dominates the cost.
    """
    x, y, z, w = q_xyzw
    return (w, x, y, z)


def quat_mul_values(a, b) -> tuple:
    """Compute the Hamilton product ``a ⊗ b`` of two w,x,y,z quaternions, not normalised.

    The one written-out product of the workspace: the rotation ``a * b`` (``b`` applied
    first). Plain arithmetic on its arguments, so it also compiles unchanged under
    ``numba.njit`` (4-tuples of floats) and is the inner step of :func:`quat_multiply_wxyz`;
    on a per-sample path it is cheaper than a ``Rotation`` or a numpy array of four.

    Parameters
    ----------
    a, b : sequence of 4 float or of 4 broadcasting arrays
        Quaternions in w,x,y,z order.

    Returns
    -------
    tuple of 4
        ``a ⊗ b`` in w,x,y,z order (floats, or arrays of the broadcast shape).
    """
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


def quat_conj_values(q) -> tuple:
    """Return the conjugate (the inverse of a unit quaternion) of a w,x,y,z quaternion.

    Parameters
    ----------
    q : sequence of 4 float
        Quaternion in w,x,y,z order.

    Returns
    -------
    tuple of 4 float
        ``(w, -x, -y, -z)``.
    """
    w, x, y, z = q
    return (w, -x, -y, -z)


def quat_rotate_values(q, v) -> tuple:
    """Rotate a 3-vector by a unit w,x,y,z quaternion (``q ⊗ v ⊗ q*``).

    Plain arithmetic like :func:`quat_mul_values` (numba-compatible).

    Parameters
    ----------
    q : sequence of 4 float
        Unit quaternion in w,x,y,z order, mapping child-frame vectors into the parent frame.
    v : sequence of 3 float
        Vector in the child frame.

    Returns
    -------
    tuple of 3 float
        ``v`` expressed in the parent frame.
    """
    w, x, y, z = q
    vx, vy, vz = v
    # t = 2 q_vec x v; v' = v + w t + q_vec x t
    tx = 2.0 * (y * vz - z * vy)
    ty = 2.0 * (z * vx - x * vz)
    tz = 2.0 * (x * vy - y * vx)
    return (vx + w * tx + (y * tz - z * ty),
            vy + w * ty + (z * tx - x * tz),
            vz + w * tz + (x * ty - y * tx))


def quat_multiply_wxyz(a_wxyz: np.ndarray, b_wxyz: np.ndarray) -> np.ndarray:
    """Compute elementwise Hamilton products ``a ⊗ b`` of quaternion arrays, not normalised.

    :func:`quat_mul_values` on whole arrays, for large batches of small products
    (integrating a turn by pairwise products) where building ``Rotation`` objects per pass
    costs more.

    Parameters
    ----------
    a_wxyz, b_wxyz : array_like, shape (..., 4)
        Quaternions in w,x,y,z order; the leading shapes broadcast.

    Returns
    -------
    ndarray, shape (..., 4)
        ``a ⊗ b`` in w,x,y,z order.
    """
    a = np.moveaxis(np.asarray(a_wxyz, dtype=float), -1, 0)
    b = np.moveaxis(np.asarray(b_wxyz, dtype=float), -1, 0)
    return np.stack(quat_mul_values(a, b), axis=-1)


def rotation_from_wxyz(q_wxyz: np.ndarray) -> Rotation:
    """Build Rotation(s) from quaternion(s) in w,x,y,z order.

    Parameters
    ----------
    q_wxyz : array_like, shape (4,) or (N, 4)
        Quaternion(s) in w,x,y,z order.

    Returns
    -------
    Rotation, single or N
    """
    return Rotation.from_quat(wxyz_to_xyzw(q_wxyz))


def rotation_to_wxyz(rot: Rotation) -> np.ndarray:
    """Return the quaternion(s) of a Rotation in w,x,y,z order with ``w >= 0`` (the canonical sign).

    Parameters
    ----------
    rot : Rotation, single or N

    Returns
    -------
    ndarray, shape (4,) or (N, 4)
        Quaternion(s) in w,x,y,z order.
    """
    q = xyzw_to_wxyz(rot.as_quat())
    sign = np.where(q[..., 0:1] < 0.0, -1.0, 1.0)
    return q * sign


def rotation_from_xyzw(q_xyzw) -> Rotation:
    """Build Rotation(s) from ROS-ordered (x,y,z,w) quaternion(s), shapes as :func:`rotation_from_wxyz`."""
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=float))


def rotation_to_xyzw(rot: Rotation) -> np.ndarray:
    """Return the ROS-ordered (x,y,z,w) quaternion(s) of a Rotation, ``w >= 0``, shapes as :func:`rotation_to_wxyz`."""
    return wxyz_to_xyzw(rotation_to_wxyz(rot))


def heading_of(rot: Rotation) -> np.ndarray:
    """Compute the heading of a frame's x axis (rotation about world z, counter-clockwise from x).

    For a frame whose x axis is nearly vertical the heading is taken from the
    projection of the frame's z axis instead, so the value is always defined.

    Parameters
    ----------
    rot : Rotation, single or N
        Orientation of the frame in world (z up).

    Returns
    -------
    ndarray, shape () or (N,)
        Heading in (-pi, pi], rad.
    """
    m = rot.as_matrix()
    x_axis = m[..., :, 0]
    z_axis = m[..., :, 2]
    horiz = np.hypot(x_axis[..., 0], x_axis[..., 1])
    use_z = horiz < 0.1
    hx = np.where(use_z, -z_axis[..., 0], x_axis[..., 0])
    hy = np.where(use_z, -z_axis[..., 1], x_axis[..., 1])
    return np.arctan2(hy, hx)


def without_heading(rot: Rotation) -> Rotation:
    """Return the same orientation with its heading (rotation about world z) removed.

    Parameters
    ----------
    rot : Rotation, single or N
        As in :func:`heading_of`.

    Returns
    -------
    Rotation, single or N
        ``Rz(-heading_of(rot)) * rot``.
    """
    return Rotation.from_euler("z", -heading_of(rot)) * rot


def inclination_heading_error_deg(estimate: Rotation, reference: Rotation):
    """Compute the inclination and heading error between two orientations in one world frame.

    The error quaternion in the earth frame is ``e = estimate * reference⁻¹``;
    heading error ``2·atan(|e_z/e_w|)``, inclination error ``2·acos(sqrt(e_w²+e_z²))``
    (the BROAD definitions, Laidig et al. 2021).

    Parameters
    ----------
    estimate, reference : Rotation, single or N
        Orientations of the same frame in the same world frame.

    Returns
    -------
    inclination : ndarray, shape () or (N,)
        Inclination error, degrees.
    heading : ndarray, shape () or (N,)
        Heading error, degrees.
    """
    e = rotation_to_wxyz(estimate * reference.inv())
    w, z = np.abs(e[..., 0]), e[..., 3]
    heading = 2.0 * np.arctan2(np.abs(z), w)
    inclination = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return np.degrees(inclination), np.degrees(heading)


def align_vectors(targets: np.ndarray, sources: np.ndarray, weights=None) -> Rotation:
    """Solve Wahba's problem: the least-squares rotation ``R`` with ``R.apply(sources) ≈ targets``.

    With one pair the minimal rotation is returned (the axis-angle rotation of the
    thesis's eq. 13).

    Parameters
    ----------
    targets : array_like, shape (3,) or (N, 3)
        Vectors in the target (parent) frame.
    sources : array_like, shape (3,) or (N, 3)
        The same vectors in the source (child) frame.
    weights : array_like, shape (N,), optional
        Per-pair weights, default equal.

    Returns
    -------
    Rotation
        ``target_from_source``.
    """
    targets = np.atleast_2d(np.asarray(targets, dtype=float))
    sources = np.atleast_2d(np.asarray(sources, dtype=float))
    rot, _ = Rotation.align_vectors(targets, sources, weights=weights)
    return rot
