"""CalibrationNode over real DDS: a synthetic protocol in, latched calibrations out."""
import json

import numpy as np
import pytest
from geometry_msgs.msg import TransformStamped
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu
from std_msgs.msg import String
from std_srvs.srv import Trigger

from calibration.calibration_node import CalibrationNode
from calibration.synthetic_protocol import make_protocol, random_mounting
from marcha_common.contract import RIGHT_LEG_SEGMENTS
from marcha_common.rotations import inclination_heading_error_deg
from marcha_common.qos import CALIBRATION_QOS, IMU_QOS
from marcha_common.parameters import ParameterError
from marcha_common.messages import ns_to_stamp, quaternion_msg_to_rotation, stamp_to_ns
from marcha_common.testing import ros_graph, spin_until

BASE_NS = 1_765_000_000_000_000_000
SEGS = RIGHT_LEG_SEGMENTS


ros = pytest.fixture(ros_graph)


def _protocol(seed=1):
    rng = np.random.default_rng(seed)
    mounting = {s: random_mounting(rng) for s in SEGS}
    # 50 Hz keeps the DDS traffic of a test small; the node works at any rate.
    return make_protocol(SEGS, mounting, gyro_noise=0.005, accel_noise=0.03, seed=seed, rate_hz=50.0,
                         static_s=4.0, move_s=5.0, pause_s=1.5, end_s=2.5)


def _publish_protocol(executor, tester, node, p, chunk=40, mutate=None, stop=None, silent=None, hold=None):
    """Publish the protocol paced so no reliable KEEP_LAST queue overflows; returns sample count.

    ``hold=(k, predicate)``: once sample ``k`` is out, wait (up to 10 s) for ``predicate``
    before going on, as a subject waits for the operator (data here flow faster than real time)."""
    held = False
    pubs = {s: tester.create_publisher(Imu, f"{s}/imu/data_raw", IMU_QOS) for s in SEGS}
    assert spin_until(executor, lambda: all(p_.get_subscription_count() > 0 for p_ in pubs.values()), 10.0)
    received = lambda: sum(len(b.stamps) for b in node._buffers.values())  # noqa: E731
    n = p.t.size
    for k0 in range(0, n, chunk):
        before = received()
        for k in range(k0, min(n, k0 + chunk)):
            for s in SEGS:
                if silent and silent(s, k):
                    continue
                msg = Imu()
                ns_to_stamp(BASE_NS + k * int(round(1e9 / p.rate_hz)), msg.header.stamp)
                msg.header.frame_id = f"{s}_imu"
                g, a = p.gyro[s][k], p.accel[s][k]
                if mutate:
                    g, a = mutate(s, k, g, a)
                msg.angular_velocity.x, msg.angular_velocity.y, msg.angular_velocity.z = (float(v) for v in g)
                msg.linear_acceleration.x, msg.linear_acceleration.y, msg.linear_acceleration.z = (
                    float(v) for v in a)
                pubs[s].publish(msg)
        expected = before + sum(1 for k in range(k0, min(n, k0 + chunk)) for s in SEGS
                                if not (silent and silent(s, k)))
        spin_until(executor, lambda expected=expected: received() >= expected or node.state != "capturing", 5.0)
        if hold and not held and k0 + chunk > hold[0]:
            assert spin_until(executor, hold[1], 10.0), f"not held: {hold[1]}"
            held = True
        if stop and stop():
            break


def _collect_calibrations(executor, tester, timeout_s=5.0):
    got = {}
    for s in SEGS:
        tester.create_subscription(TransformStamped, f"{s}/calibration",
                                   lambda m, s=s: got.__setitem__(s, m), CALIBRATION_QOS)
    spin_until(executor, lambda: len(got) == len(SEGS), timeout_s)
    return got


