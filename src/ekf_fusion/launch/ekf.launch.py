"""One orientation EKF per worn segment, each in its segment's namespace.

    ros2 launch ekf_fusion ekf.launch.py segments:=all rate_hz:=200.0
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "rate_hz": ("100.0", "sample rate the IMUs are configured for, Hz"),
    "params_file": launch_args.params_file_argument("ekf_fusion", "ekf_node.yaml"),
}


def ekf_nodes(arg):
    params = launch_args.params_file(arg["params_file"], "ekf_fusion", "ekf_node.yaml")
    rate = launch_args.number(arg["rate_hz"], "rate_hz", 1.0, 10000.0)
    return [Node(package="ekf_fusion", executable="ekf_node", namespace=seg, output="screen",
                 parameters=[params, {"nominal_rate_hz": rate}])
            for seg in launch_args.segments(arg["segments"])]


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, ekf_nodes)
