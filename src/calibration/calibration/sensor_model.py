"""Six-position static sensor calibration of one board (accelerometer offset/scale/misalignment, gyro bias).

Plain numpy. Inputs are nominally scaled samples in the **sensor frame** (what the
bridge publishes without a calibration file): accelerometer m/s², gyro rad/s, one
still window per *face*: ``x_up`` means the sensor's +x axis points up (the
specific force reads +g on x), ``x_down`` -x up, and so on for y and z.

Model (the schema of :mod:`marcha_common.sensor_calibration`)::

    a_nominal = A · a_true + offset        a_cal = M · (a_nominal − offset),  M = A⁻¹
    g_nominal = g_true + gyro_bias         g_cal = g_nominal − gyro_bias

``A`` holds the axis scale factors on its diagonal and the cross-axis terms
(misalignment / non-orthogonality of the sensor axes relative to the board's faces)
off it. :func:`fit_min_max` is the thesis's per-axis listing, kept for comparison;
:func:`fit_six_position` is weighted least squares over the face means (with a sloppy
placement it tends to the Ferraris et al. (1995) solution); :func:`fit_gyro_correction`
and :func:`fit_jointly` add the gyro scale from the turns between the positions (after
Fong et al. 2008 and Tedaldi et al. 2014). The gyro bias is the mean over all still
samples (Earth rate, 7.3e-5 rad/s, ignored). The routines (rolling, six faces) and the
method are described in the package README ("Sensor calibration", "Method (board sensor
calibration)"); :func:`calibrate_board` is the entry point.
"""
from __future__ import annotations

import numpy as np

from marcha_common.rotations import quat_multiply_wxyz, rotation_from_wxyz, rotation_to_wxyz

