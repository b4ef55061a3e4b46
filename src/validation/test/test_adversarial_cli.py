"""Hostile and careless use of validation's executables (record, play, reprocess, repair,
graph, demo): argument fuzzing on every parser (hypothesis, in-process), the known bad
cases end to end (real processes through the console entry points), parameters files
checked by the nodes' own declarations, and Ctrl-C to a running command's process group.

A refusal is exit 2, exactly one line on stderr, no traceback, nothing written.
"""
import os
import shlex

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from marcha_common.cli_testing import assert_no_traceback, assert_refused, command, interrupt, run
from marcha_common.ros_startup import split_ros_args
from validation import demo, export, graph, play, reprocess
from validation.simbag import simulated_raw_streams, write_raw_bag

PARSERS = {"play": play.build_parser, "reprocess": reprocess.build_parser, "graph": graph.build_parser,
           "demo": demo.build_parser, "export": export.build_parser}
OPTIONS = {
    "play": ["--rate", "--clock", "--start-offset", "--delay", "--remap", "--topics", "--loop"],
    "reprocess": ["--static", "--functional", "--static-end", "--jobs", "--segments", "--progress", "--csv"],
    "graph": ["--rate", "--seed", "--walk", "--stages", "--segments", "--board-ids",
              "--wait-subscribers", "--record"],
    "demo": ["--seed", "--walk", "--rate", "--segments", "--out"],
    "export": ["--format", "--model", "--start", "--end"],
}
VALUES = st.one_of(st.sampled_from(["nan", "inf", "-inf", "0", "-1", "-5", "1e12", "1e30", ",", "", "pelvis",
                                    "pelvis,thigh_r", "all", "1:2", "nan:3", "5:1", "/a:=/b", "a b", "1,x",
                                    "record", "rig,,ekf", "/proc/x", "-0", "1.5", "abc", "\x00", "é"]),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.integers(min_value=-2 ** 70, max_value=2 ** 70).map(str), st.text(max_size=12))


@pytest.mark.parametrize("name", sorted(PARSERS))
def test_parsers_refuse_fuzzed_arguments_in_one_line(name, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    parser = PARSERS[name]()

    @settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(st.tuples(st.sampled_from(OPTIONS[name]), VALUES), max_size=4))
    def check(pairs):
        argv = (["bag"] if name == "play" else ["raw", str(tmp_path / "out")] if name in ("reprocess", "export")
                else [])
        for opt, value in pairs:
            argv += [opt, value]
        try:
            ns = parser.parse_args(argv)
        except SystemExit as exc:
            err = capsys.readouterr().err
            assert exc.code == 2 and err.count("\n") == 1 and "error:" in err, err
            return
        for key, value in vars(ns).items():      # whatever was accepted is finite and in range
            if isinstance(value, float):
                assert value == value and abs(value) != float("inf"), (key, value)
    check()


def test_split_ros_args_keeps_own_remaps_away_from_rcl():
    own, ros = split_ros_args(["play", "bag", "--remap", "/a:=/b", "--ros-args", "-r", "/c:=/d", "--", "--loop"])
    assert own == ["bag", "--remap", "/a:=/b", "--loop"] and ros == ["play", "--ros-args", "-r", "/c:=/d"]


@pytest.fixture(scope="module")
def raw_bag(simulated_raw_bag):
    return simulated_raw_bag("raw", seed=2, walk_s=4.0)[1]


def _case(text, **fmt):
    return shlex.split(text.format(**fmt))


