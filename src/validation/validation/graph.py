"""``ros2 run validation graph``: the whole marcha graph composed in one process.

Python has no component container, so composition means: every node class of the
workspace instantiated in one process and spun by one executor. The same classes run
as separate processes through their own executables; nothing here changes what they do.

Composed, the simulated rig (``--sim``) and its bridges share python-can's ``virtual``
bus, which only connects buses inside one process: that is why the demo runs composed.

Usage::

    ros2 run validation graph --sim --record bags/session1          # simulated rig
    ros2 run validation graph --interface socketcan --channel can0   # real rig
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

from imu_driver import contract

DEFAULT_BOARD_IDS = {seg: i + 1 for i, seg in enumerate(contract.SEGMENTS)}


@dataclass
class GraphConfig:
    """What to compose. Segment list order is the rig's (the first board is the SYNC master)."""

    segments: tuple = contract.RIGHT_LEG_SEGMENTS
    board_ids: dict = field(default_factory=lambda: dict(DEFAULT_BOARD_IDS))
    interface: str = "virtual"
    channel: str = "marcha"
    rate_hz: float = 100.0
    sim: bool = False
    sim_seed: int = 1
    sim_walk_s: float = 30.0
    sim_real_time_factor: float = 1.0
    ground_truth_csv: str = ""
    record: str = ""
    session_file: str = ""
    subject_id: str = ""
    session_id: str = ""
    sensor_calibration_dir: str = ""


def build_graph(cfg: GraphConfig, context=None) -> dict:
    """Instantiate every node of the graph. Returns name → node, in start order.

    Raises ``ParameterError`` (from the node that refused) on a bad configuration.
    """
    from rclpy.parameter import Parameter

    from calibration.calibration_node import CalibrationNode
    from ekf_fusion.ekf_node import EkfNode
    from imu_driver.can_bridge_node import CanBridgeNode
    from joint_angles.joint_angle_node import JointAngleNode

    def P(name, value):
        return Parameter(name, value=value)

    segs = [contract.check_segment(s) for s in cfg.segments]
    ids = [int(cfg.board_ids[s]) for s in segs]
    nodes = {}
    common = {} if context is None else {"context": context}
    for seg, bid in zip(segs, ids):
        over = [P("board_id", bid), P("interface", cfg.interface), P("channel", cfg.channel),
                P("expected_rate_hz", float(cfg.rate_hz))]
        if cfg.sensor_calibration_dir:
            over.append(P("sensor_calibration_file", f"{cfg.sensor_calibration_dir}/{bid}.yaml"))
        nodes[f"{seg}/can_bridge"] = CanBridgeNode(namespace=f"/{seg}", parameter_overrides=over, **common)
    cal_over = [P("segments", segs)]
    if cfg.session_file:
        cal_over.append(P("session_file", cfg.session_file))
    nodes["calibration_node"] = CalibrationNode(parameter_overrides=cal_over, **common)
    for seg in segs:
        nodes[f"{seg}/ekf_node"] = EkfNode(namespace=f"/{seg}", **common)
    nodes["joint_angle_node"] = JointAngleNode(parameter_overrides=[P("segments", segs)], **common)
    if cfg.record:
        from validation.record import RecorderNode
        rec_over = [P("output", cfg.record), P("segments", segs), P("board_ids", ids),
                    P("subject_id", cfg.subject_id), P("session_id", cfg.session_id)]
        if cfg.sensor_calibration_dir:
            rec_over.append(P("sensor_calibration_dir", cfg.sensor_calibration_dir))
        nodes["record"] = RecorderNode(parameter_overrides=rec_over, **common)
    # The simulated rig starts sending at construction: build it last, once every
    # bridge listens on the bus.
    if cfg.sim:
        from imu_driver.pyboard_sim_node import PyboardSimNode
        nodes["pyboard_sim"] = PyboardSimNode(parameter_overrides=[
            P("interface", cfg.interface), P("channel", cfg.channel), P("segments", segs),
            P("board_ids", ids), P("rate_hz", float(cfg.rate_hz)), P("subject_seed", int(cfg.sim_seed)),
            P("walk_s", float(cfg.sim_walk_s)), P("ground_truth_csv", cfg.ground_truth_csv),
            P("real_time_factor", float(cfg.sim_real_time_factor))], **common)
    return nodes


