"""The anatomical calibration node for the worn segments.

    ros2 launch calibration calibration.launch.py segments:=all session_file:=~/marcha/S07.yaml
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "session_file": ("", "YAML the passing calibration is written to and reloaded from (empty: none)"),
    "params_file": launch_args.params_file_argument("calibration", "calibration_node.yaml"),
}


def calibration_nodes(arg):
    overrides = {"segments": launch_args.segments(arg["segments"])}
    if arg["session_file"].strip():
        # kept a string: launch_ros reads a plain one as YAML
        overrides["session_file"] = launch_args.text_parameter(arg["session_file"].strip())
    return [Node(package="calibration", executable="calibration_node", output="screen", parameters=[
        launch_args.params_file(arg["params_file"], "calibration", "calibration_node.yaml"), overrides])]


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, calibration_nodes)
