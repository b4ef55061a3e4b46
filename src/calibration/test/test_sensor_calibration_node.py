"""SensorCalibrationNode over real DDS: a calibration stream in (rolling routine, or the older six
faces with ``routine:=six_face``), a bridge-loadable board file out."""
import json

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu
from std_msgs.msg import String

from calibration.board_file import read_board_file
from calibration.sensor_calibration_node import SensorCalibrationNode
from calibration.sensor_model import (FACES, GRAVITY_M_S2, calibrate_board, face_vector, fit_jointly,
                                      fit_six_position, positions_from_stream)
from marcha_common.qos import CALIBRATION_QOS, DIAGNOSTICS_QOS, IMU_QOS
from marcha_common.messages import ns_to_stamp
from marcha_common.rotations import Rotation
from marcha_common.sensor_calibration import load_sensor_calibration
from imu_driver.simulation import Mpu6050Model
from marcha_common.testing import ros_graph, spin_until

try:
    from .sensor_recordings import NO_Y_TURN, board, recording
except ImportError:
    from sensor_recordings import NO_Y_TURN, board, recording

RATE = 100.0
A_TRUE = np.diag([1.02, 0.985, 1.01]) @ (np.eye(3) + np.array([[0, 0.01, -0.015], [0.008, 0, 0.01],
                                                                 [-0.012, 0.006, 0]]))
OFFSET = np.array([0.35, -0.25, 0.5])
BIAS = np.array([0.05, -0.08, 0.02])
# The tests of the older routine (written when it was the only one) select it explicitly.
SIX_FACE = (Parameter("routine", value="six_face"),)


def _stream(rng, faces, tilt_deg=None, hold_s=3.5, move_s=1.0):
    """Nominal accel/gyro of a board laid on ``faces`` in turn, handled in between."""
    acc, gyr = [], []
    for k, f in enumerate(faces):
        up = face_vector(f)
        if tilt_deg and tilt_deg[k]:
            perp = np.cross(up, [0.3, 0.5, 0.7])
            up = Rotation.from_rotvec(np.radians(tilt_deg[k]) * perp / np.linalg.norm(perp)).apply(up)
        n = int(hold_s * RATE)
        acc.append(np.tile(A_TRUE @ (GRAVITY_M_S2 * up) + OFFSET, (n, 1)) + rng.normal(0, 0.03, (n, 3)))
        gyr.append(BIAS + rng.normal(0, 0.003, (n, 3)))
        m = int(move_s * RATE)
        acc.append(acc[-1][:1] + rng.normal(0, 2.0, (m, 3)))
        gyr.append(rng.normal(0, 1.5, (m, 3)))
    return np.vstack(acc), np.vstack(gyr)


ros = pytest.fixture(ros_graph)


def _run(ros, tmp_path, accel, gyro, params=(), with_bridge_diagnostics=True):
    ctx, ex, add = ros
    node = add(SensorCalibrationNode(context=ctx, namespace="/thigh_r",
                                     parameter_overrides=[Parameter("output_dir", value=str(tmp_path)), *params]))
    tester = add(Node("tester", context=ctx, namespace="/thigh_r"))
    statuses = []
    tester.create_subscription(String, "sensor_calibration/status", lambda m: statuses.append(json.loads(m.data)),
                               CALIBRATION_QOS)
    pub = tester.create_publisher(Imu, "imu/data_raw", IMU_QOS)
    assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 10.0)
    # The node's first guidance (latched, depth 1) before any sample: a status subscription
    # matched only once the routine moved on would see a later status first.
    assert spin_until(ex, lambda: statuses, 10.0)
    if with_bridge_diagnostics:
        diag = tester.create_publisher(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)
        assert spin_until(ex, lambda: diag.get_subscription_count() > 0, 10.0)
        arr = DiagnosticArray(status=[DiagnosticStatus(name="thigh_r/can_bridge: thigh_r imu", values=[
            KeyValue(key=k, value=v) for k, v in (("board_id", "2"), ("segment", "thigh_r"),
                                                   ("firmware_version", "0.3.1"), ("accel_range_g", "8"),
                                                   ("gyro_range_dps", "1000"), ("calibration", "nominal"))])])
        diag.publish(arr)
        assert spin_until(ex, lambda: node._bridge.get("board_id") == "2", 5.0)
    for k0 in range(0, len(accel), 20):
        for k in range(k0, min(len(accel), k0 + 20)):
            msg = Imu()
            ns_to_stamp(1_000_000_000_000 + int(k * 1e9 / RATE), msg.header.stamp)
            (msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z) = map(float, accel[k])
            (msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z) = map(float, gyro[k])
            pub.publish(msg)
        target = min(len(accel), k0 + 20)
        spin_until(ex, lambda target=target: node._count >= target or node.state != "capturing", 5.0)
    spin_until(ex, lambda: statuses and statuses[-1]["state"] != "capturing", 2.0)
    return node, statuses