from .sensor_positions import (  # noqa: F401 (re-exported)
    GRAVITY_M_S2, FACES, _AXIS, SensorCalibrationError, face_vector, face_of, PositionStats, SensorFit,
    still_windows, still_positions, refine_positions, one_per_face, positions_from_stream, pooled_by_face,
    ROLLING_QUARTER_TURNS, quarter_turn_axis, rolled_face, rolling_faces)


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
    """Fit the thesis's per-axis formula on the face means: offset from max/min, scale from max.

    Offset ``= -(max + min) / 2`` and scale ``= g / max`` after offset removal, per axis.

    Parameters
    ----------
    positions : sequence of PositionStats
        One still position per face.
    g : float, optional
        Local gravity, m/s².

    Returns
    -------
    SensorFit
    """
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
    """Fit the accelerometer by weighted least squares over the six face means, and the gyro bias.

    Per output axis, with the known true specific force ``g·n_face``: the full ``A`` (12
    unknowns, 18 equations) or the diagonal model (6 unknowns). A reading of an axis lying
    horizontal is weighted down by the placement scatter (estimated from the data), since a
    tilt δ moves it by g·δ and the vertical axis only by g·δ²/2. With a sloppy placement this
    tends to the Ferraris et al. (1995) solution (offset from the two vertical readings per
    axis); with a perfect jig it uses all six readings.

    Parameters
    ----------
    positions, g
        See :func:`fit_min_max`.
    misalignment : {'auto', 'full', 'none'}, optional
        'auto' keeps the cross-axis terms when any is larger than ``significance`` × its
        standard error (sample noise and placement scatter).
    max_face_tilt_deg : float, optional
        Largest tilt of a face off its axis, degrees (a badly held position biases every
        coefficient).
    significance : float, optional
        1.0 is the break-even of bias against variance.

    Returns
    -------
    SensorFit

    Raises
    ------
    SensorCalibrationError
        On a missing, repeated, mislabelled or badly held face.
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


def _integrated_turns(turns, k=None):
    """Rotations (scipy, end relative to start, body frame) of several turns at once.

    ``turns`` [(dt (M-1,), omega (M, 3) rad/s)], ``k`` an optional (3, 3) correction applied to
    omega. Midpoint steps, composed in order by pairwise products (log2 M vectorised passes,
    the same product as a sample-by-sample loop up to rounding)."""
    from scipy.spatial.transform import Rotation
    length = max(len(dt) for dt, _ in turns)
    q = np.zeros((len(turns), length, 4))
    q[..., 0] = 1.0
    for i, (dt, w) in enumerate(turns):
        if k is not None:
            w = w @ k.T
        q[i, :len(dt)] = rotation_to_wxyz(Rotation.from_rotvec(0.5 * (w[1:] + w[:-1]) * dt[:, None]))
    while q.shape[1] > 1:
        if q.shape[1] % 2:
            q = np.concatenate([q, np.tile([1.0, 0.0, 0.0, 0.0], (q.shape[0], 1, 1))], axis=1)
        q = quat_multiply_wxyz(q[:, 0::2], q[:, 1::2])
    return rotation_from_wxyz(q[:, 0])


def fit_gyro_correction(t, accel_cal, gyro_nominal, windows, prior_sd: float = 0.01,
                        direction_sd_rad: float = np.radians(0.5), min_turns: int = 4) -> tuple:
    """Fit the gyro scale and cross-axis correction from the turns between the still positions.

    ``g_cal = K·(g_nominal − bias)``: in-field calibration without a turntable, after Fong
    et al. 2008 and Tedaldi et al. 2014. Between two consecutive positions the gyro,
    integrated with the bias interpolated between the two still means, must turn the first
    position's gravity direction into the second's. Five turns give ten such constraints for
    the nine entries of ``K``: too few to fit freely (the accelerometer's direction errors
    from the placement would be amplified), so the fit is the maximum a posteriori estimate
    with the datasheet's spread as the prior (MPU-6050: scale ±3 %, cross-axis ±2 %, i.e.
    ``prior_sd`` ≈ 1 % per entry): the well-determined combinations are corrected, the
    others stay near nominal.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times of one continuous recording, s.
    accel_cal : ndarray, shape (N, 3)
        Calibrated specific force (:meth:`SensorFit.apply`), sensor frame, m/s².
    gyro_nominal : ndarray, shape (N, 3)
        Angular velocity at nominal scale, sensor frame, rad/s.
    windows : list of (int, int)
        Still positions as index ranges.
    prior_sd : float, optional
        Prior SD of each entry of ``K - I``.
    direction_sd_rad : float, optional
        SD of each gravity direction, rad.
    min_turns : int, optional
        Fewest usable turns for a fit.

    Returns
    -------
    K : ndarray, shape (3, 3)
        Gyro correction; the identity with fewer than ``min_turns`` usable turns (data gaps,
        positions missing).
    info : dict
        ``used`` (bool), ``turns`` and the direction residuals (deg).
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
            out.append((_integrated_turns([(dt, w)], k)[0].inv().apply(ga) - gb) / direction_sd_rad)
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


def _perpendicular_axes(n):
    """The two sensor axes perpendicular to the nominal face vector ``n`` (a tilt's components)."""
    k = int(np.argmax(np.abs(n)))
    e = np.eye(3)
    return e[(k + 1) % 3], e[(k + 2) % 3]


# Datasheet tolerances (MPU-6050 PS rev. 3.4: sensitivity ±3 %, cross-axis ±2 %, accelerometer
# and gyro alike) read as two standard deviations: the prior of the joint fit's matrices.
DATASHEET_SCALE_SD = 0.015
DATASHEET_CROSS_AXIS_SD = 0.01
# Error of one turn integrated from the gyro (direction of gravity after the turn): angle random
# walk over a 3 s turn ~0.01°, bias change across it ~0.01°, and mostly the hand tremor sampled
# at the output rate behind the DLPF (~0.1°); 0.2° leaves room for a faster operator.
TURN_DIRECTION_SD_RAD = np.radians(0.2)
# Face means are dithered by the noise, but not better than ~0.2 mg (quantisation of ±8 g is
# 0.24 mg/LSB, DLPF-correlated samples, non-linearity).
FACE_MEAN_FLOOR_M_S2 = 2e-3
MIN_PLACEMENT_TILT_SD_RAD = np.radians(0.2)
MAX_PLACEMENT_TILT_SD_RAD = np.radians(2.0)
PLACEMENT_PRIOR_ITERATIONS = 4
# A joint fit whose χ² exceeds this quantile is refused (1 in 1000 good recordings would be).
CHI2_REFUSAL_QUANTILE = 0.999


