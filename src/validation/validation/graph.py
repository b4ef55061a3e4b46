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
import os
import sys
import time
from dataclasses import dataclass, field

from marcha_common import cli_args, contract
from marcha_common.executors import DEFAULT_EXECUTOR, EXECUTOR_KINDS
from marcha_common.launch_args import DEFAULT_BOARD_IDS  # pelvis 1 ... foot_l 7, as the launch files

STAGES = ("rig", "calibration", "ekf", "joint_angles", "record")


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
    sim_realism: str = "off"   # pyboard_sim's 'realism' (GaitRealism.parse spelling)
    ground_truth_csv: str = ""
    record: str = ""
    session_file: str = ""
    subject_id: str = ""
    session_id: str = ""
    sensor_calibration_dir: str = ""
    stages: tuple = STAGES
    # Rig stage: before the simulated boards start, wait (bounded) until every bridge's
    # imu/data_raw has this many subscribers, so a recorder in another process misses nothing.
    wait_subscribers: int = 0
    wait_subscribers_timeout_s: float = 20.0
    # EKF and joint-angle nodes composed here: the EKFs hand imu/data to the joint-angle
    # node directly (still published over DDS whenever another process subscribes).
    intra_process: bool = True
    # The executor of this process (marcha_common.executors.make_executor's kind).
    executor: str = "events"


def _wait_for_subscribers(nodes: dict, segs, count: int, timeout_s: float, context=None) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    ex = SingleThreadedExecutor(context=context)
    for n in nodes.values():
        ex.add_node(n)
    bridges = [nodes[f"{seg}/can_bridge"] for seg in segs]
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline and rclpy.ok(context=context):
            if all(b.count_subscribers(f"/{seg}/{contract.TOPIC_IMU_RAW}") >= count for b, seg in zip(bridges, segs)):
                # The graph cache sees a subscriber before DDS has fully matched its reader:
                # give the match a moment so the first samples are not lost.
                settle = time.monotonic() + 1.0
                while time.monotonic() < settle:
                    ex.spin_once(timeout_sec=0.05)
                return
            ex.spin_once(timeout_sec=0.05)
        have = {seg: b.count_subscribers(f"/{seg}/{contract.TOPIC_IMU_RAW}") for b, seg in zip(bridges, segs)}
        bridges[0].get_logger().warning(f"starting the rig without all subscribers after {timeout_s:g} s: {have}")
    finally:
        for n in nodes.values():
            ex.remove_node(n)
        ex.shutdown(timeout_sec=0.1)