def test_guided_capture_writes_board_file(ros, tmp_path):
    rng = np.random.default_rng(0)
    order = ["x_up", "z_up", "z_down", "y_down", "x_down", "y_up"]      # any order is accepted
    accel, gyro = _stream(rng, order)
    node, statuses = _run(ros, tmp_path, accel, gyro, SIX_FACE)
    assert node.state == "done", statuses[-1]
    cal = load_sensor_calibration(str(tmp_path / "board_2.yaml"))
    assert cal.board_id == 2 and cal.accel_range_g == 8 and cal.segment == "thigh_r"
    np.testing.assert_allclose(np.linalg.inv(cal.accel_correction), A_TRUE, atol=2e-3)
    np.testing.assert_allclose(cal.accel_offset_mps2, OFFSET, atol=0.01)
    np.testing.assert_allclose(cal.gyro_bias_radps, BIAS, atol=1e-3)
    assert any("z_up" in s["message"] and s["next_face"] == "z_up" for s in statuses)   # it guided
    assert statuses[-1]["file"].endswith("board_2.yaml")
    # The "handling" here is noise, not turns: no gyro correction, and the file says why.
    _, extra = read_board_file(str(tmp_path / "board_2.yaml"))
    assert "gyro_correction" not in extra and extra["gyro_correction_fit"]["used"] is False
    assert "not explained" in extra["gyro_correction_fit"]["reason"]


def test_gyro_correction_from_the_turns_between_faces(ros, tmp_path):
    """A simulated board turned by hand between its faces: the node keeps the capture and
    writes the accelerometer and gyro correction the offline core (``fit_jointly``, as
    ``calibrate_board`` runs it) fits on the same samples."""
    model = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=3)
    rec = model.simulate_six_position(seed=3, segment="thigh_r", seconds_per_face=3.5, handling_s=2.0)
    accel, gyro = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
    node, statuses = _run(ros, tmp_path, accel, gyro, SIX_FACE)
    assert node.state == "done", statuses[-1]
    _, extra = read_board_file(str(tmp_path / "board_2.yaml"))
    assert extra["gyro_correction_fit"]["used"] is True and extra["gyro_correction_fit"]["turns"] == 5
    positions = positions_from_stream(accel, gyro, RATE, min_s=3.0)
    offline, info = fit_jointly(rec.t, accel, gyro, positions, g=GRAVITY_M_S2,
                                initial=fit_six_position(positions, g=GRAVITY_M_S2))
    assert info["used"]
    k = offline.gyro_correction
    # The node finds its still windows live (hold time, its own thresholds), the offline
    # path with positions_from_stream: slightly different faces, so K agrees to ~0.3 %.
    np.testing.assert_allclose(extra["gyro_correction"], k, atol=5e-3)
    assert not np.allclose(k, np.eye(3), atol=1e-3)
    cal = load_sensor_calibration(str(tmp_path / "board_2.yaml"))
    np.testing.assert_allclose(cal.accel_correction, offline.accel_correction, atol=2e-3)


