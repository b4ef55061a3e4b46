"""Host side of the CAN protocol for one board: frame assembly, counters, scaling,
covariances; the sample-counter → host-time mapping is :mod:`imu_driver.sample_clock`.
No rclpy, no ``*_msgs``.

Units: accelerations in m/s² (specific force, +g up at rest), angular rates in
rad/s, times in seconds of the host's wall clock (``time.time()`` base, which is the
ROS system clock), sensor frame as printed on the MPU-6050.
"""
from __future__ import annotations

import math

import numpy as np

from imu_driver.firmware import marcha_codec as codec
from imu_driver.firmware import mpu6050
from imu_driver.sample_clock import SampleClock

G = 9.80665
# MPU-6050 datasheet (PS-MPU-6000A rev 3.4), typical values.
ACCEL_NOISE_PSD_G_PER_SQRT_HZ = 400e-6
GYRO_NOISE_PSD_DPS_PER_SQRT_HZ = 0.005
# Uncalibrated: initial tolerances, taken as 2 sigma (datasheet gives them as ranges).
ACCEL_ZERO_G_TOLERANCE_G = 0.08         # ±50 mg x/y, ±80 mg z: the larger for all axes
ACCEL_SENSITIVITY_TOLERANCE = 0.03      # ±3 %
GYRO_ZRO_TOLERANCE_DPS = 20.0           # ±20 °/s at 25 °C


def nominal_scales(accel_range_g: int, gyro_range_dps: int):
    """(m/s² per count, rad/s per count) for the full-scale settings (datasheet sensitivities)."""
    return G / mpu6050.ACCEL_LSB_PER_G[accel_range_g], math.radians(1.0 / mpu6050.GYRO_LSB_PER_DPS[gyro_range_dps])


def noise_variances(accel_range_g: int, gyro_range_dps: int, dlpf_cfg: int, calibrated: bool,
                    accel_residual_std: float | None = None, gyro_residual_std: float | None = None):
    """Per-axis variances (accel (m/s²)², gyro (rad/s)²) of one sample.

    White noise from the datasheet PSD over the DLPF's noise bandwidth (first-order
    approximation: π/2 × the -3 dB bandwidth), plus quantisation; without a sensor
    calibration the offset/sensitivity tolerances are added (they are not white, but
    a consumer must not trust the raw values more than that).
    """
    bw_a, bw_g = mpu6050.DLPF_BANDWIDTH_HZ[dlpf_cfg]
    sa, sg = nominal_scales(accel_range_g, gyro_range_dps)
    var_a = (ACCEL_NOISE_PSD_G_PER_SQRT_HZ * G) ** 2 * bw_a * math.pi / 2 + sa ** 2 / 12
    var_g = math.radians(GYRO_NOISE_PSD_DPS_PER_SQRT_HZ) ** 2 * bw_g * math.pi / 2 + sg ** 2 / 12
    if calibrated:
        var_a += (accel_residual_std or 0.0) ** 2
        var_g += (gyro_residual_std or 0.0) ** 2
    else:
        var_a += (ACCEL_ZERO_G_TOLERANCE_G * G / 2) ** 2 + (ACCEL_SENSITIVITY_TOLERANCE * G / 2) ** 2
        var_g += math.radians(GYRO_ZRO_TOLERANCE_DPS / 2) ** 2
    return var_a, var_g


class Sample:
    """One assembled sample: counter index, stamp (s, host clock: SYNC time minus the DLPF
    delay when compensated), raw counts, SI values, and ``first_rx_s``: the receive time
    (s, host clock) of its first data frame, where the latency benchmark starts counting."""

    __slots__ = ("index", "stamp_s", "accel_counts", "gyro_counts", "accel", "gyro",
                 "accel_var", "gyro_var", "saturated", "first_rx_s")

    def __init__(self, index, stamp_s, accel_counts, gyro_counts, accel, gyro, accel_var, gyro_var, saturated,
                 first_rx_s=math.nan):
        self.first_rx_s = first_rx_s
        self.index = index
        self.stamp_s = stamp_s
        self.accel_counts = accel_counts
        self.gyro_counts = gyro_counts
        self.accel = accel
        self.gyro = gyro
        self.accel_var = accel_var
        self.gyro_var = gyro_var
        self.saturated = saturated