def build_graph(cfg: GraphConfig, context=None) -> dict:
    """Instantiate the nodes of ``cfg.stages``. Returns name → node, in start order.

    Stages: ``rig`` (the bridges, plus the simulated boards with ``cfg.sim``),
    ``calibration``, ``ekf``, ``joint_angles``, ``record``. Raises ``ParameterError``
    (from the node that refused) on a bad configuration.
    """
    unknown = set(cfg.stages) - set(STAGES)
    if unknown:
        raise ValueError(f"unknown stage(s) {', '.join(sorted(unknown))}; stages are {', '.join(STAGES)}")
    from rclpy.parameter import Parameter

    from calibration.calibration_node import CalibrationNode
    from ekf_fusion.ekf_node import EkfNode
    from imu_driver.can_bridge_node import CanBridgeNode
    from marcha_common.executors import executor_kind
    from marcha_common.fastpath import hand_over_in_process
    from joint_angles.joint_angle_node import JointAngleNode

    def P(name, value):
        return Parameter(name, value=value)

    segs = [contract.check_segment(s) for s in cfg.segments]
    ids = [int(cfg.board_ids[s]) for s in segs]
    nodes = {}
    common = {} if context is None else {"context": context}
    for seg, bid in zip(segs, ids) if "rig" in cfg.stages else ():
        over = [P("board_id", bid), P("interface", cfg.interface), P("channel", cfg.channel),
                P("expected_rate_hz", float(cfg.rate_hz))]
        if cfg.sensor_calibration_dir:
            over.append(P("sensor_calibration_file", os.path.join(cfg.sensor_calibration_dir, f"board_{bid}.yaml")))
        nodes[f"{seg}/can_bridge"] = CanBridgeNode(namespace=f"/{seg}", parameter_overrides=over, **common)
    if "calibration" in cfg.stages:
        cal_over = [P("segments", segs)]
        if cfg.session_file:
            cal_over.append(P("session_file", cfg.session_file))
        nodes["calibration_node"] = CalibrationNode(parameter_overrides=cal_over, **common)
    if "ekf" in cfg.stages:
        for seg in segs:
            nodes[f"{seg}/ekf_node"] = EkfNode(namespace=f"/{seg}", parameter_overrides=[
                P("nominal_rate_hz", float(cfg.rate_hz))], **common)
    if "joint_angles" in cfg.stages:
        # Samples of one instant share a stamp (one SYNC clock per bus); the tolerance must stay
        # below half the sample period: 2 ms up to 125 Hz, a quarter period above.
        nodes["joint_angle_node"] = JointAngleNode(parameter_overrides=[
            P("segments", segs), P("sync_tolerance_s", min(0.002, 0.25 / float(cfg.rate_hz)))], **common)
    if cfg.intra_process and "ekf" in cfg.stages and "joint_angles" in cfg.stages:
        ja = nodes["joint_angle_node"]
        # Opt-in (--no-intra-process turns it off): see marcha_common.fastpath.
        hand_over_in_process((nodes[f"{seg}/ekf_node"], ja.take_local_input(seg)) for seg in segs)
    if cfg.intra_process and "rig" in cfg.stages and "ekf" in cfg.stages and executor_kind(cfg.executor) == "events":
        # The bridges hand each sample to their EKF in the bus receive thread: the filter,
        # and with it the joint-angle node, runs as soon as the sample is complete, with no
        # DDS take or executor wake-up per sample (7 of them per instant cost ~0.6 ms of the
        # one executor thread). The joint-angle node re-arms its deadline timer from that
        # thread, which the EventsExecutor's own timer thread follows; a SingleThreadedExecutor
        # blocked in rcl_wait would not, so with it the samples keep coming over DDS.
        hand_over_in_process((nodes[f"{seg}/can_bridge"], nodes[f"{seg}/ekf_node"].take_local_raw_input())
                             for seg in segs)
    if cfg.record and "record" in cfg.stages:
        from validation.record import RecorderNode
        rec_over = [P("output", cfg.record), P("segments", segs), P("board_ids", ids),
                    P("subject_id", cfg.subject_id), P("session_id", cfg.session_id)]
        if cfg.sensor_calibration_dir:
            rec_over.append(P("sensor_calibration_dir", cfg.sensor_calibration_dir))
        nodes["record"] = RecorderNode(parameter_overrides=rec_over, **common)
    # The simulated rig starts sending at construction: build it last, once every
    # bridge listens on the bus.
    if cfg.sim and "rig" in cfg.stages:
        if cfg.wait_subscribers > 0:
            _wait_for_subscribers(nodes, segs, cfg.wait_subscribers, cfg.wait_subscribers_timeout_s, context)
        from imu_driver.pyboard_sim_node import PyboardSimNode
        nodes["pyboard_sim"] = PyboardSimNode(parameter_overrides=[
            P("interface", cfg.interface), P("channel", cfg.channel), P("segments", segs),
            P("board_ids", ids), P("rate_hz", float(cfg.rate_hz)), P("subject_seed", int(cfg.sim_seed)),
            P("walk_s", float(cfg.sim_walk_s)), P("ground_truth_csv", cfg.ground_truth_csv),
            P("realism", cfg.sim_realism)], **common)
    return nodes


def shutdown_graph(nodes: dict) -> None:
    """Close the recorder first (so the bag is complete), then destroy every node: the
    simulated boards and the bridges before the rest, so that no sample handed over in the
    receive thread reaches a node already destroyed."""
    rec = nodes.get("record")
    if rec is not None and hasattr(rec, "close"):
        rec.close()
    order = list(reversed(list(nodes.values())))
    inputs = ([nodes["pyboard_sim"]] if "pyboard_sim" in nodes else []) + [
        n for k, n in nodes.items() if k.endswith("/can_bridge")]
    for node in inputs + [n for n in order if n not in inputs]:
        node.destroy_node()


# Ranges of the simulated rig's arguments: those of the pyboard_sim node's parameters.
MIN_RATE_HZ, MAX_RATE_HZ = 10.0, 1000.0
MAX_WALK_S = 3600.0


def segment_list(text):
    """argparse type: ``all`` or comma-separated contract segments, each once."""
    if text == "all":
        return tuple(contract.SEGMENTS)
    return tuple(cli_args.name_list(contract.SEGMENTS)(text))


