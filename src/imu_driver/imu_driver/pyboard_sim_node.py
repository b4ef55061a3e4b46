"""``pyboard_sim``: the simulated rig as a node (wraps :class:`SimulatedRig`).

Emulates every board on a python-can bus, driven by the simulated subject doing the
calibration protocol and walking. The virtual interface connects buses inside one
process only, so compose it with the bridges (same ``channel``) in one executor,
as ``validation.demo`` does. Publishes ``rig/status`` (std_msgs/String) at 1 Hz.
"""
from __future__ import annotations

from types import SimpleNamespace

from rclpy.node import Node
from std_msgs.msg import String

from imu_driver import canbus
from marcha_common import contract
from imu_driver.firmware import marcha_codec as codec
from marcha_common.cli_args import SEED_MAX, CliError, check_writable_file
from marcha_common.parameters import ParameterError, declare, refuse_read_only_changes
from marcha_common.ros_startup import node_main
from imu_driver.simulated_rig import SimulatedRig, session_source


class PyboardSimNode(Node):
    def __init__(self, **kwargs):
        super().__init__("pyboard_sim", **kwargs)
        p = self._declare_parameters()
        p.board_ppm = self._check_parameters(p)
        source, realism = self._session_source(p)
        self.rig = SimulatedRig(source, dict(zip(p.segments, p.board_ids)), self.interface, self.channel,
                                p.accel_range, p.gyro_range, p.rtf, p.jitter_ms / 1000.0, p.frame_loss, p.dup,
                                p.corrupt, seed=p.seed, loop=p.loop, clock_ppm=p.clock_ppm, sync=p.sync,
                                board_clock_ppm=dict(zip(p.segments, p.board_ppm)) if not p.sync else None)
        self.status_pub = self.create_publisher(String, "rig/status", 10)
        self._last_phase = None
        self.rig.start()
        if self.gt_csv:
            self._write_ground_truth(source, p.rtf)
        self.create_timer(1.0, self._report)
        self.get_logger().info(
            f"simulated rig: {', '.join(f'{s}=board {b}' for s, b in zip(p.segments, p.board_ids))} on "
            f"{self.interface}:{self.channel}, {p.rate_hz:g} Hz, ±{p.accel_range} g, ±{p.gyro_range} °/s, "
            f"{source.n_samples / p.rate_hz:.1f} s session (seed {p.seed}, realism {realism.describe()}), "
            f"real-time factor {p.rtf:g}"
            + ("" if p.sync else f", free-running (no SYNC), board crystals {p.board_ppm} ppm")
            + (f", faults: loss {p.frame_loss}, dup {p.dup}, corrupt {p.corrupt}, jitter {p.jitter_ms} ms"
               if p.frame_loss or p.dup or p.corrupt or p.jitter_ms else ""))

    def _declare_parameters(self) -> SimpleNamespace:
        """Declare the (read-only) parameters; the rig's settings as attributes of the result."""
        ro = dict(read_only=True)
        p = SimpleNamespace()
        self.interface = declare(self, "interface", "virtual", "python-can interface.",
                                 choices=canbus.VALID_INTERFACES, **ro)
        self.channel = declare(self, "channel", "marcha", "python-can channel.", **ro)
        p.segments = list(declare(self, "segments", list(contract.RIGHT_LEG_SEGMENTS),
                                  "Segments worn; the first one's board is the SYNC master.", **ro))
        p.board_ids = list(declare(self, "board_ids", [1, 2, 3, 4], "Board id per segment, same order.", **ro))
        p.rate_hz = declare(self, "rate_hz", 100.0, "Sampling rate, Hz.", min_value=10.0, max_value=1000.0, **ro)
        p.seed = declare(self, "subject_seed", 1, "Seed of the simulated subject and its sensors.", min_value=0,
                         max_value=SEED_MAX, **ro)
        p.walk_s = declare(self, "walk_s", 30.0, "Walking time after the calibration protocol, s.",
                           min_value=0.0, max_value=3600.0, **ro)
        self.gt_csv = declare(self, "ground_truth_csv", "", "Write the true joint angles here (empty: no file).",
                              **ro)
        if self.gt_csv:
            try:   # now, not when the session has been simulated
                check_writable_file(self.gt_csv, "parameter 'ground_truth_csv'", overwrite=True)
            except CliError as exc:
                raise ParameterError(str(exc)) from None
        p.rtf = declare(self, "real_time_factor", 1.0,
                        "Simulated seconds per wall-clock second; other than 1 the boards sample off their "
                        "announced rate, which a bridge reports (for exercising the bus only).",
                        min_value=0.05, max_value=20.0, **ro)
        p.accel_range = declare(self, "accel_range_g", 8, "Accelerometer full scale, g.",
                                choices=list(codec.ACCEL_RANGES_G), **ro)
        p.gyro_range = declare(self, "gyro_range_dps", 1000, "Gyro full scale, deg/s.",
                               choices=list(codec.GYRO_RANGES_DPS), **ro)
        p.jitter_ms = declare(self, "jitter_ms", 0.0, "Host-side receive jitter added per sample burst, ms.",
                              min_value=0.0, max_value=50.0, **ro)
        p.frame_loss = declare(self, "frame_loss", 0.0, "Probability a data frame is lost.",
                               min_value=0.0, max_value=1.0, **ro)
        p.dup = declare(self, "duplicate_prob", 0.0, "Probability a data frame is sent twice.",
                        min_value=0.0, max_value=1.0, **ro)
        p.corrupt = declare(self, "corrupt_prob", 0.0, "Probability a corrupt frame follows a data frame.",
                            min_value=0.0, max_value=1.0, **ro)
        p.loop = declare(self, "loop", False, "Start the session again when it ends.", **ro)
        p.clock_ppm = declare(self, "clock_ppm", 0.0,
                              "Main board crystal error, ppm (its SYNC timer runs slow by this).",
                              min_value=-1000.0, max_value=1000.0, **ro)
        p.sync = declare(self, "sync", True, "Boards sample on the main board's SYNC (firmware default); false = "
                         "free-running, each board on its own timer and crystal (board_clock_ppm).", **ro)
        p.realism_spec = declare(self, "realism", "off",
                                 "Gait realism of the simulated subject: 'off', 'typical', or a comma list of "
                                 "soft_tissue, impacts, fast_swing, knee_coupling, curved_walking.", **ro)
        p.board_ppm = list(declare(self, "board_clock_ppm", [0.0],
                                   "Free-running mode: each board's crystal error, ppm, in the order of 'segments' "
                                   "(one value: every board).", **ro))
        refuse_read_only_changes(self, ("interface", "channel", "segments", "board_ids", "rate_hz", "subject_seed",
                                        "walk_s", "ground_truth_csv", "real_time_factor", "accel_range_g",
                                        "gyro_range_dps", "jitter_ms", "frame_loss", "duplicate_prob",
                                        "corrupt_prob", "loop", "clock_ppm", "sync", "board_clock_ppm",
                                        "realism"))
        return p

    @staticmethod
    def _check_parameters(p) -> list:
        """Refuse inconsistent segments, board ids and clocks; the crystal error per board, ppm."""
        for s in p.segments:
            if s not in contract.SEGMENTS:
                raise ParameterError(f"parameter 'segments': {s!r} is not one of {', '.join(contract.SEGMENTS)}")
        if len(p.board_ids) != len(p.segments):
            raise ParameterError(f"parameter 'board_ids' has {len(p.board_ids)} ids for {len(p.segments)} segments")
        if (len(set(p.board_ids)) != len(p.board_ids)
                or not all(codec.BOARD_ID_MIN <= b <= codec.BOARD_ID_MAX for b in p.board_ids)):
            raise ParameterError(f"parameter 'board_ids' = {p.board_ids}: ids must be distinct, in 1..15")
        board_ppm = p.board_ppm
        if len(board_ppm) == 1:
            board_ppm = board_ppm * len(p.segments)
        if len(board_ppm) != len(p.segments) or not all(abs(v) <= 1000.0 for v in board_ppm):
            raise ParameterError(f"parameter 'board_clock_ppm' = {board_ppm}: one value, or one per segment "
                                 f"({len(p.segments)}), each within ±1000 ppm")
        if p.sync and any(board_ppm):
            raise ParameterError("parameter 'board_clock_ppm' applies to the free-running mode (sync: false); "
                                 "with SYNC only the main board's crystal matters: set 'clock_ppm'")
        if not p.sync and p.clock_ppm:
            raise ParameterError("parameter 'clock_ppm' is the SYNC master's crystal; in the free-running mode "
                                 "(sync: false) give every board's in 'board_clock_ppm'")
        return board_ppm

    @staticmethod
    def _session_source(p):
        """The simulated subject's session: ``(source, GaitRealism)``."""
        try:
            from imu_driver.simulation.realism import GaitRealism
            try:
                realism = GaitRealism.parse(p.realism_spec)
            except ValueError as exc:
                raise ParameterError(f"parameter 'realism': {exc}") from None
            source = session_source(p.segments, p.rate_hz, p.walk_s, p.seed, p.accel_range, p.gyro_range,
                                    realism=realism)
        except ImportError as exc:
            raise ParameterError(f"the simulated subject (imu_driver.simulation) is unavailable: {exc}") from None
        return source, realism

    def _write_ground_truth(self, source, rtf):
        from imu_driver.simulation import write_ground_truth_csv
        # Bridges stamp in wall-clock time. With SYNC the subject's session time t happens at
        # t0 + t·(1 + ppm)/rtf (it is played on the master's clock); free-running boards
        # sample a subject moving in host time, t0 + t/rtf.
        scale = self.rig.period_s * source.rate_hz if self.rig.sync else 1.0 / rtf
        session = source.session if scale == 1.0 else SimpleNamespace(
            t=source.session.t * scale, joint_angles=source.session.joint_angles)
        write_ground_truth_csv(self.gt_csv, session, t0_s=self.rig.t0_s)
        self.get_logger().info(f"ground truth written to {self.gt_csv} (t0 {self.rig.t0_s:.6f})")

    def _report(self):
        phase, done, total = self.rig.progress()
        text = (f"phase {phase} {done:.1f}/{total:.1f} s, frames {self.rig.frames_sent}, "
                f"send errors {self.rig.send_errors}")
        self.status_pub.publish(String(data=text))
        if phase != self._last_phase:
            self.get_logger().info(f"rig phase '{phase}' at {done:.1f} s")
            self._last_phase = phase

    def destroy_node(self):
        self.rig.stop()
        return super().destroy_node()


def main(args=None):
    node_main(PyboardSimNode, args)


if __name__ == "__main__":
    main()