# A gyro axis whose scale the fit determined no better than this (posterior SD, %) was not turned
# enough while lying horizontal: the board file says so and the operator is warned. The prior is
# DATASHEET_SCALE_SD (1.5 %); 0.3 % is what a 360° roll about the axis gives with margin (~0.1 %),
# and below the scale residual that still cost the worst simulated subject ankle accuracy.
GYRO_SCALE_SD_WARN_PCT = 0.3


def fit_jointly(t, accel_nominal, gyro_nominal, positions, g: float = GRAVITY_M_S2, initial: SensorFit = None,
                min_turns: int = 4, max_residual_deg: float = None) -> tuple:
    """Fit accelerometer and gyro in one maximum a posteriori problem over the positions and the turns between them.

    For a recording (rolling routine or six faces) whose positions are held by hand (placement
    tilts unknown) and turned between (the turns give the gyro scale/cross-axis, after Fong et
    al. 2008 and Tedaldi et al. 2014). Unknowns: accelerometer offset ``o`` (3) and matrix
    ``A`` (9), gyro correction ``K`` (9), and two tilt angles per still position (a face
    visited twice is two positions). Observations: the position means ``u_i = g·A·n_i + o``
    (standard error of the mean from the samples) and, per turn, the first position's gravity
    direction turned by the gyro (integrated with ``K``, bias interpolated between the still
    means) onto the next one's. Priors: the datasheet's spread of ``A − I`` and ``K − I``
    (:data:`DATASHEET_SCALE_SD`, :data:`DATASHEET_CROSS_AXIS_SD`) and the placement scatter of
    the tilts (from :func:`fit_six_position`, at least 0.2°). A tilt moves a horizontal axis's
    reading exactly like a cross-axis term; the turns tie the directions together through the
    gyro and so separate the two. A turn observes a gyro axis's scale only as far as that axis
    lay off vertical, so which entries are determined depends on the routine (package README,
    "Method (board sensor calibration)"). A rotation common to both sensors stays unobservable
    (fixed by the priors near the board's faces); the anatomical calibration absorbs it.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times of the one continuous recording the positions come from, s.
    accel_nominal : ndarray, shape (N, 3)
        Specific force at nominal scale, sensor frame, m/s².
    gyro_nominal : ndarray, shape (N, 3)
        Angular velocity at nominal scale, sensor frame, rad/s.
    positions : sequence of PositionStats
        Still positions with their ``window``, any number per face (e.g. :func:`still_positions`).
    g : float, optional
        Local gravity, m/s².
    initial : SensorFit, optional
        The :func:`fit_six_position` result; computed from the longest window per face if None
        (its checks refuse bad faces).
    min_turns : int, optional
        Fewest usable turns for a fit.
    max_residual_deg : float, optional
        Largest rms turn residual accepted, degrees (default :data:`MAX_GYRO_FIT_RESIDUAL_DEG`).

    Returns
    -------
    fit : SensorFit
        The joint fit; when refused, ``initial`` with a nominal gyro scale.
    info : dict
        ``used`` (False with a ``reason`` when too few turns are usable, the turns' rms residual
        exceeds ``max_residual_deg`` or χ² its limit; every axis then poorly determined), the
        turn residuals, the standard errors (%) of the accelerometer cross-axis and gyro
        correction entries, ``gyro_scale_sd_pct`` per axis (posterior SD from the Gauss-Newton
        covariance; the prior's value means the data said nothing) and
        ``poorly_determined_axes`` (above :data:`GYRO_SCALE_SD_WARN_PCT`).
    """
    if max_residual_deg is None:
        max_residual_deg = MAX_GYRO_FIT_RESIDUAL_DEG
    if initial is None:
        initial = fit_six_position(one_per_face(positions), g=g)
    t = np.asarray(t, dtype=float)
    accel_nominal, gyro_nominal = np.asarray(accel_nominal, float), np.asarray(gyro_nominal, float)
    if any(p.window is None for p in positions):
        return initial, _not_determined({"used": False, "turns": 0,
                                         "reason": "positions without their window in the recording"})
    pos = sorted(positions, key=lambda p: p.window[0])
    turns, turn_from = _turns_between(t, gyro_nominal, pos)
    info = {"method": "joint", "positions": len(pos), "turns": len(turns), "used": len(turns) >= min_turns}
    if not info["used"]:
        info["reason"] = f"{len(turns)} usable turns between the faces"
        return initial, _not_determined(info)
    problem = _JointProblem(pos, turns, turn_from, g)
    sol, tilt_sd = _solve_joint(problem, initial)
    info["placement_tilt_prior_deg"] = float(np.degrees(tilt_sd))
    o, a, k, n = problem.unpack(sol.x)
    if not _joint_fit_consistent(problem, sol, info, max_residual_deg):
        return initial, _not_determined(info)
    _joint_uncertainty(sol, info)
    by_face = pooled_by_face(positions)
    fit = SensorFit(o, np.linalg.inv(a), _gyro_bias(by_face), "least-squares-joint", gyro_correction=k)
    fit.residuals = _residuals(fit, by_face, g)
    fit.residuals["placement_tilt_rms_deg"] = info["face_tilt_rms_deg"]
    fit.residuals["accel_residual_std_m_s2"] = float(np.hypot(fit.residuals["accel_norm_rms_m_s2"],
                                                              g * info["accel_cross_axis_se_max_pct"] / 100))
    fit.residuals["cross_axis_max"] = float(np.max(np.abs((a - np.diag(np.diag(a)))) / np.diag(a)[None, :]))
    return fit, info


