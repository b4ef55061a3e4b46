"""``ros2 run validation demo``: the main job on the simulated rig, end to end.

Simulated Pyboards on python-can's virtual bus, one bridge and one EKF per segment, the
calibration node, the joint-angle node and the recorder, composed in one process
(``validation.graph``), go through the calibration protocol (static posture, hip
abduction/adduction, trunk bow) and walking. The session is recorded as an MCAP bag
under ``bags/``, then the recorded ``joint_angles`` are compared with the simulator's
ground truth (Pearson r, RMSE, Bland-Altman) and the table is printed.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import time

from marcha_common import cli_args, contract


class _Monitor:
    """A controller-side view of the graph, for the progress line (not part of the graph)."""

    def __init__(self, node, segments):
        from geometry_msgs.msg import TransformStamped
        from sensor_msgs.msg import JointState

        from marcha_common.qos import CALIBRATION_QOS, CONTROLLER_QOS

        self.angles = 0
        self.valid_angles = 0
        self.last = {}
        self.calibrated = set()
        node.create_subscription(JointState, contract.TOPIC_JOINT_ANGLES, self._on_angles, CONTROLLER_QOS)
        for seg in segments:
            node.create_subscription(TransformStamped, f"/{seg}/{contract.TOPIC_CALIBRATION}",
                                     lambda _msg, s=seg: self.calibrated.add(s), CALIBRATION_QOS)

    def _on_angles(self, msg):
        self.angles += 1
        self.last = dict(zip(msg.name, msg.position))
        if any(math.isfinite(v) for v in msg.position):
            self.valid_angles += 1


def _progress_line(rig, mon, n_segments, wall_s):
    phase, done, total = rig.progress()
    knee = mon.last.get("knee_flexion_r", float("nan"))
    knee_txt = f"{math.degrees(knee):6.1f}°" if math.isfinite(knee) else "   --  "
    bar_w = 24
    filled = int(bar_w * min(1.0, done / total)) if total else 0
    return (f"[{'#' * filled}{'.' * (bar_w - filled)}] {done:5.1f}/{total:.0f} s  phase {phase:<12} "
            f"calibrated {len(mon.calibrated)}/{n_segments}  angle msgs {mon.angles:6d} "
            f"(valid {mon.valid_angles:6d})  knee_r {knee_txt}  wall {wall_s:5.1f} s")


def calibrate_simulated_boards(directory, segments, board_ids, seed, rate_hz, accel_range_g=8, gyro_range_dps=1000,
                               local_gravity_mps2=9.81):
    """The lab's once-per-board step, on the simulated boards: the rolling routine
    (``Mpu6050Model.simulate_rolling``, src/calibration/README.md) fitted by
    ``calibration.sensor_model`` and written as ``board_<id>.yaml``, the files the bridges
    apply. A board whose gyro scale the recording did not determine is warned on stderr."""
    from calibration.board_file import write_board_file
    from calibration.sensor_model import calibrate_board, gyro_determination_warning
    from imu_driver.firmware import mpu6050
    from imu_driver.simulation import Mpu6050Model

    # The same boards the simulated rig uses (imu_driver.simulated_rig.session_source).
    model = Mpu6050Model(accel_range_g=accel_range_g, gyro_range_dps=gyro_range_dps,
                         dlpf_cfg=mpu6050.dlpf_for_rate(int(round(rate_hz))), sync=True, seed=seed)
    os.makedirs(directory, exist_ok=True)
    for seg in segments:
        rec = model.simulate_rolling(seed=seed, segment=seg, gravity_mps2=local_gravity_mps2)
        accel, gyro = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
        fit, positions, gyro_fit = calibrate_board(rec.t, accel, gyro, rec.rate_hz, g=local_gravity_mps2)
        warning = gyro_determination_warning(gyro_fit)
        if warning:
            print(f"warning: board {board_ids[seg]} ({seg}): {warning}", file=sys.stderr)
        write_board_file(os.path.join(directory, f"board_{board_ids[seg]}.yaml"), fit, board_ids[seg],
                         accel_range_g, gyro_range_dps, segment=seg, positions=positions, gyro_fit=gyro_fit)


_STATUS = re.compile(r"phase (\S+) ([\d.]+)/([\d.]+) s")


class _RigProgress:
    """The simulated rig's progress, from its node (composed) or its ``rig/status`` topic."""

    def __init__(self, node=None, rig=None):
        self.rig = rig
        self.phase, self.done, self.total = "starting", 0.0, float("inf")
        if rig is None:
            from std_msgs.msg import String
            node.create_subscription(String, "rig/status", self._on_status, 10)

    def _on_status(self, msg):
        m = _STATUS.search(msg.data)
        if m:
            self.phase, self.done, self.total = m.group(1), float(m.group(2)), float(m.group(3))

    def progress(self):
        return self.rig.progress() if self.rig is not None else (self.phase, self.done, self.total)


