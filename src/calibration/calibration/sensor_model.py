"""Six-position static sensor calibration of one board (accelerometer offset/scale/misalignment, gyro bias).

Plain numpy. Inputs are nominally scaled samples in the **sensor frame** (what the
bridge publishes without a calibration file): accelerometer m/s², gyro rad/s, one
still window per *face*: ``x_up`` means the sensor's +x axis points up (the
specific force reads +g on x), ``x_down`` -x up, and so on for y and z.

Model (the schema of :mod:`imu_driver.sensor_calibration`)::

    a_nominal = A · a_true + offset        a_cal = M · (a_nominal − offset),  M = A⁻¹
    g_nominal = g_true + gyro_bias         g_cal = g_nominal − gyro_bias

``A`` holds the axis scale factors on its diagonal and the cross-axis terms
(misalignment / non-orthogonality of the sensor axes relative to the board's faces)
off it. Fits:

* :func:`fit_min_max`: the thesis's listing (offset = −(max+min)/2, scale =
  g/max after offset removal, per axis); kept for comparison.
* :func:`fit_six_position`: weighted least squares over the six face means with the
  known true specific force ``g·n_face``, per output axis: the full ``A`` (12
  unknowns, 18 equations) or the diagonal model (6 unknowns). A reading of an axis
  lying horizontal is weighted down by the placement scatter (estimated from the
  data), since a tilt δ moves it by g·δ and the vertical axis only by g·δ²/2. With a
  sloppy placement this tends to the Ferraris et al. (1995) solution (offset from the
  two vertical readings per axis); with a perfect jig it uses all six readings.

The gyro bias is the mean over all still samples (Earth rate, 7.3e-5 rad/s, ignored).
Gyro scale cannot be observed from static positions and is left nominal.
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


def _check_positions(positions):
    faces = [p.face for p in positions]
    missing = [f for f in FACES if f not in faces]
    if missing:
        raise SensorCalibrationError(f"faces missing: {', '.join(missing)}")
    dup = sorted({f for f in faces if faces.count(f) > 1})
    if dup:
        raise SensorCalibrationError(f"faces captured twice: {', '.join(dup)}")
    for p in positions:
        seen, tilt = face_of(p.accel_mean)
        if seen != p.face:
            raise SensorCalibrationError(f"position labelled {p.face} shows {seen} up: wrong face")
    return {p.face: p for p in positions}


def _gyro_bias(by_face):
    n = np.array([by_face[f].n for f in FACES], dtype=float)
    means = np.array([by_face[f].gyro_mean for f in FACES])
    return (means * n[:, None]).sum(0) / n.sum()


def _residuals(fit: SensorFit, by_face, g):
    out = {}
    norm_err, dir_err = [], []
    for f in FACES:
        a, _ = fit.apply(by_face[f].accel_mean, np.zeros(3))
        norm_err.append(float(np.linalg.norm(a) - g))
        dir_err.append(float(np.degrees(np.arccos(np.clip(a @ face_vector(f) / np.linalg.norm(a), -1, 1)))))
    out["accel_norm_error_m_s2"] = dict(zip(FACES, norm_err))
    out["accel_direction_error_deg"] = dict(zip(FACES, dir_err))
    out["accel_norm_rms_m_s2"] = float(np.sqrt(np.mean(np.square(norm_err))))
    out["accel_noise_std_m_s2"] = float(np.sqrt(np.mean([np.mean(by_face[f].accel_std ** 2) for f in FACES])))
    out["gyro_noise_std_rad_s"] = float(np.sqrt(np.mean([np.mean(by_face[f].gyro_std ** 2) for f in FACES])))
    gm = np.array([by_face[f].gyro_mean for f in FACES])
    out["gyro_bias_spread_rad_s"] = float(np.max(np.linalg.norm(gm - fit.gyro_bias_rad_s, axis=1)))
    # Per-axis scatter of the six face means about the bias: how well the bias holds
    # (drift, noise) over the calibration, the gyro's residual error after correction.
    out["gyro_bias_residual_std_rad_s"] = float(np.sqrt(np.mean((gm - fit.gyro_bias_rad_s) ** 2)))
    return out


def fit_min_max(positions, g: float = GRAVITY_M_S2) -> SensorFit:
    """The thesis's per-axis formula on the face means: offset from max/min, scale from max."""
    by_face = _check_positions(positions)
    means = np.array([by_face[f].accel_mean for f in FACES])
    hi, lo = means.max(0), means.min(0)
    offset = (hi + lo) / 2.0                     # the listing's -(max+min)/2 with our sign convention
    scale = g / (hi - offset)                    # 9.78/max(a - offset) with g instead of 9.78
    fit = SensorFit(offset, np.diag(scale), _gyro_bias(by_face), "min-max")
    fit.residuals = _residuals(fit, by_face, g)
    return fit