END_TO_END = [
    ("play", "{bag} --start-offset -5", "--start-offset"),
    ("play", "{bag} --delay nan", "--delay"),
    ("play", "{bag} --clock nan", "--clock"),
    ("play", "{bag} --rate 0", "--rate"),
    ("play", "{bag} --remap /nope:=/joint_angles_foo", "no topic /nope"),
    ("play", "{bag} --remap '/pelvis/imu/data_raw:=/a b'", "invalid topic name"),
    ("play", "{bag} --ros-args -p use_sim_time:=", "ROS arguments"),
    ("play", "{tmp}/missing", "no such bag"),
    ("play", "{bag} --remap /pelvis/imu/data_raw:=/thigh_r/imu/data_raw", "two streams"),
    ("play", "{bag} --remap /pelvis/imu/data_raw:=/x /thigh_r/imu/data_raw:=/x", "two streams"),
    ("compare", "{binary} {binary} --out {tmp}/o", "binary"),
    ("study", "{tmp} --manifest {binary} --out {tmp}/o", "binary"),
    ("reprocess", "{bag} {tmp}/o --segments pelvis", "form no joint"),
    ("reprocess", "{bag} {tmp}/o --segments pelvis pelvis", "twice"),
    ("reprocess", "{bag} {tmp}/o --params-file {binary}", "binary"),
    ("reprocess", "{bag} {tmp}/o --params-file {tmp}/none.yaml", "no such file"),
    ("reprocess", "{bag} {tmp}/o --jobs 0", "--jobs"),
    ("reprocess", "{bag} {tmp}/o --static nan:4", "finite"),
    ("reprocess", "{bag} {tmp}/o --csv /proc/marcha.csv", "--csv"),
    ("reprocess", "{bag} {bag}", "already exists"),
    ("repair", "{tmp}/missing", "not a bag"),
    ("repair", "", "required"),
    ("graph", "--stages ,", "--stages"),
    ("graph", "--rate 0", "--rate"),
    ("graph", "--segments pelvis,arm", "arm"),
    ("graph", "--board-ids 1,x", "--board-ids"),
    ("graph", "--record /proc/marcha_bag", "--record"),
    ("demo", "--seed -1", "--seed"),
    ("demo", "--rate 0", "--rate"),
    ("demo", "--walk nan", "--walk"),
    ("demo", "--real-time-factor 1e9", "--real-time-factor"),
    ("demo", "--segments pelvis", "form no joint"),
    ("demo", "--out /proc/marcha_demo", "--out"),
    ("demo", "--ros-args -p x:=", "ROS arguments"),
]


@pytest.mark.parametrize("exe, args, needle", END_TO_END)
def test_commands_refuse_in_one_line(tmp_path, raw_bag, exe, args, needle):
    binary = tmp_path / "params.yaml"
    binary.write_bytes(bytes(range(256)) * 8)
    before = sorted(os.listdir(tmp_path))
    res = run(command("validation", exe, *_case(args, bag=raw_bag, tmp=tmp_path, binary=binary)),
              timeout=120, cwd=tmp_path)
    assert_refused(res, needle)
    assert sorted(os.listdir(tmp_path)) == before        # nothing half-written


PARAMS = [
    ("/**/ekf_node:\n  ros__parameters:\n    history_s: abc\n", "/pelvis/ekf_node", "history_s"),
    ("calibration_node:\n  ros__parameters:\n    segments: 5\n", "/calibration_node", "segments"),
    ("calibration_node:\n  ros__parameters:\n    detection_period_s: 0.0\n", "/calibration_node",
     "detection_period_s"),
    ("joint_angle_node:\n  ros__parameters:\n    sync_tolerance_s: -1.0\n", "/joint_angle_node", "sync_tolerance_s"),
    ("joint_angle_node:\n  ros__parameters:\n    no_such_parameter: 1\n", "/joint_angle_node", "no_such_parameter"),
    ("/**:\n  ros__parameters:\n    typo_everywhere: 1\n", "ekf_node", "typo_everywhere"),
    ("- a\n- b\n", "--params-file", "parse"),
    ("ekf_node: [\n", "--params-file", "parse"),
]