def _spawn_stages(cfg, out, segs, ns):
    """The graph as three processes (rig, fusion, recorder), so it uses both cores."""
    # Through the console entry point: a Ctrl-C while a stage still imports stays quiet too.
    entry = "import sys; from validation._console import graph; sys.exit(graph())"
    base = [sys.executable, "-c", entry, "--segments", ",".join(segs),
            "--channel", cfg.channel, "--rate", str(cfg.rate_hz)]
    logs, procs = {}, {}
    plan = [
        ("record", ["--stages", "record", "--record", cfg.record, "--subject", cfg.subject_id,
                    "--session", cfg.session_id]),
        ("fusion", ["--stages", "calibration,ekf,joint_angles", "--session-file", cfg.session_file]),
        # The boards start once the recorder, the calibration and the EKF listen.
        ("rig", ["--stages", "rig", "--sim", "--sensor-calibration-dir", cfg.sensor_calibration_dir,
                 "--seed", str(cfg.sim_seed), "--walk", str(cfg.sim_walk_s),
                 "--realism", cfg.sim_realism,
                 "--ground-truth", cfg.ground_truth_csv,
                 "--wait-subscribers", "3"]),
    ]
    for name, extra in plan:
        logs[name] = open(os.path.join(out, f"{name}.log"), "w")
        procs[name] = subprocess.Popen(base + extra, stdout=logs[name], stderr=subprocess.STDOUT,
                                       env=dict(os.environ))
    return procs, logs


def _stop_stages(procs, logs, already_signalled=False):
    """Stop the stage processes; ``already_signalled``: a terminal's Ctrl-C reached them
    with this process (one process group), so they are only waited for."""
    import signal
    # Rig first (no new data), then fusion, the recorder last so it keeps the tail.
    for name in ("rig", "fusion", "record"):
        p = procs.get(name)
        if p is not None and p.poll() is None:
            if already_signalled:
                try:
                    p.wait(timeout=0.5)
                    continue
                except subprocess.TimeoutExpired:
                    pass       # not in this process group after all: tell it
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    for f in logs.values():
        f.close()
    return {name: p.returncode for name, p in procs.items()}


def main(args=None) -> None:
    """Console entry point (exits: 0, 1 no valid result, 2 bad arguments, 130 interrupted)."""
    cli_args.run_cli(_demo, args, expected=(ValueError,))


def build_parser():
    from validation.graph import add_simulation_arguments, segment_list
    parser = cli_args.ArgumentParser(prog="ros2 run validation demo", description=__doc__.split("\n\n")[0])
    add_simulation_arguments(parser, walk_s=40.0)
    parser.add_argument("--segments", type=segment_list, default=tuple(contract.RIGHT_LEG_SEGMENTS),
                        help="segments worn, comma-separated, or 'all' for both legs (default: pelvis and right leg)")
    parser.add_argument("--rate", type=_rate_type(), default=100.0, help="board sample rate, Hz (default 100)")
    parser.add_argument("--composed", action="store_true",
                        help="run every node in this one process (default: rig, fusion and recorder "
                             "as three processes, which uses both cores)")
    parser.add_argument("--out", default="", help="output directory (default bags/demo_<date>_<time>)")
    from marcha_common.stream_isolation import domain_choice
    parser.add_argument("--domain", type=domain_choice, default="auto",
                        help="DDS domain: 'auto' (default: the first from ROS_DOMAIN_ID on that no other demo "
                             "holds and no ROS node uses, so two demos never mix) or an id")
    return parser


def _rate_type():
    from validation.graph import MAX_RATE_HZ, MIN_RATE_HZ
    return cli_args.finite_float(MIN_RATE_HZ, MAX_RATE_HZ, unit="Hz")