def fit_six_position(positions, g: float = GRAVITY_M_S2, misalignment: str = "auto",
                     max_face_tilt_deg: float = 10.0, significance: float = 1.0) -> SensorFit:
    """Least-squares six-position fit (module docstring).

    ``misalignment``: 'auto' (full matrix if supported), 'full' or 'none'. Each face
    must be within ``max_face_tilt_deg`` of its axis (a badly held position biases
    every coefficient). In 'auto' the cross-axis terms are kept when any is larger
    than ``significance`` × its standard error (sample noise and placement scatter);
    1.0 is the break-even of bias against variance.
    """
    if misalignment not in ("auto", "full", "none"):
        raise ValueError(f"misalignment must be 'auto', 'full' or 'none', got {misalignment!r}")
    by_face = _check_positions(positions)
    for f in FACES:
        _, tilt = face_of(by_face[f].accel_mean)
        if tilt > max_face_tilt_deg:
            raise SensorCalibrationError(f"face {f} held {tilt:.1f}° off its axis (limit {max_face_tilt_deg}°): "
                                         f"put the board flat on that face")
    U = np.array([by_face[f].accel_mean for f in FACES]).T            # (3, 6) measured means
    N = np.array([face_vector(f) for f in FACES]).T                   # (3, 6) true "up" per face
    noise_var = np.array([by_face[f].accel_std ** 2 / by_face[f].n for f in FACES]).T   # (3, 6) var of means
    # A face placed a small angle δ off its axis changes the reading of an axis lying
    # horizontal by g·δ (first order) but that of the vertical axis by g·δ²/2 only. With
    # σ_t the placement scatter, each reading gets the weight 1/(σ_n² + g²σ_t²·[horizontal]).
    # σ_t is estimated from the data: for a horizontal axis j, the sum of its readings on
    # the two opposite faces k+ and k- cancels A_jk and leaves 2·o_j + g·(δ+ + δ-).
    vertical = np.abs(N) > 0.5                                           # (3, 6): axis j vertical in face i
    o_vertical = np.array([U[j, vertical[j]].mean() for j in range(3)])   # Ferraris's offset estimate
    sums = []
    for k, ax in enumerate("xyz"):
        ip, im = FACES.index(f"{ax}_up"), FACES.index(f"{ax}_down")
        for j in range(3):
            if j != k:
                sums.append(U[j, ip] + U[j, im] - 2.0 * o_vertical[j])
    tilt_var = max(float(np.mean(np.square(sums))) / (2.0 * g * g) - float(np.mean(noise_var)) / (g * g), 0.0)
    weights = 1.0 / (noise_var + np.where(vertical, 0.0, g * g * tilt_var))
    weights = np.maximum(weights, 1e-12)

    def row_fit(j, full):
        cols = [k for k in range(3) if full or k == j]
        X = np.column_stack([g * N[k] for k in cols] + [np.ones(6)])    # (6, p)
        W = weights[j]
        beta = np.linalg.solve(X.T @ (X * W[:, None]), X.T @ (W * U[j]))
        cov = np.linalg.inv(X.T @ (X * W[:, None]))
        row = np.zeros(3)
        row[cols] = beta[:-1]
        se = np.zeros(3)
        se[cols] = np.sqrt(np.diag(cov)[:-1])
        return row, beta[-1], se

    A_full, off_full, se_full = np.zeros((3, 3)), np.zeros(3), np.zeros((3, 3))
    A_diag, off_diag_model = np.zeros((3, 3)), np.zeros(3)
    for j in range(3):
        A_full[j], off_full[j], se_full[j] = row_fit(j, True)
        A_diag[j], off_diag_model[j], _ = row_fit(j, False)
    off_diag = ~np.eye(3, dtype=bool)
    significant = np.abs(A_full[off_diag]) > significance * np.maximum(se_full[off_diag], 1e-12)
    use_full = misalignment == "full" or (misalignment == "auto" and bool(np.any(significant)))
    if use_full:
        A, offset, method = A_full, off_full, "least-squares-full"
    else:
        A, offset, method = A_diag, off_diag_model, "least-squares-diagonal"
    fit = SensorFit(offset, np.linalg.inv(A), _gyro_bias(by_face), method)
    fit.residuals = _residuals(fit, by_face, g)
    fit.residuals["misalignment_significant"] = bool(np.any(significant))
    fit.residuals["placement_tilt_rms_deg"] = float(np.degrees(np.sqrt(tilt_var)))
    # Expected error of a calibrated reading: the face fit plus what the placement scatter
    # leaves in the cross-axis terms (≈ g·σ_t/√2 per axis; the benchmark confirms the size).
    fit.residuals["accel_residual_std_m_s2"] = float(np.sqrt(fit.residuals["accel_norm_rms_m_s2"] ** 2
                                                             + g * g * tilt_var / 2.0))
    fit.residuals["significant_cross_axis_terms"] = int(np.count_nonzero(significant))
    fit.residuals["cross_axis_max"] = float(np.max(np.abs(A_full[off_diag] / np.diag(A_full)[np.where(off_diag)[1]])))
    return fit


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


