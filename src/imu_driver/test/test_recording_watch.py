"""RecordingWatch: the recording verdict from successive subscriber snapshots (plain, no rclpy)."""
import pytest

from imu_driver.recording_watch import (NEVER, NOT_RECORDED, OFF, OK, RECORDED, RESTARTED, WARN, RecordingWatch,
                                        node_fqn)

EKF = ("/pelvis/ekf_node", "e1")
REC = ("/recorder", "r1")


def test_recorded_while_a_recorder_subscribes_then_warns_when_it_is_gone_then_recovers():
    w = RecordingWatch()
    s = w.update(0.0, [EKF])
    assert (s.level, s.state) == (OK, NEVER) and "not recorded" in s.message
    s = w.update(1.0, [EKF, REC])
    assert (s.level, s.state, s.message, s.recorders) == (OK, RECORDED, "recorded by /recorder", ("/recorder",))
    s = w.update(2.0, [EKF])
    assert (s.level, s.state) == (WARN, NOT_RECORDED)
    assert "recorder /recorder" in s.message and "not recorded for 0.0 s" in s.message
    s = w.update(5.5, [EKF])
    assert "not recorded for 3.5 s" in s.message and s.values["recording_interruptions"] == 1
    s = w.update(6.0, [EKF, ("/recorder", "r2")])
    assert (s.level, s.state) == (OK, RECORDED) and s.values["recording_interruptions"] == 1


def test_rosbag2_recorder_in_any_namespace_and_qualified_names_only_exactly():
    w = RecordingWatch()
    assert w.update(0.0, [("/lab/rosbag2_recorder", "x")]).recorders == ("/lab/rosbag2_recorder",)
    w = RecordingWatch(["/lab/rec"])
    assert w.update(0.0, [("/rec", "a"), ("/other/rec", "b")]).state == NEVER
    assert w.update(1.0, [("/lab/rec", "c")]).state == RECORDED
    assert not w.is_recorder("/lab/rec2") and not w.is_recorder("/recorder")


def test_unresolved_node_names_are_not_recorders_until_resolved():
    w = RecordingWatch()
    assert w.update(0.0, [("_NODE_NAMESPACE_UNKNOWN_/_NODE_NAME_UNKNOWN_", "r1")]).state == NEVER
    assert w.update(1.0, [REC]).state == RECORDED


def test_require_recording_warns_before_any_recorder():
    s = RecordingWatch(require_recording=True).update(0.0, [EKF])
    assert s.level == WARN and "not recorded" in s.message and "recorder" in s.message


def test_restart_under_the_same_name_while_the_killed_one_is_still_listed():
    w = RecordingWatch(lease_s=20.0)
    w.update(0.0, [REC])
    # Killed at ~10 s; the new one is listed at 12 s, the dead one until its lease expires.
    s = w.update(12.0, [REC, ("/recorder", "r2")])
    assert (s.level, s.state) == (WARN, RESTARTED)
    assert "recorder /recorder restarted 0.0 s ago" in s.message and "not recorded" in s.message
    s = w.update(15.0, [REC, ("/recorder", "r2")])
    assert s.state == RESTARTED and "restarted 3.0 s ago" in s.message
    s = w.update(29.0, [("/recorder", "r2")])       # the dead one's lease expired
    assert (s.level, s.state) == (OK, RECORDED) and s.values["recording_interruptions"] == 1


def test_two_live_recorders_of_one_name_stop_being_suspected_after_a_lease():
    w = RecordingWatch(lease_s=20.0)
    w.update(0.0, [REC])
    assert w.update(5.0, [REC, ("/recorder", "r2")]).state == RESTARTED
    assert w.update(25.0, [REC, ("/recorder", "r2")]).state == RESTARTED
    s = w.update(25.5, [REC, ("/recorder", "r2")])
    assert (s.level, s.state) == (OK, RECORDED)
    # Both alive: one of them stopping leaves the session recorded.
    assert w.update(30.0, [("/recorder", "r2")]).state == RECORDED


def test_two_subscriptions_appearing_together_are_one_recorder_not_a_restart():
    w = RecordingWatch()
    assert w.update(0.0, [REC, ("/recorder", "r2")]).state == RECORDED


def test_another_recorder_taking_over_keeps_the_session_recorded():
    w = RecordingWatch()
    w.update(0.0, [REC])
    w.update(1.0, [REC, ("/rosbag2_recorder", "b1")])
    s = w.update(2.0, [("/rosbag2_recorder", "b1")])
    assert (s.level, s.state, s.recorders) == (OK, RECORDED, ("/rosbag2_recorder",))


def test_off_when_no_recorder_names_and_bad_names_refused():
    assert RecordingWatch([]).update(0.0, [REC]).state == OFF
    for bad in ("", "a b", "lab/rec", "/lab/"):
        with pytest.raises(ValueError):
            RecordingWatch([bad])


def test_node_fqn():
    assert node_fqn("/", "recorder") == "/recorder"
    assert node_fqn("/lab", "recorder") == "/lab/recorder"


def test_a_recorder_whose_heartbeat_stopped_is_not_recording_although_still_listed():
    w = RecordingWatch()
    assert w.update(0.0, [EKF, REC]).state == RECORDED
    s = w.update(1.0, [EKF, REC], silent={"/recorder"})
    assert (s.level, s.state) == (WARN, NOT_RECORDED)
    assert "recorder /recorder stopped its heartbeat" in s.message and "not recorded for 0.0 s" in s.message
    # Its subscription leaves the graph at the DDS lease: still not recorded, same start.
    s = w.update(20.0, [EKF])
    assert s.state == NOT_RECORDED and "not recorded for 19.0 s" in s.message
    assert s.values["recording_interruptions"] == 1
    # A stalled (not killed) recorder whose heartbeat resumes records again.
    w = RecordingWatch()
    w.update(0.0, [REC])
    assert w.update(1.0, [REC], silent={"/recorder"}).state == NOT_RECORDED
    s = w.update(2.0, [REC])
    assert (s.level, s.state) == (OK, RECORDED) and s.values["recording_interruptions"] == 1


def test_another_recorder_keeps_the_topic_recorded_when_one_heartbeat_stops():
    w = RecordingWatch()
    both = [REC, ("/rosbag2_recorder", "b1")]
    assert w.update(0.0, both).recorders == ("/recorder", "/rosbag2_recorder")
    s = w.update(1.0, both, silent={"/recorder"})
    assert (s.level, s.state, s.recorders) == (OK, RECORDED, ("/rosbag2_recorder",))