def _check_demo_arguments(ns):
    """What the graph would refuse later, refused now (never hidden behind 'no valid joint angles')."""
    from joint_angles.core import joint_layout
    if not joint_layout(ns.segments):
        raise cli_args.CliError(f"--segments {','.join(ns.segments)}: these segments form no joint "
                                f"(e.g. pelvis,thigh_r)")
    root = os.environ.get("MARCHA_ROOT", os.getcwd())
    out = os.path.abspath(ns.out or os.path.join(root, "bags", time.strftime("demo_%Y%m%d_%H%M%S")))
    if os.path.exists(os.path.join(out, "bag")):
        raise cli_args.CliError(f"{out}/bag exists already; choose another --out")
    if not os.path.isdir(out):
        try:
            os.makedirs(out)
        except OSError as exc:
            raise cli_args.CliError(f"--out {out}: {exc.strerror or exc}") from None
    cli_args.check_writable_dir(out, "--out", exists_ok=True)
    return out


def _graph_config(ns, segs, out, bag, truth):
    """The composed or staged graph of the demo, writing under ``out``."""
    from validation.graph import DEFAULT_BOARD_IDS, GraphConfig
    return GraphConfig(segments=segs, board_ids=dict(DEFAULT_BOARD_IDS), rate_hz=ns.rate, sim=True,
                       sim_seed=ns.seed, sim_walk_s=ns.walk,
                       sim_realism=ns.realism,
                       ground_truth_csv=truth, record=bag, session_file=os.path.join(out, "calibration.yaml"),
                       subject_id=f"sim{ns.seed:03d}", session_id=os.path.basename(out),
                       channel=f"marcha-demo-{os.getpid()}",
                       sensor_calibration_dir=os.path.join(out, "boards"))


def _use_domain(domain):
    """Take the DDS domain (``--domain``); hold the result until this process ends."""
    from marcha_common.stream_isolation import use_domain
    try:
        return use_domain(domain)
    except RuntimeError as exc:
        raise cli_args.CliError(f"--domain: {exc}") from None


def _print_banner(ns, segs, out):
    """What the demo runs and where it writes."""
    print(f"marcha demo: simulated subject {ns.seed}, segments {', '.join(segs)}, {ns.rate:g} Hz, "
          f"{'one process' if ns.composed else 'three processes'}, DDS domain "
          f"{os.environ.get('ROS_DOMAIN_ID', '0')} on {os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')}", flush=True)
    print(f"  writing {out}/", flush=True)


def _stream_until_done(executor, rig, mon, segs, procs, out, stop):
    """Spin until the rig's session ends (or a stage dies, or the rig never starts), then drain."""
    import rclpy
    t_start = time.monotonic()
    next_line = t_start
    tty = sys.stdout.isatty()
    while rclpy.ok() and not stop.requested.is_set():
        executor.spin_once(timeout_sec=0.05)
        now = time.monotonic()
        if now >= next_line:
            line = _progress_line(rig, mon, len(segs), now - t_start)
            print(("\r" + line) if tty else line, end="" if tty else "\n", flush=True)
            next_line = now + (0.5 if tty else 5.0)
        _, done, total = rig.progress()
        if done >= total:
            break
        dead = [n for n, p in procs.items() if p.poll() is not None]
        if dead:
            print(f"\nerror: the {', '.join(dead)} process ended early; see {out}/{dead[0]}.log",
                  file=sys.stderr)
            break
        if now - t_start > 60.0 and done == 0.0:
            print(f"\nerror: the simulated rig has not started after 60 s; see {out}/rig.log", file=sys.stderr)
            break
    # Let the last samples drain through the graph before the recorder closes.
    t_end = time.monotonic() + 1.5
    while time.monotonic() < t_end and not stop.requested.is_set():
        executor.spin_once(timeout_sec=0.05)
    print(("\r" if tty else "") + _progress_line(rig, mon, len(segs), time.monotonic() - t_start), flush=True)


def _compare_with_truth(bag, truth, out) -> int:
    """Compare the recorded joint angles with the simulator's ground truth and print the table."""
    from validation.compare import CompareError, format_summary_table, run_compare
    print(f"\ncomparing {bag} with the simulator's ground truth {truth}", flush=True)
    try:
        # One clock for rig and truth here, so the lag search only needs to cover filter delays.
        summary = run_compare(bag, truth, os.path.join(out, "report"), reference_format="auto", max_lag_s=0.5)
    except CompareError as exc:
        print(f"error: comparison failed: {exc}", file=sys.stderr)
        return 1
    print(format_summary_table(summary))
    print(f"\nbag: {bag}\nreport: {os.path.join(out, 'report', 'summary.md')}")
    return 0