@pytest.mark.parametrize("text, node, parameter", PARAMS)
def test_reprocess_params_file_checked_by_the_nodes_declarations(tmp_path, raw_bag, capfd, text, node, parameter):
    params = tmp_path / "p.yaml"
    params.write_text(text)
    with pytest.raises(SystemExit) as info:
        reprocess.main([str(raw_bag), str(tmp_path / "out"), "--params-file", str(params)])
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip()]   # the nodes' start-up lines too
    assert info.value.code == 2 and len(err) == 1, err
    assert str(params) in err[0] and node in err[0] and parameter in err[0], err[0]
    assert not (tmp_path / "out").exists()


def test_a_shared_wildcard_parameter_known_to_one_node_is_accepted(tmp_path):
    from validation.params_check import check_parameters_file
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    history_s: 60.0\n    sync_tolerance_s: 0.003\n")
    check_parameters_file(params, ("pelvis", "thigh_r"))


def test_a_graph_parameter_for_all_its_nodes_needs_one_node_declaring_it(tmp_path):
    """rcl gives ``-p name:=v`` to every node of the composed graph: one declaring it is enough,
    none declaring it is a typo, refused in one line."""
    base = command("validation", "graph") + ["--sim", "--stages", "rig,calibration", "--segments", "pelvis,thigh_r",
                               "--walk", "0", "--channel", f"shared-{os.getpid()}"]
    # Accepted: still running (the simulated protocol) when Ctrl-C ends it, as a graph ends.
    ok = interrupt(base + ["--ros-args", "-p", "compensate_filter_delay:=false", "--log-level", "error"],
                   after_s=8.0, timeout=60)
    assert_no_traceback(ok)
    assert ok.returncode in (0, 130) and "error" not in ok.stderr, ok.stderr[-2000:]
    bad = run(base + ["--ros-args", "-p", "compensate_filter_dleay:=false", "--log-level", "error"], timeout=120)
    assert_refused(bad, "compensate_filter_dleay")


def test_record_help_and_typos_start_no_recording(tmp_path):
    res = run(command("validation", "record", "--help"), cwd=tmp_path)
    assert res.returncode == 0 and "usage:" in res.stdout
    assert_refused(run(command("validation", "record", "mybag"), cwd=tmp_path), "unexpected argument")
    assert_refused(run(command("validation", "record", "--ros-args", "-p", "outptu:=x"), cwd=tmp_path), "outptu")
    assert_refused(run(command("validation", "record", "--ros-args", "-p", "topic_regex:=["), cwd=tmp_path),
                   "topic_regex")
    assert os.listdir(tmp_path) == []


def test_sigint_ends_a_recorder_with_its_bag_closed_and_no_rosout_failure(tmp_path):
    from rosbags.rosbag2 import Reader
    res = interrupt(command("validation", "record", "--ros-args", "-p", f"output:={tmp_path / 'bag'}"),
                    ready=lambda text: "recording to" in text, timeout=60)
    assert_no_traceback(res)
    assert res.returncode == 0 and res.seconds < 1.5, (res.seconds, res.stderr[-1500:])
    assert "Failed to publish log message to rosout" not in res.stderr
    with Reader(tmp_path / "bag") as reader:
        assert reader.message_count >= 1


@pytest.fixture(scope="module")
def long_raw_bag(tmp_path_factory):
    session, streams = simulated_raw_streams(seed=2, walk_s=4.0)
    path = tmp_path_factory.mktemp("long") / "session"
    write_raw_bag(path, session.t, streams, repeat=12)
    return path


def test_sigint_ends_reprocess_within_a_second(tmp_path, long_raw_bag):
    res = interrupt(command("validation", "reprocess", long_raw_bag, tmp_path / "out", "--progress", "always"),
                    ready=lambda text: "%" in text, timeout=120)
    assert_no_traceback(res)
    assert res.returncode == 130 and res.seconds < 1.5, (res.returncode, res.seconds, res.stderr[-1500:])


