"""One kernel for live and offline: per-sample updates, batches, and compiled and pure Python agree."""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
from scipy.signal import butter, lfilter_zi

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ekf_test_signals import foot_walking, rotating_sensor  # noqa: E402

from ekf_fusion import _conditioning, _state
from ekf_fusion.filter import KERNEL, EkfParameters, OrientationEkf, SampleStatus, run_filter, run_filter_batch

HERE = os.path.dirname(os.path.abspath(__file__))
DATA = os.path.join(HERE, "data")
needs_numba = pytest.mark.skipif(KERNEL != "numba",
                                 reason="the kernel runs as Python here (numba not importable, or "
                                        "NUMBA_DISABLE_JIT=1): nothing compiled to compare with")


def troubled_stream():
    """Rest, a rotation, rest, with every kind of bad input spliced in (stamps in s)."""
    t, gyro, accel, _ = rotating_sensor(100.0, 2.0, (0.4, -1.0, 0.3), math.radians(120.0), 1.5, seed=21)
    t, gyro, accel = t.copy(), gyro.copy(), accel.copy()
    gyro[150] = np.nan                       # non-finite
    t[160] = t[158]                          # out of order
    t[161] = t[160] + 1e-9                   # duplicate within 1 µs
    t[250:] += 2.0                           # a 2 s gap
    gyro[260, 1] = math.radians(1000.0)      # gyro at full scale
    accel[270, 2] = 8 * 9.80665              # accelerometer at full scale
    accel[280, 0] = np.inf
    return t, gyro, accel


def per_sample(t, gyro, accel, params=None):
    ekf = OrientationEkf(params)
    q, b, cov, status, valid = [], [], [], [], []
    for i in range(len(t)):
        q.append(ekf.update(t[i], gyro[i], accel[i]))
        b.append(ekf.bias)
        cov.append(ekf.attitude_covariance_in(np.eye(3)).reshape(3, 3))
        status.append(SampleStatus.CODES[ekf.status])
        valid.append(ekf.initialised and ekf.status not in (SampleStatus.NON_FINITE, SampleStatus.OUT_OF_ORDER))
    return np.array(q), np.array(b), np.array(cov), np.array(status), np.array(valid), ekf


def test_batch_is_the_per_sample_update_exactly():
    t, gyro, accel = troubled_stream()
    q, b, cov, status, valid, ekf = per_sample(t, gyro, accel)
    res = run_filter_batch(t, gyro, accel)
    np.testing.assert_array_equal(res.q, q)
    np.testing.assert_array_equal(res.bias, b)
    np.testing.assert_array_equal(res.status, status)
    np.testing.assert_array_equal(res.valid, valid)
    np.testing.assert_allclose(res.attitude_cov_world, cov, rtol=1e-12, atol=1e-15)  # rad², two op orders
    assert res.counts == ekf.counts
    # Every kind of bad input happened and was counted.
    for name in ("non_finite", "out_of_order", "gap", "gyro_saturated", "accel_saturated", "rest"):
        assert res.counts[name] >= 1, name
    assert res.counts["non_finite"] == 2 and res.counts["out_of_order"] == 2
    # the gap was followed by a re-acquisition of the tilt (covered by compiled ≡ Python)
    assert np.any(res.status == SampleStatus.CODES[SampleStatus.REACQUIRING])
    # NaN until initialised, never after; a rejected sample repeats the previous estimate.
    first = int(np.argmax(res.valid))
    assert np.all(np.isnan(res.q[:first])) and np.all(np.isfinite(res.q[first:]))
    assert np.array_equal(res.q[150], res.q[149]) and not res.valid[150]
    assert SampleStatus.NAMES[res.status[150]] == SampleStatus.NON_FINITE


def test_batches_continue_the_same_state():
    t, gyro, accel = troubled_stream()
    whole = run_filter_batch(t, gyro, accel)
    ekf = OrientationEkf()
    parts = [ekf.update_batch(t[a:b], gyro[a:b], accel[a:b]) for a, b in ((0, 1), (1, 155), (155, 155), (155, len(t)))]
    np.testing.assert_array_equal(np.concatenate([p.q for p in parts]), whole.q)
    np.testing.assert_array_equal(np.concatenate([p.status for p in parts]), whole.status)
    # and mixing per-sample updates with a batch changes nothing either
    ekf = OrientationEkf()
    head = [ekf.update(t[i], gyro[i], accel[i]) for i in range(200)]
    tail = ekf.update_batch(t[200:], gyro[200:], accel[200:]).q
    np.testing.assert_array_equal(np.vstack([head, tail]), whole.q)
    np.testing.assert_array_equal(run_filter(t, gyro, accel), whole.q)