def _demo(args) -> int:
    import rclpy

    from marcha_common.parameters import ParameterError
    from marcha_common.ros_startup import (check_ros_args, default_environment, init_ros, split_ros_args,
                                           StopOnSignals)
    from marcha_common.executors import make_executor
    from marcha_common.fastpath import prepare_for_streaming
    from validation.graph import build_graph, shutdown_graph

    argv, ros_argv = split_ros_args(sys.argv if args is None else args)
    ns = build_parser().parse_args(argv)
    check_ros_args(ros_argv)     # before any work
    segs = tuple(ns.segments)
    out = _check_demo_arguments(ns)
    bag = os.path.join(out, "bag")
    truth = os.path.join(out, "ground_truth.csv")
    cfg = _graph_config(ns, segs, out, bag, truth)

    print(f"  sensor calibration of the simulated boards (rolling routine each) -> {cfg.sensor_calibration_dir}/",
          flush=True)
    calibrate_simulated_boards(cfg.sensor_calibration_dir, segs, cfg.board_ids, ns.seed, ns.rate)

    default_environment()
    domain = _use_domain(ns.domain)  # noqa: F841 - held until this process ends; the stages inherit it
    # Signals stop the loop (StopOnSignals): the graph (the recorder's bag) closes before the context.
    init_ros(ros_argv, signal_handlers=False)
    stop = StopOnSignals().__enter__()
    nodes, procs, logs = {}, {}, {}
    interrupted = False
    mon = None
    _print_banner(ns, segs, out)
    try:
        monitor_node = rclpy.create_node("demo_monitor")
        mon = _Monitor(monitor_node, segs)
        executor = make_executor()
        if ns.composed:
            try:
                nodes = build_graph(cfg)
            except (ParameterError, ValueError) as exc:
                raise cli_args.CliError(str(exc)) from None
            for node in nodes.values():
                executor.add_node(node)
            rig = _RigProgress(rig=nodes["pyboard_sim"].rig)
        else:
            rig = _RigProgress(node=monitor_node)
            procs, logs = _spawn_stages(cfg, out, segs, ns)
        executor.add_node(monitor_node)
        prepare_for_streaming()   # composed: the whole graph streams from this loop
        _stream_until_done(executor, rig, mon, segs, procs, out, stop)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        interrupted = interrupted or stop.requested.is_set()
        shutdown_graph(nodes)
        codes = _stop_stages(procs, logs, already_signalled=stop.interrupted)
        if rclpy.ok():
            rclpy.shutdown()
        stop.__exit__(None, None, None)
    if interrupted:
        print(f"\ninterrupted: {bag} closed with what was recorded", file=sys.stderr)
        return 130
    failed = {n: c for n, c in codes.items() if c not in (0, None)}
    if failed:
        print(f"warning: process exit codes {failed}; logs in {out}/", file=sys.stderr)
    if mon is None or mon.valid_angles == 0:
        calibrated = f"{len(mon.calibrated)}/{len(segs)}" if mon is not None else "0"
        print(f"error: no valid joint angles arrived on joint_angles (segments calibrated: {calibrated}); "
              f"{_first_problem(out)}", file=sys.stderr)
        return 1
    return _compare_with_truth(bag, truth, out)


def _first_problem(out) -> str:
    """Where to look when the graph gave nothing: the first error (else warning) line of
    the stages' logs in ``out``, or the logs above when the graph ran in this process."""
    found = {}
    for name in sorted(os.listdir(out)) if os.path.isdir(out) else []:
        if not name.endswith(".log"):
            continue
        try:
            with open(os.path.join(out, name), errors="replace") as f:
                for line in f:
                    for level in ("[ERROR]", "[WARN]"):
                        if line.startswith(level) and level not in found:
                            found[level] = f"{name}: {' '.join(line.split()[3:])[:200]}"
        except OSError:
            continue
    first = found.get("[ERROR]") or found.get("[WARN]")
    return f"first problem in {out}/{first}" if first else "see the logs above"


if __name__ == "__main__":
    main()
