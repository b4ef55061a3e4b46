"""Agreement metrics against hand-computed values, eq. 17 written out and numpy.corrcoef."""
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from validation.metrics import (LOA_Z, agreement, bland_altman, mae, paired_differences, pearson_r, range_of_motion,
                                rmse, rom_errors)


def eq17_written_out(a, b):
    """The thesis's eq. 17 as printed: 1/(N−1) Σ ((A−μA)/σA)((B−μB)/σB), σ with N−1."""
    n = len(a)
    mu_a = sum(a) / n
    mu_b = sum(b) / n
    sd_a = math.sqrt(sum((x - mu_a) ** 2 for x in a) / (n - 1))
    sd_b = math.sqrt(sum((x - mu_b) ** 2 for x in b) / (n - 1))
    return sum(((x - mu_a) / sd_a) * ((y - mu_b) / sd_b) for x, y in zip(a, b)) / (n - 1)


def test_pearson_hand_computed():
    # dA = [-2,-1,0,1,2], dB = [-2,0,1,0,1]: Σ dA·dB = 6, Σ dA² = 10, Σ dB² = 6 → r = 6/√60.
    a, b = [1, 2, 3, 4, 5], [2, 4, 5, 4, 5]
    assert pearson_r(a, b) == pytest.approx(6 / math.sqrt(60), abs=1e-12)
    assert eq17_written_out(a, b) == pytest.approx(6 / math.sqrt(60), abs=1e-12)


def test_pearson_perfect_and_inverted():
    x = np.linspace(0, 1, 50)
    assert pearson_r(x, 3 * x + 2) == pytest.approx(1.0)
    assert pearson_r(x, -x) == pytest.approx(-1.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(3, 60), elements=st.floats(-1e3, 1e3)),
       st.integers(0, 2**31 - 1))
def test_pearson_matches_corrcoef_and_eq17(a, seed):
    assume(a.std() > 1e-3)  # constant input has its own test (r undefined)
    b = a * 0.5 + np.random.default_rng(seed).normal(0, 10, a.size)
    expected = np.corrcoef(a, b)[0, 1]
    assert pearson_r(a, b) == pytest.approx(expected, abs=1e-9)
    assert pearson_r(a, b) == pytest.approx(eq17_written_out(list(a), list(b)), abs=1e-9)


def test_pearson_undefined_is_nan_not_zero():
    assert math.isnan(pearson_r([1, 1, 1, 1], [1, 2, 3, 4]))
    assert math.isnan(pearson_r([1, 2], [2, 3]))


def test_nan_pairs_excluded():
    a = np.array([1, 2, np.nan, 3, 4, 5])
    b = np.array([2, 4, 7, 5, np.nan, 4])
    # Remaining pairs: (1,2) (2,4) (3,5) (5,4)
    assert pearson_r(a, b) == pytest.approx(np.corrcoef([1, 2, 3, 5], [2, 4, 5, 4])[0, 1])
    assert rmse(a, b) == pytest.approx(math.sqrt((1 + 4 + 4 + 1) / 4))
    assert bland_altman(a, b)["n"] == 4


def test_bland_altman_worked_example():
    # d = est − ref = [0.5, −0.5, 1, −1, 1]: mean 0.2; Σ(d − 0.2)² = 0.09+0.49+0.64+1.44+0.64 = 3.3;
    # SD = √(3.3/4) = 0.9082951; LoA = 0.2 ± 1.96·0.9082951 = [−1.5802585, 1.9802585].
    est = np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    ref = np.array([0.5, 2.5, 2.0, 5.0, 4.0])
    ba = bland_altman(est, ref)
    assert ba["bias"] == pytest.approx(0.2)
    assert ba["sd"] == pytest.approx(math.sqrt(3.3 / 4))
    assert ba["loa_low"] == pytest.approx(0.2 - 1.96 * 0.9082951, abs=1e-6)
    assert ba["loa_high"] == pytest.approx(1.9802585, abs=1e-6)
    assert LOA_Z == 1.96
    assert rmse(est, ref) == pytest.approx(math.sqrt(0.7))     # Σd² = 3.5 over 5
    assert mae(est, ref) == pytest.approx(0.8)                  # Σ|d| = 4 over 5


def test_agreement_degrees_and_offset_removal():
    est = np.radians([1.0, 2.0, 3.0, 4.0, 5.0])
    ref = np.radians([0.5, 2.5, 2.0, 5.0, 4.0])
    m = agreement(est, ref)
    raw, off = m["raw"], m["offset_removed"]
    assert m["n"] == 5
    assert m["offset_deg"] == pytest.approx(0.2)
    assert raw["bias_deg"] == pytest.approx(0.2)
    assert raw["rmse_deg"] == pytest.approx(math.sqrt(0.7))
    assert off["bias_deg"] == pytest.approx(0.0, abs=1e-12)
    assert off["rmse_deg"] == pytest.approx(math.sqrt(3.3 / 5))  # the N-denominator SD of d
    assert off["r"] == pytest.approx(raw["r"])
    assert off["loa_high_deg"] - off["loa_low_deg"] == pytest.approx(raw["loa_high_deg"] - raw["loa_low_deg"])
    # MAE after removing the offset: |d − 0.2| = [0.3, 0.7, 0.8, 1.2, 0.8] → 3.8/5
    assert off["mae_deg"] == pytest.approx(0.76)


def test_range_of_motion_per_cycle_and_error():
    t = np.linspace(0, 2, 201)
    ref = np.radians(30 * np.sin(2 * np.pi * t))      # ROM 60° per 1 s cycle
    est = np.radians(33 * np.sin(2 * np.pi * t) + 5)  # ROM 66°, offset irrelevant to ROM
    cycles = [(0, 100), (100, 201)]
    assert range_of_motion(np.degrees(ref), cycles) == pytest.approx([60, 60], abs=0.05)
    r = rom_errors(est, ref, cycles)
    assert r["n_cycles"] == 2
    assert r["rom_error_mean_deg"] == pytest.approx(6.0, abs=0.05)
    assert r["rom_error_mae_deg"] == pytest.approx(6.0, abs=0.05)


def test_range_of_motion_nan_cycle_is_undefined():
    x = np.array([0.0, 1.0, np.nan, 2.0, 0.0, 5.0])
    out = range_of_motion(x, [(0, 3), (3, 6)])
    assert math.isnan(out[0]) and out[1] == 5.0


def test_length_mismatch_is_an_error():
    with pytest.raises(ValueError, match="differ in length"):
        rmse([1, 2, 3], [1, 2])


def test_paired_differences_leave_out_pairs_with_a_nan_and_refuse_unequal_lengths():
    d = paired_differences([1.0, np.nan, 3.0, 4.0], [0.5, 2.0, np.inf, 5.0])
    assert d.tolist() == [0.5, -1.0]
    assert paired_differences([np.nan], [1.0]).size == 0
    with pytest.raises(ValueError, match="differ in length"):
        paired_differences([1.0, 2.0], [1.0])
