"""One ``can_bridge`` per worn segment, each in its segment's namespace.

    ros2 launch imu_driver bridges.launch.py segments:=pelvis,thigh_r,shank_r,foot_r \
        interface:=socketcan channel:=can0 sensor_calibration_dir:=~/marcha/boards
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "board_ids": launch_args.BOARD_IDS_ARGUMENT,
    **launch_args.can_arguments("can0"),
    "rate_hz": ("100.0", "sample rate the boards stream at, Hz"),
    "sensor_calibration_dir": ("", "directory of board_<id>.yaml sensor calibrations (empty: nominal scale)"),
    "params_file": launch_args.params_file_argument("imu_driver", "can_bridge.yaml"),
}


def bridge_nodes(arg):
    """The bridges of the rig described by the launch arguments."""
    segs = launch_args.segments(arg["segments"])
    ids = launch_args.board_ids(arg["board_ids"], segs)
    params = launch_args.params_file(arg["params_file"], "imu_driver", "can_bridge.yaml")
    rate = launch_args.number(arg["rate_hz"], "rate_hz", 1.0, 1000.0)
    interface = launch_args.non_empty(arg["interface"], "interface")
    channel = launch_args.non_empty(arg["channel"], "channel")
    nodes = []
    for seg, bid in zip(segs, ids):
        given = {"board_id": bid, "interface": launch_args.text_parameter(interface),
                 "channel": launch_args.text_parameter(channel), "expected_rate_hz": rate}
        calibration = launch_args.calibration_file(arg["sensor_calibration_dir"], bid)
        if calibration:
            given["sensor_calibration_file"] = launch_args.text_parameter(calibration)
        nodes.append(Node(package="imu_driver", executable="can_bridge", namespace=seg, output="screen",
                          parameters=[params, given]))
    return nodes


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, bridge_nodes)
