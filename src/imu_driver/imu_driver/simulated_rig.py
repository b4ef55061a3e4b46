"""A simulated rig of Pyboards on a python-can bus (plain Python, no rclpy).

Every board sends exactly the frames the firmware sends (same codec: CONFIG and
STATUS at boot, SYNC from the main board, ACCEL+GYRO per sample, STATUS at 1 Hz,
CONFIG every 2 s), paced by one thread on absolute deadlines
``t_k = t_start + k / (rate · real_time_factor)`` so the rate never drifts.

The samples come from a :class:`RigSource` (raw int16 counts per segment), built
from the simulated subject (:func:`session_source`, ``imu_driver.simulation``) or
synthetic (:func:`synthetic_source`, for tests that need analytic values).

Faults on demand: random frame loss/duplication/corruption (probabilities), a
board going silent, a bus-off (adapter unplugged, virtual interface), host-side
receive jitter, and exact one-shot faults via :meth:`SimulatedRig.inject`.

Clocks: with SYNC (the default) only the main board's crystal matters
(``clock_ppm``): every board samples on its SYNC. ``sync=False`` is the free-running
mode of the firmware (``board_config.FREE_RUNNING``, the thesis's situation): no
SYNC, each board samples on its own timer, whose crystal is off by
``board_clock_ppm[segment]`` and which started at its own phase and counter, so the
boards' sample instants drift apart and each bridge must track its own board.
:meth:`SimulatedRig.sample_time` gives the true host time of any board's sample.
"""
from __future__ import annotations

import random
import threading
import time

import can
import numpy as np

from imu_driver import canbus
from imu_driver.firmware import marcha_codec as codec
from imu_driver.firmware import mpu6050
from imu_driver.firmware import sampler as fw

G = 9.80665
INJECTABLE = ("skip", "drop_accel", "drop_gyro", "duplicate", "swap", "wrong_dlc", "unknown_id",
              "garbage", "bad_config")


class RigSource:
    """What the boards measure: ``accel_counts``/``gyro_counts`` dict seg -> (N, 3) int16,
    ``rate_hz``, ``phases`` list of (name, start_s, end_s), optional ``session`` (truth)."""

    def __init__(self, accel_counts: dict, gyro_counts: dict, rate_hz: float, phases=(), session=None):
        self.accel_counts = accel_counts
        self.gyro_counts = gyro_counts
        self.rate_hz = float(rate_hz)
        self.phases = list(phases)
        self.session = session
        self.segments = tuple(accel_counts)
        self.n_samples = min(len(v) for v in accel_counts.values())

    def phase_at(self, t_s: float) -> str:
        for name, start, end in self.phases:
            if start <= t_s < end:
                return name
        return "done" if t_s >= self.n_samples / self.rate_hz else "-"


def counts_from_si(accel_mps2, gyro_radps, accel_range_g=8, gyro_range_dps=1000):
    """Nominal-scale int16 counts (saturating) from SI arrays (..., 3)."""
    a = np.rint(np.asarray(accel_mps2) / G * mpu6050.ACCEL_LSB_PER_G[accel_range_g])
    g = np.rint(np.degrees(np.asarray(gyro_radps)) * mpu6050.GYRO_LSB_PER_DPS[gyro_range_dps])
    return (np.clip(a, -32768, 32767).astype(np.int16), np.clip(g, -32768, 32767).astype(np.int16))


def synthetic_source(segments, rate_hz=100.0, duration_s=5.0, accel_range_g=8, gyro_range_dps=1000,
                     gyro_amplitude_radps=1.0, gyro_frequency_hz=1.0):
    """Analytic samples: +1 g on z (at rest, z up), a sine on the gyro's x axis whose phase
    is the sample time (so a consumer can check stamps against values)."""
    n = int(round(duration_s * rate_hz))
    t = np.arange(n) / rate_hz
    acc, gyr = {}, {}
    for i, seg in enumerate(segments):
        accel = np.tile([0.0, 0.0, G], (n, 1))
        gyro = np.zeros((n, 3))
        gyro[:, 0] = gyro_amplitude_radps * np.sin(2 * np.pi * gyro_frequency_hz * t)
        gyro[:, 2] = 0.1 * (i + 1)
        acc[seg], gyr[seg] = counts_from_si(accel, gyro, accel_range_g, gyro_range_dps)
    return RigSource(acc, gyr, rate_hz, [("synthetic", 0.0, n / rate_hz)])