@pytest.mark.parametrize("stage", ["orientation", "joint angles"])
def test_sigint_late_in_reprocess_ends_it_within_a_second_and_leaves_nothing(tmp_path, long_raw_bag, stage):
    # Late in a run the process holds every stage's arrays; ending it must not wait for
    # the interpreter to free them.
    res = interrupt(command("validation", "reprocess", long_raw_bag, tmp_path / "out", "--progress", "always"),
                    ready=lambda text: stage in text, timeout=120)
    assert_no_traceback(res)
    assert res.returncode == 130 and res.seconds < 1.0, (res.returncode, res.seconds, res.stderr[-1500:])
    assert not (tmp_path / "out").exists()


def test_sigint_ends_the_demo_and_its_stage_processes_quietly(tmp_path):
    out = tmp_path / "demo"
    res = interrupt(command("validation", "demo", "--walk", "5", "--out", out),
                    ready=lambda text: "phase" in text, timeout=120)
    assert_no_traceback(res)
    assert res.returncode == 130 and res.seconds < 1.5, (res.returncode, res.seconds, res.stderr[-1500:])
    for log in ("rig.log", "fusion.log", "record.log"):
        text = (out / log).read_text() if (out / log).exists() else ""
        assert "Traceback" not in text and "Exception in" not in text, (log, text[-2000:])


# --- every node's start-up validation, fuzzed in-process --------------------------------------

def _node_classes():
    from calibration.calibration_node import CalibrationNode
    from calibration.sensor_calibration_node import SensorCalibrationNode
    from ekf_fusion.ekf_node import EkfNode
    from imu_driver.can_bridge_node import CanBridgeNode
    from joint_angles.joint_angle_node import JointAngleNode
    return {"ekf_node": lambda ctx, o: EkfNode(namespace="pelvis", context=ctx, parameter_overrides=o),
            "calibration_node": lambda ctx, o: CalibrationNode(start_worker=False, context=ctx,
                                                               parameter_overrides=o),
            "joint_angle_node": lambda ctx, o: JointAngleNode(context=ctx, parameter_overrides=o),
            "sensor_calibration": lambda ctx, o: SensorCalibrationNode(context=ctx, parameter_overrides=o),
            "can_bridge": lambda ctx, o: CanBridgeNode(namespace="pelvis", context=ctx, parameter_overrides=o)}


PARAMETER_VALUES = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True), st.integers(min_value=-2 ** 63, max_value=2 ** 63 - 1),
    st.booleans(), st.text(max_size=10), st.sampled_from(["", "pelvis", "[", "/nonexistent/x", "/proc"]),
    st.lists(st.sampled_from(["pelvis", "thigh_r", "shank_r", "arm", ""]), max_size=4),
    st.lists(st.integers(min_value=-5, max_value=300), min_size=1, max_size=4),
    st.lists(st.floats(allow_nan=True), min_size=1, max_size=3))


@pytest.fixture(scope="module")
def node_context():
    import rclpy
    from rclpy.context import Context
    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.shutdown(context=ctx)


@pytest.mark.parametrize("name", ["ekf_node", "calibration_node", "joint_angle_node", "sensor_calibration",
                                  "can_bridge"])
def test_fuzzed_node_parameters_are_refused_with_a_parameter_error_or_accepted(name, node_context, tmp_path,
                                                                               monkeypatch):
    from rclpy.parameter import Parameter

    from marcha_common.parameters import ParameterError
    from marcha_common.ros_startup import build_node
    monkeypatch.chdir(tmp_path)
    factory = _node_classes()[name]
    probe = factory(node_context, [])
    declared = sorted(probe._parameters)
    probe.destroy_node()

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(st.tuples(st.sampled_from(declared + ["no_such_parameter"]), PARAMETER_VALUES),
                    min_size=1, max_size=3, unique_by=lambda kv: kv[0]))
    def check(overrides):
        params = []
        for key, value in overrides:
            try:
                params.append(Parameter(key, value=value))
            except (TypeError, ValueError):      # rclpy itself has no such parameter type (mixed lists)
                return
        try:
            node = build_node(lambda: factory(node_context, params))
        except ParameterError as exc:
            assert "\n" not in str(exc) and str(exc)
            return
        try:
            for key, _value in overrides:
                got = node.get_parameter(key).value
                if isinstance(got, float):
                    assert got == got and abs(got) != float("inf"), (key, got)
        finally:
            node.destroy_node()
    check()