def positions_from_stream(accel, gyro, rate_hz: float, min_s: float = 2.0) -> list:
    """Split a continuous six-position recording into :class:`PositionStats`, one per face.

    Still windows are labelled by the axis that points up; for a face seen more
    than once the longest window is kept.
    """
    best = {}
    for i0, i1 in still_windows(accel, gyro, rate_hz, min_s):
        a = np.asarray(accel[i0:i1])
        face, _ = face_of(a.mean(0))
        if face not in best or i1 - i0 > best[face][1] - best[face][0]:
            best[face] = (i0, i1)
    return [PositionStats.from_samples(f, accel[i0:i1], gyro[i0:i1], (i0, i1)) for f, (i0, i1) in best.items()]


def _integrated_turn(dt, omega):
    """Rotation (scipy, end relative to start, body frame) from body rates (M, 3) rad/s, midpoint steps."""
    from scipy.spatial.transform import Rotation
    steps = Rotation.from_rotvec(0.5 * (omega[1:] + omega[:-1]) * dt[:, None]).as_quat()
    x, y, z, w = 0.0, 0.0, 0.0, 1.0
    for bx, by, bz, bw in steps:
        x, y, z, w = (w * bx + x * bw + y * bz - z * by, w * by - x * bz + y * bw + z * bx,
                      w * bz + x * by - y * bx + z * bw, w * bw - x * bx - y * by - z * bz)
    return Rotation.from_quat([x, y, z, w])