def session_source(segments, rate_hz=100.0, walk_s=30.0, seed=1, accel_range_g=8, gyro_range_dps=1000,
                   realism=None):
    """Samples of the simulated subject (``imu_driver.simulation``) doing the calibration
    protocol and walking, measured by the MPU-6050 model at the given ranges.

    ``realism``: a ``GaitRealism`` (soft tissue, impacts, ...) or None (off)."""
    from imu_driver.simulation import Mpu6050Model, draw_subject, simulate_session
    subject = draw_subject(seed)
    session = simulate_session(subject, rate_hz=rate_hz, segments=tuple(segments), walk_s=walk_s, seed=seed,
                               realism=realism)
    # The DLPF the firmware sets for this rate (mpu6050.dlpf_for_rate), boards on SYNC.
    model = Mpu6050Model(accel_range_g=accel_range_g, gyro_range_dps=gyro_range_dps,
                         dlpf_cfg=mpu6050.dlpf_for_rate(int(round(rate_hz))), sync=True, seed=seed)
    acc, gyr = {}, {}
    for seg in segments:
        a, g = model.measure(session, seg)
        acc[seg], gyr[seg] = np.asarray(a, dtype=np.int16), np.asarray(g, dtype=np.int16)
    phases = [(p.name, p.start_s, p.end_s) for p in session.phases]
    return RigSource(acc, gyr, session.rate_hz, phases, session)


