"""The whole marcha graph: bridges (or the simulated rig), calibration, one EKF per IMU, joint
angles, the diagnostics aggregator, and the recorder when asked.

    ros2 launch marcha_bringup rig.launch.py interface:=socketcan channel:=can0 \
        sensor_calibration_dir:=~/marcha/boards record:=true output:=bags/S07_walk2 subject_id:=S07
    ros2 launch marcha_bringup rig.launch.py use_sim:=true segments:=all

With ``use_sim:=true`` and the ``virtual`` interface (the default then), the simulated boards
and their bridges run composed in one process (``validation graph --sim --stages rig``):
python-can's virtual bus connects buses inside one process only. With another interface
(``socketcan`` on ``vcan0``) the simulated rig and each bridge run as processes of their own.
"""
import os

from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "board_ids": launch_args.BOARD_IDS_ARGUMENT,
    "interface": ("", "python-can interface (empty: socketcan, or virtual with use_sim)"),
    "channel": ("", "python-can channel (empty: can0, or marcha with use_sim)"),
    "rate_hz": ("100.0", "sample rate of the boards, Hz"),
    "sensor_calibration_dir": ("", "directory of the boards' board_<id>.yaml sensor calibrations"),
    "session_file": ("", "anatomical calibration YAML to write and reload (empty: none)"),
    "use_sim": ("false", "the simulated rig instead of real boards"),
    "sim_walk_s": ("30.0", "simulated rig: walking time after the calibration protocol, s"),
    "sim_seed": ("1", "simulated rig: seed of the simulated subject"),
    "record": ("false", "record the session to an MCAP bag"),
    "output": ("", "record: bag directory to create (empty: marcha_<subject>_<session>_<UTC time>)"),
    "subject_id": ("", "record: subject id stored in the bag"),
    "session_id": ("", "record: session id stored in the bag"),
    "aggregate_diagnostics": ("true", "run diagnostic_aggregator with marcha_bringup's config/analyzers.yaml"),
}


def _include(package, launch_file, **arguments):
    from ament_index_python.packages import get_package_share_directory
    path = os.path.join(get_package_share_directory(package), "launch", launch_file)
    return IncludeLaunchDescription(PythonLaunchDescriptionSource(path),
                                    launch_arguments={k: str(v) for k, v in arguments.items()}.items())


def _composed_sim_rig(segs, ids, interface, channel, rate, arg):
    """The simulated boards and their bridges in one process, with the nodes' parameters files.
    No ``name=``: launch_ros would rename every node of the process. The boards start once the
    calibration, the EKF (and the recorder) listen to each bridge."""
    from ament_index_python.packages import get_package_share_directory
    config = os.path.join(get_package_share_directory("imu_driver"), "config")
    listeners = 3 if launch_args.flag(arg["record"], "record") else 2
    cal_dir = arg["sensor_calibration_dir"].strip()
    extra = ["--sensor-calibration-dir", cal_dir] if cal_dir else []
    return Node(package="validation", executable="graph", output="screen",
                arguments=["--sim", "--stages", "rig", "--segments", ",".join(segs),
                           "--board-ids", ",".join(map(str, ids)), "--interface", interface,
                           "--channel", channel, "--rate", str(rate),
                           "--walk", str(launch_args.number(arg["sim_walk_s"], "sim_walk_s", 0.0, 3600.0)),
                           "--seed", str(launch_args.integer(arg["sim_seed"], "sim_seed", 0, 2**32 - 1)),
                           "--wait-subscribers", str(listeners)] + extra,
                parameters=[os.path.join(config, "can_bridge.yaml"), os.path.join(config, "pyboard_sim.yaml")])


def rig_actions(arg):
    sim = launch_args.flag(arg["use_sim"], "use_sim")
    segs = launch_args.segments(arg["segments"])
    ids = launch_args.board_ids(arg["board_ids"], segs)
    rate = launch_args.number(arg["rate_hz"], "rate_hz", 10.0, 1000.0)
    interface = arg["interface"].strip() or ("virtual" if sim else "socketcan")
    channel = arg["channel"].strip() or ("marcha" if sim else "can0")
    seg_text, id_text = ",".join(segs), ",".join(map(str, ids))
    actions = []
    if sim and interface == "virtual":
        actions.append(_composed_sim_rig(segs, ids, interface, channel, rate, arg))
    else:
        actions.append(_include("imu_driver", "bridges.launch.py", segments=seg_text, board_ids=id_text,
                                interface=interface, channel=channel, rate_hz=rate,
                                sensor_calibration_dir=arg["sensor_calibration_dir"]))
        if sim:
            actions.append(_include("imu_driver", "pyboard_sim.launch.py", segments=seg_text, board_ids=id_text,
                                    interface=interface, channel=channel, rate_hz=rate,
                                    walk_s=arg["sim_walk_s"], subject_seed=arg["sim_seed"]))
    actions.append(_include("calibration", "calibration.launch.py", segments=seg_text,
                            session_file=arg["session_file"]))
    actions.append(_include("ekf_fusion", "ekf.launch.py", segments=seg_text, rate_hz=rate))
    actions.append(_include("joint_angles", "joint_angles.launch.py", segments=seg_text, rate_hz=rate))
    if launch_args.flag(arg["record"], "record"):
        actions.append(_include("validation", "record.launch.py", segments=seg_text, board_ids=id_text,
                                output=arg["output"], subject_id=arg["subject_id"], session_id=arg["session_id"],
                                sensor_calibration_dir=arg["sensor_calibration_dir"]))
    if launch_args.flag(arg["aggregate_diagnostics"], "aggregate_diagnostics"):
        actions.append(Node(package="diagnostic_aggregator", executable="aggregator_node", output="screen",
                            parameters=[launch_args.params_file("", "marcha_bringup", "analyzers.yaml")]))
    return actions


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, rig_actions)