def test_protocol_to_latched_calibration_then_reload(ros, tmp_path):
    ctx, executor, add = ros
    session = str(tmp_path / "session.yaml")
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("session_file", value=session),
                                                                 Parameter("detection_period_s", value=0.2)]))
    tester = add(Node("tester", context=ctx))
    statuses = []
    tester.create_subscription(String, "calibration/status", lambda m: statuses.append(json.loads(m.data)),
                               CALIBRATION_QOS)
    # The scan and the solve run off the executor: callbacks of other nodes on the same
    # executor keep running while one is in progress (composed, they are the bridges and EKFs).
    during_scan = []
    tester.create_timer(0.002, lambda: during_scan.append(node._scan_job is not None and node._scan_job.running()))
    p = _protocol()
    # The static posture is reported done while the next movement is under way (1 s into it).
    k_hold = int(round((p.phases["abduction_r"][0] + 1.0) * p.rate_hz))
    _publish_protocol(executor, tester, node, p, stop=lambda: node.state == "calibrated",
                      hold=(k_hold, lambda: bool(statuses) and statuses[-1]["phases_done"] == ["static"]))
    assert spin_until(executor, lambda: node.state == "calibrated", 10.0), statuses[-1:]
    assert sum(during_scan) >= 3, f"{sum(during_scan)} of {len(during_scan)} timer callbacks ran during a scan"

    # A subscriber created after the publication still receives every segment (transient local).
    late = add(Node("late_subscriber", context=ctx))
    got = _collect_calibrations(executor, late)
    assert set(got) == set(SEGS)
    stamps = set()
    for s, msg in got.items():
        assert msg.header.frame_id == s and msg.child_frame_id == f"{s}_imu"
        err = np.degrees((quaternion_msg_to_rotation(msg.transform.rotation) * p.mounting[s].inv()).magnitude())
        assert err < 0.5, (s, err)
        stamps.add(stamp_to_ns(msg.header.stamp))
    # One reference instant for all, a real sample time inside the static window.
    (ref,) = stamps
    assert (ref - BASE_NS) % 20_000_000 == 0 and 0 < (ref - BASE_NS) * 1e-9 < 4.0
    # The status topic is a separate message: wait for the one announcing the result.
    assert spin_until(executor, lambda: statuses and statuses[-1]["state"] == "calibrated", 5.0), statuses[-1:]
    phases_seen = {tuple(st["phases_done"]) for st in statuses}
    assert ("static",) in phases_seen

    # Restart: the new node publishes the saved session immediately, no protocol.
    executor.remove_node(node)
    node.destroy_node()
    node2 = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("session_file", value=session)]))
    assert node2.state == "loaded"
    again = _collect_calibrations(executor, add(Node("after_restart", context=ctx)))
    assert set(again) == set(SEGS)
    for s in SEGS:
        assert stamp_to_ns(again[s].header.stamp) == ref
        q1 = quaternion_msg_to_rotation(again[s].transform.rotation)
        assert np.degrees((q1 * quaternion_msg_to_rotation(got[s].transform.rotation).inv()).magnitude()) < 1e-4

    # Calibrated: the raw streams are unsubscribed (no per-sample cost); a reset resubscribes.
    assert all(tester.count_subscribers(f"/{s}/imu/data_raw") == 0 for s in SEGS)
    cli = tester.create_client(Trigger, "calibration/reset")
    assert cli.wait_for_service(timeout_sec=5.0)
    fut = cli.call_async(Trigger.Request())
    assert spin_until(executor, fut.done, 5.0) and fut.result().success
    assert node2.state == "capturing"
    assert spin_until(executor, lambda: all(tester.count_subscribers(f"/{s}/imu/data_raw") == 1 for s in SEGS), 5.0)


def test_nan_in_a_phase_refused_and_nothing_published(ros, tmp_path):
    ctx, executor, add = ros
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("detection_period_s", value=0.2)]))
    tester = add(Node("tester", context=ctx))
    statuses = []
    tester.create_subscription(String, "calibration/status", lambda m: statuses.append(json.loads(m.data)),
                               CALIBRATION_QOS)
    p = _protocol(seed=2)
    bad_k = int(6.0 * p.rate_hz)   # inside abduction_r

    def mutate(s, k, g, a):
        return (g, np.full(3, np.nan)) if s == "shank_r" and k == bad_k else (g, a)

    _publish_protocol(executor, tester, node, p, mutate=mutate, stop=lambda: node.state == "refused")
    assert spin_until(executor, lambda: node.state == "refused", 10.0)
    spin_until(executor, lambda: statuses and statuses[-1]["state"] == "refused", 3.0)
    assert "shank_r" in statuses[-1]["message"] and "abduction_r" in statuses[-1]["message"]
    assert _collect_calibrations(executor, tester, timeout_s=1.0) == {}


def test_silent_sensor_reported_and_nothing_published(ros):
    ctx, executor, add = ros
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("detection_period_s", value=0.1)]))
    tester = add(Node("tester", context=ctx))
    p = _protocol(seed=4)
    stop_k = int(8.0 * p.rate_hz)                         # foot_r board dies during abduction_r
    _publish_protocol(executor, tester, node, p, silent=lambda s, k: s == "foot_r" and k >= stop_k)
    assert spin_until(executor, lambda: "no data from foot_r" in node._status()["message"], 3.0), \
        node._status()["message"]
    assert node.state == "capturing"
    assert _collect_calibrations(executor, tester, timeout_s=1.0) == {}


