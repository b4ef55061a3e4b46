"""CalibrationNode over real DDS without the protocol: standing still, then walking."""
import json

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu
from std_msgs.msg import String

from calibration import session_file
from calibration.calibration_node import CalibrationNode
from marcha_common.contract import RIGHT_LEG_SEGMENTS
from marcha_common.rotations import inclination_heading_error_deg
from marcha_common.qos import CALIBRATION_QOS, IMU_QOS
from marcha_common.messages import ns_to_stamp, quaternion_msg_to_rotation
from marcha_common.testing import ros_graph, spin_until

BASE_NS = 1_765_000_000_000_000_000
SEGS = RIGHT_LEG_SEGMENTS

ros = pytest.fixture(ros_graph)


def _measured_session(seed, protocol, walk_s):
    """A simulated subject on MPU-6050 boards (offsets/scale corrected as a board file would), 50 Hz."""
    from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
    session = simulate_session(draw_subject(seed), rate_hz=50.0, segments=SEGS, walk_s=walk_s, seed=seed,
                               protocol=protocol)
    model = Mpu6050Model(seed=seed)
    gyro, accel = {}, {}
    for s in SEGS:
        a, g = model.counts_to_si(*model.measure(session, s))
        e = model.errors(s)
        accel[s] = (a - e.accel_offset_mps2) @ np.linalg.inv(e.accel_matrix).T
        gyro[s] = g - e.gyro_bias_rps
    return session, gyro, accel


def _publish(executor, tester, node, t, gyro, accel, rate_hz, chunk=40, stop=None):
    pubs = {s: tester.create_publisher(Imu, f"{s}/imu/data_raw", IMU_QOS) for s in SEGS}
    assert spin_until(executor, lambda: all(p.get_subscription_count() > 0 for p in pubs.values()), 10.0)
    received = lambda: sum(len(b.stamps) for b in node._buffers.values())  # noqa: E731
    for k0 in range(0, t.size, chunk):
        before = received()
        for k in range(k0, min(t.size, k0 + chunk)):
            for s in SEGS:
                msg = Imu()
                ns_to_stamp(BASE_NS + k * int(round(1e9 / rate_hz)), msg.header.stamp)
                msg.header.frame_id = f"{s}_imu"
                msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = map(float, gyro[s][k])
                msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = map(
                    float, accel[s][k])
                pubs[s].publish(msg)
        n = min(t.size, k0 + chunk) - k0
        want = before + n * len(SEGS)
        spin_until(executor, lambda want=want: received() >= want or node.state != "capturing", 5.0)
        # a subject walks in real time: give the worker's scans time to catch up
        spin_until(executor, lambda: node._scan_job is None or node.state != "capturing", 2.0)
        if stop and stop():
            return k0 + chunk
    return t.size


def test_standing_then_walking_calibrates_live(ros, tmp_path):
    ctx, executor, add = ros
    path = str(tmp_path / "session.yaml")
    session, gyro, accel = _measured_session(11, "standing_walking", 12.0)
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("detection_period_s", value=0.2),
                                                                 Parameter("session_file", value=path)]))
    tester = add(Node("tester", context=ctx))
    statuses, diags, got = [], [], {}
    tester.create_subscription(String, "calibration/status", lambda m: statuses.append(json.loads(m.data)),
                               CALIBRATION_QOS)
    tester.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    for s in SEGS:
        tester.create_subscription(TransformStamped, f"{s}/calibration", lambda m, s=s: got.__setitem__(s, m),
                                   CALIBRATION_QOS)
    sent = _publish(executor, tester, node, session.t, gyro, accel, session.rate_hz,
                    stop=lambda: node.state != "capturing")
    assert spin_until(executor, lambda: node.state == "calibrated", 10.0), node._status()["message"]
    # Standing, then some strides: calibrated before the end of the walk, not at its start.
    walk_k = int(session.phase("walk").start_s * session.rate_hz)
    assert walk_k + 2 * session.rate_hz < sent <= session.t.size
    assert spin_until(executor, lambda: len(got) == len(SEGS), 5.0)
    for s in SEGS:
        inc, head = inclination_heading_error_deg(quaternion_msg_to_rotation(got[s].transform.rotation),
                                                  session.mounting[s])
        # within the standing + walking floor (< 5°): the foot linked to the pelvis by its strides
        assert inc < 1.5 and head < 5.0, (s, inc, head)
    assert spin_until(executor, lambda: statuses and statuses[-1]["state"] == "calibrated", 5.0)
    last = statuses[-1]
    assert set(last["method"].values()) == {"standing_walking"}
    assert all(0.0 < last["heading_uncertainty_deg"][s] < 10.0 for s in SEGS)
    assert spin_until(executor, lambda: any(kv.key == "pelvis method" and kv.value == "standing_walking"
                                             for d in diags for st in d.status for kv in st.values), 5.0)
    cal, _ = session_file.load(path)
    assert set(cal.method.values()) == {"standing_walking"}


def test_standing_without_walking_publishes_nothing_and_says_walk(ros):
    ctx, executor, add = ros
    session, gyro, accel = _measured_session(11, "standing_walking", 12.0)
    keep = session.t < session.phase("walk").start_s + 2.0   # standing and two steps
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("detection_period_s", value=0.2)]))
    tester = add(Node("tester", context=ctx))
    got = {}
    for s in SEGS:
        tester.create_subscription(TransformStamped, f"{s}/calibration", lambda m, s=s: got.__setitem__(s, m),
                                   CALIBRATION_QOS)
    _publish(executor, tester, node, session.t[keep], {s: g[keep] for s, g in gyro.items()},
             {s: a[keep] for s, a in accel.items()}, session.rate_hz)
    spin_until(executor, lambda: "walk a few more strides" in node._status()["message"], 5.0)
    assert node.state == "capturing"
    assert "walk a few more strides" in node._status()["message"]
    assert not got
