"""The InvenSense MPU-6050 as the boards read it: errors, noise, filtering, counts.

Figures from the *MPU-6000/MPU-6050 Product Specification* rev. 3.4 (InvenSense
PS-MPU-6000A-00, 2013) and *Register Map* rev. 4.2 (RM-MPU-6000A-00):

* accelerometer: noise power spectral density 400 µg/√Hz; zero-g initial calibration
  tolerance ±50 mg (x, y), ±80 mg (z); sensitivity initial tolerance ±3 %;
  cross-axis sensitivity ±2 %; full scale ±2/4/8/16 g = 16384/8192/4096/2048 LSB/g;
* gyroscope: rate noise spectral density 0.005 °/s/√Hz; initial ZRO tolerance ±20 °/s
  (typical parts a few °/s; drawn with SD 2.5 °/s here); sensitivity tolerance ±3 %;
  cross-axis ±2 %; full scale ±250/500/1000/2000 °/s = 131/65.5/32.8/16.4 LSB/(°/s);
* digital low-pass filter (DLPF_CFG 0-6): accelerometer bandwidth 260/184/94/44/21/10/5
  Hz, gyroscope 256/188/98/42/20/10/5 Hz;
* 16-bit two's complement outputs, saturating at the full-scale range.

Bias instability and warm-up drift are not in the datasheet; the values used (random
walk 0.002 °/s/√s, warm-up drift SD 0.3 °/s with a 120 s time constant) are typical of
consumer MEMS gyros of that generation (documented in ``src/imu_driver/docs/simulation.md``).
Board clocks: each Pyboard's crystal is off by a few tens of ppm unless the boards
follow the shared SYNC signal. No rclpy or ``*_msgs`` import.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import binary_erosion
from scipy.signal import butter, sosfilt, sosfilt_zi
from scipy.spatial.transform import Rotation

STANDARD_GRAVITY = 9.80665  # the datasheet's g (LSB/g)
ACCEL_LSB_PER_G = {2: 16384.0, 4: 8192.0, 8: 4096.0, 16: 2048.0}
GYRO_LSB_PER_DPS = {250: 131.0, 500: 65.5, 1000: 32.8, 2000: 16.4}
DLPF_ACCEL_HZ = (260.0, 184.0, 94.0, 44.0, 21.0, 10.0, 5.0)
DLPF_GYRO_HZ = (256.0, 188.0, 98.0, 42.0, 20.0, 10.0, 5.0)
ACCEL_NOISE_G_PER_RTHZ = 400e-6
GYRO_NOISE_DPS_PER_RTHZ = 0.005
INT16_MIN, INT16_MAX = -32768, 32767
# The rolling sensor-calibration routine (src/calibration/README.md), as quarter-turns
# (board axis 0/1/2 = x/y/z, sign of the turn) from +z up: 4 about x, 5 about y, 4 about z.
ROLLING_ROUTINE = ((0, 1),) * 4 + ((1, 1),) * 5 + ((2, 1),) * 4


@dataclass(frozen=True)
class BoardErrors:
    """True error parameters of one board (what sensor calibration should recover).

    Measurement model (sensor frame, SI units, before noise and quantisation)::

        accel_meas = accel_matrix @ accel_true + accel_offset_mps2
        gyro_meas  = gyro_matrix  @ gyro_true  + gyro_bias_rps + drift(t)

    ``accel_matrix``/``gyro_matrix`` (3, 3) = diag(1 + scale error) + cross-axis terms;
    ``gyro_bias_rps`` turn-on bias (rad/s); ``gyro_warmup_rps`` the extra bias reached
    after warm-up (time constant ``warmup_tau_s``); ``gyro_bias_walk_rps_rts`` random
    walk density (rad/s/√s); ``clock_ppm`` the board clock's rate error (0 with SYNC).
    """
    accel_offset_mps2: np.ndarray
    accel_matrix: np.ndarray
    gyro_bias_rps: np.ndarray
    gyro_matrix: np.ndarray
    gyro_warmup_rps: np.ndarray
    warmup_tau_s: float
    gyro_bias_walk_rps_rts: float
    clock_ppm: float

    @property
    def accel_scale(self) -> np.ndarray:
        """Per-axis sensitivity (1 + scale error), the diagonal of ``accel_matrix``."""
        return np.diag(self.accel_matrix).copy()


@dataclass
class SixPositionRecording:
    """Raw counts of a sensor-calibration routine of one board (six-position or rolling).

    ``t`` (N,) s; ``accel_counts``/``gyro_counts`` (N, 3) int16; ``faces`` list of
    ``(label, start_idx, end_idx)`` of the still windows in capture order, label like
    '+z' = that board axis pointing up (repeated in the rolling routine); ``board_in_world``
    Rotation (N) the board's true orientation;
    ``noise_seed`` for :meth:`Mpu6050Model.true_gyro_bias` of this recording.
    """
    t: np.ndarray
    rate_hz: float
    accel_counts: np.ndarray
    gyro_counts: np.ndarray
    faces: list
    board_in_world: Rotation
    segment: str
    noise_seed: int = 0
    routine: str = "six-position"   # or "rolling" (Mpu6050Model.simulate_rolling)


class Mpu6050Model:
    """A set of MPU-6050 boards with one configuration; each segment's board has its own errors.

    ``accel_range_g`` 2/4/8/16; ``gyro_range_dps`` 250/500/1000/2000; ``dlpf_cfg`` 0-6
    (DLPF_CFG register); ``sync``: boards follow the shared SYNC clock (no drift);
    ``seed``: the boards' errors and noise derive from (seed, segment) deterministically.
    """

    def __init__(self, accel_range_g: int = 8, gyro_range_dps: int = 1000, dlpf_cfg: int = 3,
                 sync: bool = True, seed: int = 0, clock_ppm_sd: float = 30.0):
        if accel_range_g not in ACCEL_LSB_PER_G:
            raise ValueError(f"accel_range_g must be one of {sorted(ACCEL_LSB_PER_G)}, got {accel_range_g!r}")
        if gyro_range_dps not in GYRO_LSB_PER_DPS:
            raise ValueError(f"gyro_range_dps must be one of {sorted(GYRO_LSB_PER_DPS)}, got {gyro_range_dps!r}")
        if dlpf_cfg not in range(7):
            raise ValueError(f"dlpf_cfg must be 0..6, got {dlpf_cfg!r}")
        self.accel_range_g = int(accel_range_g)
        self.gyro_range_dps = int(gyro_range_dps)
        self.dlpf_cfg = int(dlpf_cfg)
        self.sync = bool(sync)
        self.seed = int(seed)
        self.clock_ppm_sd = float(clock_ppm_sd)
        self.accel_lsb_per_g = ACCEL_LSB_PER_G[self.accel_range_g]
        self.gyro_lsb_per_dps = GYRO_LSB_PER_DPS[self.gyro_range_dps]
        self._errors = {}

    def _rng(self, segment: str, purpose: int, extra: int = 0):
        return np.random.default_rng([self.seed, zlib.crc32(segment.encode()), purpose, int(extra)])

    def errors(self, segment: str) -> BoardErrors:
        """The true error parameters of the board worn on ``segment``."""
        if segment not in self._errors:
            rng = self._rng(segment, 1)
            g = STANDARD_GRAVITY
            offset = np.clip(rng.normal(0.0, [0.02, 0.02, 0.035]), [-0.05, -0.05, -0.08],
                             [0.05, 0.05, 0.08]) * g
            scale = np.clip(rng.normal(0.0, 0.012, 3), -0.03, 0.03)
            cross = np.clip(rng.normal(0.0, 0.007, (3, 3)), -0.02, 0.02)
            np.fill_diagonal(cross, 0.0)
            g_scale = np.clip(rng.normal(0.0, 0.012, 3), -0.03, 0.03)
            g_cross = np.clip(rng.normal(0.0, 0.007, (3, 3)), -0.02, 0.02)
            np.fill_diagonal(g_cross, 0.0)
            bias = np.radians(np.clip(rng.normal(0.0, 2.5, 3), -20.0, 20.0))
            self._errors[segment] = BoardErrors(
                accel_offset_mps2=offset, accel_matrix=np.diag(1.0 + scale) + cross,
                gyro_bias_rps=bias, gyro_matrix=np.diag(1.0 + g_scale) + g_cross,
                gyro_warmup_rps=np.radians(rng.normal(0.0, 0.3, 3)), warmup_tau_s=120.0,
                gyro_bias_walk_rps_rts=math.radians(0.002),
                clock_ppm=0.0 if self.sync else float(rng.normal(0.0, self.clock_ppm_sd)))
        return self._errors[segment]

    # ------------------------------------------------------------------ signal chain
    def _dlpf(self, x, rate_hz, bandwidth_hz):
        """The DLPF as a 2nd-order low-pass at the output rate (when below Nyquist), started settled."""
        if bandwidth_hz >= 0.45 * rate_hz:
            return x
        sos = butter(2, bandwidth_hz, fs=rate_hz, output="sos")
        zi = sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
        y, _ = sosfilt(sos, x, axis=0, zi=zi)
        return y

    def _noise(self, rng, n, rate_hz, density, bandwidth_hz):
        """White noise whose sampled power matches ``density`` over the DLPF band."""
        if bandwidth_hz >= 0.45 * rate_hz:
            # Above Nyquist the chip's filtered noise aliases into the samples.
            sd = density * math.sqrt(bandwidth_hz * math.pi / 2.0)
            return rng.normal(0.0, sd, (n, 3)), False
        return rng.normal(0.0, density * math.sqrt(rate_hz / 2.0), (n, 3)), True

    def true_gyro_bias(self, t, segment: str, noise_seed: int = 0) -> np.ndarray:
        """The gyro bias (rad/s, (N, 3)) of the board on ``segment`` at times ``t`` (s) of a recording.

        Turn-on bias + warm-up drift (exponential from the recording's first sample) +
        random walk; ``noise_seed`` is the one given to :meth:`measure_si`/:meth:`measure`.
        """
        e = self.errors(segment)
        t = np.asarray(t, dtype=float)
        rng = self._rng(segment, 3, noise_seed)
        dt = np.diff(t, prepend=t[0])
        walk = np.cumsum(rng.normal(0.0, 1.0, (t.size, 3)) * np.sqrt(dt)[:, None], axis=0)
        warm = (1.0 - np.exp(-(t - t[0]) / e.warmup_tau_s))[:, None]
        return e.gyro_bias_rps + e.gyro_warmup_rps * warm + e.gyro_bias_walk_rps_rts * walk

    def measure_si(self, t, accel, gyro, segment: str, noise_seed: int = 0):
        """What the board reports before quantisation, in SI units (no saturation).

        ``t`` (N,) s true sample times, ``accel`` (N, 3) true specific force (m/s²),
        ``gyro`` (N, 3) true angular velocity (rad/s), both in the sensor frame.
        """
        e = self.errors(segment)
        t = np.asarray(t, dtype=float)
        accel = np.asarray(accel, dtype=float)
        gyro = np.asarray(gyro, dtype=float)
        n = t.size
        rate = 1.0 / np.median(np.diff(t)) if n > 1 else 100.0
        rng = self._rng(segment, 2, noise_seed)
        a = accel @ e.accel_matrix.T + e.accel_offset_mps2
        w = gyro @ e.gyro_matrix.T + e.gyro_bias_rps
        w += self.true_gyro_bias(t, segment, noise_seed) - e.gyro_bias_rps
        na, filt_a = self._noise(rng, n, rate, ACCEL_NOISE_G_PER_RTHZ * STANDARD_GRAVITY,
                                 DLPF_ACCEL_HZ[self.dlpf_cfg])
        nw, filt_w = self._noise(rng, n, rate, math.radians(GYRO_NOISE_DPS_PER_RTHZ),
                                 DLPF_GYRO_HZ[self.dlpf_cfg])
        a = self._dlpf(a + (na if filt_a else 0.0), rate, DLPF_ACCEL_HZ[self.dlpf_cfg]) + (0.0 if filt_a else na)
        w = self._dlpf(w + (nw if filt_w else 0.0), rate, DLPF_GYRO_HZ[self.dlpf_cfg]) + (0.0 if filt_w else nw)
        return a, w

    def si_to_counts(self, accel_mps2, gyro_rps):
        """Quantise to the configured ranges: int16 counts, saturated at full scale."""
        a = np.rint(np.asarray(accel_mps2) / STANDARD_GRAVITY * self.accel_lsb_per_g)
        w = np.rint(np.degrees(np.asarray(gyro_rps)) * self.gyro_lsb_per_dps)
        return (np.clip(a, INT16_MIN, INT16_MAX).astype(np.int16),
                np.clip(w, INT16_MIN, INT16_MAX).astype(np.int16))

    def counts_to_si(self, accel_counts, gyro_counts):
        """Nominal conversion of counts to (accel m/s², gyro rad/s), no calibration applied."""
        a = np.asarray(accel_counts, dtype=float) / self.accel_lsb_per_g * STANDARD_GRAVITY
        w = np.radians(np.asarray(gyro_counts, dtype=float) / self.gyro_lsb_per_dps)
        return a, w

    def board_times(self, session_t, segment: str):
        """Sample instants (s, true time) of this board: nominal grid scaled by its clock error."""
        return np.asarray(session_t, dtype=float) * (1.0 + 1e-6 * self.errors(segment).clock_ppm)

    def measure(self, session, segment: str, noise_seed: int = 0):
        """Raw counts of the board on ``segment`` over ``session``.

        Returns ``(accel_counts (N, 3) int16, gyro_counts (N, 3) int16)``, one row per
        board sample. With ``sync`` the board samples at ``session.t``; otherwise at
        :meth:`board_times` (its own clock), the truth linearly interpolated there.
        """
        if segment not in session.accel:
            raise ValueError(f"segment {segment!r} carries no sensor in this session "
                             f"(simulated: {', '.join(session.segments)})")
        t = np.asarray(session.t, dtype=float)
        acc, gyr = session.accel[segment], session.gyro[segment]
        if self.errors(segment).clock_ppm != 0.0:
            tb = np.clip(self.board_times(t, segment), t[0], t[-1])
            acc = np.column_stack([np.interp(tb, t, acc[:, k]) for k in range(3)])
            gyr = np.column_stack([np.interp(tb, t, gyr[:, k]) for k in range(3)])
        a, w = self.measure_si(t, acc, gyr, segment, noise_seed=noise_seed)
        return self.si_to_counts(a, w)

    # ------------------------------------------------------------------ sensor-calibration routines
    def simulate_six_position(self, rate_hz: float = 100.0, seconds_per_face: float = 5.0, seed: int = 0,
                              segment: str = "pelvis", gravity_mps2: float = 9.81,
                              handling_s: float = 3.0) -> SixPositionRecording:
        """Raw counts of the board on ``segment`` held still on its six faces in turn (the old routine).

        Order +z, -z, +x, -x, +y, -y up; each face tilted by up to ~1° (a hand against a
        box), ``seconds_per_face`` still, then ``handling_s`` of smooth turning (with a
        little hand tremor) to the next face, the shortest way. ``seed`` seeds the handling
        and noise. The shortest turns leave some gyro axes barely turned (the gyro's scale on
        them is then not observable): :meth:`simulate_rolling` is the routine the lab uses.
        """
        rng = np.random.default_rng([int(seed), zlib.crc32(segment.encode()), 6])
        up = {"+z": [0, 0, 1], "-z": [0, 0, -1], "+x": [1, 0, 0], "-x": [-1, 0, 0],
              "+y": [0, 1, 0], "-y": [0, -1, 0]}
        poses = []
        for label, axis in up.items():
            base, _ = Rotation.align_vectors([[0, 0, 1]], [axis])  # board axis → world up
            tilt = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.5, 3)) * [1, 1, 0])
            yaw = Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))
            poses.append((label, yaw * tilt * base))
        return self._handled_recording(poses, rate_hz, seconds_per_face, handling_s, rng, seed, segment,
                                       gravity_mps2, routine="six-position")

    def simulate_rolling(self, rate_hz: float = 100.0, seconds_per_face: float = 4.0, seed: int = 0,
                         segment: str = "pelvis", gravity_mps2: float = 9.81, roll_s: float = 1.5,
                         box_half_m: float = 0.03) -> SixPositionRecording:
        """Raw counts of the board on ``segment`` in its box, rolled along a table over its edges.

        The rolling routine (``src/calibration/README.md``): start +z up; four quarter-turns
        about the board's x axis (x horizontal, the box tips over an edge each time:
        +z, +y, -z, -y, +z up), four about y (+z, -x, -z, +x, +z), one more about y (-x up,
        so z lies horizontal), four about z (-x, +y, +x, -y, -x): 13 rolls, 14 still faces,
        every gyro axis turned through 360° while lying horizontal, so the accelerometer
        sees the start, intermediate and end angles of every roll through gravity.

        The same hand as :meth:`simulate_six_position`: each placement tilted ~0.7° off
        level and its heading ~2° off the roll line, ``seconds_per_face`` still, each roll
        ``roll_s`` with a minimum-jerk profile, a ~2° wobble of the roll axis, tremor 0.3° at
        8 Hz and a few cm of hand translation; the box (half size ``box_half_m``) pivots
        on its edge, so its centre follows the arc of the roll (in the accelerometer).
        ``faces`` labels the 14 still windows (labels repeat).
        """
        rng = np.random.default_rng([int(seed), zlib.crc32(segment.encode()), 7])
        nominal = [Rotation.from_euler("z", rng.uniform(-np.pi, np.pi))]
        for axis, sign in ROLLING_ROUTINE:
            nominal.append(nominal[-1] * Rotation.from_rotvec(sign * np.pi / 2 * np.eye(3)[axis]))
        poses = []
        for base in nominal:
            up_body = base.inv().apply([0.0, 0.0, 1.0])
            k = int(np.argmax(np.abs(up_body)))
            label = f"{'+' if up_body[k] > 0 else '-'}{'xyz'[k]}"
            tilt = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.5, 3)) * [1, 1, 0])
            yaw = Rotation.from_euler("z", np.radians(rng.normal(0.0, 2.0)))
            poses.append((label, yaw * tilt * base))
        return self._handled_recording(poses, rate_hz, seconds_per_face, roll_s, rng, seed, segment,
                                       gravity_mps2, routine="rolling", wobble_deg=2.0, box_half_m=box_half_m)

    def _handled_recording(self, poses, rate_hz, seconds_per_face, handling_s, rng, seed, segment, gravity_mps2,
                           routine, wobble_deg=0.0, box_half_m=0.0) -> SixPositionRecording:
        """Still on each of ``poses`` [(label, board_in_world)], turned the shortest way (minimum jerk,
        plus a smooth wobble of ``wobble_deg`` off the turn axis) to the next; with
        ``box_half_m`` the board's centre pivots about the box's lower leading edge during each turn
        (a roll). Hand tremor and translation during the handling; counts through the board's model."""
        dt = 1.0 / rate_hz
        n_face = int(round(seconds_per_face * rate_hz))
        n_move = int(round(handling_s * rate_hz))
        quats, faces, cursor = [], [], 0
        arcs = []          # (i0, i1, pivot offset from the centre, world rotation of the turn so far)
        for i, (label, pose) in enumerate(poses):
            quats.append(np.repeat(pose.as_quat()[None], n_face, axis=0))
            faces.append((label, cursor, cursor + n_face))
            cursor += n_face
            if i + 1 < len(poses):
                u = np.arange(1, n_move + 1) / (n_move + 1)
                s = u * u * u * (10 + u * (-15 + 6 * u))
                rel = (pose.inv() * poses[i + 1][1]).as_rotvec()
                turn = pose * Rotation.from_rotvec(np.outer(s, rel))
                if wobble_deg:
                    wob = np.radians(rng.normal(0.0, wobble_deg, 3))
                    wob -= rel * (wob @ rel) / max(rel @ rel, 1e-12)       # off the turn axis only
                    turn = turn * Rotation.from_rotvec(np.outer(np.sin(np.pi * u), wob))
                quats.append(turn.as_quat())
                if box_half_m:
                    w = pose.apply(rel) / max(np.linalg.norm(rel), 1e-12)   # world roll axis (horizontal)
                    d = np.cross(w, [0.0, 0.0, 1.0])                        # the top tips this way
                    d /= max(np.linalg.norm(d), 1e-12)
                    arcs.append((cursor, cursor + n_move, box_half_m * (d - [0.0, 0.0, 1.0]),
                                 turn * pose.inv()))
                cursor += n_move
        q = np.vstack(quats)
        n = q.shape[0]
        t = np.arange(n) * dt
        board = Rotation.from_quat(q)
        # Smooth hand motion: translation of a few cm during handling, tremor ~0.3° at 8 Hz.
        moving = np.ones(n, dtype=bool)
        for _, a0, a1 in faces:
            moving[a0:a1] = False
        half = max(2, int(0.2 * rate_hz))
        # Eroded before smoothing so the still windows stay exactly still.
        core = binary_erosion(moving, iterations=half, border_value=1)
        env = np.convolve(core.astype(float), np.hanning(2 * half + 1), mode="same")
        env /= max(env.max(), 1e-9)
        tremor = np.radians(0.3) * env[:, None] * np.sin(2 * np.pi * 8.0 * t[:, None] + rng.uniform(0, 6.3, 3))
        board = board * Rotation.from_rotvec(tremor)
        pos = 0.03 * env[:, None] * np.sin(2 * np.pi * 0.4 * t[:, None] + rng.uniform(0, 6.3, 3))
        # Rolling over an edge: the centre turns about the pivot, c = p + R(c0 − p), then rests 2h on.
        centre = np.zeros(3)
        roll = np.zeros((n, 3))
        prev = 0
        for i0, i1, to_pivot, rot in arcs:
            roll[prev:i0] = centre
            roll[i0:i1] = centre + to_pivot - rot.apply(to_pivot)
            centre = roll[i1 - 1]
            prev = i1
        roll[prev:] = centre
        pos = pos + roll
        gyro = np.zeros((n, 3))
        gyro[1:-1] = (board[:-2].inv() * board[2:]).as_rotvec() / (2 * dt)
        acc_world = np.zeros((n, 3))
        acc_world[1:-1] = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / (dt * dt)
        accel = board.inv().apply(acc_world + [0.0, 0.0, gravity_mps2])
        a, w = self.measure_si(t, accel, gyro, segment, noise_seed=int(seed) + 1_000_003)
        ac, gc = self.si_to_counts(a, w)
        return SixPositionRecording(t=t, rate_hz=float(rate_hz), accel_counts=ac, gyro_counts=gc,
                                    faces=faces, board_in_world=board, segment=segment,
                                    noise_seed=int(seed) + 1_000_003, routine=routine)
