"""Per-board sensor calibration file (YAML): schema, loading, saving, applying.

Written by the calibration package, read by ``can_bridge`` (parameter
``sensor_calibration_file``). Schema v1 (also in docs/protocol.md)::

    format: marcha_sensor_calibration
    version: 1
    board_id: 2                 # the board this file belongs to
    segment: thigh_r            # optional, informative
    accel_range_g: 8            # the ranges the calibration was made at
    gyro_range_dps: 1000
    accel_offset_mps2: [ox, oy, oz]        # subtracted from the nominally scaled accel
    accel_correction: [[..],[..],[..]]     # 3x3, a = C @ (a_nominal - offset)
    gyro_bias_radps: [bx, by, bz]          # g = K @ (g_nominal - bias)
    gyro_correction: [[..],[..],[..]]      # optional 3x3 K (scale, cross-axis); identity if absent
    accel_residual_std_mps2: 0.02          # optional: residual error after calibration
    gyro_residual_std_radps: 0.002         # optional
    method: six-position                   # optional, informative
    created: 2026-12-14T18:00:00Z          # optional, informative

All vectors are in the sensor frame, SI units. No rclpy here.
"""
from __future__ import annotations

import math

import numpy as np
import yaml

FORMAT_NAME = "marcha_sensor_calibration"
FORMAT_VERSION = 1
G = 9.80665


class CalibrationFileError(ValueError):
    """A calibration file that is missing, unreadable or implausible."""


class SensorCalibration:
    """Offset/correction for the accelerometer and bias for the gyro of one board."""

    def __init__(self, board_id: int, accel_range_g: int, gyro_range_dps: int,
                 accel_offset_mps2=(0.0, 0.0, 0.0), accel_correction=np.eye(3),
                 gyro_bias_radps=(0.0, 0.0, 0.0), gyro_correction=None,
                 accel_residual_std_mps2: float | None = None,
                 gyro_residual_std_radps: float | None = None, segment: str = "", method: str = "",
                 created: str = "", source: str = ""):
        self.board_id = int(board_id)
        self.accel_range_g = int(accel_range_g)
        self.gyro_range_dps = int(gyro_range_dps)
        self.accel_offset_mps2 = np.asarray(accel_offset_mps2, dtype=float).reshape(3)
        self.accel_correction = np.asarray(accel_correction, dtype=float).reshape(3, 3)
        self.gyro_bias_radps = np.asarray(gyro_bias_radps, dtype=float).reshape(3)
        self.gyro_correction = (np.eye(3) if gyro_correction is None
                                else np.asarray(gyro_correction, dtype=float).reshape(3, 3))
        self.accel_residual_std_mps2 = accel_residual_std_mps2
        self.gyro_residual_std_radps = gyro_residual_std_radps
        self.segment = segment
        self.method = method
        self.created = created
        self.source = source
        self.check()

    def check(self) -> None:
        for name in ("accel_offset_mps2", "accel_correction", "gyro_bias_radps", "gyro_correction"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise CalibrationFileError(f"{name} has a non-finite value")
        if np.any(np.abs(self.accel_offset_mps2) > 2 * G):
            raise CalibrationFileError(f"accel_offset_mps2 {self.accel_offset_mps2.tolist()} exceeds 2 g")
        sv = np.linalg.svd(self.accel_correction, compute_uv=False)
        if sv.min() < 0.5 or sv.max() > 2.0:
            raise CalibrationFileError(f"accel_correction singular values {sv.round(3).tolist()} outside [0.5, 2]")
        # MPU-6050: scale ±3 %, cross-axis ±2 %: a correction further from identity is not one.
        sv = np.linalg.svd(self.gyro_correction, compute_uv=False)
        if sv.min() < 0.8 or sv.max() > 1.25 or np.linalg.det(self.gyro_correction) <= 0.0:
            raise CalibrationFileError(f"gyro_correction singular values {sv.round(3).tolist()} outside [0.8, 1.25] "
                                       "(or a reflection)")
        if np.any(np.abs(self.gyro_bias_radps) > math.radians(100)):
            raise CalibrationFileError(f"gyro_bias_radps {self.gyro_bias_radps.tolist()} exceeds 100 deg/s")

    def apply(self, accel_nominal: np.ndarray, gyro_nominal: np.ndarray):
        """Corrected (accel m/s², gyro rad/s) from nominally scaled values, shapes (..., 3)."""
        accel = (np.asarray(accel_nominal) - self.accel_offset_mps2) @ self.accel_correction.T
        return accel, (np.asarray(gyro_nominal) - self.gyro_bias_radps) @ self.gyro_correction.T

    def to_dict(self) -> dict:
        d = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "board_id": self.board_id,
             "segment": self.segment, "accel_range_g": self.accel_range_g,
             "gyro_range_dps": self.gyro_range_dps,
             "accel_offset_mps2": [float(v) for v in self.accel_offset_mps2],
             "accel_correction": [[float(v) for v in row] for row in self.accel_correction],
             "gyro_bias_radps": [float(v) for v in self.gyro_bias_radps]}
        if not np.array_equal(self.gyro_correction, np.eye(3)):
            d["gyro_correction"] = [[float(v) for v in row] for row in self.gyro_correction]
        if self.accel_residual_std_mps2 is not None:
            d["accel_residual_std_mps2"] = float(self.accel_residual_std_mps2)
        if self.gyro_residual_std_radps is not None:
            d["gyro_residual_std_radps"] = float(self.gyro_residual_std_radps)
        if self.method:
            d["method"] = self.method
        if self.created:
            d["created"] = self.created
        return d


def save_sensor_calibration(path, calibration: SensorCalibration) -> None:
    with open(path, "w", encoding="utf-8") as f:
        f.write("# marcha sensor calibration (schema: imu_driver docs/protocol.md)\n")
        yaml.safe_dump(calibration.to_dict(), f, sort_keys=False)


MAX_FILE_BYTES = 1024 * 1024     # a calibration file is a few kB


def load_sensor_calibration(path) -> SensorCalibration:
    """Load and validate; raises :class:`CalibrationFileError` with the reason."""
    from marcha_common.cli_args import CliError, read_yaml_file
    try:
        d = read_yaml_file(path, "sensor calibration file", MAX_FILE_BYTES)
    except CliError as exc:
        raise CalibrationFileError(str(exc)) from None
    if not isinstance(d, dict) or d.get("format") != FORMAT_NAME:
        raise CalibrationFileError(f"{path} is not a {FORMAT_NAME} file")
    if d.get("version") != FORMAT_VERSION:
        raise CalibrationFileError(f"{path}: unsupported version {d.get('version')!r}")
    try:
        return SensorCalibration(
            board_id=d["board_id"], accel_range_g=d["accel_range_g"], gyro_range_dps=d["gyro_range_dps"],
            accel_offset_mps2=d["accel_offset_mps2"], accel_correction=d["accel_correction"],
            gyro_bias_radps=d["gyro_bias_radps"], gyro_correction=d.get("gyro_correction"),
            accel_residual_std_mps2=d.get("accel_residual_std_mps2"),
            gyro_residual_std_radps=d.get("gyro_residual_std_radps"),
            segment=d.get("segment", ""), method=d.get("method", ""), created=str(d.get("created", "")),
            source=str(path))
    except KeyError as exc:
        raise CalibrationFileError(f"{path}: missing key {exc.args[0]!r}") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, CalibrationFileError):
            raise CalibrationFileError(f"{path}: {exc}") from None
        raise CalibrationFileError(f"{path}: malformed value ({exc})") from None
