"""Hostile and careless starts of joint_angle_node (real processes): every bad parameter is
one line, exit 2; Ctrl-C to its process group ends it quietly."""
import pytest

from marcha_common.cli_testing import assert_no_traceback, assert_refused, command, interrupt, run

CASES = [
    (["-p", "segments:=[pelvis]"], "segments"),
    (["-p", "segments:=[]"], "segments"),
    (["-p", "segments:=[pelvis, knee]"], "segments"),
    (["-p", "sync_tolerance_s:=abc"], "sync_tolerance_s"),
    (["-p", "sync_tolerance_s:=.nan"], "sync_tolerance_s"),
    (["-p", "sync_tolerance_s:=-0.1"], "sync_tolerance_s"),
    (["-p", "no_such_parameter:=true"], "no_such_parameter"),
]


CONTROLLER_CASES = [
    (["--ros-args", "-p", "x:="], "ROS arguments"),
    (["--ros-args", "--params-file", "/nonexistent/p.yaml"], "no such file"),
    (["--count", "-1"], "--count"),
    (["--count", "1.5"], "--count"),
    (["--timeout", "nan"], "--timeout"),
    (["--max-age", "-0.1"], "--max-age"),
    (["--max-age", "inf"], "--max-age"),
    (["--joint", "knee"], "--joint"),
]


@pytest.mark.parametrize("args, needle", CONTROLLER_CASES)
def test_example_controller_refuses_in_one_line(args, needle):
    assert_refused(run(command("joint_angles", "example_controller", *args), timeout=60), needle)


@pytest.mark.parametrize("params, needle", CASES)
def test_bad_start_refused_in_one_line(params, needle):
    assert_refused(run(command("joint_angles", "joint_angle_node", "--ros-args", *params), timeout=60), needle)


def test_sigint_ends_it_quietly():
    res = interrupt(command("joint_angles", "joint_angle_node"), ready=lambda text: "joint_angle" in text,
                    timeout=60)
    assert_no_traceback(res)
    assert res.returncode == 0 and res.seconds < 1.5, (res.seconds, res.stderr[-1000:])
