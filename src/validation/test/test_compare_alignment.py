"""Time alignment: a lag recovered from shifted signals, ambiguity reported, gaps not bridged."""
import math

import numpy as np
import pytest

from validation.alignment import LagSearchError, estimate_lag, overlap_span, resample, uniform_grid
from validation.testing import synthetic_walk


def _shifted(lag, *, noise_deg=1.0, est_rate=100.0, ref_rate=100.0, seed=3):
    walk = synthetic_walk(rate_hz=1000.0, strides=14, seed=seed)
    rng = np.random.default_rng(seed)
    joints = ["hip_flexion_r", "knee_flexion_r", "ankle_dorsiflexion_r"]
    truth = np.column_stack([walk.angles[j] for j in joints])
    # Reference on its own clock starting at 0; estimate on a clock 1000 s + lag later.
    t_ref = np.arange(0, walk.t[-1], 1 / ref_rate)
    t_est_local = np.arange(0.5, walk.t[-1] - 0.5, 1 / est_rate)
    ref = np.column_stack([np.interp(t_ref, walk.t, c) for c in truth.T])
    est = np.column_stack([np.interp(t_est_local, walk.t, c) for c in truth.T])
    est = est + rng.normal(0, math.radians(noise_deg), est.shape)
    return t_est_local + 1000.0 + lag, est, t_ref, ref


@pytest.mark.parametrize("lag", [0.0, 0.237, -1.5])
def test_lag_recovered_from_shifted_signal(lag):
    t_e, e, t_r, r = _shifted(lag)
    res = estimate_lag(t_e, e, t_r, r, rate_hz=100.0)
    assert res.clear, res.message
    assert res.lag_s == pytest.approx(1000.0 + lag, abs=0.005)
    assert res.peak_r > 0.95


def test_lag_recovered_across_rates():
    t_e, e, t_r, r = _shifted(0.4, est_rate=100.0, ref_rate=120.0)
    res = estimate_lag(t_e, e, t_r, r, rate_hz=100.0)
    assert res.clear
    assert res.lag_s == pytest.approx(1000.4, abs=0.005)


def test_max_lag_bounds_the_search():
    t_e, e, t_r, r = _shifted(0.3)
    t_e = t_e - 1000.0  # same clock now
    res = estimate_lag(t_e, e, t_r, r, rate_hz=100.0, max_lag_s=0.6)
    assert res.search_lo_s >= -0.6 - 1e-9 and res.search_hi_s <= 0.6 + 1e-9
    assert res.lag_s == pytest.approx(0.3, abs=0.005)
    with pytest.raises(LagSearchError, match="overlap"):
        estimate_lag(t_e + 500.0, e, t_r, r, rate_hz=100.0, max_lag_s=0.6)


def test_periodic_signal_has_no_clear_peak():
    # A perfectly periodic signal matches itself one period later: the search must say so.
    t = np.arange(0, 30, 0.01)
    x = np.sin(2 * np.pi * t)[:, None]
    res = estimate_lag(t, x, t, x, rate_hz=100.0)
    assert not res.clear
    assert "no clear correlation peak" in res.message
    sep = abs(res.competitor_lag_s - res.lag_s)
    assert sep >= 0.9 and abs(sep - round(sep)) < 0.02   # a whole number of periods away


def test_unrelated_signals_have_no_clear_peak():
    rng = np.random.default_rng(0)
    t = np.arange(0, 20, 0.01)
    res = estimate_lag(t, rng.normal(size=(t.size, 1)), t, rng.normal(size=(t.size, 1)), rate_hz=100.0)
    assert not res.clear
    assert res.peak_r < 0.5


def test_no_shared_joint_is_an_error():
    t = np.arange(0, 5, 0.01)
    with pytest.raises(LagSearchError):
        estimate_lag(t, np.zeros((t.size, 0)), t, np.zeros((t.size, 0)), rate_hz=100.0)
    with pytest.raises(LagSearchError, match="constant or NaN"):
        estimate_lag(t, np.full((t.size, 1), np.nan), t, np.ones((t.size, 1)), rate_hz=100.0)


def test_resample_does_not_bridge_gaps_or_nan():
    t = np.array([0.0, 0.1, 0.2, 0.3, 1.0, 1.1])  # a hole between 0.3 and 1.0
    x = np.array([0.0, 1.0, np.nan, 3.0, 10.0, 11.0])
    g = np.array([0.05, 0.15, 0.25, 0.3, 0.6, 1.05, 1.2])
    y = resample(t, x, g, max_gap_s=0.25)
    assert y[0] == pytest.approx(0.5)
    assert math.isnan(y[1]) and math.isnan(y[2])     # next to the NaN
    assert y[3] == pytest.approx(3.0)                # exact hit on a valid sample
    assert math.isnan(y[4])                           # inside the hole
    assert y[5] == pytest.approx(10.5)
    assert math.isnan(y[6])                           # outside the recording


def test_uniform_grid_and_overlap():
    g = uniform_grid(1.0, 2.0, 10.0)
    assert g.size == 11 and g[0] == 1.0 and g[-1] == pytest.approx(2.0)
    assert overlap_span(np.array([0.0, 10.0]), np.array([0.0, 10.0]), 4.0) == (4.0, 10.0)
    assert overlap_span(np.array([0.0, 10.0]), np.array([0.0, 10.0]), 11.0) is None
