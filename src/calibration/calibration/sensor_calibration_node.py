"""Guided sensor calibration of one board: ``ros2 run calibration sensor_calibration
--ros-args -r __ns:=/thigh_r``.

Run the board's bridge WITHOUT a ``sensor_calibration_file`` (nominal scale). This
node subscribes ``imu/data_raw``, tells the operator what to do with the board (log and
``sensor_calibration/status``, std_msgs/String JSON), waits until the board has been
still for ``hold_s``, finds which axis points up, and accepts the position or rejects
one held badly (tilted, moving). ``routine``:

* ``rolling`` (default): the box is rolled over its edges along the table, four
  quarter-turns about each board axis lying horizontal (x, then y, then z), still on
  each face; the node counts the quarter-turns per axis from the faces it sees and asks
  for the next roll; done after 360° about every axis;
* ``six_face``: the older routine, each face once in any order (a face captured twice is
  rejected); its shortest turns may leave a gyro axis barely turned.

Then it runs the offline core (:func:`calibration.sensor_model.fit_six_position` on one
window per face, :func:`calibration.sensor_model.fit_jointly` on all positions and the
turns between them, as ``calibrate_board`` does), WARNs naming any gyro axis whose scale
the capture did not determine, and writes ``<output_dir>/board_<id>.yaml`` in the
bridge's schema. Board id, firmware version and ranges come from the bridge's
``/diagnostics`` unless given as parameters.
"""
from __future__ import annotations

import json
import os
from collections import deque

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Imu
from std_msgs.msg import String
from std_srvs.srv import Trigger

from marcha_common.contract import SEGMENTS, TOPIC_DIAGNOSTICS, TOPIC_IMU_RAW, segment_from_namespace
from marcha_common.cli_args import CliError, check_writable_dir
from marcha_common.qos import CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS
from marcha_common.parameters import declare, refuse_read_only_changes, ParameterError
from marcha_common.ros_startup import node_main
from marcha_common.throttle import WarningThrottle

from .board_file import write_board_file
from .sensor_model import (FACES, ROLLING_QUARTER_TURNS, PositionStats, SensorCalibrationError, face_of,
                           fit_jointly, fit_six_position, gyro_determination_warning, one_per_face,
                           quarter_turn_axis, refine_positions, rolled_face)

FACE_HINT = {
    "z_up": "board flat, component side (sensor +z) up",
    "z_down": "board flat, component side down (sensor +z down)",
    "x_up": "board on its edge with sensor +x pointing up",
    "x_down": "board on its edge with sensor +x pointing down",
    "y_up": "board on its edge with sensor +y pointing up",
    "y_down": "board on its edge with sensor +y pointing down",
}
# Evaluate the hold window every this many samples (data-driven, independent of wall time).
EVALUATE_EVERY = 10
# The whole capture is kept for the gyro fit (the turns between the faces); beyond this many
# samples (~33 min at 100 Hz) it is dropped and the file carries no gyro correction.
MAX_STREAM_SAMPLES = 200_000
ROUTINES = ("rolling", "six_face")


