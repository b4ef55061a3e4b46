"""The recorder's services over real DDS (pause, resume, split_bagfile, called by a service
client) and its trial name; the bag read back by the mcap library."""
import subprocess
import sys
import time

import rclpy
import yaml
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Imu

from marcha_common.testing import spin_until
from marcha_common.qos import IMU_QOS
from validation.record import RecorderNode, _service_types, trial_option

TOPIC = "/pelvis/imu/data_raw"


def imu(i):
    m = Imu()
    m.header.frame_id = "pelvis_imu"
    m.header.stamp.sec, m.header.stamp.nanosec = divmod(5_000_000_000 + i * 10_000_000, 10**9)
    m.orientation.w = 1.0
    return m


def call(executor, client, timeout_s=20.0):
    assert client.wait_for_service(timeout_sec=timeout_s), f"service {client.srv_name} never appeared"
    fut = client.call_async(client.srv_type.Request())
    assert spin_until(executor, fut.done, timeout_s), f"service {client.srv_name} never answered"
    return fut.result()


def test_pause_resume_split_over_dds_and_trial_in_metadata(ctx, tmp_path):
    from mcap.reader import make_reader
    src = rclpy.create_node("services_rig", context=ctx)
    pub = src.create_publisher(Imu, TOPIC, IMU_QOS)
    bag = tmp_path / "trial_bag"
    rec = RecorderNode(context=ctx, parameter_overrides=[
        Parameter("output", value=str(bag)), Parameter("trial", value="walk 3 (fast)"),
        Parameter("discovery_period_s", value=0.1), Parameter("topics", value=[TOPIC])])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(src)
    ex.add_node(rec)
    types = _service_types()
    clients = {name: src.create_client(types[name], f"/recorder/{name}") for name in types}
    sent = {"before": [], "paused": [], "after": [], "split": []}
    i = 0
    try:
        assert spin_until(ex, lambda: pub.get_subscription_count() > 0, 30), "the recorder never subscribed"

        def publish(phase, n):
            nonlocal i
            for _ in range(n):
                pub.publish(imu(i))
                sent[phase].append(i)
                i += 1
                ex.spin_once(timeout_sec=0.005)
            # reliable, keep-last depth: let every sample arrive before the next phase
            assert spin_until(ex, lambda: rec.counts.get(TOPIC, 0) + rec.paused_dropped >= i, 20)

        publish("before", 30)
        r = call(ex, clients["pause"])
        assert getattr(r, "success", True) and rec.paused
        publish("paused", 20)
        assert rec.paused_dropped == 20
        r = call(ex, clients["resume"])
        assert getattr(r, "success", True) and not rec.paused
        publish("after", 25)
        r = call(ex, clients["split_bagfile"])
        assert getattr(r, "success", True) and rec.writer.current_file == "trial_bag_1.mcap"
        publish("split", 15)
    finally:
        rec.destroy_node()
        src.destroy_node()
        ex.shutdown()
    # read back by the mcap library: two files, the paused samples absent, nothing else lost
    files = sorted(bag.glob("*.mcap"))
    assert [f.name for f in files] == ["trial_bag_0.mcap", "trial_bag_1.mcap"]
    per_file = []
    for f in files:
        with open(f, "rb") as fh:
            per_file.append([(_stamp(m.data) - 5_000_000_000) // 10_000_000
                             for _, _, m in make_reader(fh).iter_messages(topics=[TOPIC])])
    assert per_file[0] == sent["before"] + sent["after"]
    assert per_file[1] == sent["split"]
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["custom_data"]["trial"] == "walk 3 (fast)"
    assert info["relative_file_paths"] == ["trial_bag_0.mcap", "trial_bag_1.mcap"]
    assert info["message_count"] == 30 + 25 + 15 + 1   # and the latched /session_info


def _stamp(data: bytes) -> int:
    return int.from_bytes(data[4:8], "little", signed=True) * 1_000_000_000 + int.from_bytes(data[8:12], "little")


def test_trial_option_becomes_the_parameter():
    assert trial_option(["record", "--trial", "T1"]) == ["record", "--ros-args", "-p", "trial:='T1'"]
    assert trial_option(["record", "--trial=it's 2", "--ros-args", "-p", "output:=x"]) == \
        ["record", "--ros-args", "-p", "output:=x", "--ros-args", "-p", "trial:='it''s 2'"]
    assert trial_option(["record", "--ros-args", "-p", "trial:=x"]) == ["record", "--ros-args", "-p", "trial:=x"]


def test_trial_on_the_command_line_reaches_the_bag(tmp_path):
    bag = tmp_path / "cli_bag"
    proc = subprocess.Popen([sys.executable, "-m", "validation.record", "--trial", "007",
                             "--ros-args", "-p", f"output:={bag}", "-p", "topics:=['/none']"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        end = time.monotonic() + 60
        while time.monotonic() < end and not (bag / "metadata.yaml").is_file():
            time.sleep(0.1)
        assert (bag / "metadata.yaml").is_file(), proc.communicate(timeout=5)
        time.sleep(0.5)
    finally:
        proc.send_signal(2)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["custom_data"]["trial"] == "007"   # a string, whatever it looks like
