"""Every launch file compiles, and launching it (through a stand-in for launch / launch_ros,
``fake_launch``) starts only executables that exist, with parameters their nodes declare."""
import glob
import os
import py_compile
import re
import xml.etree.ElementTree as ET

import pytest

import fake_launch
from declarations import declared, label_of
from marcha_common.launch_args import LaunchArgumentError
from marcha_bringup.param_files import NODES

SRC = fake_launch.SRC
LAUNCH_FILES = sorted(glob.glob(os.path.join(SRC, "*", "launch", "*.launch.py")))
RIG = os.path.join(SRC, "marcha_bringup", "launch", "rig.launch.py")


def _launch(pkg, name):
    return os.path.join(SRC, pkg, "launch", name)


def _console_scripts(pkg):
    path = os.path.join(SRC, pkg, "setup.py")
    if not os.path.isfile(path):
        return set()
    return set(re.findall(r"'(\w+) = [\w.]+:\w+'", open(path, encoding="utf-8").read()))


def _exec_depends(pkg):
    root = ET.parse(os.path.join(SRC, pkg, "package.xml")).getroot()
    return {e.text.strip() for e in root.findall("exec_depend")}


def test_the_launch_files_are_there_and_compile():
    packages = {p.split(os.sep)[-3] for p in LAUNCH_FILES}
    assert packages == {"imu_driver", "calibration", "ekf_fusion", "joint_angles", "validation", "marcha_bringup"}
    for path in LAUNCH_FILES:
        py_compile.compile(path, doraise=True)


@pytest.mark.parametrize("pkg", ["imu_driver", "calibration", "ekf_fusion", "joint_angles", "validation",
                                 "marcha_bringup"])
def test_setup_installs_launch_and_config(pkg):
    text = open(os.path.join(SRC, pkg, "setup.py"), encoding="utf-8").read()
    assert "(os.path.join('share', package_name, 'launch'), glob('launch/*.launch.py'))" in text
    assert "(os.path.join('share', package_name, 'config'), glob('config/*'))" in text
    assert glob.glob(os.path.join(SRC, pkg, "config", "*.yaml")), f"{pkg} has no config/*.yaml"
    assert {"launch", "launch_ros"} <= _exec_depends(pkg)


CASES = [
    (_launch("imu_driver", "bridges.launch.py"), {}),
    (_launch("imu_driver", "bridges.launch.py"), {"segments": "all", "interface": "pcan", "channel": "PCAN_USBBUS1"}),
    (_launch("imu_driver", "pyboard_sim.launch.py"), {"segments": "left", "walk_s": "5"}),
    (_launch("calibration", "calibration.launch.py"), {"session_file": "/tmp/s.yaml"}),
    (_launch("ekf_fusion", "ekf.launch.py"), {"segments": "all", "rate_hz": "200"}),
    (_launch("joint_angles", "joint_angles.launch.py"), {"rate_hz": "200"}),
    (_launch("validation", "record.launch.py"), {"output": "bags/x", "subject_id": "S07"}),
    (_launch("validation", "record.launch.py"), {"subject_id": "007", "session_id": "1"}),   # stay strings
    (_launch("calibration", "calibration.launch.py"), {"session_file": "on"}),
    (RIG, {}),
    (RIG, {"use_sim": "true"}),
    (RIG, {"use_sim": "true", "record": "true", "segments": "all"}),
    (RIG, {"use_sim": "true", "interface": "socketcan", "channel": "vcan0"}),
    (RIG, {"segments": "left", "board_ids": "1,5,6,7", "record": "true", "aggregate_diagnostics": "false"}),
]


def _check_node(node):
    """The node's executable exists and every parameter it is given is declared, of its type."""
    where = f"{os.path.basename(node.launch_file)}: {node.package} {node.executable}"
    if node.package == "diagnostic_aggregator":
        assert node.executable == "aggregator_node"
        assert "diagnostic_aggregator" in _exec_depends(node.launch_file.split(os.sep)[-3]), where
        assert node.parameters == [os.path.join(SRC, "marcha_bringup", "config", "analyzers.yaml")]
        return
    assert os.path.isfile(os.path.join(SRC, node.package, "package.xml")), f"{where}: no such package"
    assert node.executable in _console_scripts(node.package), f"{where}: no such executable"
    if (node.package, node.executable) == ("validation", "graph"):
        from validation.graph import build_parser
        ns = build_parser().parse_args(node.arguments)       # the graph's own argument parser
        assert ns.sim and list(ns.stages) == ["rig"], where
        for path in node.parameters:
            assert os.path.isfile(path), where
        return
    label = label_of(node.package, node.executable)
    assert label is not None, f"{where}: not a node of marcha_bringup.param_files.NODES"
    spec, decl = NODES[label], declared(label)
    files = [p for p in node.parameters if not isinstance(p, dict)]
    assert files == [os.path.join(SRC, spec.package, "config", spec.config)], where
    assert spec.namespaced == bool(node.namespace), f"{where}: namespace {node.namespace!r}"
    for given in (p for p in node.parameters if isinstance(p, dict)):
        for name, value in given.items():
            assert name in decl, f"{where}: the node declares no parameter {name!r}"
            default = decl[name].value
            if default is not None:
                assert type(value) is type(default), f"{where}: {name}={value!r} is not a {type(default).__name__}"
                if isinstance(value, list):
                    assert {type(v) for v in value} <= {type(v) for v in default}, f"{where}: {name}={value!r}"