class SensorCalibrationNode(Node):
    def __init__(self, **kwargs):
        super().__init__("sensor_calibration", **kwargs)
        self._warn = WarningThrottle(self.get_logger())  # per problem, 5 s
        self._board_id = declare(self, "board_id", -1, "Board id; -1 = take it from the bridge's diagnostics.",
                                 read_only=True, min_value=-1, max_value=15)
        self._firmware = declare(self, "firmware_version", "", "Firmware version; '' = from the bridge's "
                                 "diagnostics.", read_only=True)
        self._accel_range_g = declare(self, "accel_range_g", 0, "Accelerometer range the board runs at (g); "
                                      "0 = from the bridge's diagnostics.", read_only=True,
                                      choices=[0, 2, 4, 8, 16])
        self._gyro_range_dps = declare(self, "gyro_range_dps", 0, "Gyro range (°/s); 0 = from the bridge's "
                                       "diagnostics.", read_only=True, choices=[0, 250, 500, 1000, 2000])
        self._output_dir = declare(self, "output_dir", ".", "Directory for board_<id>.yaml.", read_only=True)
        # Checked now, not after the routine: a minute of holding the box still is not lost to a typo.
        if not os.path.isdir(self._output_dir):
            raise ParameterError(f"parameter 'output_dir' = {self._output_dir!r}: no such folder")
        try:
            check_writable_dir(self._output_dir, "parameter 'output_dir'", exists_ok=True)
        except CliError as exc:
            raise ParameterError(str(exc)) from None
        self._hold_s = declare(self, "hold_s", 3.0, "How long each face must be held still (s).",
                               min_value=0.5, max_value=60.0)
        self._max_tilt = declare(self, "max_face_tilt_deg", 8.0, "A face more than this off its axis is "
                                 "rejected (board not flat; the uncalibrated offset alone gives up to ~4°).",
                                 min_value=0.5, max_value=20.0)
        self._gyro_std = declare(self, "still_gyro_std_rad_s", 0.02, "Stillness: per-axis gyro std (rad/s).",
                                 min_value=0.001, max_value=1.0)
        self._accel_std = declare(self, "still_accel_std_m_s2", 0.15, "Stillness: per-axis accel std (m/s²).",
                                  min_value=0.005, max_value=2.0)
        self._gravity = declare(self, "local_gravity_m_s2", 9.80665, "Local gravity (m/s²) the faces are "
                                "scaled to (e.g. 9.78 in Mexico City).", read_only=True, min_value=9.7, max_value=9.9)
        self._misalignment = declare(self, "misalignment", "auto", "Cross-axis terms: fit when supported by "
                                     "the data, always, or never.", read_only=True, choices=["auto", "full", "none"])
        self._routine = declare(self, "routine", "rolling", "Calibration routine: 'rolling' (roll the box over "
                                "its edges, four quarter-turns about each board axis lying horizontal: "
                                "determines the gyro scale on every axis) or 'six_face' (each face once, "
                                "the older routine).", read_only=True, choices=list(ROUTINES))
        refuse_read_only_changes(self, ["board_id", "firmware_version", "accel_range_g", "gyro_range_dps",
                                        "output_dir", "misalignment", "local_gravity_m_s2", "routine"])
        self._segment = segment_from_namespace(self.get_namespace())
        if self._segment and self._segment not in SEGMENTS:
            self.get_logger().warning(f"namespace segment {self._segment!r} is not a contract segment; "
                                      f"the file will carry no segment")
            self._segment = ""
        self._bridge = {}
        self._stamps = deque()
        self._accel = deque()
        self._gyro = deque()
        self._count = 0
        self._nonfinite = 0
        self._status_pub = self.create_publisher(String, "sensor_calibration/status", CALIBRATION_QOS)
        self.create_subscription(Imu, TOPIC_IMU_RAW, self._on_imu, IMU_QOS)
        self.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, self._on_diagnostics, DIAGNOSTICS_QOS)
        self.create_service(Trigger, "sensor_calibration/restart", self._on_restart)
        self._restart()
        self.get_logger().info(
            f"{self._routine} sensor calibration of {self._segment or 'board'} on "
            f"{self.resolve_topic_name(TOPIC_IMU_RAW)}: hold each face {self._hold_s:g} s, max tilt "
            f"{self._max_tilt:g}°, misalignment {self._misalignment}; output {self._output_dir}")
        self._announce()

    # --- state ------------------------------------------------------------------------------
    def _restart(self):
        self._positions = {}          # face -> its first capture (one per face, the six-position fit)
        self._captures = []           # every accepted position, capture order (the joint fit)
        self._quarter_turns = {"x": 0, "y": 0, "z": 0}
        self._last_roll = None        # axis of the last quarter-turn
        self._state = "capturing"
        self._armed = True            # the board must move between two captures
        self._message = ""
        self._result_path = None
        self._fit = None
        self._gyro_fit = None
        self._stamps.clear(), self._accel.clear(), self._gyro.clear()
        self._stream = ([], [], [])   # every sample of the capture: t (s), accel, gyro (nominal)
        self._windows = []            # (i0, i1) of each accepted face in the stream, capture order

    def _next_roll_axis(self):
        """Rolling routine: the first board axis (x, y, z) with fewer than four quarter-turns, or None."""
        return next((ax for ax in "xyz" if self._quarter_turns[ax] < ROLLING_QUARTER_TURNS), None)

    def _next_face(self):
        if self._routine == "six_face":
            return next((f for f in FACES if f not in self._positions), None)
        axis = self._next_roll_axis()
        if axis is None:
            return None
        if not self._captures:
            return "z_up"
        last = self._captures[-1].face
        if last[0] == axis:
            # That axis points up: one more quarter-turn the way the box was rolling lays it horizontal.
            axis = self._last_roll if self._last_roll not in (None, axis) else \
                next(ax for ax in "xyz" if ax != axis)
        return rolled_face(last, axis)

    def _announce(self, prefix=""):
        nxt = self._next_face()
        if nxt is None:
            return
        if self._routine == "six_face":
            self._set(f"{prefix}put the board on face {nxt} ({FACE_HINT[nxt]}) and hold it still "
                      f"{self._hold_s:g} s [{len(self._positions)}/6]")
        elif not self._captures:
            self._set(f"{prefix}put the box on the table on face {nxt} ({FACE_HINT[nxt]}) and hold it still "
                      f"{self._hold_s:g} s")
        else:
            axis = quarter_turn_axis(self._captures[-1].face, nxt)
            done = ", ".join(f"{ax} {n}/{ROLLING_QUARTER_TURNS}" for ax, n in self._quarter_turns.items())
            self._set(f"{prefix}roll the box a quarter-turn over its edge about its {axis} axis (lying "
                      f"horizontal) onto face {nxt}, hold it still {self._hold_s:g} s [quarter-turns {done}]")

    def _set(self, message, level="info"):
        if message != self._message:
            self._message = message
            # One call site per severity: rclpy refuses a severity change at one site.
            if level == "error":
                self.get_logger().error(message)
            elif level == "warning":
                self.get_logger().warning(message)
            else:
                self.get_logger().info(message)
        status = {"state": self._state, "routine": self._routine,
                  "faces_done": [f for f in FACES if f in self._positions],
                  "positions": len(self._captures), "quarter_turns": dict(self._quarter_turns),
                  "next_face": self._next_face() if self._state == "capturing" else None,
                  "message": self._message, "board_id": self._effective("board_id"),
                  "samples": self._count, "nonfinite": self._nonfinite}
        if self._result_path:
            status["file"] = self._result_path
        if self._fit is not None:
            status["method"] = self._fit.method
            status["accel_norm_rms_m_s2"] = self._fit.residuals["accel_norm_rms_m_s2"]
        if self._gyro_fit is not None:
            status["gyro_scale_sd_pct"] = self._gyro_fit.get("gyro_scale_sd_pct")
            status["gyro_poorly_determined_axes"] = self._gyro_fit.get("poorly_determined_axes")
        self._status_pub.publish(String(data=json.dumps(status, sort_keys=True)))

    def _effective(self, key):
        own = {"board_id": self._board_id, "firmware_version": self._firmware,
               "accel_range_g": self._accel_range_g, "gyro_range_dps": self._gyro_range_dps}[key]
        if own not in (-1, 0, ""):
            return own
        value = self._bridge.get(key)
        if value in (None, "unknown"):
            return None
        return value if key == "firmware_version" else int(float(value))

    # --- input ------------------------------------------------------------------------------
    def _on_diagnostics(self, msg):
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if "board_id" in values and (not self._segment or values.get("segment") == self._segment):
                self._bridge = values

    def _on_imu(self, msg):
        if self._state != "capturing":
            return
        a = np.array([msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z])
        g = np.array([msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z])
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(g))):
            self._nonfinite += 1
            self._warn.warning("non_finite", lambda: f"non-finite IMU sample ({self._nonfinite} so far), "
                                                      "window restarted")
            self._stamps.clear(), self._accel.clear(), self._gyro.clear()
            return
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if self._stamps and t <= self._stamps[-1]:
            return
        self._stamps.append(t), self._accel.append(a), self._gyro.append(g)
        if self._stream is not None:
            for buf, v in zip(self._stream, (t, a, g)):
                buf.append(v)
            if len(self._stream[0]) > MAX_STREAM_SAMPLES:
                self._stream = None
                self.get_logger().warning("capture longer than the gyro fit keeps; the board file will carry "
                                          "no gyro correction (restart to capture anew)")
        while self._stamps and t - self._stamps[0] > self._hold_s:
            self._stamps.popleft(), self._accel.popleft(), self._gyro.popleft()
        self._count += 1
        if self._count % EVALUATE_EVERY == 0:
            self._evaluate()

    def _evaluate(self):
        if len(self._stamps) < 10 or self._stamps[-1] - self._stamps[0] < 0.95 * self._hold_s:
            return
        accel, gyro = np.array(self._accel), np.array(self._gyro)
        still = accel.std(0).max() < self._accel_std and gyro.std(0).max() < self._gyro_std
        if not still:
            self._armed = True
            return
        if not self._armed:
            return
        self._armed = False             # one decision per still period
        face, tilt = face_of(accel.mean(0))
        nxt = self._next_face()
        if the_bridge_calibrated(self._bridge):
            self._set("the bridge applies a calibration file: restart it without sensor_calibration_file "
                      "(this needs nominal data)", "error")
            return
        if self._routine == "six_face" and face in self._positions:
            self._announce(prefix=f"face {face} is already captured; ")
            return
        if self._routine == "rolling" and self._captures and face == self._captures[-1].face:
            self._announce(prefix=f"face {face} again (the last position); ")
            return
        if tilt > self._max_tilt:
            self._set(f"position rejected: face {face} held {tilt:.1f}° off its axis (limit "
                      f"{self._max_tilt:g}°); lay the board flat and hold it again", "warning")
            return
        window = None
        if self._stream is not None:
            n = len(self._stream[0])
            window = (n - len(self._stamps), n)
            self._windows.append(window)
        # The window ties the face to the kept stream: the joint fit integrates the turns between.
        position = PositionStats.from_samples(face, accel, gyro, window=window)
        roll = quarter_turn_axis(self._captures[-1].face, face) if self._captures else None
        if roll is not None:
            self._quarter_turns[roll] += 1
            self._last_roll = roll
        self._captures.append(position)
        self._positions.setdefault(face, position)
        extra = "" if face == nxt else f" (asked for {nxt}; accepted {face} anyway)"
        self.get_logger().info(f"face {face} captured: tilt {tilt:.1f}°, |a| {np.linalg.norm(accel.mean(0)):.3f} "
                               f"m/s²{extra}")
        if self._next_face() is None and len(self._positions) == len(FACES):
            self._finish()
        else:
            self._announce()

    def _finish(self):
        if self._stream is not None:
            # The offline core's still windows (a live capture may start at the slow end of a turn).
            t, a, g = (np.asarray(x, dtype=float) for x in self._stream)
            rate = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 100.0
            self._captures = refine_positions(a, g, rate, self._captures, min_s=min(2.0, 0.8 * self._hold_s))
        try:
            fit = fit_six_position(one_per_face(self._captures), g=self._gravity,
                                   misalignment=self._misalignment, max_face_tilt_deg=self._max_tilt)
        except SensorCalibrationError as exc:
            self._state = "refused"
            self._set(f"calibration refused: {exc}; call sensor_calibration/restart", "error")
            return
        board = self._effective("board_id")
        ranges = self._effective("accel_range_g"), self._effective("gyro_range_dps")
        if board is None or None in ranges:
            self._state = "refused"
            self._set("board id or ranges unknown (no bridge diagnostics seen): set -p board_id:=N "
                      "-p accel_range_g:=G -p gyro_range_dps:=D and restart", "error")
            return
        fit, gyro_fit = self._fit_jointly(fit)
        path = os.path.join(self._output_dir, f"board_{board}.yaml")
        try:
            write_board_file(path, fit, board_id=board, accel_range_g=ranges[0], gyro_range_dps=ranges[1],
                             firmware_version=self._effective("firmware_version") or "unknown",
                             segment=self._segment, positions=self._captures, gyro_fit=gyro_fit)
        except (OSError, ValueError) as exc:
            self._state = "refused"
            self._set(f"cannot write {path}: {exc}", "error")
            return
        self._fit, self._gyro_fit, self._result_path, self._state = fit, gyro_fit, path, "done"
        r = fit.residuals
        warning = gyro_determination_warning(gyro_fit)
        self._set(f"board {board} calibrated ({fit.method}): scale {np.round(fit.accel_scale, 4).tolist()}, "
                  f"offset {np.round(fit.accel_offset_m_s2, 3).tolist()} m/s², gyro bias "
                  f"{np.round(fit.gyro_bias_rad_s, 4).tolist()} rad/s, |a| residual "
                  f"{r['accel_norm_rms_m_s2']:.4f} m/s² rms; written to {path}"
                  + (f"; WARNING: {warning}" if warning else ""), "warning" if warning else "info")

    def _fit_jointly(self, fit):
        """Accelerometer and gyro together from all captured positions and the turns between them
        (:func:`sensor_model.fit_jointly`, the fit ``calibrate_board`` makes offline); returns
        ``(fit, summary for the board file)``: the six-position ``fit`` with a nominal gyro
        when the turns cannot be used (the summary says why; :meth:`_finish` WARNs naming every
        gyro axis the capture did not determine, and the file and the status list them)."""
        if self._stream is None or len(self._windows) < 2:
            joint, info = fit, {"used": False, "turns": 0, "reason": "capture not kept",
                                "poorly_determined_axes": ["x", "y", "z"]}
        else:
            t, a, g = (np.asarray(x, dtype=float) for x in self._stream)
            joint, info = fit_jointly(t, a, g, self._captures, g=self._gravity, initial=fit)
        if info["used"]:
            self.get_logger().info(f"accelerometer and gyro fitted jointly with {info['turns']} turns: gravity "
                                   f"direction residual {info['direction_residual_rms_deg']:.2f}° rms, gyro "
                                   f"scale SD x/y/z {'/'.join(f'{v:.2f}' for v in info['gyro_scale_sd_pct'])} %")
        return joint, info

    def _on_restart(self, request, response):
        self._restart()
        self._announce(prefix="restarted; ")
        response.success, response.message = True, self._message
        return response

    @property
    def state(self):
        return self._state


def the_bridge_calibrated(values: dict) -> bool:
    """True if the bridge's diagnostics say it already applies a calibration file."""
    return bool(values) and values.get("calibration", "nominal") != "nominal"


def main(args=None):
    node_main(SensorCalibrationNode, args)


if __name__ == "__main__":
    main()