def test_badly_held_position_rejected_then_redone(ros, tmp_path):
    rng = np.random.default_rng(1)
    faces = ["z_up", "z_down", "x_up", "x_up", "x_down", "y_up", "y_down"]
    accel, gyro = _stream(rng, faces, tilt_deg=[0, 0, 12.0, 0, 0, 0, 0])
    node, statuses = _run(ros, tmp_path, accel, gyro, SIX_FACE)
    assert any(s["message"].startswith("position rejected: face x_up held") for s in statuses)
    assert node.state == "done"
    assert load_sensor_calibration(str(tmp_path / "board_2.yaml")).board_id == 2


def test_unknown_board_refused_without_diagnostics(ros, tmp_path):
    rng = np.random.default_rng(2)
    accel, gyro = _stream(rng, FACES)
    node, statuses = _run(ros, tmp_path, accel, gyro, SIX_FACE, with_bridge_diagnostics=False)
    assert node.state == "refused" and "board id or ranges unknown" in statuses[-1]["message"]
    assert not list(tmp_path.iterdir())


def test_rolling_routine_guided_and_gyro_determined_on_every_axis(ros, tmp_path):
    """The default routine on a simulated board rolled along a table: the node asks for each roll,
    counts the quarter-turns per axis, and writes the gyro correction the offline
    ``calibrate_board`` fits, with every axis's scale determined (no warning)."""
    model = Mpu6050Model(accel_range_g=8, gyro_range_dps=1000, seed=3)
    rec = model.simulate_rolling(seed=3, segment="thigh_r", gravity_mps2=GRAVITY_M_S2)
    accel, gyro = model.counts_to_si(rec.accel_counts, rec.gyro_counts)
    node, statuses = _run(ros, tmp_path, accel, gyro)
    assert node.state == "done", statuses[-1]
    assert statuses[0]["routine"] == "rolling" and statuses[0]["next_face"] == "z_up"
    assert any("quarter-turn over its edge about its x axis" in s["message"] and s["next_face"] == "y_up"
               for s in statuses)
    assert any("about its z axis" in s["message"] for s in statuses)
    assert statuses[-1]["positions"] == 14 and statuses[-1]["quarter_turns"] == {"x": 4, "y": 5, "z": 4}
    assert statuses[-1]["gyro_poorly_determined_axes"] == [] and "poorly determined" not in statuses[-1]["message"]
    _, extra = read_board_file(str(tmp_path / "board_2.yaml"))
    fit_info = extra["gyro_correction_fit"]
    assert fit_info["used"] is True and fit_info["turns"] == 13 and fit_info["poorly_determined_axes"] == []
    assert set(extra["faces"]) == set(FACES) and extra["faces"]["z_up"]["windows"] == 3
    offline, _, _ = calibrate_board(rec.t, accel, gyro, RATE, g=GRAVITY_M_S2)
    np.testing.assert_allclose(extra["gyro_correction"], offline.gyro_correction, atol=1e-3)
    # Against the simulator's true gyro matrix: every axis's scale to 0.1 %.
    eg = np.asarray(extra["gyro_correction"]) @ model.errors("thigh_r").gyro_matrix - np.eye(3)
    assert np.abs(np.diag(eg)).max() < 1e-3


def test_six_face_routine_warns_naming_the_axis_it_did_not_turn(ros, tmp_path):
    rng = np.random.default_rng(52)
    a_true, offset, g_true, bias = board(rng)
    _, accel, gyro = recording(NO_Y_TURN, a_true, offset, g_true, bias, rng, still_s=4.0, turn_s=2.5)
    node, statuses = _run(ros, tmp_path, accel, gyro, SIX_FACE)
    assert node.state == "done", statuses[-1]
    assert "y" in statuses[-1]["gyro_poorly_determined_axes"]
    assert "gyro scale poorly determined on axis" in statuses[-1]["message"]
    assert "y ±1.5" in statuses[-1]["message"]
    _, extra = read_board_file(str(tmp_path / "board_2.yaml"))
    assert extra["gyro_correction_fit"]["used"] is True            # x and z are still corrected
    assert "y" in extra["gyro_correction_fit"]["poorly_determined_axes"]