def board_id_list(text):
    """argparse type: comma-separated CAN board ids."""
    from imu_driver.firmware import marcha_codec as codec
    one = cli_args.bounded_int(codec.BOARD_ID_MIN, codec.BOARD_ID_MAX)
    return tuple(one(x) for x in cli_args.name_list()(text))


def add_graph_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--segments", type=segment_list, default=tuple(contract.RIGHT_LEG_SEGMENTS),
                        help="comma-separated segments worn (default: pelvis and right leg; 'all' for both legs)")
    parser.add_argument("--board-ids", type=board_id_list, default=(),
                        help="comma-separated board ids in segment order (default: pelvis 1, thigh_r 2, ... foot_l 7)")
    parser.add_argument("--interface", default="virtual", help="python-can interface (socketcan, pcan, virtual, ...)")
    parser.add_argument("--channel", default="marcha", help="python-can channel (can0, ...)")
    parser.add_argument("--rate", type=cli_args.finite_float(MIN_RATE_HZ, MAX_RATE_HZ, unit="Hz"), default=100.0,
                        help=f"sample rate of the boards, Hz, [{MIN_RATE_HZ:g}, {MAX_RATE_HZ:g}]")
    parser.add_argument("--record", default="", type=_new_dir_or_empty,
                        help="record the session to this bag directory")
    parser.add_argument("--session-file", default="", help="anatomical calibration YAML to write/reload")
    parser.add_argument("--sensor-calibration-dir", default="",
                        help="directory of the boards' sensor calibrations, board_<id>.yaml "
                             "(calibration sensor_calibration)")
    parser.add_argument("--stages", type=cli_args.name_list(STAGES), default=list(STAGES),
                        help=f"comma-separated stages to run in this process (default all: {','.join(STAGES)})")
    parser.add_argument("--no-intra-process", action="store_true",
                        help="EKF and joint-angle nodes composed here talk over DDS like separate processes "
                             "(default: the EKFs hand imu/data to the joint-angle node directly)")
    parser.add_argument("--executor", choices=EXECUTOR_KINDS, default=DEFAULT_EXECUTOR,
                        help=f"executor of this process (default {DEFAULT_EXECUTOR}; 'single': rclpy's "
                             f"SingleThreadedExecutor, the samples then stay on DDS)")
    parser.add_argument("--subject", default="", help="subject id stored in the bag")
    parser.add_argument("--session", default="", help="session id stored in the bag")


def _new_dir_or_empty(text):
    return cli_args.writable_dir()(text) if text else text


def add_simulation_arguments(parser: argparse.ArgumentParser, walk_s: float) -> None:
    """The simulated subject's arguments (graph --sim, demo), with the rig node's ranges."""
    parser.add_argument("--seed", type=cli_args.seed(), default=1,
                        help=f"simulated subject seed, [0, {cli_args.SEED_MAX}] (default 1)")
    parser.add_argument("--walk", type=cli_args.duration_s(MAX_WALK_S, allow_zero=True), default=walk_s,
                        help=f"walking time after the protocol, s, [0, {MAX_WALK_S:g}] (default {walk_s:g})")
    parser.add_argument("--realism", type=_realism_spec, default="off",
                        help="gait realism of the simulated subject: off (default), typical, or a comma list of "
                             "soft_tissue, impacts, fast_swing, knee_coupling, curved_walking")


def _realism_spec(text: str) -> str:
    """A ``GaitRealism.parse`` spelling, refused at once when it is not one."""
    from imu_driver.simulation.realism import GaitRealism
    try:
        GaitRealism.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def config_from_args(ns) -> GraphConfig:
    segs = tuple(ns.segments)
    ids = dict(DEFAULT_BOARD_IDS)
    if ns.board_ids:
        given = list(ns.board_ids)
        if len(given) != len(segs):
            raise ValueError(f"--board-ids has {len(given)} ids for {len(segs)} segments")
        if len(set(given)) != len(given):
            raise ValueError(f"--board-ids: an id is given twice in {','.join(map(str, given))}")
        ids.update(zip(segs, given))
    return GraphConfig(segments=segs, board_ids=ids, interface=ns.interface, channel=ns.channel,
                       rate_hz=ns.rate, record=ns.record, session_file=ns.session_file,
                       sensor_calibration_dir=ns.sensor_calibration_dir, subject_id=ns.subject,
                       session_id=ns.session, stages=tuple(ns.stages),
                       intra_process=not ns.no_intra_process, executor=ns.executor)