def agreement_cases():
    """Real data, every kind of bad input, and a simulated walk with clipped heel strikes
    (held low-pass, hold-off), fast swings (no bias learning from the accelerometer) and a
    bounded correction rate: (t, gyro, accel, params) each."""
    d = np.load(os.path.join(DATA, "broad_21_excerpt.npz"))
    n = 2500                                  # the initial rest and ~5 s of movement
    t = np.arange(n) / float(d["rate"])
    params = EkfParameters(gyro_range=np.radians(2000.0), accel_range=16 * 9.80665)
    ft, fgyro, faccel, _, info = foot_walking(6.0, 200.0, seed=5, impact_g=(15.0, 40.0), rest_s=1.0)
    assert info["accel_clipped"].sum() >= 3
    return [(t, d["gyr"][:n].astype(float), d["acc"][:n].astype(float), params),
            troubled_stream() + (params,), (ft, fgyro, faccel, params)]


def dump_agreement_outputs(path):
    """Run :func:`agreement_cases` through the kernel as it runs in this process; save to ``path``."""
    out = {}
    for k, (t, gyro, accel, params) in enumerate(agreement_cases()):
        res = run_filter_batch(t, gyro, accel, params)
        out.update({f"{k}_q": res.q, f"{k}_b": res.bias, f"{k}_c": res.attitude_cov_world,
                    f"{k}_s": res.status, f"{k}_v": res.valid})
    np.savez(path, kernel=KERNEL, **out)


@needs_numba
def test_compiled_and_pure_python_kernels_agree(tmp_path):
    """The same source under NUMBA_DISABLE_JIT=1 (a child process: numba reads it at import)."""
    path = tmp_path / "python_kernel.npz"
    env = dict(os.environ, NUMBA_DISABLE_JIT="1", PYTHONPATH=os.pathsep.join([HERE] + sys.path))
    subprocess.run([sys.executable, "-c", f"import test_kernel; test_kernel.dump_agreement_outputs({str(path)!r})"],
                   env=env, check=True, timeout=600)
    py = np.load(path)
    assert str(py["kernel"]) == "python"
    for k, (t, gyro, accel, params) in enumerate(agreement_cases()):
        jit = run_filter_batch(t, gyro, accel, params)
        np.testing.assert_array_equal(jit.status, py[f"{k}_s"])
        np.testing.assert_array_equal(jit.valid, py[f"{k}_v"])
        ok = jit.valid
        assert np.max(np.abs(jit.q[ok] - py[f"{k}_q"][ok])) < 1e-12
        assert np.max(np.abs(jit.bias - py[f"{k}_b"])) < 1e-12
        assert np.max(np.abs(jit.attitude_cov_world[ok] - py[f"{k}_c"][ok])) < 1e-15


def test_lowpass_design_is_scipy_butterworth():
    """The kernel's closed form equals scipy.signal.butter(2, wn) and lfilter_zi."""
    for tau, rate in ((1.5, 100.0), (1.5, 285.714), (0.05, 100.0), (3.0, 500.0)):
        lp = _state.record(_state.new_state()).lowpass
        _conditioning.lowpass_design(lp, tau, rate)
        wn = min(math.sqrt(2.0) / (2.0 * math.pi * tau) / (0.5 * rate), 0.99)
        b, a = butter(2, wn)
        np.testing.assert_allclose(lp.b, b, rtol=1e-12)
        np.testing.assert_allclose(lp.a, a[1:], rtol=1e-12)
        np.testing.assert_allclose(lp.zi, lfilter_zi(b, a), rtol=1e-10)


def test_state_is_named_and_start_from_sets_it():
    """The state record's fields are what the properties show; start_from writes them."""
    ekf = OrientationEkf()
    q = np.array([0.9, 0.1, -0.3, 0.2])
    P = np.diag([1e-3, 2e-3, 3e-3, 1e-6, 2e-6, 3e-6])
    ekf.start_from(q, [0.01, -0.02, 0.03], P, at_rest=False)
    st = _state.record(ekf._state)
    np.testing.assert_allclose(st.q, q / np.linalg.norm(q), rtol=1e-15)
    np.testing.assert_array_equal(st.rest_centre, [0.01, -0.02, 0.03])
    np.testing.assert_array_equal(ekf.P, P)
    assert ekf.initialised and not ekf.initialised_at_rest and st.lowpass_fresh and not st.reacq.active
    ekf.update(0.0, [0.01, -0.02, 0.03], [0.0, 0.0, 9.80665])
    ekf.update(0.01, [0.01, -0.02, 0.03], [0.0, 0.0, 9.80665])
    assert ekf.counts["samples"] == 2 and ekf.rate_hz == pytest.approx(100.0)
    assert st.rest.count == 2.0     # the running rest window restarted with the new state