# --- every file reader: truncated, flipped, binary, empty and oversized inputs -----------------

def _damage(data: bytes, how: str, rng) -> bytes:
    data = bytearray(data)
    if how == "truncated":
        return bytes(data[:rng.randrange(1, max(2, len(data) - 1))])
    if how == "flipped":
        for _ in range(8):
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
        return bytes(data)
    if how == "binary":
        return bytes(rng.randrange(256) for _ in range(len(data) or 512))
    if how == "empty":
        return b""
    if how == "oversized":
        return bytes(data) + b"#" * (65 * 1024 * 1024)
    raise ValueError(how)


DAMAGE = ["truncated", "flipped", "binary", "empty"]


def _copy_bag(src, dst):
    import shutil
    shutil.copytree(src, dst)
    return dst, sorted(p for p in dst.iterdir() if p.suffix == ".mcap")[0]


@pytest.mark.parametrize("target", ["mcap", "metadata"])
@pytest.mark.parametrize("how", DAMAGE)
def test_reprocess_of_a_damaged_bag_refuses_or_runs_never_a_traceback(tmp_path, raw_bag, capfd, target, how):
    import random
    bag, mcap = _copy_bag(raw_bag, tmp_path / "bag")
    victim = mcap if target == "mcap" else bag / "metadata.yaml"
    victim.write_bytes(_damage(victim.read_bytes(), how, random.Random(hash((target, how)) & 0xffff)))
    with pytest.raises(SystemExit) as info:
        reprocess.main([str(bag), str(tmp_path / "out"), "--jobs", "1"])
    err = capfd.readouterr().err
    assert "Traceback" not in err and info.value.code in (0, 2), err[-2000:]
    if info.value.code == 2:
        lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1, err[-2000:]


@pytest.mark.parametrize("how", DAMAGE + ["oversized"])
def test_damaged_params_file_is_one_line(tmp_path, raw_bag, capfd, how):
    import random
    params = tmp_path / "p.yaml"
    good = (b"/**/ekf_node:\n  ros__parameters:\n    history_s: 60.0\n"
            b"calibration_node:\n  ros__parameters:\n    detection_period_s: 0.5\n")
    params.write_bytes(_damage(good, how, random.Random(7)))
    with pytest.raises(SystemExit) as info:
        reprocess.main([str(raw_bag), str(tmp_path / "out"), "--params-file", str(params)])
    err = [ln for ln in capfd.readouterr().err.splitlines() if ln.strip() and not ln.startswith("[INFO]")]
    assert not any("Traceback" in ln for ln in err)
    if info.value.code != 0:
        assert info.value.code == 2 and len(err) == 1, err
    assert info.value.code != 0 or how in ("truncated", "flipped", "empty")   # a mangled file may stay valid


@pytest.mark.parametrize("how", DAMAGE + ["oversized"])
def test_damaged_calibration_files_raise_their_own_error_only(tmp_path, how):
    import random

    from calibration import session_file
    from marcha_common.sensor_calibration import CalibrationFileError, load_sensor_calibration
    board = tmp_path / "board_1.yaml"
    board.write_text("format: marcha_sensor_calibration\nversion: 1\nboard_id: 1\naccel_range_g: 8\n"
                     "gyro_range_dps: 1000\naccel_offset_mps2: [0.0, 0.0, 0.0]\n"
                     "accel_correction: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]\ngyro_bias_radps: [0.0, 0.0, 0.0]\n")
    board.write_bytes(_damage(board.read_bytes(), how, random.Random(3)))
    try:
        load_sensor_calibration(board)
    except CalibrationFileError as exc:
        assert "\n" not in str(exc)
    session = tmp_path / "session.yaml"
    session.write_bytes(_damage(b"format: marcha_session_calibration\nversion: 1\nsegments: {}\n", how,
                                random.Random(4)))
    try:
        session_file.load(str(session))
    except session_file.SessionFileError as exc:
        assert "\n" not in str(exc)


