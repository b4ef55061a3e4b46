"""A board's still positions in a sensor-calibration recording: faces, still windows, the rolling routine.

Plain numpy.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

GRAVITY_M_S2 = 9.80665
FACES = ("z_up", "z_down", "x_up", "x_down", "y_up", "y_down")
_AXIS = {"x": 0, "y": 1, "z": 2}


class SensorCalibrationError(ValueError):
    """Six-position data that cannot give a calibration (missing face, moving, wrong face)."""


def face_vector(face: str) -> np.ndarray:
    """Unit vector (sensor frame) that points up when ``face`` is captured."""
    if face not in FACES:
        raise ValueError(f"unknown face {face!r}; expected one of {', '.join(FACES)}")
    n = np.zeros(3)
    n[_AXIS[face[0]]] = 1.0 if face.endswith("_up") else -1.0
    return n


def face_of(accel_mean: np.ndarray) -> tuple:
    """``(face, tilt_deg)``: the sensor axis closest to up, and the angle between it and up."""
    a = np.asarray(accel_mean, dtype=float)
    k = int(np.argmax(np.abs(a)))
    face = f"{'xyz'[k]}_{'up' if a[k] > 0 else 'down'}"
    tilt = float(np.degrees(np.arccos(np.clip(abs(a[k]) / np.linalg.norm(a), -1.0, 1.0))))
    return face, tilt


@dataclass(frozen=True)
class PositionStats:
    """One still face: mean and standard deviation of the samples, sample count."""
    face: str
    accel_mean: np.ndarray
    accel_std: np.ndarray
    gyro_mean: np.ndarray
    gyro_std: np.ndarray
    n: int
    window: tuple = None      # (i0, i1) in the recording it came from, if known

    @staticmethod
    def from_samples(face, accel, gyro, window=None) -> "PositionStats":
        accel, gyro = np.asarray(accel, dtype=float), np.asarray(gyro, dtype=float)
        if accel.ndim != 2 or accel.shape[1] != 3 or accel.shape != gyro.shape or accel.shape[0] < 2:
            raise SensorCalibrationError(f"face {face}: need (M, 3) accel and gyro with M >= 2, "
                                         f"got {accel.shape} and {gyro.shape}")
        if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(gyro))):
            raise SensorCalibrationError(f"face {face}: non-finite samples")
        return PositionStats(face, accel.mean(0), accel.std(0, ddof=1), gyro.mean(0), gyro.std(0, ddof=1),
                             accel.shape[0], window)


@dataclass
class SensorFit:
    """Coefficients and residuals of one board (SI units, sensor frame)."""
    accel_offset_m_s2: np.ndarray
    accel_correction: np.ndarray        # M, a_cal = M @ (a_nominal - offset)
    gyro_bias_rad_s: np.ndarray
    method: str                          # 'min-max', 'least-squares-diagonal', 'least-squares-full'
    residuals: dict = field(default_factory=dict)
    # K, g_cal = K @ (g_nominal - bias): identity unless fit_gyro_correction() was run.
    gyro_correction: np.ndarray = field(default_factory=lambda: np.eye(3))

    @property
    def accel_scale(self) -> np.ndarray:
        """Scale factors of ``A = M⁻¹`` (nominal units per true unit, ~1)."""
        return np.diag(np.linalg.inv(self.accel_correction)).copy()

    def apply(self, accel_nominal, gyro_nominal):
        """Calibrated (accel, gyro) from nominal samples ``(..., 3)``."""
        accel = (np.asarray(accel_nominal, dtype=float) - self.accel_offset_m_s2) @ self.accel_correction.T
        return accel, (np.asarray(gyro_nominal, dtype=float) - self.gyro_bias_rad_s) @ self.gyro_correction.T


def still_windows(accel, gyro, rate_hz: float, min_s: float = 2.0, gyro_std_rad_s: float = 0.02,
                  accel_std_m_s2: float = 0.15, window_s: float = 0.5) -> list:
    """Index ranges ``[(i0, i1)]`` where the board lies still for at least ``min_s`` (plain stream)."""
    from scipy.ndimage import uniform_filter1d
    w = max(3, int(round(window_s * rate_hz)))
    accel, gyro = np.asarray(accel, float), np.asarray(gyro, float)

    def mstd(x):
        m = uniform_filter1d(x, w, axis=0, mode="nearest")
        return np.sqrt(np.maximum(uniform_filter1d(x * x, w, axis=0, mode="nearest") - m * m, 0).max(axis=1))

    still = (mstd(gyro) < gyro_std_rad_s) & (mstd(accel) < accel_std_m_s2)
    out, start = [], None
    for i, s in enumerate(np.append(still, False)):
        if s and start is None:
            start = i
        elif not s and start is not None:
            if (i - start) / rate_hz >= min_s:
                out.append((start, i))
            start = None
    return out


def still_positions(accel, gyro, rate_hz: float, min_s: float = 2.0) -> list:
    """Every still window of a continuous calibration recording as a :class:`PositionStats`, in
    capture order, labelled by the axis that points up (a face can appear several times: the
    rolling routine comes back to a face after each roll)."""
    return [PositionStats.from_samples(face_of(np.asarray(accel[i0:i1]).mean(0))[0], accel[i0:i1], gyro[i0:i1],
                                       (i0, i1))
            for i0, i1 in still_windows(accel, gyro, rate_hz, min_s)]


def refine_positions(accel, gyro, rate_hz: float, positions, min_s: float = 2.0) -> list:
    """Positions captured live (a hold window cut when the board *became* still, which may hold
    the slow end of a turn) replaced by the still window :func:`still_windows` finds around each in
    the kept stream (the one the offline :func:`calibrate_board` uses), when one overlaps at least
    half of it and shows the same face; otherwise kept as captured. ``accel``/``gyro`` (N, 3)
    the whole stream the positions' ``window`` index."""
    accel, gyro = np.asarray(accel, float), np.asarray(gyro, float)
    found = still_windows(accel, gyro, rate_hz, min_s)
    out = []
    for p in positions:
        best = None
        if p.window is not None:
            i0, i1 = p.window
            overlaps = [(min(i1, b) - max(i0, a), (a, b)) for a, b in found]
            overlap, best = max(overlaps, default=(0, None))
            if overlap < 0.5 * (i1 - i0) or face_of(accel[best[0]:best[1]].mean(0))[0] != p.face:
                best = None
        out.append(p if best is None else
                   PositionStats.from_samples(p.face, accel[best[0]:best[1]], gyro[best[0]:best[1]], best))
    return out


