"""``ros2 run validation play BAG``: publish a bag's messages with the recorded timing.

Messages go out in log-time order, spaced by their recorded receive times divided by
``--rate``, as the serialized CDR bytes they were recorded as (no decode/encode).
Each topic is published with the QoS its recorded publishers offered (transient-local
for ``*/calibration`` so late subscribers still get the calibration).  ``--clock``
publishes ``/clock`` (bag time) for nodes running with ``use_sim_time``; ``--loop``
repeats; ``--topics`` selects; ``--remap old:=new`` renames.

Bad input (missing/corrupt/truncated bag, unknown message type) prints one line naming
the file and the problem and exits with code 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from marcha_common import cli_args
from validation.bag_metadata import BagError, qos_profile_from_dicts
from validation.bag_reader import BagReader
from validation.bag_types import message_class


MAX_RATE = 1000.0          # playback speed multiple
MAX_CLOCK_HZ = 10_000.0
MAX_SECONDS = 1e7          # longer than any session (~116 days)
MAX_DELAY_S = 3600.0


@dataclass
class PlayStats:
    """What a play run did; ``lateness_s``: publish time minus scheduled time per message (s)."""
    published: int = 0
    loops: int = 0
    clock_published: int = 0
    lateness_s: list = field(default_factory=list)

    def jitter_summary(self) -> dict:
        late = np.asarray(self.lateness_s) if self.lateness_s else np.zeros(1)
        return {"n": len(self.lateness_s), "mean_ms": float(late.mean() * 1e3),
                "p99_ms": float(np.percentile(late, 99) * 1e3), "max_ms": float(late.max() * 1e3)}


def parse_remaps(remaps) -> dict:
    """``["old:=new", ...]`` → {old: new}; raises ValueError on a malformed entry."""
    out = {}
    for r in remaps or []:
        old, sep, new = r.partition(":=")
        if not sep or not old or not new:
            raise ValueError(f"remap {r!r} is not old:=new")
        out[old] = new
    return out


class BagPlayer:
    """Publishes a bag through ``node``'s publishers.

    ``rate``: playback speed multiple (> 0). ``topics``: names to play (None: all).
    ``remap``: {recorded name: published name}. ``clock_hz``: publish ``/clock`` at
    this rate (0: no clock). ``start_offset_s``: skip the first seconds of the bag.
    Call :meth:`play` (blocking; :meth:`stop` from another thread ends it).
    """

    def __init__(self, node, bag, rate: float = 1.0, loop: bool = False, topics=None, remap=None,
                 clock_hz: float = 0.0, start_offset_s: float = 0.0):
        if not rate > 0:
            raise ValueError(f"rate must be > 0, got {rate}")
        if clock_hz < 0:
            raise ValueError(f"clock frequency must be >= 0, got {clock_hz}")
        self.node = node
        self.reader = bag if isinstance(bag, BagReader) else BagReader(bag)
        self.rate = float(rate)
        self.loop = loop
        self.remap = dict(remap or {})
        self.clock_period = 1.0 / clock_hz if clock_hz else 0.0
        self.start_offset_ns = int(start_offset_s * 1e9)
        self._stop = False
        self.stats = PlayStats()
        available = self.reader.topics
        if topics:
            missing = [t for t in topics if t not in available]
            if missing:
                raise BagError(self.reader.path, f"no topic {', '.join(missing)} in the bag "
                                                 f"(it has {', '.join(sorted(available))})")
        self.topics = list(topics) if topics else sorted(available)
        self._check_remap(available)
        self.publishers = {}
        for name in self.topics:
            info = available[name]
            try:
                cls = message_class(info.type)
            except (ImportError, AttributeError, ValueError):
                raise BagError(self.reader.path, f"topic {name}: message type {info.type} is not "
                                                 f"installed here") from None
            qos = qos_profile_from_dicts(info.offered_qos_profiles)
            self.publishers[name] = node.create_publisher(cls, self.remap.get(name, name), qos)
        self._clock_pub = None
        if self.clock_period:
            from rclpy.qos import QoSProfile
            from rosgraph_msgs.msg import Clock
            self._clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=1))
        start = self.reader.start_ns
        if start is not None and self.start_offset_ns and start + self.start_offset_ns > self.reader.end_ns:
            raise BagError(self.reader.path, f"start offset {start_offset_s} s is beyond the bag's end "
                                             f"({(self.reader.end_ns - start) * 1e-9:.3f} s)")

    def _check_remap(self, available) -> None:
        """Every remap names a recorded topic and a valid new name that no other played
        topic has: two recorded streams are never merged on one topic (ValueError otherwise)."""
        from rclpy.validate_full_topic_name import validate_full_topic_name
        from rclpy.exceptions import InvalidTopicNameException
        for old, new in self.remap.items():
            if old not in available:
                raise ValueError(f"remap {old}:={new}: no topic {old} in the bag")
            try:
                validate_full_topic_name(new if new.startswith("/") else "/" + new)
            except InvalidTopicNameException as exc:
                reason = str(exc).splitlines()[0].replace("Invalid topic name: ", "").rstrip(":")
                raise ValueError(f"remap {old}:={new}: invalid topic name ({reason})") from None
        published = {}     # published name -> recorded name
        for name in self.topics:
            out = self.remap.get(name, name)
            other = published.setdefault(out, name)
            if other != name:
                kinds = (f"both {available[other].type} and {available[name].type}"
                         if available[other].type != available[name].type else "two streams")
                raise ValueError(f"remap onto {out}: it would carry {kinds} ({other} and {name}); "
                                 f"remap one of them elsewhere or leave it out with --topics")

    def stop(self) -> None:
        self._stop = True

    def _publish_clock(self, bag_ns: int) -> None:
        from rosgraph_msgs.msg import Clock
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(int(bag_ns), 1_000_000_000)
        self._clock_pub.publish(msg)
        self.stats.clock_published += 1

    def _wait_until(self, target: float, bag_at) -> None:
        """Sleep until perf_counter() >= target, publishing /clock on the way."""
        while not self._stop:
            now = time.perf_counter()
            if now >= target:
                return
            if self._clock_pub is not None:
                if now >= self._next_clock:
                    self._publish_clock(bag_at(now))
                    self._next_clock = now + self.clock_period
                time.sleep(max(0.0, min(target, self._next_clock) - now))
            else:
                time.sleep(min(target - now, 0.1))

    def play(self) -> PlayStats:
        """Publish the bag (once, or until :meth:`stop` with loop). Returns the stats."""
        start_ns = self.reader.start_ns
        if start_ns is None:
            return self.stats
        first_ns = start_ns + self.start_offset_ns
        while not self._stop:
            wall0 = time.perf_counter()
            self._next_clock = wall0

            def bag_at(wall, wall0=wall0):
                return first_ns + int((wall - wall0) * self.rate * 1e9)

            for m in self.reader.messages(self.topics):
                if self._stop:
                    break
                if m.log_time_ns < first_ns:
                    continue
                target = wall0 + (m.log_time_ns - first_ns) * 1e-9 / self.rate
                self._wait_until(target, bag_at)
                if self._stop:
                    break
                if self._clock_pub is not None and time.perf_counter() >= self._next_clock:
                    self._publish_clock(m.log_time_ns)
                    self._next_clock += self.clock_period
                self.publishers[m.topic].publish(m.data)
                self.stats.lateness_s.append(time.perf_counter() - target)
                self.stats.published += 1
            self.stats.loops += 1
            if not self.loop:
                break
        return self.stats


def build_parser() -> argparse.ArgumentParser:
    ap = cli_args.ArgumentParser(prog="ros2 run validation play", description=__doc__.split("\n\n")[0])
    ap.add_argument("bag", help="bag directory (metadata.yaml + .mcap) or an .mcap file")
    ap.add_argument("--rate", type=cli_args.finite_float(0.0, MAX_RATE, lo_open=True), default=1.0,
                    help=f"playback speed multiple, (0, {MAX_RATE:g}] (default 1)")
    ap.add_argument("--loop", action="store_true", help="repeat until interrupted")
    ap.add_argument("--clock", type=cli_args.finite_float(0.0, MAX_CLOCK_HZ, unit="Hz"), nargs="?", const=100.0,
                    default=0.0, metavar="HZ",
                    help=f"publish /clock at HZ, [0, {MAX_CLOCK_HZ:g}] (default 100 when given) for use_sim_time")
    ap.add_argument("--topics", nargs="+", default=None, help="only these topics")
    ap.add_argument("--remap", nargs="+", default=[], metavar="OLD:=NEW",
                    help="publish OLD as NEW (also: --ros-args -r OLD:=NEW)")
    ap.add_argument("--start-offset", type=cli_args.duration_s(MAX_SECONDS, allow_zero=True), default=0.0,
                    metavar="S", help="skip the first S seconds of the bag")
    ap.add_argument("--delay", type=cli_args.duration_s(MAX_DELAY_S, allow_zero=True), default=0.0, metavar="S",
                    help=f"wait S seconds, [0, {MAX_DELAY_S:g}], before playing (lets subscribers discover "
                         f"the publishers)")
    return ap


def _play(args) -> int:
    import rclpy

    from marcha_common.ros_startup import default_environment, init_ros, split_ros_args
    # Our own arguments are those before --ros-args: `--remap /a:=/b` never reaches rcl,
    # which would take `/a:=/b` as a (deprecated) remap rule of its own.
    argv, ros_argv = split_ros_args(sys.argv if args is None else args)
    opts = build_parser().parse_args(argv)
    remap = parse_remaps(opts.remap)
    reader = BagReader(opts.bag)
    default_environment()
    init_ros(ros_argv, signal_handlers=False)    # Ctrl-C: KeyboardInterrupt here, publishers closed in order
    node = None
    try:
        node = rclpy.create_node("player")
        player = BagPlayer(node, reader, rate=opts.rate, loop=opts.loop, topics=opts.topics, remap=remap,
                           clock_hz=opts.clock, start_offset_s=opts.start_offset)
        node.get_logger().info(f"playing {opts.bag}: {len(player.topics)} topics, "
                               f"{reader.message_count} messages, rate {opts.rate}x"
                               f"{', loop' if opts.loop else ''}{', /clock' if opts.clock else ''}")
        if opts.delay > 0:
            time.sleep(opts.delay)
        stats = player.play()
        j = stats.jitter_summary()
        node.get_logger().info(f"published {stats.published} messages; lateness mean {j['mean_ms']:.2f} ms, "
                               f"p99 {j['p99_ms']:.2f} ms, max {j['max_ms']:.2f} ms")
        time.sleep(0.5)  # let reliable readers acknowledge the last messages before the writers go
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return 0


def main(args=None):
    cli_args.run_cli(_play, args, expected=(BagError, ValueError))

if __name__ == "__main__":
    main()