@pytest.mark.parametrize("how", DAMAGE)
def test_play_of_a_damaged_bag_is_one_line(tmp_path, raw_bag, how):
    import random
    bag, mcap = _copy_bag(raw_bag, tmp_path / "bag")
    mcap.write_bytes(_damage(mcap.read_bytes(), how, random.Random(11)))
    res = run(command("validation", "play", bag, "--rate", "1000"), timeout=120)
    assert_no_traceback(res)
    if res.returncode != 0:
        # Damage found before playing: the one line. Inside a chunk found while playing: the
        # player's start-up log line, then the one error line.
        errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        others = [ln for ln in res.stderr.splitlines() if ln.strip() and not ln.startswith(("error:", "[INFO]"))]
        assert res.returncode == 2 and len(errors) == 1 and not others, res.stderr[-2000:]


@pytest.mark.parametrize("form", [["--remap", "/pelvis/imu/data_raw:=/replayed/imu"],
                                  ["--ros-args", "-r", "/pelvis/imu/data_raw:=/replayed/imu"]])
def test_play_remap_as_documented_reaches_the_new_topic(raw_bag, form):
    """`play BAG --remap OLD:=NEW` (rcl never sees it) and rcl's own `-r` both rename."""
    import subprocess
    import threading

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Imu

    from marcha_common.cli_testing import environment
    from marcha_common.qos import IMU_QOS
    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node("remap_probe", context=ctx)
    got = {"new": 0, "old": 0}
    node.create_subscription(Imu, "/replayed/imu", lambda _m: got.__setitem__("new", got["new"] + 1), IMU_QOS)
    node.create_subscription(Imu, "/pelvis/imu/data_raw", lambda _m: got.__setitem__("old", got["old"] + 1),
                             IMU_QOS)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    stop = threading.Event()
    def spin():
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.05)
    spinner = threading.Thread(target=spin)
    spinner.start()
    try:
        argv = command("validation", "play", raw_bag, "--topics", "/pelvis/imu/data_raw", "--rate", "20",
                       "--delay", "1.5", *form)
        out = subprocess.run(argv, capture_output=True, text=True, timeout=120, env=environment())
    finally:
        stop.set()
        spinner.join()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    assert out.returncode == 0 and "Traceback" not in out.stderr, out.stderr[-2000:]
    assert got["new"] > 100 and got["old"] == 0, got


def test_a_demo_without_angles_names_the_first_problem_of_its_stage_logs(tmp_path):
    from validation.demo import _first_problem
    assert _first_problem(tmp_path) == "see the logs above"        # composed: the logs were on the terminal
    (tmp_path / "rig.log").write_text("[INFO] [1.0] [pelvis.can_bridge]: started\n"
                                      "[WARN] [2.0] [pelvis.can_bridge]: bus silent\n")
    (tmp_path / "record.log").write_text("[ERROR] [3.0] [recorder]: /pelvis/imu/data_raw: header.stamp 5 ns is "
                                         "not after the previous 9 ns: two streams mixed\n")
    line = _first_problem(tmp_path)
    assert line.startswith(f"first problem in {tmp_path}/record.log: ") and "two streams mixed" in line, line
    (tmp_path / "record.log").unlink()
    assert _first_problem(tmp_path).endswith("rig.log: bus silent")