COUNTER_NAMES = ("frames", "samples", "dropped_samples", "duplicates", "out_of_order", "malformed_frames",
                 "unknown_ids", "orphan_accel", "orphan_gyro", "saturated_samples", "waiting_for_config",
                 "sync_frames", "heartbeats", "rig_restarts", "other_board_frames",
                 "missed_sync_window", "after_sync_window", "sync_overdue", "sync_after_due")


class _RecentMax:
    """The largest value noted over the last ``memory_s`` (s, host clock), in 1 s buckets."""
    __slots__ = ("now", "bucket_end", "past", "memory")

    def __init__(self, memory_s: float):
        self.now, self.bucket_end, self.past, self.memory = 0.0, None, [], int(memory_s)

    def note(self, value: float, t_s: float) -> None:
        if self.bucket_end is None or t_s >= self.bucket_end:
            if self.bucket_end is not None:
                self.past.append(self.now)
                del self.past[:-self.memory]
            self.now, self.bucket_end = 0.0, t_s + 1.0
        if value > self.now:
            self.now = value

    def max(self) -> float:
        return max(self.now, max(self.past, default=0.0))


class MissedSample:
    """A sample the board owed for a SYNC and did not complete within the SYNC window:
    ``index`` (SYNC counter) and ``stamp_s`` (s, host clock), the stamp it would have had.
    ``no_sync``: the SYNC itself did not come by its time (:meth:`BoardStream.sync_wait_s`):
    no board sampled, so nothing is owed yet; a late SYNC still brings the samples."""
    __slots__ = ("index", "stamp_s", "no_sync")

    def __init__(self, index: int, stamp_s: float, no_sync: bool = False):
        self.index = index
        self.stamp_s = stamp_s
        self.no_sync = no_sync

    def __repr__(self):
        return f"MissedSample(index={self.index}, stamp_s={self.stamp_s:.6f}, no_sync={self.no_sync})"


# Automatic SYNC window (``sync_window_s`` 0): the time after a SYNC arrived by which the
# board's sample must be complete. Twice the longest SYNC -> sample delay of the last few
# seconds plus a margin (the frames wait for bus arbitration behind the other boards', a
# fixed order on a real bus), at least half a sample period (a simulated rig on a loaded
# host sends a burst late; a real board's frames come within ~2 ms at 1 Mbit/s), at most
# two periods (a board further behind than that is missing however busy the bus).
_WINDOW_DELAY_FACTOR = 2.0
_WINDOW_MARGIN_S = 0.0005
_WINDOW_MIN_PERIODS = 0.5
_WINDOW_MAX_PERIODS = 2.0
_WINDOW_MEMORY_S = 5.0        # the delays of this long ago still count
_OWED_MAX = 8                 # SYNCs a silent board can owe at once (older ones are dropped)
# Automatic SYNC wait (``sync_wait_s`` 0): how long after its time on the SYNC clock's line
# a SYNC may come before it is reported overdue (every board stops without it, so only
# this says so within a period or two). Twice the latest SYNC lateness of the last 30 s
# plus a margin, at least half a period, at most one: a SYNC later than that is missing
# (the boards would be sampling on the next one); one period for the first
# _SYNC_WAIT_WARMUP_S of streaming, while the lateness is not known. A hardware timer's
# SYNC is late by the bus and the host's receive path only; a simulated master is a
# Python thread, late by up to several ms on a loaded host, so the memory is long (a
# false report costs the consumers a status flap, not data: they keep waiting).
_SYNC_WAIT_LATENESS_FACTOR = 2.0
_SYNC_WAIT_MARGIN_S = 0.0005
_SYNC_WAIT_MIN_PERIODS = 0.5
_SYNC_WAIT_MAX_PERIODS = 1.0
_SYNC_LATENESS_MEMORY_S = 30.0
_SYNC_WAIT_WARMUP_S = 5.0

