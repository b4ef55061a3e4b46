"""The filter's parameters: defaults, ranges for the node, and the packing for the kernel."""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import NamedTuple

from ekf_fusion import _state

__all__ = ["EkfParameters", "FilterParameter", "FILTER_PARAMETERS", "pack_parameters"]

_DEG = math.pi / 180.0
_G0 = 9.80665  # standard gravity: the datasheet's "g"


@dataclass
class EkfParameters:
    """Filter parameters; defaults from the MPU-6050 datasheet (PS-MPU-6000A rev 3.4) and physics.

    All in SI units (the unit of each field is in its comment); the README's "Parameters
    (defaults)" table gives the reasons.

    Sensor noise (datasheet, "total RMS noise" / "noise spectral density"):

    * ``gyro_noise_density``: 0.005 °/s/√Hz, in rad/s/√Hz.
    * ``accel_noise_density``: 400 µg/√Hz, in m/s²/√Hz.
    * ``gyro_bias_instability``: bias random walk, rad/s/√s. Not in the datasheet; chosen so
      the bias can wander ~0.1 °/s in a minute (MEMS gyros of this class drift with
      temperature by ~0.03 °/s/°C).
    * ``gyro_scale_error``, ``gyro_scale_correlation_s``: a rate-proportional gyro error
      (scale, nonlinearity) the bias states cannot explain makes the attitude error grow with
      variance rate ``(gyro_scale_error·|ω|)²·gyro_scale_correlation_s`` (rad²/s), independent
      of the sample rate. Defaults: the datasheet's nonlinearity (±0.2 %), correlated over ~1 s
      of movement. ``gyro_scale_correlation_s = 0`` gives the white-per-sample form
      ``(s·|ω|·dt)²`` (sample-rate dependent).

    Motion model (physics of a body segment, not of any data set):

    * ``lowpass_leak``: the share of the linear acceleration that passes the inertial
      low-pass; the accelerometer variance grows by ``leak²·⟨|a − a_f|²⟩``, the smoothed power
      (over ``accel_lowpass_tau_s``) of what the low-pass removed (linear acceleration +
      noise). Default 0.2 = ``(f_c/f)²`` of the τ = 1.5 s Butterworth (f_c = 0.15 Hz) at
      f = 0.33 Hz, the slow end of limb movements (a 3 s cycle).
    * ``body_accel_std_mps2``: linear acceleration of a segment that the norm does not show.
    * ``norm_gain``: multiplies ``| |a_f| − g |`` (a lower bound on the linear acceleration).
    * ``lever_arm_m``: distance from sensor to the rotation centre (centripetal term).
    * ``gravity_mps2``: local gravity (the thesis used 9.78 for Mexico City).

    Raises
    ------
    ValueError
        On construction, for a non-finite or negative value, or one out of its range.
    """

    gyro_noise_density: float = 0.005 * _DEG          # rad/s/√Hz
    accel_noise_density: float = 400e-6 * _G0          # m/s²/√Hz
    gyro_bias_instability: float = 2e-5                 # rad/s/√s
    gyro_scale_error: float = 0.002                     # relative (datasheet nonlinearity ±0.2 %)
    gyro_scale_correlation_s: float = 1.0               # s (0: the scale term is white per sample)
    lowpass_leak: float = 0.2                           # 1: (f_c / 0.33 Hz)² of the τ = 1.5 s low-pass
    body_accel_std_mps2: float = 0.0                    # m/s²
    norm_gain: float = 1.0                              # 1
    lever_arm_m: float = 0.0                            # m
    gravity_mps2: float = _G0                           # m/s²
    accel_lowpass_tau_s: float = 1.5                    # s: 0 disables the inertial low-pass
    initial_bias_std: float = 0.5 * _DEG               # rad/s, when not initialised at rest
    initial_tilt_std: float = 5.0 * _DEG               # rad, after the still initialisation
    # Rest detection (VQF-like bounds; a still body on a table or a standing subject).
    rest_gyro_deviation: float = 2.0 * _DEG             # rad/s, max |ω − mean ω| at rest
    rest_accel_deviation: float = 0.5                   # m/s², max |a − mean a| at rest
    rest_min_duration_s: float = 1.0                    # s
    # rad/s, max |ω − ω at the initial rest| at rest (a slow turn is no rest)
    rest_max_rate: float = 3.0 * _DEG
    # Only a spin is excluded while waiting for the initial rest: the turn-on bias of an
    # uncalibrated MPU-6050 is up to ±20 °/s (datasheet ZRO tolerance), and the subject
    # stands in the static posture.
    init_max_rate: float = 30.0 * _DEG                  # rad/s, max measured |ω| for the initial rest
    bias_clip: float = 3.0 * _DEG                       # rad/s: |bias − bias at the initial rest| bound
    rest_bias_update: bool = True
    init_duration_s: float = 0.5                        # s of rest averaged for the start
    # s: start anyway (flagged) after this, tilt re-measured as after a gap (so a filter
    # restarted while the subject walks is honest at once; it was 5 s when such a start
    # took one accelerometer sample for the tilt)
    init_timeout_s: float = 2.0
    # Timing and input validation.
    max_dt_s: float = 0.1                               # s: longer steps are gaps, not integrated
    gyro_range: float = 1000.0 * _DEG                   # rad/s full scale (0: unknown)
    accel_range: float = 8.0 * _G0                      # m/s² full scale (0: unknown)
    saturation_fraction: float = 0.995                  # |value| ≥ this × range is saturated
    heading_variance_cap: float = math.pi ** 2          # rad²: unobservable heading, bounded
    # Re-acquisition after a gap (the motion during it was not measured): the tilt is
    # re-measured as the mean specific force in a gyro-carried frame, where gravity is
    # constant and gait's linear acceleration averages out; its error is ~ spread · τ / T for
    # T s of averaging, τ ≈ a third of a stride (the error of a periodic signal's mean over
    # T is at most A·T_s/(π·T), amplitude A, period T_s ≈ 1.1 s).
    # Ends once the mean is good to ``reacquire_tilt_std`` (at rest: at once), else after
    # ``reacquire_max_s`` with the error it has, which the normal corrections then shrink.
    # Measured (benchmarks/ekf_gap_recovery.py, 8 simulated subjects x 6 gaps of 2 s while
    # walking): sagittal angles valid again 2.3-2.5 s after a gap, none > 10° off (max 8.2°);
    # with 1.5 s: 9 values > 10° off.
    reacquire_correlation_s: float = 0.4                # s (τ)
    reacquire_tilt_std: float = 4.0 * _DEG              # rad
    reacquire_min_s: float = 0.1                        # s
    reacquire_max_s: float = 2.5                        # s
    # Gait (heel strikes clip the accelerometer, swings turn the foot at ~10 rad/s): the
    # accelerometer's ring-down after a clipped sample (heel-strike transient and soft-tissue
    # wobble, ~0.1 s) is not used; the tilt moves at most this fast by the accelerometer, so
    # a wrong tilt is corrected at a known speed and a burst of impacts cannot pull it;
    # the accelerometer does not move the bias while the segment turns faster than this.
    clip_holdoff_s: float = 0.1                         # s
    max_tilt_correction_rate: float = 5.0 * _DEG        # rad/s (0: unbounded)
    motion_bias_max_rate: float = 2.0                   # rad/s (0: no limit)
    # bound on the motion part of the accelerometer's std (the leak term overstates fast motion)
    max_motion_accel_std_mps2: float = 2.0              # m/s² (0: unbounded)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            if not math.isfinite(v) or v < 0.0:
                raise ValueError(f"EkfParameters.{f.name} = {v!r} must be finite and >= 0")
        for name in ("gyro_noise_density", "accel_noise_density", "gravity_mps2", "max_dt_s",
                     "rest_min_duration_s", "init_duration_s"):
            if getattr(self, name) <= 0.0:
                raise ValueError(f"EkfParameters.{name} must be > 0")
        if not 0.5 < self.saturation_fraction <= 1.0:
            raise ValueError("EkfParameters.saturation_fraction must be in (0.5, 1]")

    @classmethod
    def field_names(cls):
        """Return the names of all fields, in declaration order.

        Returns
        -------
        tuple of str
        """
        return tuple(f.name for f in fields(cls))