def shutdown_graph(nodes: dict) -> None:
    """Close the recorder first (so the bag is complete), then destroy every node."""
    rec = nodes.get("record")
    if rec is not None and hasattr(rec, "close"):
        rec.close()
    for node in reversed(list(nodes.values())):
        node.destroy_node()


def add_graph_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--segments", default=",".join(contract.RIGHT_LEG_SEGMENTS),
                        help="comma-separated segments worn (default: pelvis and right leg; 'all' for both legs)")
    parser.add_argument("--board-ids", default="",
                        help="comma-separated board ids in segment order (default: pelvis 1, thigh_r 2, ... foot_l 7)")
    parser.add_argument("--interface", default="virtual", help="python-can interface (socketcan, pcan, virtual, ...)")
    parser.add_argument("--channel", default="marcha", help="python-can channel (can0, ...)")
    parser.add_argument("--rate", type=float, default=100.0, help="sample rate of the boards, Hz")
    parser.add_argument("--record", default="", help="record the session to this bag directory")
    parser.add_argument("--session-file", default="", help="anatomical calibration YAML to write/reload")
    parser.add_argument("--sensor-calibration-dir", default="", help="directory of <board_id>.yaml sensor calibrations")
    parser.add_argument("--subject", default="", help="subject id stored in the bag")
    parser.add_argument("--session", default="", help="session id stored in the bag")


def config_from_args(ns) -> GraphConfig:
    segs = contract.SEGMENTS if ns.segments == "all" else tuple(s.strip() for s in ns.segments.split(",") if s.strip())
    for s in segs:
        contract.check_segment(s)
    ids = dict(DEFAULT_BOARD_IDS)
    if ns.board_ids:
        given = [int(x) for x in ns.board_ids.split(",")]
        if len(given) != len(segs):
            raise ValueError(f"--board-ids has {len(given)} ids for {len(segs)} segments")
        ids.update(zip(segs, given))
    return GraphConfig(segments=segs, board_ids=ids, interface=ns.interface, channel=ns.channel,
                       rate_hz=ns.rate, record=ns.record, session_file=ns.session_file,
                       sensor_calibration_dir=ns.sensor_calibration_dir, subject_id=ns.subject,
                       session_id=ns.session)


def main(args=None) -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
    from rclpy.utilities import remove_ros_args

    from imu_driver.ros_common import ParameterError, default_environment

    argv = sys.argv if args is None else args
    parser = argparse.ArgumentParser(prog="ros2 run validation graph", description=__doc__.split("\n\n")[0])
    add_graph_arguments(parser)
    parser.add_argument("--sim", action="store_true", help="include the simulated rig (virtual bus)")
    parser.add_argument("--seed", type=int, default=1, help="simulated subject seed")
    parser.add_argument("--walk", type=float, default=30.0, help="simulated walking time, s")
    ns = parser.parse_args(remove_ros_args(argv)[1:])
    try:
        cfg = config_from_args(ns)
    except ValueError as exc:
        parser.exit(2, f"error: {exc}\n")
    cfg.sim, cfg.sim_seed, cfg.sim_walk_s = ns.sim, ns.seed, ns.walk
    default_environment()
    rclpy.init(args=argv)
    nodes = {}
    code = 0
    try:
        nodes = build_graph(cfg)
        executor = SingleThreadedExecutor()
        for node in nodes.values():
            executor.add_node(node)
        executor.spin()
    except ParameterError as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        shutdown_graph(nodes)
        if rclpy.ok():
            rclpy.shutdown()
    sys.exit(code)


if __name__ == "__main__":
    main()
