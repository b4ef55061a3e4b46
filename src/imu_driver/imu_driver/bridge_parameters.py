"""The ``can_bridge`` node's parameters: names, defaults, descriptions, ranges (no rclpy).

:class:`imu_driver.can_bridge_node.CanBridgeNode` declares them with
:func:`marcha_common.parameters.declare_parameters`, which refuses a value out of range at start-up.
"""
from __future__ import annotations

from imu_driver import canbus
from imu_driver.firmware import marcha_codec as codec
from imu_driver.recording_watch import DEFAULT_RECORDER_NODES
from marcha_common.parameters import ParameterSpec

__all__ = ["PARAMETERS"]

# The bridge's parameters: (name, default (gives the type), description, range or choices,
# read-only). Read-only ones are structural: rclpy refuses a change at run time.
PARAMETERS = (
    ParameterSpec("board_id", 1, "Board id on the CAN bus (board_config.BOARD_ID).",
                  min_value=codec.BOARD_ID_MIN, max_value=codec.BOARD_ID_MAX),
    ParameterSpec("segment", "", "Segment this board is strapped to; empty = the namespace."),
    ParameterSpec("interface", "virtual", "python-can interface.", choices=canbus.VALID_INTERFACES),
    ParameterSpec("channel", "marcha", "python-can channel (can0, a virtual channel name, ...)."),
    ParameterSpec("bitrate", codec.BITRATE, "Bus bitrate, bit/s (ignored by socketcan).",
                  min_value=10000, max_value=1000000),
    ParameterSpec("expected_rate_hz", 100.0, "Sample rate the rig should stream at, Hz (diagnostics reference; "
                  "the board's CONFIG frame sets the scaling).", min_value=1.0, max_value=1000.0, read_only=False),
    ParameterSpec("sensor_calibration_file", "", "Per-board sensor calibration YAML (schema in docs/protocol.md); "
                  "empty = nominal datasheet scale and larger covariance."),
    ParameterSpec("timestamp_source", "auto", "Receive time fed to the sample clock: 'auto' = the interface's "
                  "frame timestamp when it is host epoch time (socketcan, virtual), else the time the frame was "
                  "read; 'receive' = always the time the frame was read.", choices=("auto", "receive")),
    ParameterSpec("compensate_filter_delay", True, "Stamp = SYNC time minus the MPU-6050 DLPF delay of the board's "
                  "DLPF setting (datasheet; 4.85 ms at 100 Hz), i.e. the time the motion happened."),
    ParameterSpec("rate_warn_fraction", 0.95, "WARN when the measured rate is below this fraction of "
                  "expected_rate_hz.", min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("rate_error_fraction", 0.5, "ERROR when the measured rate is below this fraction.",
                  min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("drop_error_fraction", 0.05, "ERROR when more than this fraction of samples was dropped in a "
                  "period.", min_value=0.0, max_value=1.0, read_only=False),
    ParameterSpec("heartbeat_timeout_s", 3.0, "ERROR when no STATUS frame arrived for this long, s.",
                  min_value=0.5, max_value=60.0, read_only=False),
    ParameterSpec("share_sync_clock", True, "Bridges composed in one process on the same interface and channel "
                  "share one SYNC counter -> ROS time mapping, so every board's sample of one SYNC gets the same "
                  "stamp (each bridge's receive thread reads a frame at a different instant)."),
    ParameterSpec("share_bus_reader", True, "Bridges composed in one process on the same interface and channel "
                  "read the bus with one receive thread, each taking its board's frames and SYNC (one wake-up "
                  "per frame instead of one per bridge)."),
    ParameterSpec("sync_window_s", 0.0, "Time after a SYNC (s) by which the board's sample must be complete, else "
                  "it is reported missed on imu/missed (the first of a run of misses) so the joint angles stop "
                  "waiting for it. 0: automatic, 2 x the longest SYNC-to-sample delay of the last 5 s + 0.5 ms, "
                  "within 0.5-2 sample periods.", min_value=0.0, max_value=1.0),
    ParameterSpec("sync_wait_s", 0.0, "Time after its time on the SYNC clock (s) by which the next SYNC must come, "
                  "else it is reported on imu/missed with frame_id 'no_sync' (no board sampled; consumers keep "
                  "waiting, a late SYNC brings the samples). 0: automatic, 2 x the latest SYNC lateness of the "
                  "last 30 s + 0.5 ms, within 0.5-1 sample period.", min_value=0.0, max_value=1.0),
    ParameterSpec("sample_timeout_s", 0.25, "ERROR when no sample arrived for this long (board silent, SYNC "
                  "master down, sensor failed), s.", min_value=0.02, max_value=10.0, read_only=False),
    ParameterSpec("fault_check_period_s", 0.1, "Period of the fault watch, s: a new fault (bus down, no samples, "
                  "bad or missing frames) publishes /diagnostics at once instead of waiting for the next "
                  "diagnostics period.", min_value=0.01, max_value=1.0),
    ParameterSpec("diagnostics_period_s", 1.0, "Diagnostics period, s.", min_value=0.1, max_value=10.0),
    ParameterSpec("reopen_backoff_min_s", 0.2, "First bus reopen delay, s (a shared bus reader keeps the first "
                  "bridge's).", min_value=0.01, max_value=10.0),
    ParameterSpec("reopen_backoff_max_s", 5.0, "Longest bus reopen delay, s (a shared bus reader keeps the first "
                  "bridge's).", min_value=0.1, max_value=60.0),
    ParameterSpec("recorder_nodes", list(DEFAULT_RECORDER_NODES), "Node names of recorders (a bare name matches "
                  "in any namespace, '/ns/name' only that node): the status says 'recorded by ...' while one "
                  "subscribes to imu/data_raw and WARNs 'not recorded' once one was seen and is gone (a killed "
                  "recorder is noticed when its DDS lease expires, ~20 s). [''] = no recording watch."),
    ParameterSpec("require_recording", False, "Also WARN 'not recorded' while no recorder has subscribed yet."),
)