class FilterParameter(NamedTuple):
    """Describe one tunable filter parameter as the EKF node declares it and parameter files name it.

    Attributes
    ----------
    field : str
        The :class:`EkfParameters` field it sets.
    description : str
        Description with units.
    min_value, max_value : float
        Accepted range, in the field's unit.
    """
    field: str
    description: str
    min_value: float
    max_value: float


# Parameter name (ROS parameter of ``ekf_node``, key in a parameters file) -> FilterParameter;
# the name is the EkfParameters field. Float parameters only; ``rest_bias_update`` (bool) is
# declared on its own.
_FILTER_PARAMETER_TABLE = {
    "gyro_noise_density": ("gyro white noise density, rad/s/√Hz (MPU-6050: 0.005 °/s/√Hz)", 1e-9, 1.0),
    "accel_noise_density": ("accelerometer white noise density, m/s²/√Hz (MPU-6050: 400 µg/√Hz)", 1e-9, 10.0),
    "gyro_bias_instability": ("gyro bias random walk, rad/s/√s", 0.0, 1.0),
    "gyro_scale_error": ("relative rate-proportional gyro error (process noise ∝ rate; MPU-6050 nonlinearity 0.2 %)",
                         0.0, 0.5),
    "gyro_scale_correlation_s": ("correlation time of the rate-proportional gyro error, s (0: white per sample)",
                                 0.0, 60.0),
    "lowpass_leak": ("share of the linear acceleration the accelerometer low-pass lets through (trust ∝ 1/leak²)",
                     0.0, 10.0),
    "body_accel_std_mps2": ("std of segment linear acceleration, m/s² (accelerometer trust)", 0.0, 100.0),
    "norm_gain": ("accelerometer variance grows with (norm_gain·(|a|−g))²", 0.0, 100.0),
    "lever_arm_m": ("sensor distance from the rotation centre, m (centripetal term)", 0.0, 5.0),
    "gravity_mps2": ("local gravity, m/s²", 9.7, 9.9),
    "accel_lowpass_tau_s": ("time constant of the accelerometer low-pass in the inertial frame, s (0: off)",
                            0.0, 60.0),
    "rest_gyro_deviation": ("rest detection: max gyro deviation from its mean, rad/s", 1e-4, 1.0),
    "rest_accel_deviation": ("rest detection: max accelerometer deviation from its mean, m/s²", 1e-3, 10.0),
    "rest_min_duration_s": ("rest detection: minimum duration, s", 0.05, 60.0),
    "rest_max_rate": ("rest detection: max deviation of the measured rate from the initial rest's, rad/s",
                      1e-4, 1.0),
    "init_max_rate": ("initial rest: max measured rate (the bias is unknown yet), rad/s", 1e-4, 10.0),
    "bias_clip": ("bound on the gyro bias estimate's change from the initial rest's, per axis, rad/s", 0.0, 1.0),
    "init_duration_s": ("rest needed to start the filter, s", 0.01, 60.0),
    "init_timeout_s": ("start without rest (flagged) after this, s", 0.1, 600.0),
    "max_dt_s": ("a step longer than this is a gap (not integrated), s", 1e-4, 10.0),
    "gyro_range": ("gyro full scale, rad/s (0 = unknown, no saturation check)", 0.0, 100.0),
    "accel_range": ("accelerometer full scale, m/s² (0 = unknown)", 0.0, 2000.0),
    "reacquire_correlation_s": ("after a gap: the tilt re-measured over T s is off by ~ linear-acceleration "
                                "spread x this / T, s", 0.0, 10.0),
    "reacquire_tilt_std": ("after a gap: re-measure the tilt until its error is below this, rad", 1e-4, 1.0),
    "reacquire_min_s": ("after a gap: re-measure the tilt for at least this long, s", 0.0, 10.0),
    "reacquire_max_s": ("after a gap: re-measure the tilt for at most this long, s", 0.01, 60.0),
    "clip_holdoff_s": ("after a clipped accelerometer sample the accelerometer is not used for this long, s",
                       0.0, 5.0),
    "max_tilt_correction_rate": ("the accelerometer turns the tilt at most this fast, rad/s (0: unbounded)",
                                 0.0, 10.0),
    "motion_bias_max_rate": ("the accelerometer moves the gyro bias only below this rate, rad/s (0: always)",
                             0.0, 100.0),
    "max_motion_accel_std_mps2": ("bound on the motion part of the accelerometer std, m/s² (0: unbounded)",
                                  0.0, 100.0),
}
FILTER_PARAMETERS = {name: FilterParameter(name, description, lo, hi)
                     for name, (description, lo, hi) in _FILTER_PARAMETER_TABLE.items()}


