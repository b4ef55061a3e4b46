"""Hostile and careless use of imu_driver's executables: import_sdlog (in-process, hypothesis
on its arguments and on its input file), can_bridge and pyboard_sim (real processes).

Every refusal is exit 2 with exactly one line on stderr and no traceback; nothing is left
at the output path; an accepted import is a bag the rosbags reader reads whole.
"""
import random

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from rosbags.rosbag2 import Reader

from imu_driver import import_sdlog
from marcha_common.cli_testing import assert_no_traceback, assert_refused, command, interrupt, run
from imu_driver.firmware import mpu6050

N_SAMPLES = 400


def _log(path, n=N_SAMPLES, seed=0):
    rng = np.random.default_rng(seed)
    counts = np.column_stack([rng.integers(-50, 50, (n, 2)), 4096 + rng.integers(-8, 9, n),
                              rng.integers(-300, 300, (n, 3))])
    path.write_text("".join(mpu6050.sd_line(tuple(int(v) for v in c), 8, 1000) for c in counts))
    return path


@pytest.fixture(scope="module")
def data_txt(tmp_path_factory):
    return _log(tmp_path_factory.mktemp("sd") / "data.txt")


def _import(capfd, *args):
    code = import_sdlog.main([str(a) for a in args])
    out, err = capfd.readouterr()
    return code, out, err


def _assert_refusal(code, err, out_dir, *needles):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, (code, err)
    for n in needles:
        assert n in lines[0], (n, lines[0])
    assert not out_dir.exists()


BAD_ARGUMENTS = [
    (["--duration", "pelvis=0"], "outside"), (["--duration", "pelvis=-3"], "outside"),
    (["--duration", "pelvis=nan"], "finite"), (["--offset", "pelvis=nan"], "finite"),
    (["--start-time", "nan"], "finite"), (["--max-lag", "nan"], "finite"), (["--start-time", "1e30"], "outside"),
    (["--align", "auto", "--align-window", "1e9"], "outside"), (["--rate", "1e12"], "outside"),
    (["--rate", "0"], "outside"), (["--rate=-inf"], "finite"), (["--duration", "pelvis=0.001"], "Hz"),
    (["--rate", "4.392633447393323e-292"], "longer than a day"),
    (["--offset", "pelvis=5", "--start-time", "0"], "before 1970"),
    (["--board", "pelvis={log}"], "given twice"), (["--duration", "arm=3"], "unknown segment"),
    (["--offset", "thigh_r=1"], "has no --board"), (["--reference", "foot_r"], "has no --board"),
    (["--duration", "pelvis"], "KEY=VALUE"), (["--align", "sideways"], "invalid choice"),
    (["--align", "auto", "--max-lag", "4"], "shorter than the alignment window"),
]


@pytest.mark.parametrize("extra, needle", BAD_ARGUMENTS)
def test_bad_arguments_are_one_line_and_write_nothing(tmp_path, capfd, data_txt, extra, needle):
    out = tmp_path / "bag"
    extra = [e.format(log=data_txt) for e in extra]
    code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={data_txt}", *extra)
    _assert_refusal(code, err, out, needle)


def test_unusable_out_is_refused_before_reading(tmp_path, capfd, data_txt):
    for out, needle in ((tmp_path, "already exists"), ("/proc/marcha_bag", "cannot write"),
                        (tmp_path / "no" / "bag", "does not exist")):
        code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={data_txt}")
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and needle in lines[0], err


NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                    st.sampled_from(["0", "-0", "1e-300", "1e300", "nan", "abc", "", "5", "100", "20"]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(rate=NUMBERS, duration=NUMBERS, offset=NUMBERS, window=NUMBERS, lag=NUMBERS, start=NUMBERS,
       align=st.sampled_from(["auto", "none"]))
def test_fuzzed_arguments_refuse_cleanly_or_import_in_order(tmp_path_factory, capfd, data_txt, rate, duration,
                                                            offset, window, lag, start, align):
    out = tmp_path_factory.mktemp("fz") / "bag"
    code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={data_txt}", "--board", f"foot_r={data_txt}",
                           "--rate", rate, "--duration", f"foot_r={duration}", "--offset", f"foot_r={offset}",
                           "--align", align, "--align-window", window, "--max-lag", lag, "--start-time", start)
    assert "Traceback" not in err
    if code == 2:
        _assert_refusal(code, err, out)
        return
    assert code == 0, err
    with Reader(out) as reader:
        stamps = {c.topic: [] for c in reader.connections}
        for conn, stamp, _ in reader.messages():
            stamps[conn.topic].append(stamp)
    for topic, s in stamps.items():
        assert len(s) == N_SAMPLES and np.all(np.diff(s) > 0), topic      # in time order, every sample


def _damaged(path, how, rng):
    data = bytearray(path.read_bytes())
    if how == "truncated":
        data = data[:rng.randrange(1, len(data) - 1)]
    elif how == "flipped":
        for _ in range(5):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif how == "binary":
        data = bytes(rng.randrange(256) for _ in range(4096))
    elif how == "empty":
        data = b""
    elif how == "utf16":
        data = path.read_text().encode("utf-16")
    return bytes(data)