class SimulatedRig:
    """The boards of ``board_ids`` (segment -> board id) on one python-can bus.

    The first segment's board (pelvis by convention) is the SYNC master.
    ``t0_s`` (after :meth:`start`) is the host wall-clock time of sample 0's SYNC
    deadline, the instant bridges map sample 0 to.
    """

    def __init__(self, source: RigSource, board_ids: dict, interface: str = "virtual",
                 channel: str = "marcha", accel_range_g: int = 8, gyro_range_dps: int = 1000,
                 real_time_factor: float = 1.0, jitter_s: float = 0.0, frame_loss: float = 0.0,
                 duplicate_prob: float = 0.0, corrupt_prob: float = 0.0, seed: int = 0,
                 loop: bool = False, start_delay_s: float = 0.2, bus=None, counter_start: int = 0,
                 clock_ppm: float = 0.0, sync: bool = True, board_clock_ppm=None):
        self._check_boards(source, board_ids, real_time_factor)
        self.source = source
        self.board_ids = dict(board_ids)
        self.segments = tuple(board_ids)
        self.interface, self.channel = interface, channel
        self.accel_range_g, self.gyro_range_dps = accel_range_g, gyro_range_dps
        self.rate_hz = source.rate_hz
        self._set_up_clocks(clock_ppm, sync, board_clock_ppm, real_time_factor, seed, counter_start)
        self._counts = self._board_counts(real_time_factor)
        self.real_time_factor = real_time_factor
        self.jitter_s = jitter_s
        self.frame_loss, self.duplicate_prob, self.corrupt_prob = frame_loss, duplicate_prob, corrupt_prob
        self.loop = loop
        self.start_delay_s = start_delay_s
        self.counter_start = counter_start
        self._rng = random.Random(seed)
        self._bus = bus
        self._own_bus = bus is None
        self._init_run_state()
        self.dlpf = mpu6050.dlpf_for_rate(int(round(self.rate_hz)))

    @staticmethod
    def _check_boards(source, board_ids, real_time_factor):
        """Refuse an empty board set, boards without samples, bad or repeated ids, a rate factor ≤ 0."""
        if not board_ids:
            raise ValueError("no boards")
        missing = [s for s in board_ids if s not in source.accel_counts]
        if missing:
            raise ValueError(f"source has no samples for {missing}")
        for b in board_ids.values():
            codec.check_board_id(b)
        if len(set(board_ids.values())) != len(board_ids):
            raise ValueError(f"board ids must be distinct: {board_ids}")
        if real_time_factor <= 0:
            raise ValueError("real_time_factor must be > 0")

    def _set_up_clocks(self, clock_ppm, sync, board_clock_ppm, real_time_factor, seed, counter_start):
        """The main board's timer period and, free-running, each board's period, phase and counter."""
        board_ids = self.board_ids
        source = self.source
        # The main board's crystal: its timer period is off by clock_ppm (the host must track it).
        self.clock_ppm = clock_ppm
        self.period_s = (1.0 + clock_ppm * 1e-6) / (source.rate_hz * real_time_factor)
        self.sync = bool(sync)
        board_clock_ppm = dict(board_clock_ppm or {})
        unknown = [seg for seg in board_clock_ppm if seg not in board_ids]
        if unknown:
            raise ValueError(f"board_clock_ppm names segments without a board: {unknown}")
        if any(abs(v) > 1000 for v in board_clock_ppm.values()):
            raise ValueError(f"board_clock_ppm beyond ±1000 ppm is not a crystal: {board_clock_ppm}")
        self.board_clock_ppm = {seg: float(board_clock_ppm.get(seg, clock_ppm if i == 0 else 0.0))
                                for i, seg in enumerate(board_ids)}
        # Free-running: each board's own timer period, start phase (s after t0) and counter.
        phase_rng = random.Random(seed + 1)
        self.board_period_s = {seg: (1.0 + self.board_clock_ppm[seg] * 1e-6) / (source.rate_hz * real_time_factor)
                               for seg in board_ids}
        self.board_phase_s = {seg: 0.0 if (sync or i == 0) else phase_rng.uniform(0.0, self.board_period_s[seg])
                              for i, seg in enumerate(board_ids)}
        self.board_counter_start = {seg: counter_start if (sync or i == 0) else
                                    (counter_start + phase_rng.randrange(1, 1 << 16)) & codec.SYNC_COUNTER_MASK
                                    for i, seg in enumerate(board_ids)}
        if sync:
            self.period_s = self.board_period_s[self.segments[0]]

    def _board_counts(self, real_time_factor):
        """Each board's ``(accel, gyro)`` int16 counts, at its own sampling instants when free-running."""
        source = self.source
        counts = {seg: (source.accel_counts[seg], source.gyro_counts[seg]) for seg in self.board_ids}
        if not self.sync:
            # The subject moves in host time (session second s at t0 + s / real_time_factor);
            # a free-running board samples that motion at its own instants.
            for seg in self.board_ids:
                n = source.n_samples
                pos = np.clip((self.board_phase_s[seg] + np.arange(n) * self.board_period_s[seg])
                              * real_time_factor * source.rate_hz, 0, n - 1)
                counts[seg] = tuple(self._resample(c[:n], pos) for c in counts[seg])
        return counts

    def _init_run_state(self):
        """The sender thread's state, fault injections and counters, before :meth:`start`."""
        self._thread = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._silent_until: dict = {}
        self._sensor_failed_until: dict = {}
        self._i2c_errors: dict = dict.fromkeys(self.board_ids, 0)
        self._injections: list = []        # [kind, segment]
        self._held: list = []              # frames held back by 'swap'
        self.t0_s = None
        self.sample_index = 0
        self.send_time_monotonic = 0.0    # when the frames being built will be sent (monotonic s)
        self.frames_sent = 0
        self.send_errors = 0
        self.late_deadlines = 0
        self.record_lateness = False      # benchmarks: SYNC send time minus its deadline, s
        self.sync_lateness_s: list = []
        self.finished = threading.Event()

    @staticmethod
    def _resample(counts, pos):
        """int16 counts (N, 3) linearly interpolated at fractional sample positions ``pos``."""
        idx = np.arange(len(counts))
        return np.stack([np.rint(np.interp(pos, idx, counts[:, i].astype(float))) for i in range(3)],
                        axis=1).astype(np.int16)

    # --- control ------------------------------------------------------------------------
    def start(self) -> None:
        if self._bus is None:
            self._bus = canbus.open_bus(self.interface, self.channel)
        self._send = canbus.frame_sender(self._bus)
        self._stop.clear()
        # Deadlines on the wall clock: it is the ROS time base the bridges stamp in and
        # the ground truth is written in (on some hosts it runs measurably off monotonic).
        self.t0_s = time.time() + self.start_delay_s
        self._thread = threading.Thread(target=self._run, name="simulated-rig", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
        if self._own_bus and self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def silence(self, segment: str, duration_s: float) -> None:
        """Board of ``segment`` sends nothing (no samples, no heartbeat) for ``duration_s``.
        Silencing the SYNC master stops every board's samples (they sample on SYNC)."""
        with self._lock:
            self._silent_until[segment] = time.monotonic() + duration_s

    def fail_sensor(self, segment: str, duration_s: float) -> None:
        """The MPU-6050 of ``segment`` stops answering for ``duration_s``: like the firmware,
        the board keeps its heartbeat (sensor-OK flag cleared, I2C errors counting) and
        sends no samples."""
        with self._lock:
            self._sensor_failed_until[segment] = time.monotonic() + duration_s

    def bus_off(self, duration_s: float) -> int:
        """Virtual interface only: every other bus on the channel goes down for ``duration_s``."""
        if self.interface != "virtual":
            raise RuntimeError("bus_off emulation needs the virtual interface")
        return canbus.unplug_virtual(self.channel, duration_s, keep=(self._bus,))

    def inject(self, kind: str, segment: str, count: int = 1) -> None:
        """One-shot faults on the next ``count`` samples of ``segment`` (kinds: INJECTABLE)."""
        if kind not in INJECTABLE:
            raise ValueError(f"unknown fault {kind!r}; one of {INJECTABLE}")
        with self._lock:
            self._injections.extend([[kind, segment]] * count)

    def progress(self):
        """(phase name, seconds of session done, session length s)."""
        n = self.source.n_samples
        k = self.sample_index % n if self.loop else min(self.sample_index, n)
        return self.source.phase_at(k / self.rate_hz), k / self.rate_hz, n / self.rate_hz

    def sample_time(self, segment: str, k):
        """True host wall-clock time (s) of sample ``k`` (0 = the board's first, int or array)
        of ``segment``'s board: SYNC mode ``t0 + k·period`` for every board; free-running
        ``t0 + phase + k·period`` of that board's own timer. Its sample counter is
        ``board_counter_start[segment] + k``."""
        if self.sync:
            return self.t0_s + np.asarray(k) * self.period_s
        return self.t0_s + self.board_phase_s[segment] + np.asarray(k) * self.board_period_s[segment]

    # --- sending ------------------------------------------------------------------------
    def _tx(self, can_id, payload):
        try:
            self._send(can_id, payload)
            self.frames_sent += 1
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1   # bus down or queue full: a real board counts and goes on

    def _board_config(self, seg):
        b = self.board_ids[seg]
        flags = codec.CFG_IMU_PRESENT | (codec.CFG_SYNC_MASTER if seg == self.segments[0] and self.sync else 0)
        if not self.sync:
            flags |= codec.CFG_FREE_RUNNING
        self._tx(codec.config_id(b), codec.encode_config(self.accel_range_g, self.gyro_range_dps,
                                                          int(round(self.rate_hz)), self.dlpf, flags))

    def _board_status(self, seg, sync_seen=True, sensor_ok=True):
        # Free-running boards have no SYNC: the firmware leaves ST_SYNC_SEEN set by its own timer.
        flags = (codec.ST_IMU_OK if sensor_ok else 0) | (codec.ST_SYNC_SEEN if sync_seen else 0)
        self._tx(codec.status_id(self.board_ids[seg]),
                 codec.encode_status(fw.FW_MAJOR, fw.FW_MINOR, self.accel_range_g, self.gyro_range_dps,
                                     flags, int(round(self.rate_hz)), self._i2c_errors[seg], self.send_errors))

    def _corrupt(self, board, seq):
        choice = self._rng.randrange(4)
        if choice == 0:
            return codec.accel_id(board), codec.encode_sample(seq, 1, 2, 3)[:self._rng.randrange(8)]
        if choice == 1:
            return (0x0F << 4) | board, bytes(self._rng.randrange(256) for _ in range(8))
        if choice == 2:
            return codec.config_id(board), bytes([99, 8, 0, 0, 0, 0, 0, 0])
        return codec.gyro_id(board), bytes(self._rng.randrange(256) for _ in range(7))

    def _sample_frames(self, seg, k_src, seq, injected):
        board = self.board_ids[seg]
        a = self._counts[seg][0][k_src]
        g = self._counts[seg][1][k_src]
        fa = (codec.accel_id(board), codec.encode_sample(seq, int(a[0]), int(a[1]), int(a[2])))
        fg = (codec.gyro_id(board), codec.encode_sample(seq, int(g[0]), int(g[1]), int(g[2])))
        frames = [fa, fg]
        if injected == "skip":
            frames = []
        elif injected == "drop_accel":
            frames = [fg]
        elif injected == "drop_gyro":
            frames = [fa]
        elif injected == "duplicate":
            frames = [fa, fg, fa, fg]
        elif injected == "wrong_dlc":
            frames = [(fa[0], fa[1][:6]), fg]      # accel unusable -> its gyro is an orphan too
        elif injected == "unknown_id":
            frames = [fa, fg, ((0x0C << 4) | board, fa[1])]
        elif injected == "garbage":
            frames = [fa, fg, (codec.status_id(board), bytes(self._rng.randrange(256) for _ in range(3)))]
        elif injected == "bad_config":
            frames = [fa, fg, (codec.config_id(board), bytes([7, 3, 0, 0, 0, 0, 9, 0]))]
        out = []
        for f in frames:
            if self.frame_loss and self._rng.random() < self.frame_loss:
                continue
            out.append(f)
            if self.duplicate_prob and self._rng.random() < self.duplicate_prob:
                out.append(f)
            if self.corrupt_prob and self._rng.random() < self.corrupt_prob:
                out.append(self._corrupt(board, seq))
        return out

    def _run(self):
        if not self.sync:
            self._run_free()
            return
        n = self.source.n_samples
        status_every = max(1, int(round(self.rate_hz * fw.STATUS_PERIOD_MS / 1000)))
        config_every = max(1, int(round(self.rate_hz * fw.CONFIG_PERIOD_MS / 1000)))
        for seg in self.segments:      # boot: what Sampler.start() + the first service() send
            self._board_config(seg)
            self._board_status(seg)
        k = 0
        try:
            while not self._stop.is_set():
                if k >= n and not self.loop:
                    break
                deadline = self.t0_s + k * self.period_s
                if self.jitter_s:
                    deadline += self._rng.uniform(0.0, self.jitter_s)
                # This sample's frames are built before its SYNC time and sent right after
                # the SYNC: real boards' frames follow SYNC by a time their firmware and the
                # bus set, not by how long this thread waits for the GIL while building them.
                now = time.monotonic() + max(deadline - time.time(), 0.0)
                self.send_time_monotonic = now     # when the frames being built will be sent
                counter = (self.counter_start + k) & codec.SYNC_COUNTER_MASK
                with self._lock:
                    silent = {s for s, until in self._silent_until.items() if now < until}
                    failed = {s for s, until in self._sensor_failed_until.items() if now < until}
                    injections = {}
                    rest = []
                    for kind, seg in self._injections:
                        if seg in injections:
                            rest.append([kind, seg])
                        else:
                            injections[seg] = kind
                    self._injections = rest
                released, self._held = self._held, []
                burst = []
                master_silent = self.segments[0] in silent
                for seg in self.segments:
                    if seg in silent or master_silent:   # followers sample only on SYNC
                        continue
                    if seg in failed:                    # I2C read failed: no frames, counted
                        self._i2c_errors[seg] += 1
                        continue
                    frames = self._sample_frames(seg, k % n, counter, injections.get(seg))
                    if injections.get(seg) == "swap":
                        self._held.extend(frames)   # sent after the next sample's frames
                        continue
                    burst.extend(frames)
                # Arbitration: lower id first (all ACCEL frames, then all GYRO frames).
                burst.sort(key=lambda f: f[0])
                delay = deadline - time.time()
                if delay > 0 and self._stop.wait(delay):
                    break                               # stopped: do not send this sample early
                if delay < -self.period_s:
                    self.late_deadlines += 1
                if not master_silent:
                    self._tx(codec.ID_SYNC, codec.encode_sync(counter))
                    if self.record_lateness:
                        self.sync_lateness_s.append(time.time() - (self.t0_s + k * self.period_s))
                for can_id, payload in burst + released:
                    self._tx(can_id, payload)
                for i, seg in enumerate(self.segments):
                    if seg in silent:
                        continue
                    if (k + i) % status_every == status_every - 1:
                        self._board_status(seg, sync_seen=not master_silent or i == 0, sensor_ok=seg not in failed)
                    if (k + i) % config_every == config_every // 2:
                        self._board_config(seg)
                k += 1
                self.sample_index = k
        finally:
            self.finished.set()

    def _run_free(self):
        """Free-running boards: each on its own timer (period, phase, counter), no SYNC."""
        n = self.source.n_samples
        status_every = max(1, int(round(self.rate_hz * fw.STATUS_PERIOD_MS / 1000)))
        config_every = max(1, int(round(self.rate_hz * fw.CONFIG_PERIOD_MS / 1000)))
        for seg in self.segments:
            self._board_config(seg)
            self._board_status(seg)
        next_k = dict.fromkeys(self.segments, 0)
        try:
            while not self._stop.is_set():
                seg = min(self.segments, key=lambda s: self.sample_time(s, next_k[s]))
                k = next_k[seg]
                if k >= n and not self.loop:
                    break
                deadline = float(self.sample_time(seg, k))
                if self.jitter_s:
                    deadline += self._rng.uniform(0.0, self.jitter_s)
                delay = deadline - time.time()
                if delay > 0 and self._stop.wait(delay):
                    break
                if delay < -self.board_period_s[seg]:
                    self.late_deadlines += 1
                now = time.monotonic()
                self.send_time_monotonic = now
                counter = (self.board_counter_start[seg] + k) & codec.SYNC_COUNTER_MASK
                with self._lock:
                    silent = now < self._silent_until.get(seg, 0.0)
                    failed = now < self._sensor_failed_until.get(seg, 0.0)
                    injected = None
                    for i, (kind, s) in enumerate(self._injections):
                        if s == seg:
                            injected = kind
                            del self._injections[i]
                            break
                if not silent:
                    if failed:
                        self._i2c_errors[seg] += 1
                    else:
                        frames = self._sample_frames(seg, k % n, counter, injected)
                        if injected == "swap":
                            self._held.extend(frames)
                        else:
                            released, self._held = self._held, []
                            for can_id, payload in frames + released:
                                self._tx(can_id, payload)
                    i = self.segments.index(seg)
                    if (k + i) % status_every == status_every - 1:
                        self._board_status(seg, sensor_ok=not failed)
                    if (k + i) % config_every == config_every // 2:
                        self._board_config(seg)
                next_k[seg] = k + 1
                self.sample_index = min(next_k.values())
        finally:
            self.finished.set()