def test_manual_mode_services(ros):
    ctx, executor, add = ros
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("mode", value="manual")]))
    tester = add(Node("tester", context=ctx))
    p = _protocol(seed=3)

    def call(name):
        cli = tester.create_client(Trigger, f"calibration/{name}")
        assert cli.wait_for_service(timeout_sec=5.0)
        fut = cli.call_async(Trigger.Request())
        assert spin_until(executor, fut.done, 5.0)
        return fut.result()

    assert not call("finish").success            # nothing marked yet
    assert call("start_static").success
    # Operator marks at the true phase starts while the data stream in.
    marks = {int(round(p.phases[name][0] * p.rate_hz)): name
             for name in ("abduction_r", "trunk_bow", "squat", "static_end")}
    pubs_done = []

    def mutate(s, k, g, a):
        if s == SEGS[0] and k in marks and k not in pubs_done:
            pubs_done.append(k)
            # Let everything before this sample arrive, then mark.
            spin_until(executor, lambda: all(len(b.stamps) >= k for b in node._buffers.values()), 5.0)
            assert call(f"start_{marks[k]}").success
        return g, a

    _publish_protocol(executor, tester, node, p, chunk=10, mutate=mutate)
    spin_until(executor, lambda: all(len(b.stamps) >= p.t.size for b in node._buffers.values()), 5.0)
    result = call("finish")
    assert result.success, result.message
    got = _collect_calibrations(executor, tester)
    for s in SEGS:
        err = np.degrees((quaternion_msg_to_rotation(got[s].transform.rotation) * p.mounting[s].inv()).magnitude())
        assert err < 0.5, (s, err)


def test_corrupt_session_file_is_reported_not_published(ros, tmp_path):
    ctx, executor, add = ros
    path = tmp_path / "session.yaml"
    path.write_text("format: something_else\n")
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("session_file", value=str(path))]))
    assert node.state == "capturing"
    status = node._status()
    assert "format" in status["session_file_error"] and status["state"] == "capturing"
    assert _collect_calibrations(executor, add(Node("t", context=ctx)), timeout_s=1.0) == {}


@pytest.mark.parametrize("name,value,message", [
    ("segments", ["pelvis", "knee"], "'segments'"),
    ("segments", ["pelvis", "pelvis"], "'segments'"),
    ("mode", "sometimes", "'mode'"),
    ("detection_period_s", 0.0, "'detection_period_s'"),
])
def test_bad_parameters_refused(ros, name, value, message):
    ctx, _, _ = ros
    with pytest.raises(ParameterError, match=message):
        CalibrationNode(context=ctx, parameter_overrides=[Parameter(name, value=value)])


def test_simulated_subject_over_dds(ros):
    """The simulated subject measured by MPU-6050 boards (noise, DLPF, quantisation, bias
    drift; offsets/scale corrected as a board file would), at 50 Hz, through the node in
    automatic mode: calibrated, inclination < 1.5°, heading < 4° (the squat's knee axis)."""
    from types import SimpleNamespace

    from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
    ctx, executor, add = ros
    session = simulate_session(draw_subject(6), rate_hz=50.0, segments=SEGS, walk_s=2.0, seed=6)
    model = Mpu6050Model(seed=6)
    gyro, accel = {}, {}
    for s in SEGS:
        a, g = model.counts_to_si(*model.measure(session, s))
        e = model.errors(s)                                       # as after a six-position calibration
        accel[s] = (a - e.accel_offset_mps2) @ np.linalg.inv(e.accel_matrix).T
        gyro[s] = g - e.gyro_bias_rps
    p = SimpleNamespace(t=session.t, rate_hz=session.rate_hz, gyro=gyro, accel=accel)
    node = add(CalibrationNode(context=ctx, parameter_overrides=[Parameter("detection_period_s", value=0.2)]))
    tester = add(Node("tester", context=ctx))
    _publish_protocol(executor, tester, node, p, stop=lambda: node.state != "capturing")
    assert spin_until(executor, lambda: node.state == "calibrated", 5.0), node._status()["message"]
    got = _collect_calibrations(executor, tester)
    for s in SEGS:
        inc, head = inclination_heading_error_deg(quaternion_msg_to_rotation(got[s].transform.rotation),
                                                  session.mounting[s])
        assert inc < 1.5 and head < 4.0, (s, inc, head)
