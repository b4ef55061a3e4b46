"""Hostile and careless starts of the calibration nodes (real processes through their console
entry points): bad parameters refused in one line before any routine starts, a binary
session file reported (not a traceback), and Ctrl-C to the process group while the scan
worker process runs ending everything quietly."""
import pytest

from marcha_common.cli_testing import assert_no_traceback, assert_refused, command, interrupt, run

CASES = [
    ("calibration_node", ["-p", "segments:=[]"], "segments"),
    ("calibration_node", ["-p", "segments:=[pelvis, pelvis]"], "segments"),
    ("calibration_node", ["-p", "detection_period_s:=0.0"], "detection_period_s"),
    ("calibration_node", ["-p", "detection_period_s:=.nan"], "detection_period_s"),
    ("calibration_node", ["-p", "mode:=sideways"], "mode"),
    ("calibration_node", ["-p", "no_such_parameter:=1"], "no_such_parameter"),
    ("calibration_node", ["-p", "session_file:=/proc/marcha_session.yaml"], "session_file"),
    ("calibration_node", ["-p", "session_file:=/nonexistent/session.yaml"], "session_file"),
    ("sensor_calibration", ["-p", "output_dir:=/nonexistent/boards"], "output_dir"),
    ("sensor_calibration", ["-p", "output_dir:=/proc"], "output_dir"),
    ("sensor_calibration", ["-p", "hold_s:=abc"], "hold_s"),
    ("sensor_calibration", ["-p", "hold_s:=.inf"], "hold_s"),
]


@pytest.mark.parametrize("exe, params, needle", CASES)
def test_bad_start_refused_in_one_line(exe, params, needle):
    assert_refused(run(command("calibration", exe, "--ros-args", *params), timeout=60), needle)


def test_output_dir_that_is_a_file_is_refused_at_start(tmp_path):
    f = tmp_path / "boards"
    f.write_text("x")
    assert_refused(run(command("calibration", "sensor_calibration", "--ros-args", "-p", f"output_dir:={f}")),
                   "output_dir")


def test_session_file_that_is_a_folder_is_refused_at_start(tmp_path):
    assert_refused(run(command("calibration", "calibration_node", "--ros-args", "-p", f"session_file:={tmp_path}")),
                   "session_file", "is a directory")


def test_binary_session_file_is_reported_not_a_traceback(tmp_path):
    session = tmp_path / "session.yaml"
    session.write_bytes(bytes(range(256)) * 4)
    res = interrupt(command("calibration", "calibration_node", "--ros-args", "-p", f"session_file:={session}"),
                    ready=lambda text: "binary" in text, timeout=60)
    assert_no_traceback(res)
    assert "binary" in res.stderr


@pytest.mark.parametrize("delay_s", [0.5, 2.0, 4.0])
def test_sigint_to_the_group_ends_node_and_scan_worker_quietly(delay_s):
    # The worker process starts with the node and warms up for a few seconds: the signal
    # lands during the imports, while the worker is warming up, or once it idles.
    res = interrupt(command("calibration", "calibration_node"), after_s=delay_s, timeout=60)
    assert_no_traceback(res)
    assert "KeyboardInterrupt" not in res.stderr and "leaked" not in res.stderr, res.stderr[-2000:]
    assert res.returncode in (0, 130) and res.seconds < 1.5, (res.returncode, res.seconds, res.stderr[-1500:])
