"""play: recorded timing at a rate, remap, topic selection, /clock, QoS per topic, bad input (real DDS)."""
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import rclpy
from geometry_msgs.msg import QuaternionStamped
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Imu

from marcha_common.qos import CALIBRATION_QOS, IMU_QOS
from validation.bag_metadata import BagError, qos_dict
from validation.bag_writer import BagWriter
from validation.play import BagPlayer, parse_remaps

N = 60
PERIOD_NS = 20_000_000  # 50 Hz recorded


@pytest.fixture
def bag(tmp_path):
    path = tmp_path / "play"
    w = BagWriter(path)
    w.add_topic("/pelvis/imu/data_raw", "sensor_msgs/msg/Imu", [qos_dict(depth=200)])
    w.add_topic("/pelvis/calibration", "geometry_msgs/msg/QuaternionStamped",
                [qos_dict(depth=1, durability="transient_local")])
    t0 = 1_000_000_000_000
    cal = QuaternionStamped()
    cal.quaternion.w = 1.0
    w.write("/pelvis/calibration", t0, serialize_message(cal))
    for i in range(N):
        m = Imu()
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(i * PERIOD_NS, 10**9)
        m.angular_velocity.x = float(i)
        w.write("/pelvis/imu/data_raw", t0 + i * PERIOD_NS, serialize_message(m))
    w.close()
    return path


def run_player(player):
    th = threading.Thread(target=player.play, daemon=True)
    th.start()
    return th


def test_play_timing_rate_and_remap(ctx, bag):
    sub_node = rclpy.create_node("listener", context=ctx)
    arrivals = []
    sub_node.create_subscription(Imu, "/replayed/imu", lambda m: arrivals.append((time.perf_counter(), m)), IMU_QOS)
    play_node = rclpy.create_node("player", context=ctx)
    player = BagPlayer(play_node, bag, rate=2.0, topics=["/pelvis/imu/data_raw"],
                       remap=parse_remaps(["/pelvis/imu/data_raw:=/replayed/imu"]))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(sub_node)
    end = time.monotonic() + 10
    while sub_node.count_publishers("/replayed/imu") == 0 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.3)
    th = run_player(player)
    while len(arrivals) < N and time.monotonic() < end + 10:
        ex.spin_once(timeout_sec=0.05)
    th.join(timeout=5)
    assert [m.angular_velocity.x for _, m in arrivals] == list(range(N))
    gaps = np.diff([t for t, _ in arrivals])
    # 20 ms recorded at rate 2 → 10 ms apart; the whole run lasts (N-1)·10 ms
    assert abs(np.median(gaps) - 0.010) < 0.003, np.median(gaps)
    total = arrivals[-1][0] - arrivals[0][0]
    assert abs(total - (N - 1) * 0.010) < 0.1, total
    assert play_node.count_publishers("/pelvis/calibration") == 0  # not selected
    j = player.stats.jitter_summary()
    assert j["n"] == N and j["p99_ms"] < 20.0
    ex.shutdown()
    sub_node.destroy_node()
    play_node.destroy_node()


def test_play_latched_calibration_and_clock(ctx, bag):
    play_node = rclpy.create_node("player", context=ctx)
    player = BagPlayer(play_node, bag, rate=4.0, clock_hz=200.0)
    info = play_node.get_publishers_info_by_topic("/pelvis/calibration")
    assert info and info[0].qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    imu_info = play_node.get_publishers_info_by_topic("/pelvis/imu/data_raw")
    assert imu_info[0].qos_profile.reliability == ReliabilityPolicy.RELIABLE
    player.play()  # nobody listening yet
    assert player.stats.published == N + 1 and player.stats.clock_published > 20
    # a subscriber joining after the end still gets the latched calibration
    late = rclpy.create_node("late", context=ctx)
    got = []
    late.create_subscription(QuaternionStamped, "/pelvis/calibration", got.append, CALIBRATION_QOS)
    clocks = []
    late.create_subscription(Clock, "/clock", lambda m: clocks.append(m.clock.sec * 10**9 + m.clock.nanosec),
                             QoSProfile(depth=100))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(late)
    end = time.monotonic() + 10
    while not got and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    assert len(got) == 1 and got[0].quaternion.w == 1.0
    # clock during a second (looped) run: monotonic bag time within the bag's span
    while late.count_publishers("/clock") == 0 and time.monotonic() < end:
        ex.spin_once(timeout_sec=0.05)
    time.sleep(0.2)
    player.loop = True
    th = run_player(player)
    while len(clocks) < 30 and time.monotonic() < end + 10:
        ex.spin_once(timeout_sec=0.05)
    player.stop()
    th.join(timeout=5)
    assert len(clocks) >= 30
    first = clocks[: max(5, len(clocks) // 3)]
    assert all(b >= a for a, b in zip(first, first[1:]))
    assert 1_000_000_000_000 <= min(clocks) and max(clocks) <= 1_000_000_000_000 + N * PERIOD_NS
    ex.shutdown()
    late.destroy_node()
    play_node.destroy_node()


def test_play_bad_inputs(ctx, bag, tmp_path):
    node = rclpy.create_node("player", context=ctx)
    with pytest.raises(BagError, match="no topic /nope"):
        BagPlayer(node, bag, topics=["/nope"])
    with pytest.raises(ValueError, match="rate"):
        BagPlayer(node, bag, rate=0.0)
    with pytest.raises(BagError, match="beyond the bag's end"):
        BagPlayer(node, bag, start_offset_s=100.0)
    with pytest.raises(ValueError, match="old:=new"):
        parse_remaps(["/a=/b"])
    node.destroy_node()


@pytest.mark.parametrize("make", ["missing", "garbage", "truncated"])
def test_play_cli_bad_bag_one_line_exit_2(tmp_path, bag, make):
    target = tmp_path / "x"
    if make == "garbage":
        target.mkdir()
        (target / "x_0.mcap").write_bytes(b"not an mcap at all")
    elif make == "truncated":
        target = bag
        f = next(bag.glob("*.mcap"))
        f.write_bytes(f.read_bytes()[:-100])
    out = subprocess.run([sys.executable, "-m", "validation.play", str(target)], capture_output=True, text=True,
                         timeout=60, env=os.environ)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and str(target) in lines[0] and "Traceback" not in out.stderr, out.stderr
