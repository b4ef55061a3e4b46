"""Anatomical calibration's names: phases, thresholds, the result and its error. Plain numpy."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from marcha_common.contract import check_segment, side_of


GRAVITY_M_S2 = 9.80665

PHASE_STATIC = "static"
PHASE_STATIC_END = "static_end"
PHASE_TRUNK_BOW = "trunk_bow"
PHASE_SQUAT = "squat"


def abduction_phase(side: str) -> str:
    """Return the name of the hip abduction phase of one side (``abduction_r``, ``abduction_l``).

    Parameters
    ----------
    side : str
        ``'r'`` or ``'l'``.

    Returns
    -------
    str
    """
    return f"abduction_{side}"


class CalibrationError(Exception):
    """A calibration refused: ``reason`` says what is wrong, ``redo`` which phases to repeat."""

    def __init__(self, reason: str, redo=()):
        self.reason = reason
        self.redo = tuple(redo)
        super().__init__(f"{reason}" + (f" (redo: {', '.join(self.redo)})" if self.redo else ""))

    def __reduce__(self):
        # Pickled whole (the node's worker process sends it back): reason and redo, not args.
        return (CalibrationError, (self.reason, self.redo))


@dataclass(frozen=True)
class CalibrationThresholds:
    """Quality thresholds (stated in the README). Units in the names."""

    window_s: float = 0.5                 # moving window for stillness statistics
    still_gyro_std_rad_s: float = 0.06    # per-axis-summed moving std of the gyro
    still_gyro_norm_rad_s: float = 0.35   # moving mean of |gyro| (tolerates an uncalibrated bias)
    still_accel_std_m_s2: float = 0.25    # moving std of |accel|
    still_accel_norm_tol_m_s2: float = 0.8  # | |accel| - g |
    min_static_s: float = 3.0             # static posture, protocol asks for 5 s
    min_static_end_s: float = 1.5         # protocol asks for 2 s
    min_movement_s: float = 1.0           # shorter motion is a fidget, ignored by detection
    merge_gap_s: float = 0.8              # pauses shorter than this inside one movement are merged
    min_functional_rate_rad_s: float = 0.3  # 90th percentile of the horizontal angular rate
    min_axis_consistency: float = 0.75    # resultant length of doubled axis angles (1 = one axis)
    max_axis_elevation_deg: float = 25.0  # the functional axis must be horizontal
    min_tilt_deg: float = 2.0             # mean one-sided tilt that resolves the axis sign
    max_static_end_tilt_deg: float = 8.0  # segment z vs gravity at static_end (sensor slipped?)
    leg_rate_ratio: tuple = (0.6, 1.6)    # shank/thigh and foot/thigh rate in abduction (knee straight)
    leg_range_ratio: tuple = (0.4, 2.5)   # right/left abduction range
    # Squat (knee flexion axis: the thigh's medio-lateral axis) and how it is combined.
    min_squat_knee_deg: float = 30.0      # knee flexion reached in the squat
    min_knee_axis_consistency: float = 0.9  # resultant of the hip-knee-ankle plane normals
    max_knee_axis_elevation_deg: float = 20.0  # the knee axis must be near horizontal
    max_knee_abduction_disagreement_deg: float = 20.0  # forward from squat vs from abduction
    min_relative_consistency: float = 0.9  # eq. 14-15 relative angle resultant within a leg
    knee_axis_sd_deg: float = 1.5         # prior heading uncertainty of the knee axis (WLS weight)
    abduction_axis_sd_deg: float = 6.0    # prior heading uncertainty of the abduction axis (WLS weight)
    max_pelvis_axes_disagreement_deg: float = 15.0  # bow vs squat pelvis axis
    max_pelvis_gyro_accel_disagreement_deg: float = 6.0  # hip line from gyro vs from accelerometer
    max_hip_line_tilt_rms_deg: float = 1.5  # up out of the bow's plane (sway sideways): ~3° heading at 30°
    min_pelvis_squat_deg: float = 8.0     # pelvis tilt in the squat worth using for its heading
    # Phase detection (which movement a block is): see _classify_movement.
    min_block_rate_rad_s: float = 0.15    # mean rate of the moving group
    max_pelvis_share_in_abduction: float = 0.25
    classify_leg_ratio: tuple = (0.4, 1.6)  # shank/thigh and foot/thigh rate in an abduction block
    squat_shank_ratio: tuple = (0.3, 1.2)   # shank/thigh rate in a squat block (walking: 1.5-2)
    squat_single_leg_max_shank_ratio: float = 0.9  # one leg worn, no foot: the shank must tilt less
    squat_max_foot_ratio: float = 0.35      # foot/thigh rate in a squat block (feet flat)
    squat_leg_balance: tuple = (0.5, 2.0)   # right/left thigh rate in a squat block
    max_movement_s: float = 20.0          # a longer movement is not a protocol phase (e.g. walking)
    accel_saturation_m_s2: float = 0.98 * 8 * GRAVITY_M_S2
    gyro_saturation_rad_s: float = 0.98 * np.radians(1000.0)


@dataclass
class AnatomicalCalibration:
    """Result of :func:`calibrate`.

    Attributes
    ----------
    segment_from_sensor : dict of str to Rotation
        Segment → ``q_segment_sensor``, the sensor's orientation in the anatomical segment frame.
    reference_time : float
        Mid time of the static window, s on the input time base.
    reference_index : int
        Sample index of ``reference_time``.
    gyro_bias : dict of str to ndarray, shape (3,)
        Segment → gyro bias over the static window, sensor frame, rad/s.
    phases : dict of str to (float, float)
        Phase name → ``(start_s, end_s)``.
    quality : dict of str to dict
        Segment → quality metrics.
    method : dict of str to str
        Segment → how its heading was found (``full``, ``standing_walking``, ``thesis``;
        :mod:`calibration.recording_calibration`).
    uncertainty_deg : dict of str to float
        Segment → heading uncertainty estimated from the data, degrees, 1 SD.
    """

    segment_from_sensor: dict
    reference_time: float
    reference_index: int = -1
    gyro_bias: dict = field(default_factory=dict)
    phases: dict = field(default_factory=dict)
    quality: dict = field(default_factory=dict)
    method: dict = field(default_factory=dict)
    uncertainty_deg: dict = field(default_factory=dict)


def required_phases(segments) -> list:
    """List the protocol phases needed for ``segments``, in protocol order.

    Parameters
    ----------
    segments : iterable of str

    Returns
    -------
    list of str
    """
    segs = [check_segment(s) for s in segments]
    out = [PHASE_STATIC]
    for side in ("r", "l"):
        if any(side_of(s) == side for s in segs):
            out.append(abduction_phase(side))
    if "pelvis" in segs:
        out.append(PHASE_TRUNK_BOW)
    if squat_sides(segs):
        out.append(PHASE_SQUAT)
    out.append(PHASE_STATIC_END)
    return out


def squat_sides(segments) -> list:
    """List the sides whose thigh and shank are both worn: the squat's knee axis fixes their heading.

    Parameters
    ----------
    segments
        See :func:`required_phases`.

    Returns
    -------
    list of {'r', 'l'}
        The sides, right first.
    """
    segs = set(segments)
    return [side for side in ("r", "l") if {f"thigh_{side}", f"shank_{side}"} <= segs]


def functional_phase_of(segment: str) -> str:
    """Return the functional phase that fixes a segment's heading: its side's abduction, or the trunk bow (pelvis).

    Parameters
    ----------
    segment : str

    Returns
    -------
    str
    """
    side = side_of(segment)
    return PHASE_TRUNK_BOW if side is None else abduction_phase(side)


# --- input checks ---------------------------------------------------------------------------

def _as_inputs(t, gyro, accel, segments):
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise CalibrationError(f"time base must be (N,) with N >= 2, got shape {t.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise CalibrationError("time base must be finite and strictly increasing")
    segments = tuple(segments)
    if not segments:
        raise CalibrationError("no segments given")
    g, a = {}, {}
    for seg in segments:
        try:
            check_segment(seg)
        except ValueError as exc:
            raise CalibrationError(str(exc)) from None
        for name, src, dst in (("gyro", gyro, g), ("accel", accel, a)):
            if seg not in src:
                raise CalibrationError(f"segment {seg}: no {name} data (sensor missing)",
                                       redo=required_phases(segments))
            arr = np.asarray(src[seg], dtype=float)
            if arr.shape != (t.size, 3):
                raise CalibrationError(f"segment {seg}: {name} shape {arr.shape}, expected ({t.size}, 3)")
            dst[seg] = arr
    return t, g, a, segments