def _turns_between(t, gyro_nominal, pos):
    """Bias-corrected turns between consecutive positions, with the index of each turn's first position.

    Per turn: the sample intervals (s) and the angular velocity less the bias interpolated between
    the two positions' gyro means (rad/s). A turn over a gap in ``t`` is left out."""
    dt_nom = float(np.median(np.diff(t)))
    turns, turn_from = [], []
    for ia in range(len(pos) - 1):
        (a0, a1), (b0, b1) = pos[ia].window, pos[ia + 1].window
        i0, i1 = a1 - 1, b0 + 1
        if i1 - i0 < 3 or np.any(np.diff(t[i0:i1]) > 1.5 * dt_nom):
            continue                     # a gap: the turn cannot be integrated
        ba, bb = gyro_nominal[a0:a1].mean(0), gyro_nominal[b0:b1].mean(0)
        s = (t[i0:i1] - t[i0]) / (t[i1 - 1] - t[i0])
        w = gyro_nominal[i0:i1] - (1.0 - s)[:, None] * ba - s[:, None] * bb
        turns.append((np.diff(t[i0:i1]), w))
        turn_from.append(ia)
    return turns, np.array(turn_from, dtype=int)


class _JointProblem:
    """Whitened residuals of the joint fit over its parameter vector ``p``.

    ``p``: accelerometer offset (3, m/s²), ``A − I`` (9), ``K − I`` (9), then two tilt angles (rad)
    per position about the axes perpendicular to its face."""

    def __init__(self, pos, turns, turn_from, g):
        self.m, self.turns, self.turn_from, self.g = len(pos), turns, turn_from, g
        self.u = np.array([p.accel_mean for p in pos])                                     # (m, 3)
        self.sigma = np.sqrt(np.array([p.accel_std ** 2 / p.n for p in pos]) + FACE_MEAN_FLOOR_M_S2 ** 2)
        self.n0 = np.array([face_vector(p.face) for p in pos])
        self.perp = np.array([_perpendicular_axes(n) for n in self.n0])                   # (m, 2, 3)
        self.prior_sd = np.where(np.eye(3, dtype=bool), DATASHEET_SCALE_SD, DATASHEET_CROSS_AXIS_SD).ravel()

    def unpack(self, p):
        """Offset ``o``, matrices ``A`` and ``K`` and the tilted unit face vectors of ``p``."""
        tilts = p[21:].reshape(self.m, 2)
        n = self.n0 + tilts[:, :1] * self.perp[:, 0] + tilts[:, 1:] * self.perp[:, 1]
        return p[:3], np.eye(3) + p[3:12].reshape(3, 3), np.eye(3) + p[12:21].reshape(3, 3), \
            n / np.linalg.norm(n, axis=1, keepdims=True)

    def turn_errors(self, k, n):
        """Per turn, the first position's gravity direction turned by the gyro minus the next one's."""
        return _integrated_turns(self.turns, k).inv().apply(n[self.turn_from]) - n[self.turn_from + 1]

    def residuals(self, p, tilt_sd):
        """Every residual in units of its standard deviation (face means, priors, turns)."""
        o, a, k, n = self.unpack(p)
        return np.concatenate([((self.u - (self.g * n @ a.T + o)) / self.sigma).ravel(), p[3:12] / self.prior_sd,
                               p[12:21] / self.prior_sd, p[21:] / tilt_sd,
                               self.turn_errors(k, n).ravel() / TURN_DIRECTION_SD_RAD])