def one_per_face(positions) -> list:
    """The longest window of each face (what :func:`fit_six_position` and :func:`fit_min_max` take)."""
    best = {}
    for p in positions:
        if p.face not in best or p.n > best[p.face].n:
            best[p.face] = p
    return list(best.values())


def positions_from_stream(accel, gyro, rate_hz: float, min_s: float = 2.0) -> list:
    """Split a continuous six-position recording into :class:`PositionStats`, one per face.

    Still windows are labelled by the axis that points up; for a face seen more
    than once the longest window is kept (:func:`still_positions` keeps them all).
    """
    return one_per_face(still_positions(accel, gyro, rate_hz, min_s))


def pooled_by_face(positions) -> dict:
    """face -> one :class:`PositionStats` pooling every window of that face (sample-weighted mean,
    within-window standard deviation), for the per-face residuals and the board file."""
    out = {}
    for f in FACES:
        ps = [p for p in positions if p.face == f]
        if not ps:
            continue
        n = np.array([p.n for p in ps], dtype=float)

        def mean(attr, ps=ps, n=n):
            return (np.array([getattr(p, attr) for p in ps]) * n[:, None]).sum(0) / n.sum()

        def std(attr, ps=ps, n=n):
            return np.sqrt((np.array([getattr(p, attr) ** 2 for p in ps]) * (n - 1)[:, None]).sum(0)
                           / max(n.sum() - len(ps), 1.0))
        out[f] = PositionStats(f, mean("accel_mean"), std("accel_std"), mean("gyro_mean"), std("gyro_std"),
                               int(n.sum()), ps[0].window if len(ps) == 1 else None)
    return out


# The rolling routine (README "Sensor calibration"): the box starts z_up and is rolled over its
# edges, ROLLING_QUARTER_TURNS quarter-turns about x, then about y (plus one to lay z horizontal),
# then about z, each +90° about the board axis (right hand): the faces it shows, in order.
ROLLING_QUARTER_TURNS = 4


def quarter_turn_axis(face_from: str, face_to: str):
    """The board axis ('x', 'y', 'z') a quarter-turn from ``face_from`` onto ``face_to`` rolls
    about (the one perpendicular to both up axes), or None if the two are not 90° apart."""
    a, b = face_from[0], face_to[0]
    if a == b:
        return None
    return next(ax for ax in "xyz" if ax not in (a, b))


def rolled_face(face: str, axis: str) -> str:
    """The face up after rolling the board +90° about its own ``axis`` from ``face`` up."""
    k = _AXIS[axis]
    angle = -np.pi / 2     # the up vector, seen from the board, turns the other way
    c, s = np.cos(angle), np.sin(angle)
    i, j = (k + 1) % 3, (k + 2) % 3
    up = face_vector(face)
    new = up.copy()
    new[i], new[j] = c * up[i] - s * up[j], s * up[i] + c * up[j]
    m = int(np.argmax(np.abs(new)))
    return f"{'xyz'[m]}_{'up' if new[m] > 0 else 'down'}"


def rolling_faces() -> list:
    """The faces of the rolling routine in order (14: start and after each of the 13 rolls)."""
    faces = ["z_up"]
    for axis in "x" * ROLLING_QUARTER_TURNS + "y" * (ROLLING_QUARTER_TURNS + 1) + "z" * ROLLING_QUARTER_TURNS:
        faces.append(rolled_face(faces[-1], axis))
    return faces
