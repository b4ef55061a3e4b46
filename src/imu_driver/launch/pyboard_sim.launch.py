"""The simulated rig (``pyboard_sim``) on a CAN bus other processes share.

python-can's ``virtual`` bus connects buses inside one process only: bridges in other
processes hear the simulated boards on a bus such as SocketCAN's ``vcan0``
(``sudo ip link add dev vcan0 type vcan && sudo ip link set vcan0 up``)::

    ros2 launch imu_driver pyboard_sim.launch.py interface:=socketcan channel:=vcan0
    ros2 launch imu_driver bridges.launch.py interface:=socketcan channel:=vcan0

(``ros2 launch marcha_bringup rig.launch.py use_sim:=true`` composes the simulated boards
with their bridges on the virtual bus instead.)
"""
from launch_ros.actions import Node

from marcha_common import launch_args

ARGUMENTS = {
    "segments": launch_args.SEGMENTS_ARGUMENT,
    "board_ids": launch_args.BOARD_IDS_ARGUMENT,
    **launch_args.can_arguments("vcan0"),
    "rate_hz": ("100.0", "sampling rate, Hz"),
    "walk_s": ("30.0", "walking time after the calibration protocol, s"),
    "subject_seed": ("1", "seed of the simulated subject"),
    "realism": ("off", "gait realism: off, typical, or a comma list (see pyboard_sim)"),
    "params_file": launch_args.params_file_argument("imu_driver", "pyboard_sim.yaml"),
}


def sim_node(arg):
    segs = launch_args.segments(arg["segments"])
    return [Node(package="imu_driver", executable="pyboard_sim", output="screen", parameters=[
        launch_args.params_file(arg["params_file"], "imu_driver", "pyboard_sim.yaml"),
        {"segments": segs, "board_ids": launch_args.board_ids(arg["board_ids"], segs),
         "interface": launch_args.text_parameter(launch_args.non_empty(arg["interface"], "interface")),
         "channel": launch_args.text_parameter(launch_args.non_empty(arg["channel"], "channel")),
         "rate_hz": launch_args.number(arg["rate_hz"], "rate_hz", 10.0, 1000.0),
         "walk_s": launch_args.number(arg["walk_s"], "walk_s", 0.0, 3600.0),
         "subject_seed": launch_args.integer(arg["subject_seed"], "subject_seed", 0, 2**32 - 1),
         "realism": launch_args.text_parameter(launch_args.non_empty(arg["realism"], "realism"))}])]


def generate_launch_description():
    return launch_args.launch_description(ARGUMENTS, sim_node)