def _truth_csv_or_empty(text):
    return cli_args.writable_file(overwrite=True)(text) if text else text


def build_parser():
    parser = cli_args.ArgumentParser(prog="ros2 run validation graph", description=__doc__.split("\n\n")[0])
    add_graph_arguments(parser)
    parser.add_argument("--sim", action="store_true", help="include the simulated rig (virtual bus)")
    add_simulation_arguments(parser, walk_s=30.0)
    parser.add_argument("--ground-truth", default="", type=_truth_csv_or_empty,
                        help="simulated rig: write the true joint angles to this CSV")
    parser.add_argument("--wait-subscribers", type=cli_args.bounded_int(0, 100), default=0,
                        help="simulated rig: start the boards once each imu/data_raw has this many subscribers")
    from marcha_common.stream_isolation import domain_choice
    parser.add_argument("--domain", type=domain_choice, default=None,
                        help="DDS domain: 'auto' (a free one: no other marcha demo or graph holds it, no ROS node "
                             "on it) or an id; default ROS_DOMAIN_ID (with --sim and every stage here: the first "
                             "from it that no other marcha demo or graph holds)")
    return parser


def _choose_domain(ns, cfg):
    """``--domain`` (see :func:`marcha_common.stream_isolation.use_domain`); the claim is kept
    on ``ns`` so that it is held until the process ends."""
    from marcha_common.stream_isolation import use_domain
    implicit = ns.domain is None and ns.sim and set(cfg.stages) >= set(STAGES)
    if implicit:
        # A whole simulated graph: not on a domain another marcha demo or graph holds (not
        # probed for other nodes: a controller may already wait on ROS_DOMAIN_ID for it).
        ns.domain = "auto"
    if ns.domain is None:
        return
    try:
        ns.domain_claim = use_domain(ns.domain, probe=not implicit)
    except RuntimeError as exc:
        raise cli_args.CliError(f"--domain: {exc}") from None
    print(f"graph: DDS domain {ns.domain_claim.domain}", file=sys.stderr, flush=True)


def main(args=None) -> None:
    """Console entry point (exits: 0, 2 for bad arguments, 130 interrupted)."""
    cli_args.run_cli(_graph, args, expected=(ValueError,))


def _graph(args) -> int:
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from marcha_common.parameters import ParameterError
    from marcha_common.ros_startup import default_environment, init_ros, StopOnSignals, split_ros_args
    from marcha_common.executors import make_executor, spin_until_shutdown
    from marcha_common.fastpath import prepare_for_streaming, set_switch_interval
    from marcha_common.ros_startup import check_shared_parameters, compose_nodes

    argv, ros_argv = split_ros_args(sys.argv if args is None else args)
    ns = build_parser().parse_args(argv)
    cfg = config_from_args(ns)
    cfg.sim, cfg.sim_seed, cfg.sim_walk_s, cfg.sim_realism = ns.sim, ns.seed, ns.walk, ns.realism
    cfg.ground_truth_csv, cfg.wait_subscribers = ns.ground_truth, ns.wait_subscribers
    default_environment()
    _choose_domain(ns, cfg)
    if len(cfg.stages) > 1:
        # Several stages share this process's GIL with the bus reader (and the simulated
        # boards): a thread waiting for it waits up to the switch interval, 5 ms by default.
        # 1 ms cut the composed 7-IMU, 200 Hz steady p99 from 6.1-7.7 to 4.9-6.3 ms.
        set_switch_interval(0.001)
    # Signals stop the spin (StopOnSignals): the nodes (a recorder's bag) close before the context.
    init_ros(ros_argv, signal_handlers=False)
    stop = StopOnSignals().__enter__()
    nodes = {}
    code = 0
    try:
        compose_nodes()   # a -p given to the graph goes to every node; one of them must declare it
        nodes = build_graph(cfg)
        check_shared_parameters(nodes.values())
        executor = make_executor(kind=cfg.executor)
        for node in nodes.values():
            executor.add_node(node)
        prepare_for_streaming()   # opt-in: start-up's objects out of the collector's reach (fastpath)
        spin_until_shutdown(executor, stop=stop.requested)
    except (ParameterError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():  # a signal during construction is a normal stop, anything else is not
            raise
    finally:
        shutdown_graph(nodes)
        if rclpy.ok():
            rclpy.shutdown()
        stop.__exit__(None, None, None)
    return code


if __name__ == "__main__":
    main()