def _solve_joint(problem, initial):
    """Solve the joint fit from ``initial`` (Levenberg-Marquardt); returns the solution and the tilt prior (rad)."""
    from scipy.optimize import least_squares
    # The placement scatter (the tilts' prior) starts from the six faces' estimate, which is rough
    # (one opposite-face pair per axis). Too small, it pulls every tilt to its nominal face and
    # fails the χ² check although the data are good; so while the fitted tilts' rms exceeds the
    # prior by more than 10 % the fit is repeated with that rms (empirical Bayes, increasing only:
    # shrinkage keeps the fitted rms below a prior that is large enough).
    tilt_sd = max(np.radians(initial.residuals.get("placement_tilt_rms_deg", 0.0)), MIN_PLACEMENT_TILT_SD_RAD)
    p0 = np.zeros(21 + 2 * problem.m)
    p0[:3] = initial.accel_offset_m_s2
    p0[3:12] = (np.linalg.inv(initial.accel_correction) - np.eye(3)).ravel()
    sol = least_squares(problem.residuals, p0, method="lm", args=(tilt_sd,))
    for _ in range(PLACEMENT_PRIOR_ITERATIONS):
        fitted = float(np.sqrt(np.mean(sol.x[21:] ** 2)))
        if fitted <= 1.1 * tilt_sd:
            break
        tilt_sd = min(fitted, MAX_PLACEMENT_TILT_SD_RAD)
        sol = least_squares(problem.residuals, sol.x, method="lm", args=(tilt_sd,))
    return sol, tilt_sd


def _joint_fit_consistent(problem, sol, info, max_residual_deg) -> bool:
    """Record the joint fit's residuals and χ² in ``info``; False (with a ``reason``) when they refuse it."""
    from scipy.stats import chi2
    o, a, k, n = problem.unpack(sol.x)
    turn_err = problem.turn_errors(k, n)
    info["direction_residual_rms_deg"] = float(np.degrees(np.sqrt(np.mean(np.sum(turn_err ** 2, 1)) / 2.0)))
    info["face_residual_rms_m_s2"] = float(np.sqrt(np.mean((problem.u - (problem.g * n @ a.T + o)) ** 2)))
    info["face_tilt_rms_deg"] = float(np.degrees(np.sqrt(np.mean(sol.x[21:] ** 2))))
    info["chi2"] = float(2.0 * sol.cost)
    # Consistency: the residuals are in units of their standard deviations and every prior term
    # comes with its parameter, so the total is χ² with as many degrees of freedom as readings
    # and turn constraints; a knock or an unseen gap during a turn shows as a far larger value.
    n_obs = 3 * problem.m + 2 * len(problem.turns)
    info["chi2_limit"] = float(chi2.ppf(CHI2_REFUSAL_QUANTILE, n_obs))
    if info["direction_residual_rms_deg"] > max_residual_deg or info["chi2"] > info["chi2_limit"]:
        info.update(used=False, reason=f"turns not explained ({info['direction_residual_rms_deg']:.2f}° rms, "
                                       f"χ² {info['chi2']:.0f} > {info['chi2_limit']:.0f} for {n_obs} readings): "
                                       f"handled with gaps or knocks")
        return False
    return True