_SAT_HI, _SAT_LO = 32767, -32768
_RECENT = 256


class BoardStream:
    """Decodes and assembles the frames of one board (plus SYNC) into :class:`Sample`.

    ``handle(can_id, data, rx_time_s)`` never raises for bad input: every problem is
    counted in :attr:`counters` (keys :data:`COUNTER_NAMES`) and the frame dropped.
    Samples are returned in strictly increasing ``index``; a missing index is a
    dropped sample. Until the board's CONFIG or STATUS frame told the ranges, samples
    are not published (``waiting_for_config``): scaling with guessed ranges would give
    values that look valid and are not.

    SYNC window: once the board streams, each SYNC makes it owe that sample within
    :meth:`sync_window_s` of the SYNC's receive time. :meth:`missed` returns those it
    did not complete in time (or skipped: a later one came first), for consumers to
    stop waiting for them; only the first of a run of misses, until the board sends
    again. A sample that completes after its window is still returned, and counted
    (``after_sync_window``). ``sync_window_s`` (s): 0 = automatic (see ``_WINDOW_*``).

    SYNC wait: once the board streams, the next SYNC is expected at its time on the SYNC
    clock's line; one not received :meth:`sync_wait_s` later is returned by :meth:`missed`
    too (``no_sync``, counted ``sync_overdue``), once until a SYNC comes; that SYNC, if it
    is the overdue one itself, is counted ``sync_after_due``. ``sync_wait_s`` (s): 0 =
    automatic (see ``_SYNC_WAIT_*``).
    """

    def __init__(self, board_id: int, expected_rate_hz: float = 100.0, calibration=None, clock=None,
                 compensate_filter_delay: bool = True, sync_clock=None, sync_window_s: float = 0.0,
                 sync_wait_s: float = 0.0):
        codec.check_board_id(board_id)
        for name, value in (("sync_window_s", sync_window_s), ("sync_wait_s", sync_wait_s)):
            if not (value >= 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be >= 0 and finite, got {value!r}")
        self.board_id = board_id
        self.fixed_sync_window_s = sync_window_s
        self.fixed_sync_wait_s = sync_wait_s
        # The DLPF delays the measured signal (datasheet: 4.8 ms at DLPF_CFG 3); stamping
        # sample k at SYNC time minus that delay makes the stamp the time the motion happened.
        self.compensate_filter_delay = compensate_filter_delay
        self.filter_delay_s = 0.0
        self.calibration = calibration
        self.calibration_applied = False
        self.counters = dict.fromkeys(COUNTER_NAMES, 0)
        # The SYNC counter's clock is the bus's (``sync_clock``: shared by the bridges of one
        # process, :class:`SharedSampleClock`); a free-running board (no SYNC) has its own.
        self._own_clock = clock or SampleClock(1.0 / expected_rate_hz)
        self._sync_clock = sync_clock or self._own_clock
        self.expected_rate_hz = expected_rate_hz
        self.accel_range_g = None
        self.gyro_range_dps = None
        self.rate_hz = None
        self.dlpf_cfg = None
        self.config_source = None       # 'config' or 'status'
        self.firmware_version = None
        self.status_flags = 0
        self.board_i2c_errors = 0
        self.board_can_errors = 0
        self._last_board_err = None
        self.last_heartbeat_s = None
        self.events: list = []          # (kind, text) for the node to log (throttled there)
        self._pending_accel: dict = {}
        self._last_index = None          # last published
        self._recent = set()
        self._sync_index = None
        self._scale = None
        self._drift_reported = False
        # SYNC window: index -> (its SYNC's receive time, due; host s), the misses ready for
        # missed(), whether a miss is reported (the board completed a sample since the last
        # one), the indices reported missed lately, and the largest recent delays of a
        # sample after its SYNC.
        self._owed: dict = {}
        self._missed: list = []
        self._report_misses = True
        self._reported_missed: set = set()
        self._sample_delay = _RecentMax(_WINDOW_MEMORY_S)
        # SYNC wait: (index, host s) by which the next SYNC is due, the index reported
        # overdue (until a SYNC comes), the largest recent SYNC lateness past the line.
        self._sync_due = None
        self._sync_overdue_index = None
        self._sync_lateness = _RecentMax(_SYNC_LATENESS_MEMORY_S)
        self._sync_watch_from_s = None    # first SYNC received while streaming (host s)
        self._sync_lateness_known = False  # _SYNC_WAIT_WARMUP_S of SYNCs seen since

    @property
    def sync_heard(self) -> bool:
        """True once a SYNC frame was received (the board is not free-running)."""
        return self._sync_index is not None

    @property
    def clock(self):
        """The clock stamping this board's samples: the SYNC clock once SYNC was heard."""
        return self._sync_clock if self._sync_index is not None else self._own_clock

    # --- configuration ---------------------------------------------------------------
    def _set_ranges(self, accel_range_g, gyro_range_dps, rate_hz, dlpf_cfg, source):
        changed = (accel_range_g, gyro_range_dps, rate_hz) != (self.accel_range_g, self.gyro_range_dps, self.rate_hz)
        if changed and self.accel_range_g is not None:
            self.events.append(("reconfigured", f"board {self.board_id} now reports ±{accel_range_g} g, "
                                f"±{gyro_range_dps} °/s, {rate_hz} Hz"))
        if changed or self.dlpf_cfg is None:
            self.accel_range_g, self.gyro_range_dps, self.rate_hz = accel_range_g, gyro_range_dps, rate_hz
            self.dlpf_cfg = dlpf_cfg if dlpf_cfg is not None else mpu6050.dlpf_for_rate(rate_hz)
            self.config_source = source
            self._update_scaling()
            for clock in {id(self._own_clock): self._own_clock, id(self._sync_clock): self._sync_clock}.values():
                if abs(1.0 / rate_hz - clock.nominal_period_s) > 1e-9:
                    clock.reset(1.0 / rate_hz)
        elif source == "config" and dlpf_cfg != self.dlpf_cfg:
            self.dlpf_cfg = dlpf_cfg
            self.config_source = source
            self._update_scaling()

    def _update_scaling(self):
        cal = self.calibration
        usable = (cal is not None and cal.accel_range_g == self.accel_range_g
                  and cal.gyro_range_dps == self.gyro_range_dps)
        if cal is not None and not usable:
            self.events.append(("calibration_mismatch",
                                f"calibration {cal.source} was made at "
                                f"±{cal.accel_range_g} g/±{cal.gyro_range_dps} °/s "
                                f"but the board runs ±{self.accel_range_g} g/±{self.gyro_range_dps} °/s: not applied"))
        self.calibration_applied = usable
        if self.compensate_filter_delay:
            self.filter_delay_s = sum(mpu6050.DLPF_DELAY_MS[self.dlpf_cfg]) / 2 * 1e-3
        sa, sg = nominal_scales(self.accel_range_g, self.gyro_range_dps)
        var_a, var_g = noise_variances(self.accel_range_g, self.gyro_range_dps, self.dlpf_cfg, usable,
                                       cal.accel_residual_std_mps2 if usable else None,
                                       cal.gyro_residual_std_radps if usable else None)
        sat_var_a = (self.accel_range_g * G) ** 2
        sat_var_g = math.radians(self.gyro_range_dps) ** 2
        self._scale = (sa, sg, var_a, var_g, sat_var_a, sat_var_g)

    # --- frames --------------------------------------------------------------------------
    def _index_of(self, seq16):
        ref = self._sync_index if self._sync_index is not None else self._last_index
        return seq16 if ref is None else codec.unwrap16(seq16, ref)

    def handle(self, can_id: int, data, rx_time_s: float):
        c = self.counters
        c["frames"] += 1
        try:
            frame = codec.decode(can_id, bytes(data))
        except codec.DecodeError as exc:
            if str(exc).startswith("unknown id"):
                c["unknown_ids"] += 1
            else:
                c["malformed_frames"] += 1
            return None
        kind, board = frame[0], frame[1]
        if kind == codec.KIND_SYNC:
            return self._on_sync(frame[2], rx_time_s)
        if board != self.board_id:
            c["other_board_frames"] += 1
            return None
        if kind == codec.KIND_ACCEL or kind == codec.KIND_GYRO:
            index = self._fresh_index(frame)
            if index is None:
                return None
            on_data = self._on_accel if kind == codec.KIND_ACCEL else self._on_gyro
            return on_data(index, frame, rx_time_s)
        if kind == codec.KIND_CONFIG:
            _, _, _ver, a_rng, g_rng, rate, dlpf, _flags = frame
            self._set_ranges(a_rng, g_rng, rate, dlpf, "config")
            return None
        # STATUS
        _, _, major, minor, a_rng, g_rng, flags, rate, i2c_err, can_err = frame
        c["heartbeats"] += 1
        self.last_heartbeat_s = rx_time_s
        self.firmware_version = f"{major}.{minor}"
        self.status_flags = flags
        if self._last_board_err is not None:
            self.board_i2c_errors += (i2c_err - self._last_board_err[0]) & 0xFFFF
            self.board_can_errors += (can_err - self._last_board_err[1]) & 0xFFFF
        else:
            self.board_i2c_errors, self.board_can_errors = i2c_err, can_err
        self._last_board_err = (i2c_err, can_err)
        if self.config_source != "config":
            self._set_ranges(a_rng, g_rng, rate, None, "status")
        return None

    def _on_sync(self, counter30, rx_time_s):
        self.counters["sync_frames"] += 1
        mask, half = codec.SYNC_COUNTER_MASK, (codec.SYNC_COUNTER_MASK + 1) // 2
        if self._sync_index is None:
            index = counter30
        else:
            index = self._sync_index + ((counter30 - self._sync_index) & mask)
            back = (self._sync_index - counter30) & mask
            if 0 < back < half and back > 2 * max(self.rate_hz or self.expected_rate_hz, 1):
                # The counter went back by more than ~2 s: the main board restarted.
                self.counters["rig_restarts"] += 1
                self.events.append(("rig_restart", f"SYNC counter went back to {counter30}: rig restarted"))
                self._pending_accel.clear()
                self._last_index = None
                self._recent.clear()
                self._owed.clear()
                self._reported_missed.clear()
                self._sync_due = self._sync_overdue_index = self._sync_watch_from_s = None
                self._sync_lateness_known = False
                self._sync_clock.restart(counter30)
                self._sync_index = None
                index = counter30
            elif 0 < back < half:
                self.counters["out_of_order"] += 1
                return None
        newest = self._sync_index is None or index > self._sync_index   # not a repeat
        self._sync_index = max(index, self._sync_index or index)
        clock = self._sync_clock
        clock.observe(index, rx_time_s)
        if self._sync_overdue_index is not None:
            if index == self._sync_overdue_index:
                self.counters["sync_after_due"] += 1    # reported overdue, came after all
            self._sync_overdue_index = None
        streaming = self._last_index is not None and self._scale is not None
        if streaming and newest and math.isfinite(rx_time_s):
            line = clock.expected_rx_s(index)
            if line is not None:
                self._sync_lateness.note(rx_time_s - line, rx_time_s)
            if self._sync_watch_from_s is None:
                self._sync_watch_from_s = rx_time_s
            self._sync_lateness_known = rx_time_s - self._sync_watch_from_s >= _SYNC_WAIT_WARMUP_S
            # The next SYNC is due at its time on the line (never before this one came).
            nxt = clock.expected_rx_s(index + 1)
            nxt = rx_time_s + clock.nominal_period_s if nxt is None else max(nxt, rx_time_s)
            self._sync_due = (index + 1, nxt + self.sync_wait_s())
        if streaming and index > self._last_index and index not in self._owed:
            # Streaming: the board owes this sample within the window.
            self._owed[index] = (rx_time_s, rx_time_s + self.sync_window_s())
            while len(self._owed) > _OWED_MAX:
                del self._owed[min(self._owed)]
        problem = self._sync_clock.drift_problem()
        if bool(problem) != self._drift_reported:
            self._drift_reported = bool(problem)
            self.events.append(("clock_drift", problem or f"sample clock back within ±"
                                f"{self._sync_clock.plausible_drift_ppm:.0f} ppm "
                                f"({self._sync_clock.drift_ppm:+.0f} ppm)"))
        return None

    def _seen(self, index):
        return self._last_index is not None and index <= self._last_index

    def _fresh_index(self, frame):
        """The sample index of a data ``frame``, or None (counted) when it was seen already or comes too late."""
        index = self._index_of(frame[2])
        if self._seen(index):
            self.counters["duplicates" if index in self._recent else "out_of_order"] += 1
            return None
        return index

    def _on_accel(self, index, frame, rx_time_s):
        c = self.counters
        if index in self._pending_accel:
            c["duplicates"] += 1
            return None
        if self._sync_index is None:
            self._own_clock.observe(index, rx_time_s)   # free-running (no SYNC): the board's own clock
        self._pending_accel[index] = ((frame[3], frame[4], frame[5]), rx_time_s)
        if len(self._pending_accel) > 4:
            for old in sorted(self._pending_accel)[:-4]:
                del self._pending_accel[old]
                c["orphan_accel"] += 1
        return None

    def _on_gyro(self, index, frame, rx_time_s):
        c = self.counters
        pending = self._pending_accel.pop(index, None)
        if pending is None:
            c["orphan_gyro"] += 1
            return None
        accel, accel_rx_s = pending
        for old in [k for k in self._pending_accel if k < index]:
            del self._pending_accel[old]
            c["orphan_accel"] += 1
        if self._scale is None:
            c["waiting_for_config"] += 1
            return None
        gyro = (frame[3], frame[4], frame[5])
        if self._last_index is not None and index > self._last_index + 1:
            c["dropped_samples"] += index - self._last_index - 1
        self._last_index = index
        self._recent.add(index)
        if len(self._recent) > _RECENT:
            self._recent = {k for k in self._recent if k > index - _RECENT // 2}
        c["samples"] += 1
        self._sample_completed(index, rx_time_s)
        return self._convert(index, accel, gyro, accel_rx_s)

    # --- SYNC window -------------------------------------------------------------------------
    def sync_window_s(self) -> float:
        """The SYNC window in use (s): the fixed ``sync_window_s``, or automatic
        (``_WINDOW_*``, from how long after their SYNC samples completed lately)."""
        if self.fixed_sync_window_s:
            return self.fixed_sync_window_s
        period = self._sync_clock.nominal_period_s
        wanted = _WINDOW_DELAY_FACTOR * self._sample_delay.max() + _WINDOW_MARGIN_S
        return min(_WINDOW_MAX_PERIODS * period, max(_WINDOW_MIN_PERIODS * period, wanted))

    def sync_wait_s(self) -> float:
        """The SYNC wait in use (s): the fixed ``sync_wait_s``, or automatic
        (``_SYNC_WAIT_*``, from how late past the SYNC clock's line SYNCs came lately)."""
        if self.fixed_sync_wait_s:
            return self.fixed_sync_wait_s
        period = self._sync_clock.nominal_period_s
        if not self._sync_lateness_known:
            return _SYNC_WAIT_MAX_PERIODS * period
        wanted = _SYNC_WAIT_LATENESS_FACTOR * self._sync_lateness.max() + _SYNC_WAIT_MARGIN_S
        return min(_SYNC_WAIT_MAX_PERIODS * period, max(_SYNC_WAIT_MIN_PERIODS * period, wanted))

    def _sample_completed(self, index: int, rx_time_s: float) -> None:
        owed = self._owed.pop(index, None)
        if owed is not None and math.isfinite(rx_time_s):
            sync_rx, due = owed
            self._sample_delay.note(rx_time_s - sync_rx, rx_time_s)
            if rx_time_s > due:
                self.counters["after_sync_window"] += 1
        elif index in self._reported_missed:
            self.counters["after_sync_window"] += 1   # reported missed, came after all
            self._reported_missed.discard(index)
        for k in [k for k in self._owed if k < index]:
            # A later sample came first: this one will not (out-of-order ones are dropped).
            del self._owed[k]
            self._miss(k)
        self._report_misses = True

    def _miss(self, index: int) -> None:
        if not self._report_misses:
            return
        self._report_misses = False     # the first miss of a run: consumers then stop waiting
        self.counters["missed_sync_window"] += 1
        self._reported_missed.add(index)
        if len(self._reported_missed) > _RECENT:
            self._reported_missed = {k for k in self._reported_missed if k > index - _RECENT // 2}
        self._missed.append(MissedSample(index, self.clock.stamp(index) - self.filter_delay_s))

    def next_window_end_s(self):
        """The earliest end of a SYNC window still open or of the SYNC wait (s, host
        clock), or None."""
        due = min((due for _, due in self._owed.values()), default=None)
        if self._sync_due is not None and (due is None or self._sync_due[1] < due):
            due = self._sync_due[1]
        return due

    def missed(self, now_s: float):
        """The :class:`MissedSample` s (a tuple) to report by ``now_s`` (s, host clock): the
        board's misses and an overdue SYNC (``no_sync``). Every frame received before
        ``now_s`` must have been handled (call it with a frame's receive time after handling
        it, or with the time a receive found the queue empty)."""
        if self._owed:      # called per frame: nothing built while nothing is owed
            for k in [k for k, (_, due) in self._owed.items() if due <= now_s]:
                del self._owed[k]
                self._miss(k)
        sync_due = self._sync_due
        if sync_due is not None and sync_due[1] <= now_s:
            k = sync_due[0]
            self._sync_due = None
            self._sync_overdue_index = k
            self.counters["sync_overdue"] += 1
            self._missed.append(MissedSample(k, self.clock.stamp(k) - self.filter_delay_s, no_sync=True))
        if not self._missed:
            return ()
        out = tuple(self._missed)
        self._missed.clear()
        return out

    def _convert(self, index, accel_counts, gyro_counts, first_rx_s=math.nan):
        sa, sg, var_a, var_g, sat_var_a, sat_var_g = self._scale
        accel = np.array(accel_counts, dtype=float) * sa
        gyro = np.array(gyro_counts, dtype=float) * sg
        if self.calibration_applied:
            accel, gyro = self.calibration.apply(accel, gyro)
        accel_var = np.full(3, var_a)
        gyro_var = np.full(3, var_g)
        sat = False
        for i in range(3):
            # A clipped axis is not a measurement of the true value: say so in its variance.
            if accel_counts[i] >= _SAT_HI or accel_counts[i] <= _SAT_LO:
                accel_var[i] = sat_var_a
                sat = True
            if gyro_counts[i] >= _SAT_HI or gyro_counts[i] <= _SAT_LO:
                gyro_var[i] = sat_var_g
                sat = True
        if sat:
            self.counters["saturated_samples"] += 1
        return Sample(index, self.clock.stamp(index) - self.filter_delay_s, accel_counts, gyro_counts, accel, gyro,
                      accel_var, gyro_var, sat, first_rx_s)