# Kernel field <- EkfParameters field, for pack_parameters: copied as they are ...
_PACKED_AS_IS = {
    "scale_err": "gyro_scale_error", "scale_corr": "gyro_scale_correlation_s", "norm_gain": "norm_gain",
    "lever": "lever_arm_m", "gravity": "gravity_mps2", "tau": "accel_lowpass_tau_s", "leak": "lowpass_leak",
    "rest_gyro_dev": "rest_gyro_deviation", "rest_accel_dev": "rest_accel_deviation",
    "rest_duration": "rest_min_duration_s", "rest_max_rate": "rest_max_rate", "init_max_rate": "init_max_rate",
    "bias_clip": "bias_clip", "init_duration": "init_duration_s", "init_timeout": "init_timeout_s",
    "max_dt": "max_dt_s", "gyro_range": "gyro_range", "heading_cap": "heading_variance_cap",
    "reacq_corr": "reacquire_correlation_s", "reacq_tilt": "reacquire_tilt_std", "reacq_min": "reacquire_min_s",
    "clip_hold": "clip_holdoff_s",
}
# ... squared (a standard deviation or noise density becomes a variance) ...
_PACKED_SQUARED = {
    "gyro_nd2": "gyro_noise_density", "accel_nd2": "accel_noise_density", "bias_rw2": "gyro_bias_instability",
    "body_var": "body_accel_std_mps2", "init_bias_var": "initial_bias_std", "init_tilt_var": "initial_tilt_std",
}
# ... and bounds for which 0 means unbounded (inf), with the power they are packed at.
_PACKED_BOUNDS = {
    "max_corr_rate": ("max_tilt_correction_rate", 1), "motion_bias_rate": ("motion_bias_max_rate", 1),
    "motion_var_cap": ("max_motion_accel_std_mps2", 2),
}


def pack_parameters(p: EkfParameters):
    """Pack the parameters for the kernel: per-sample constants, SI units.

    Parameters
    ----------
    p : EkfParameters

    Returns
    -------
    ndarray, shape (1,)
        A one-element structured array of dtype :data:`ekf_fusion._state.PARAMS`.
    """
    packed = _state.new_params()
    v = _state.record(packed)
    for field, name in _PACKED_AS_IS.items():
        setattr(v, field, getattr(p, name))
    for field, name in _PACKED_SQUARED.items():
        setattr(v, field, getattr(p, name) ** 2)
    for field, (name, power) in _PACKED_BOUNDS.items():
        bound = getattr(p, name)
        setattr(v, field, bound ** power if bound > 0 else math.inf)
    v.rest_bias_update = 1.0 if p.rest_bias_update else 0.0
    v.gyro_sat = p.saturation_fraction * p.gyro_range if p.gyro_range > 0 else math.inf
    v.accel_sat = p.saturation_fraction * p.accel_range if p.accel_range > 0 else math.inf
    v.reacq_max = max(p.reacquire_max_s, p.reacquire_min_s)
    return packed