def _joint_uncertainty(sol, info):
    """Record the joint fit's standard errors (%) in ``info`` and name the poorly determined gyro axes."""
    # Standard errors from the Gauss-Newton covariance (residuals are in units of their SD), i.e.
    # the posterior's: an entry the data do not constrain keeps its prior SD.
    cov = np.linalg.pinv(sol.jac.T @ sol.jac)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    off = ~np.eye(3, dtype=bool).ravel()
    info["accel_cross_axis_se_max_pct"] = float(100 * se[3:12][off].max())
    info["accel_scale_se_max_pct"] = float(100 * se[3:12][~off].max())
    info["gyro_correction_se_max_pct"] = float(100 * se[12:21].max())
    info["gyro_scale_sd_pct"] = [float(100 * se[12 + 4 * j]) for j in range(3)]
    info["gyro_cross_axis_sd_pct"] = (100 * se[12:21].reshape(3, 3)).round(4).tolist()
    info["poorly_determined_axes"] = [ax for ax, sd in zip("xyz", info["gyro_scale_sd_pct"])
                                      if sd > GYRO_SCALE_SD_WARN_PCT]


def _not_determined(info):
    """``info`` of a fit that left the gyro nominal: every axis's scale is only known to the datasheet."""
    info["gyro_scale_sd_pct"] = [100 * DATASHEET_SCALE_SD] * 3
    info["poorly_determined_axes"] = ["x", "y", "z"]
    return info


def gyro_determination_warning(info) -> str:
    """Word a one-line warning naming the gyro axes whose scale the calibration did not determine.

    Parameters
    ----------
    info : dict
        ``info`` from :func:`fit_jointly`.

    Returns
    -------
    str
        The warning, or ``''`` when every axis is determined.
    """
    axes = info.get("poorly_determined_axes", ["x", "y", "z"])
    if not axes:
        return ""
    sds = info.get("gyro_scale_sd_pct", [100 * DATASHEET_SCALE_SD] * 3)
    detail = ", ".join(f"{ax} ±{sds['xyz'.index(ax)]:.2f} %" for ax in axes)
    why = f"no gyro correction ({info['reason']})" if not info.get("used") else "axis not turned enough"
    return (f"gyro scale poorly determined on axis {'/'.join(axes)} ({detail}; limit "
            f"{GYRO_SCALE_SD_WARN_PCT:g} %): {why}; redo the rolling routine (four quarter-turns about "
            f"each board axis lying horizontal)")


def calibrate_board(t, accel_nominal, gyro_nominal, rate_hz: float, g: float = GRAVITY_M_S2):
    """Run the once-per-board calibration from one continuous recording at nominal scale.

    For the rolling routine (or six faces): every still position (:func:`still_positions`),
    :func:`fit_six_position` on the longest window of each face (which refuses bad or missing
    faces), then the accelerometer and gyro together from all the positions and the turns
    between them (:func:`fit_jointly`). When the turns cannot be used the six-position fit
    stands with a nominal gyro scale.

    Parameters
    ----------
    t : ndarray, shape (N,)
        Sample times, s.
    accel_nominal : ndarray, shape (N, 3)
        Specific force at nominal scale, sensor frame, m/s².
    gyro_nominal : ndarray, shape (N, 3)
        Angular velocity at nominal scale, sensor frame, rad/s.
    rate_hz : float
        Sample rate, Hz.
    g : float, optional
        Local gravity, m/s².

    Returns
    -------
    fit : SensorFit
    positions : list of PositionStats
        One per face.
    gyro_fit_summary : dict
        ``info`` of :func:`fit_jointly`; :func:`gyro_determination_warning` of it names any
        gyro axis the recording did not determine.

    Notes
    -----
    The three values are what :func:`calibration.board_file.write_board_file` takes.
    """
    every = still_positions(accel_nominal, gyro_nominal, rate_hz)
    positions = one_per_face(every)
    initial = fit_six_position(positions, g=g)
    fit, gyro_fit = fit_jointly(t, accel_nominal, gyro_nominal, every, g=g, initial=initial)
    return fit, positions, gyro_fit