@pytest.mark.parametrize("how", ["truncated", "flipped", "binary", "empty", "utf16"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_damaged_logs_refused_or_imported_with_their_valid_samples(tmp_path, capfd, data_txt, how, seed):
    bad = tmp_path / "data.txt"
    bad.write_bytes(_damaged(data_txt, how, random.Random(seed)))
    out = tmp_path / "bag"
    code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={bad}", "--start-time", "0")
    assert "Traceback" not in err
    if code == 2:
        _assert_refusal(code, err, out)
        return
    assert code == 0
    valid = int(import_sdlog.read_sdlog(bad).valid.sum())
    with Reader(out) as reader:
        assert reader.message_count == valid > 0


def test_oversized_log_refused_without_reading_it(tmp_path, capfd, monkeypatch, data_txt):
    monkeypatch.setattr(import_sdlog, "MAX_LOG_BYTES", 1000)
    out = tmp_path / "bag"
    code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={data_txt}")
    _assert_refusal(code, err, out, "larger than")


def test_failed_write_leaves_nothing(tmp_path, capfd, monkeypatch, data_txt):
    def full_disk(out_dir, *a, **k):
        import os
        os.makedirs(out_dir)
        (tmp_path / "bag" / "bag_0.mcap").write_bytes(b"")
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(import_sdlog, "write_bag", full_disk)
    out = tmp_path / "bag"
    code, _, err = _import(capfd, "--out", out, "--board", f"pelvis={data_txt}", "--start-time", "0")
    _assert_refusal(code, err, out, "No space left")


def _small_disk():
    """The child sees a 'disk' that holds 3 kB a file (EFBIG instead of SIGXFSZ)."""
    import resource
    import signal
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (3000, 3000))


def test_a_full_disk_is_one_line_naming_the_output_and_leaves_nothing(tmp_path, data_txt):
    import subprocess

    from marcha_common.cli_testing import Result, environment
    out = tmp_path / "bag"
    proc = subprocess.run(command("imu_driver", "import_sdlog", "--out", out, "--board", f"pelvis={data_txt}",
                                  "--start-time", "0"), capture_output=True, text=True, timeout=120,
                          stdin=subprocess.DEVNULL, env=environment(), preexec_fn=_small_disk)
    assert_refused(Result(proc.returncode, proc.stdout, proc.stderr), f"--out {out}", "File too large")
    assert not out.exists()


# --- nodes, as real processes ----------------------------------------------------------------

NODE_CASES = [
    ("can_bridge", ["--ros-args", "-p", "channel:="], "parameter override"),
    ("can_bridge", ["--ros-args", "-p", "segment:=pelvis", "-p", "no_such_parameter:=3"], "no_such_parameter"),
    ("can_bridge", ["--ros-args", "--params-file", "/nonexistent/p.yaml"], "no such file"),
    ("can_bridge", ["--ros-args", "--log-level", "loud"], "log level"),
    ("can_bridge", ["stray_argument"], "unexpected argument"),
    ("pyboard_sim", ["--ros-args", "-p", "subject_seed:=-1"], "subject_seed"),
    ("pyboard_sim", ["--ros-args", "-p", "rate_hz:=0.0"], "rate_hz"),
    ("pyboard_sim", ["--ros-args", "-p", "ground_truth_csv:=/proc/marcha/truth.csv"], "ground_truth_csv"),
    ("pyboard_sim", ["--ros-args", "-p", "segments:=[]"], "segments"),
]


@pytest.mark.parametrize("exe, args, needle", NODE_CASES)
def test_node_refuses_bad_start_in_one_line(exe, args, needle):
    assert_refused(run(command("imu_driver", exe, *args), timeout=60), needle)


def test_node_refuses_binary_params_file(tmp_path):
    p = tmp_path / "p.yaml"
    p.write_bytes(bytes(range(256)))
    assert_refused(run(command("imu_driver", "can_bridge", "--ros-args", "--params-file", p)), "binary")


def test_node_refuses_a_params_file_entry_for_every_node_it_does_not_declare(tmp_path):
    """Alone in its process (ros2 run, a launch file's Node), a node's ``/**:`` section is its
    own: a name it does not declare is a typo (launch_ros writes ``parameters=[{...}]`` so)."""
    p = tmp_path / "p.yaml"
    p.write_text("/**:\n  ros__parameters:\n    board_id: 2\n    expected_rate: 100.0\n")
    line = assert_refused(run(command("imu_driver", "can_bridge", "--ros-args", "-r", "__ns:=/thigh_r",
                                      "--params-file", p)), "'expected_rate'")
    assert "has no parameter" in line


def test_node_help_prints_usage_and_starts_nothing():
    res = run(command("imu_driver", "pyboard_sim", "--help"), timeout=60)
    assert res.returncode == 0 and "usage:" in res.stdout and "Traceback" not in res.stderr


def test_sigint_to_the_process_group_of_a_streaming_rig_ends_it_quietly():
    res = interrupt(command("imu_driver", "pyboard_sim", "--ros-args", "-p", "walk_s:=5.0"),
                    ready=lambda text: "real-time factor" in text, timeout=60)
    assert_no_traceback(res)
    assert res.returncode == 0 and res.seconds < 1.5, (res.returncode, res.seconds, res.stderr[-1000:])
    assert "Failed to publish log message to rosout" not in res.stderr
