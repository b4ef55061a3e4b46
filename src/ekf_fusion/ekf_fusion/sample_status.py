"""What the filter did with a sample, and the sender's clipped-axis flags.

Bad input never reaches the state: non-finite samples and out-of-order stamps are counted and
rejected; a gap longer than ``max_dt_s`` inflates the attitude covariance and re-measures the
tilt (status ``reacquiring``); saturated samples are flagged and excluded. The kernel reports
each sample as an int8 code; :class:`SampleStatus` names them.
"""
from __future__ import annotations

import numpy as np

__all__ = ["SampleStatus", "CLIPPED_VARIANCE_SHARE", "at_full_scale_where_flagged"]


class SampleStatus:
    """Name what ``update`` did with the last sample (strings, stable for diagnostics).

    ``NAMES[code]`` maps the kernel's int8 codes (``EkfBatchResult.status``) to these strings,
    ``CODES`` the reverse.
    """
    OK = "ok"
    INITIALISING = "initialising"
    NON_FINITE = "non_finite"
    OUT_OF_ORDER = "out_of_order"
    GAP = "gap"
    GYRO_SATURATED = "gyro_saturated"
    ACCEL_SATURATED = "accel_saturated"
    REACQUIRING = "reacquiring"   # after a gap, the tilt being re-measured (covariance large, honest)
    NAMES = (OK, INITIALISING, NON_FINITE, OUT_OF_ORDER, GAP, GYRO_SATURATED, ACCEL_SATURATED, REACQUIRING)
    CODES = {name: code for code, name in enumerate(NAMES)}


# --- clipped axes flagged by the sender -------------------------------------------------
# The bridge (imu_driver.bridge_core) gives a clipped axis (raw count at ±32767/−32768) the
# variance full_scale² in imu/data_raw; after its sensor calibration the value itself may sit
# a little below full scale, where the filter's own rule (|value| ≥ saturation_fraction ×
# range) would miss it. A variance of at least this share of range² is such a flag: no
# sensor noise is half its full scale.
CLIPPED_VARIANCE_SHARE = 0.25


def at_full_scale_where_flagged(values: np.ndarray, variances: np.ndarray, full_scale: float) -> np.ndarray:
    """Set every axis flagged as clipped by its variance to ±full scale, so the filter counts and excludes it.

    Parameters
    ----------
    values : ndarray, shape (N, 3)
        Samples, m/s² or rad/s.
    variances : ndarray, shape (N, 3) or broadcastable
        The diagonal of the message covariance, in the values' units squared; an axis with a
        variance ≥ ``CLIPPED_VARIANCE_SHARE``·full_scale² is flagged.
    full_scale : float
        Full scale in the values' units; 0 (unknown) leaves the values unchanged.

    Returns
    -------
    ndarray, shape (N, 3)
        A new array with the flagged axes at ±full_scale (sign kept) when any changed, else ``values``.
    """
    if full_scale <= 0.0:
        return values
    flagged = np.asarray(variances) >= CLIPPED_VARIANCE_SHARE * full_scale * full_scale
    if not np.any(flagged):
        return values
    out = np.array(values, dtype=float, copy=True)
    flagged = np.broadcast_to(flagged, out.shape)
    out[flagged] = np.copysign(full_scale, out[flagged])
    return out
