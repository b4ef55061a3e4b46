"""The session recorder (``validation record``): contract topics to an MCAP bag.

    ros2 launch validation record.launch.py output:=bags/S07_walk2 subject_id:=S07 session_id:=walk2
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "output": ("", "bag directory to create (empty: marcha_<subject>_<session>_<UTC time>)"),
    "subject_id": ("", "subject id stored in the bag"),
    "session_id": ("", "session id stored in the bag"),
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "board_ids": launch_args.BOARD_IDS_ARGUMENT,
    "sensor_calibration_dir": ("", "directory of the boards' sensor calibrations to store in the bag"),
    "params_file": launch_args.params_file_argument("validation", "record.yaml", node="recorder"),
}


def recorder_nodes(arg):
    segs = launch_args.segments(arg["segments"])
    overrides = {"segments": segs, "board_ids": launch_args.board_ids(arg["board_ids"], segs)}
    for name in ("output", "subject_id", "session_id", "sensor_calibration_dir"):
        if arg[name].strip():
            # kept a string: launch_ros reads a plain one as YAML (subject '007' → 7)
            overrides[name] = launch_args.text_parameter(arg[name].strip())
    # Ctrl-C: the recorder closes its bag (flushes, writes its metadata) before launch's
    # SIGTERM, which comes sigterm_timeout seconds after the SIGINT.
    return [Node(package="validation", executable="record", output="screen", sigterm_timeout="15", parameters=[
        launch_args.params_file(arg["params_file"], "validation", "record.yaml"), overrides])]


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, recorder_nodes)