@pytest.mark.parametrize("path, args", CASES, ids=[f"{os.path.basename(p)}-{'-'.join(a.values()) or 'defaults'}"
                                                    for p, a in CASES])
def test_launch_starts_declared_nodes(path, args):
    nodes = fake_launch.expand(path, **args)
    assert nodes
    for node in nodes:
        _check_node(node)


def test_rig_starts_one_bridge_and_one_ekf_per_segment_in_its_namespace():
    nodes = fake_launch.expand(RIG, segments="pelvis,thigh_l,shank_l", board_ids="1,5,6", record="true",
                               output="bags/S07", subject_id="S07")
    bridges = {n.namespace: n.parameters[1] for n in nodes if n.executable == "can_bridge"}
    assert {ns: p["board_id"] for ns, p in bridges.items()} == {"pelvis": 1, "thigh_l": 5, "shank_l": 6}
    assert all(p["interface"] == "socketcan" and p["channel"] == "can0" for p in bridges.values())
    assert sorted(n.namespace for n in nodes if n.executable == "ekf_node") == ["pelvis", "shank_l", "thigh_l"]
    (rec,) = [n for n in nodes if n.executable == "record"]
    assert rec.parameters[1] == {"segments": ["pelvis", "thigh_l", "shank_l"], "board_ids": [1, 5, 6],
                                 "output": "bags/S07", "subject_id": "S07"}
    assert float(rec.options["sigterm_timeout"]) > 10.0      # the recorder's own grace for closing its bag
    (ja,) = [n for n in nodes if n.executable == "joint_angle_node"]
    assert ja.parameters[1]["segments"] == ["pelvis", "thigh_l", "shank_l"]
    assert not [n for n in nodes if n.executable in ("pyboard_sim", "graph")]


def test_rig_with_the_simulated_rig_composes_boards_and_bridges_on_the_virtual_bus():
    nodes = fake_launch.expand(RIG, use_sim="true")
    (rig,) = [n for n in nodes if n.executable == "graph"]
    assert not rig.name                 # a name would rename every node of the composed process
    assert not [n for n in nodes if n.executable in ("can_bridge", "pyboard_sim", "record")]
    on_vcan = fake_launch.expand(RIG, use_sim="true", interface="socketcan", channel="vcan0")
    (sim,) = [n for n in on_vcan if n.executable == "pyboard_sim"]
    assert sim.parameters[1]["channel"] == "vcan0"
    assert len([n for n in on_vcan if n.executable == "can_bridge"]) == 4


def test_sensor_calibration_files_per_board(tmp_path):
    for bid in (1, 2):
        (tmp_path / f"board_{bid}.yaml").write_text("{}\n")
    nodes = fake_launch.expand(_launch("imu_driver", "bridges.launch.py"), segments="pelvis,thigh_r",
                               sensor_calibration_dir=str(tmp_path))
    assert [n.parameters[1]["sensor_calibration_file"] for n in nodes] == [
        str(tmp_path / "board_1.yaml"), str(tmp_path / "board_2.yaml")]


@pytest.mark.parametrize("args, needle", [
    ({"board_ids": "1,2,3"}, "has 3 ids for 4 segments"),
    ({"board_ids": "1,1,2,3"}, "distinct"),
    ({"segments": "pelvis,knee_r"}, "'knee_r' is not one of"),
    ({"use_sim": "maybe"}, "'use_sim' = 'maybe'"),
    ({"record": "yes please"}, "'record'"),
    ({"rate_hz": "fast"}, "'rate_hz'"),
    ({"sensor_calibration_dir": "/nonexistent/boards"}, "board_1.yaml does not exist"),
])
def test_bad_launch_arguments_are_refused_in_one_line(args, needle):
    with pytest.raises(LaunchArgumentError) as info:
        fake_launch.expand(RIG, **args)
    text = str(info.value)
    assert needle in text and "\n" not in text, text


def test_an_undeclared_launch_argument_is_an_error():
    with pytest.raises(KeyError, match="segmnets"):
        fake_launch.expand(RIG, segmnets="all")


@pytest.mark.parametrize("path", LAUNCH_FILES, ids=os.path.basename)
def test_the_params_file_argument_names_the_file_its_node_reads_by_default(path):
    with fake_launch.installed() as modules:
        description = fake_launch.load(path).generate_launch_description()
    declared = {e.name: e for e in description.entities
                if isinstance(e, modules["launch.actions"].DeclareLaunchArgument)}
    if "params_file" not in declared:
        pytest.skip("no params_file argument")
    files = {p for node in fake_launch.expand(path) for p in node.parameters if isinstance(p, str)}
    assert len(files) == 1 and os.path.isfile(next(iter(files))), files
    package, _config, name = next(iter(files)).split(os.sep)[-3:]
    assert declared["params_file"].default_value == ""
    assert f"config/{name})" in declared["params_file"].description
    assert declared["params_file"].description.split(" ")[-2].startswith(package + "'")