def fit_gyro_correction(t, accel_cal, gyro_nominal, windows, prior_sd: float = 0.01,
                        direction_sd_rad: float = np.radians(0.5), min_turns: int = 4) -> tuple:
    """Gyro scale and cross-axis correction ``K`` (``g_cal = K·(g_nominal − bias)``) from the turns
    between the still positions of a six-position recording (in-field calibration without a
    turntable, after Fong et al. 2008 and Tedaldi et al. 2014).

    ``t`` (N,) s of one continuous recording, ``accel_cal`` (N, 3) m/s² already calibrated
    (:meth:`SensorFit.apply`), ``gyro_nominal`` (N, 3) rad/s nominal scale, ``windows``
    [(i0, i1)] still positions. Between two consecutive positions the gyro, integrated with
    the bias interpolated between the two still means, must turn the first position's
    gravity direction into the second's. Five turns give ten such constraints for the nine
    entries of ``K``: too few to fit freely (the accelerometer's direction errors, ~0.5°
    per face from the placement, would be amplified), so the fit is the maximum a
    posteriori estimate with the datasheet's spread as the prior (MPU-6050: scale ±3 %,
    cross-axis ±2 %, i.e. ``prior_sd`` ≈ 1 % per entry) and ``direction_sd_rad`` per
    gravity direction: the well-determined combinations are corrected, the others stay
    near nominal. Returns ``(K, info)``; with fewer than ``min_turns`` usable turns
    (data gaps, positions missing) ``K`` is the identity and ``info['used']`` False.
    """
    from scipy.optimize import least_squares
    t = np.asarray(t, dtype=float)
    accel_cal, gyro_nominal = np.asarray(accel_cal, float), np.asarray(gyro_nominal, float)
    windows = sorted((int(a), int(b)) for a, b in windows)
    dt_nom = float(np.median(np.diff(t)))
    turns = []
    for (a0, a1), (b0, b1) in zip(windows[:-1], windows[1:]):
        i0, i1 = a1 - 1, b0 + 1
        if i1 - i0 < 3 or np.any(np.diff(t[i0:i1]) > 1.5 * dt_nom):
            continue                     # a gap: the turn cannot be integrated
        ga, gb = accel_cal[a0:a1].mean(0), accel_cal[b0:b1].mean(0)
        ba, bb = gyro_nominal[a0:a1].mean(0), gyro_nominal[b0:b1].mean(0)
        u = (t[i0:i1] - t[i0]) / (t[i1 - 1] - t[i0])
        w = gyro_nominal[i0:i1] - (1.0 - u)[:, None] * ba - u[:, None] * bb
        turns.append((np.diff(t[i0:i1]), w, ga / np.linalg.norm(ga), gb / np.linalg.norm(gb)))
    info = {"turns": len(turns), "used": len(turns) >= min_turns}
    if not info["used"]:
        return np.eye(3), info

    def residuals(p):
        k = np.eye(3) + p.reshape(3, 3)
        out = [p / prior_sd]
        for dt, w, ga, gb in turns:
            out.append((_integrated_turn(dt, w @ k.T).inv().apply(ga) - gb) / direction_sd_rad)
        return np.concatenate(out)

    r0 = residuals(np.zeros(9))[9:]
    sol = least_squares(residuals, np.zeros(9), method="lm")
    k = np.eye(3) + sol.x.reshape(3, 3)
    info["direction_residual_rms_deg"] = float(np.degrees(direction_sd_rad * np.sqrt(np.mean(sol.fun[9:] ** 2))))
    info["direction_residual_nominal_rms_deg"] = float(np.degrees(direction_sd_rad * np.sqrt(np.mean(r0 ** 2))))
    return k, info


# A turn fit that leaves the gravity directions this far off (rms) did not explain the
# turns (the board was knocked, or the capture has gaps): the correction is not used.
MAX_GYRO_FIT_RESIDUAL_DEG = 2.0


def accept_gyro_correction(fit: SensorFit, t, accel_nominal, gyro_nominal, windows,
                           max_residual_deg: float = MAX_GYRO_FIT_RESIDUAL_DEG) -> dict:
    """:func:`fit_gyro_correction` on one six-position capture (nominal-scale samples, the
    still ``windows``) with its acceptance check; sets ``fit.gyro_correction`` only when it
    holds. Returns the fit's summary (``used``, ``turns``, residuals, ``reason`` if unused),
    as written to the board file."""
    k, info = fit_gyro_correction(t, fit.apply(accel_nominal, gyro_nominal)[0], gyro_nominal, windows)
    if info["used"] and info["direction_residual_rms_deg"] > max_residual_deg:
        info.update(used=False, reason=f"turns not explained ({info['direction_residual_rms_deg']:.2f}° rms > "
                                       f"{max_residual_deg}°): handled with gaps or knocks")
    elif not info["used"]:
        info["reason"] = f"{info['turns']} usable turns between the faces"
    if info["used"]:
        fit.gyro_correction = k
    return info


def calibrate_board(t, accel_nominal, gyro_nominal, rate_hz: float, g: float = GRAVITY_M_S2):
    """The once-per-board calibration from one continuous six-position recording at nominal
    scale (``t`` (N,) s, ``accel_nominal``/``gyro_nominal`` (N, 3)): the still faces
    (:func:`positions_from_stream`), :func:`fit_six_position`, and the gyro correction from
    the turns between them (:func:`accept_gyro_correction`). Returns ``(fit, positions,
    gyro_fit_summary)``, what :func:`calibration.board_file.write_board_file` takes."""
    positions = positions_from_stream(accel_nominal, gyro_nominal, rate_hz)
    fit = fit_six_position(positions, g=g)
    gyro_fit = accept_gyro_correction(fit, t, accel_nominal, gyro_nominal, [p.window for p in positions])
    return fit, positions, gyro_fit
