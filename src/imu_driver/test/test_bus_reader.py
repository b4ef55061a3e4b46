"""imu_driver.canbus.BusReader: one receive thread per bus, frames dispatched by filter,
over python-can's real virtual bus."""
import threading
import time
import uuid

import can

from imu_driver import canbus
from imu_driver.firmware import marcha_codec as codec


def _board_filters(board_id):
    return [{"can_id": board_id, "can_mask": 0x00F, "extended": False},
            {"can_id": codec.ID_SYNC, "can_mask": 0x7FF, "extended": False}]


class _Listener:
    def __init__(self, fail_on=None):
        self.frames, self.states, self.errors = [], [], []
        self.fail_on = fail_on
        self.event = threading.Event()

    def on_frame(self, msg):
        if msg.arbitration_id == self.fail_on:
            raise RuntimeError("listener bug")
        self.frames.append(msg.arbitration_id)
        self.event.set()

    def on_state(self, state, reason):
        self.states.append(state)

    def on_error(self, exc):
        self.errors.append(exc)


def _wait(pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)
    return pred()


def test_filters_match_follows_python_can_semantics():
    f = _board_filters(2)
    assert canbus.filters_match(f, codec.accel_id(2), False)
    assert canbus.filters_match(f, codec.ID_SYNC, False)
    assert not canbus.filters_match(f, codec.accel_id(3), False)
    assert not canbus.filters_match(f, codec.accel_id(2), True)       # extended id refused
    assert canbus.filters_match(None, 0x123, False) and canbus.filters_match([], 0x123, True)


def test_shared_reader_dispatches_by_board_and_survives_a_listener_bug():
    channel = f"br-{uuid.uuid4().hex[:8]}"
    a, b = _Listener(fail_on=codec.accel_id(2)), _Listener()
    ra = canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(2), a.on_frame, a.on_state,
                              a.on_error)
    rb = canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(3), b.on_frame, b.on_state,
                              b.on_error)
    assert ra is rb                                  # one reader, one thread, for the channel
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        assert _wait(lambda: a.states == ["up"] and b.states == ["up"])
        for cid in (codec.accel_id(2), codec.gyro_id(2), codec.accel_id(3), codec.ID_SYNC, codec.accel_id(4)):
            tx.send(can.Message(arbitration_id=cid, data=b"\x00" * 8, is_extended_id=False))
        assert _wait(lambda: len(b.frames) == 2 and len(a.frames) == 2)
        time.sleep(0.1)
        assert a.frames == [codec.gyro_id(2), codec.ID_SYNC]               # its accel frame raised
        assert len(a.errors) == 1 and isinstance(a.errors[0], RuntimeError)
        assert b.frames == [codec.accel_id(3), codec.ID_SYNC]              # board 4's frame went nowhere
        # The adapter is pulled out: every listener hears it, and the reader comes back by itself.
        assert canbus.unplug_virtual(channel, 0.15, keep=(tx,)) == 1
        assert _wait(lambda: "down" in b.states and b.states[-1] == "up" and a.states[-1] == "up")
    finally:
        canbus.release_reader(ra, a.on_frame)
        assert ra._thread.is_alive()                  # noqa: SLF001 - b still listens
        canbus.release_reader(rb, b.on_frame)
        assert not ra._thread.is_alive()              # noqa: SLF001 - the last one stopped it
        tx.shutdown()


def test_unshared_readers_are_separate():
    channel = f"br-{uuid.uuid4().hex[:8]}"
    a, b = _Listener(), _Listener()
    ra = canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(2), a.on_frame, a.on_state,
                              a.on_error, shared=False)
    rb = canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(2), b.on_frame, b.on_state,
                              b.on_error, shared=False)
    try:
        assert ra is not rb
        assert _wait(lambda: a.states == ["up"] and b.states == ["up"])
        tx = can.Bus(interface="virtual", channel=channel)
        tx.send(can.Message(arbitration_id=codec.accel_id(2), data=b"\x00" * 8, is_extended_id=False))
        assert _wait(lambda: a.frames and b.frames)
        tx.shutdown()
    finally:
        canbus.release_reader(ra, a.on_frame)
        canbus.release_reader(rb, b.on_frame)


def test_a_wake_up_asked_for_runs_every_listeners_idle_check_once_the_queue_is_empty():
    channel = f"br-{uuid.uuid4().hex[:8]}"
    reader_box = []
    idle_calls = []          # (now passed, frames the asking listener had handled by then)

    class Asking(_Listener):
        def on_frame(self, msg):
            super().on_frame(msg)
            if msg.arbitration_id == codec.ID_SYNC:
                reader_box[0].wake_by(time.time() + 0.03)     # a SYNC window closing in 30 ms

        def on_idle(self, now):
            idle_calls.append((now, len(self.frames)))
            return None

    a, other = Asking(), _Listener()
    other_idle = []
    ra = canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(2), a.on_frame, a.on_state,
                              a.on_error, on_idle=a.on_idle)
    reader_box.append(ra)
    canbus.attach_reader("virtual", channel, 1000000, 0.05, 0.2, _board_filters(3), other.on_frame,
                         other.on_state, other.on_error, on_idle=lambda now: other_idle.append(now))
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        assert _wait(lambda: a.states == ["up"])
        time.sleep(0.2)
        assert idle_calls == [] and other_idle == []          # nobody asked: no idle checks
        t_sync = time.time()
        tx.send(can.Message(arbitration_id=codec.ID_SYNC, data=codec.encode_sync(1), is_extended_id=False))
        # Frames keep coming for 20 ms: the check waits for them, then for the time asked.
        for _ in range(4):
            time.sleep(0.005)
            tx.send(can.Message(arbitration_id=codec.accel_id(2), data=b"\x00" * 8, is_extended_id=False))
        assert _wait(lambda: idle_calls and other_idle, timeout=1.0)
        time.sleep(0.2)
        (now, handled), = idle_calls                          # once, not again without a new request
        assert now >= t_sync + 0.03 and handled == 5          # after the time asked, every frame handled
        assert len(other_idle) == 1                           # every listener's check runs
    finally:
        canbus.release_reader(ra, a.on_frame)
        canbus.release_reader(ra, other.on_frame)
        tx.shutdown()
