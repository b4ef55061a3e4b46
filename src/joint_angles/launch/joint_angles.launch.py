"""The joint-angle node for the worn segments.

    ros2 launch joint_angles joint_angles.launch.py segments:=all rate_hz:=200.0
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "rate_hz": ("100.0", "sample rate of the rig, Hz (sets the stamp tolerance of one instant)"),
    "params_file": launch_args.params_file_argument("joint_angles", "joint_angle_node.yaml"),
}


def joint_angle_nodes(arg):
    rate = launch_args.number(arg["rate_hz"], "rate_hz", 1.0, 1000.0)
    # Samples of one instant share a stamp (one SYNC clock per bus); the tolerance stays
    # below half a sample period: 2 ms up to 125 Hz, a quarter period above.
    return [Node(package="joint_angles", executable="joint_angle_node", output="screen", parameters=[
        launch_args.params_file(arg["params_file"], "joint_angles", "joint_angle_node.yaml"),
        {"segments": launch_args.segments(arg["segments"]), "sync_tolerance_s": min(0.002, 0.25 / rate)}])]


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, joint_angle_nodes)
