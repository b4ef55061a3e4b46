"""Optional realism of the simulated gait: soft tissue, impacts, fast swings, knee, path.

Every option is off by default (:class:`GaitRealism` ``()``), and then the simulator's
output is bit-identical to a session simulated without it. :meth:`GaitRealism.typical`
turns everything on with literature-typical ranges (sources and ranges in
``src/imu_driver/docs/simulation.md``, "Gait realism"); :meth:`GaitRealism.parse` reads the
``--realism`` / ``realism`` spelling of benchmarks and nodes (``off``, ``typical`` or a
comma list of components).

Components (each independent):

* ``soft_tissue``: the thigh and shank sensors ring on their segment after each initial
  contact (a damped rotation of one to a few degrees and a displacement of a few millimetres,
  10-20 Hz, settling within 0.1-0.2 s), and the thigh sensor slides on the skin with knee
  flexion (along and about the thigh's long axis). Sensor-relative motion only: the
  accelerometer and the gyro both follow from the same sensor pose, and the ground truth
  stays the bones'.
* ``impacts``: a heel-strike acceleration pulse at every initial contact (foot 5-17 g,
  a 10-30 ms transient, the harder the shorter), attenuated and broadened up the leg (shank 2-5 g, thigh 1-2 g,
  pelvis 0.5-1 g), and a push-off transient before toe off (foot 2-4 g). The true signal
  is not clipped: the MPU-6050 model's full scale clips it, as on hardware.
* ``fast_swing`` (``swing_speed_scale`` > 1): mid swing is run faster (and early and late
  swing slower) within an unchanged swing duration, so the foot and shank reach the
  10-12 rad/s of real swing.
* ``knee_coupling``: tibial internal rotation and varus (adduction) proportional to knee
  flexion in walking, on top of the normative curves.
* ``curved_walking``: a gentle constant path curvature and a meandering heading while
  walking; turns at the walkway ends of other angles than 180° (``turn_angles_deg``).

No rclpy or ``*_msgs`` import. Units: s, m, rad, m/s² unless a field name says otherwise.
"""
from __future__ import annotations

import math
import zlib
from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.integrate import cumulative_trapezoid
from scipy.interpolate import CubicSpline

from marcha_common.contract import side_of

G = 9.80665  # the field ranges in g use the standard gravity
# Swing of each leg's gait cycle (Perry & Burnfield: toe off at 62 %).
SWING_START = 0.62
# Push-off transient: Gaussian width (s) of the sensor's dip (a 1-2 mm, 40 ms event).
PUSH_OFF_SIGMA_S = 0.006
COMPONENTS = ("soft_tissue", "impacts", "fast_swing", "knee_coupling", "curved_walking")
_TAG = 0x4EA1  # keys this module's random streams apart from the simulator's own


@dataclass(frozen=True)
class GaitRealism:
    """The realism options of :func:`~imu_driver.simulation.simulate_session` (all off by default).

    Pairs ``(low, high)`` are the uniform ranges the simulator draws from (per subject and
    segment for tissue properties and couplings, per impact for impact severity).
    """
    soft_tissue: bool = False
    tissue_thigh_deg: tuple = (1.0, 2.5)      # peak rotation of the sensor on the thigh
    tissue_shank_deg: tuple = (0.5, 1.5)
    tissue_thigh_mm: tuple = (1.0, 3.0)       # peak displacement of the sensor on the thigh
    tissue_shank_mm: tuple = (0.5, 1.5)
    tissue_thigh_hz: tuple = (10.0, 15.0)     # natural frequency
    tissue_shank_hz: tuple = (14.0, 20.0)
    tissue_settle_s: tuple = (0.1, 0.2)       # envelope down to 5 % (3 time constants)
    skin_slide_mm_per_rad: tuple = (8.0, 16.0)    # thigh sensor, distally, per rad of knee flexion
    skin_slide_deg_per_rad: tuple = (2.0, 5.0)    # thigh sensor, about the thigh axis, per rad
    impacts: bool = False
    impact_foot_g: tuple = (5.0, 17.0)        # heel-strike peak, foot
    impact_shank_g: tuple = (2.0, 5.0)
    impact_thigh_g: tuple = (1.0, 2.0)
    impact_pelvis_g: tuple = (0.5, 1.0)
    impact_duration_s: tuple = (0.010, 0.030)  # whole transient (±3σ) at the foot, broader further up
    push_off_foot_g: tuple = (2.0, 4.0)
    push_off_shank_g: tuple = (0.5, 1.5)
    swing_speed_scale: float = 1.0            # mid-swing speed-up factor (1: normative curves)
    knee_coupling: bool = False
    knee_rotation_per_flexion: tuple = (0.08, 0.16)   # rad of tibial internal rotation per rad
    knee_adduction_per_flexion: tuple = (0.02, 0.06)  # rad of varus per rad of flexion
    curved_walking: bool = False
    curvature_deg_per_m: tuple = (0.5, 2.0)   # |mean heading change| per metre walked
    meander_deg: tuple = (2.0, 5.0)           # RMS of the heading's wander
    meander_hz: tuple = (0.05, 0.3)
    turn_angles_deg: tuple = (180.0,)         # turn at each walkway end: one of these

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name == "turn_angles_deg":
                if not v or any(not (30.0 <= float(a) <= 360.0) for a in v):
                    raise ValueError(f"realism turn_angles_deg must be angles in 30..360 deg, got {v!r}")
            elif isinstance(v, tuple):
                if len(v) != 2 or not all(math.isfinite(float(x)) and float(x) >= 0 for x in v) or v[0] > v[1]:
                    raise ValueError(f"realism {f.name} must be a range (low, high) with 0 <= low <= high, got {v!r}")
        if not 0.5 <= self.swing_speed_scale <= 1.8:
            raise ValueError(f"realism swing_speed_scale must be in 0.5..1.8, got {self.swing_speed_scale!r}")
        if self.tissue_settle_s[0] <= 0 or self.impact_duration_s[0] <= 0:
            raise ValueError("realism tissue_settle_s and impact_duration_s must be > 0")

    @property
    def fast_swing(self) -> bool:
        return self.swing_speed_scale != 1.0

    @property
    def enabled(self) -> bool:
        """Whether any option is on (off: the simulator runs exactly as without realism)."""
        return any(getattr(self, c) for c in COMPONENTS) or tuple(self.turn_angles_deg) != (180.0,)

    def components(self) -> tuple:
        """Names of the components that are on."""
        return tuple(c for c in COMPONENTS if getattr(self, c))

    @classmethod
    def typical(cls) -> "GaitRealism":
        """Every component on, literature-typical ranges, turns of 90° or 180°."""
        return cls(soft_tissue=True, impacts=True, swing_speed_scale=1.4, knee_coupling=True,
                   curved_walking=True, turn_angles_deg=(90.0, 180.0))

    @classmethod
    def parse(cls, spec: str) -> "GaitRealism":
        """``off`` (or empty), ``typical`` (or ``on``), or a comma list of :data:`COMPONENTS`.

        Components named in a list take the :meth:`typical` settings (``curved_walking``
        brings its turn angles with it). Raises ``ValueError`` naming an unknown component.
        """
        words = [w.strip() for w in str(spec).split(",") if w.strip()]
        if not words or words == ["off"]:
            return cls()
        if words in (["typical"], ["on"]):
            return cls.typical()
        unknown = [w for w in words if w not in COMPONENTS]
        if unknown:
            raise ValueError(f"{unknown[0]!r} is not 'off', 'typical' or one of {', '.join(COMPONENTS)}")
        t = cls.typical()
        kw = {"soft_tissue": "soft_tissue" in words, "impacts": "impacts" in words,
              "knee_coupling": "knee_coupling" in words, "curved_walking": "curved_walking" in words,
              "swing_speed_scale": t.swing_speed_scale if "fast_swing" in words else 1.0}
        if "curved_walking" in words:
            kw["turn_angles_deg"] = t.turn_angles_deg
        return replace(cls(), **kw)

    def describe(self) -> str:
        """One line for logs and tables: ``off`` or the components that are on (and the turns)."""
        words = list(self.components())
        if tuple(self.turn_angles_deg) != (180.0,):
            words.append("turns " + "/".join(f"{a:g}" for a in self.turn_angles_deg) + " deg")
        return ",".join(words) or "off"


def _rng(*key):
    return np.random.default_rng([_TAG] + [int(k) for k in key])


def _uniform(rng, pair):
    return float(rng.uniform(pair[0], pair[1]))


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


def _segment_class(seg):
    return seg.split("_")[0]  # pelvis, thigh, shank, foot


def impact_shape(freq_hz, damping, onset_s, decays=6.0):
    """Response of a damped oscillator to a short impact, as a displacement profile.

    Returns ``(duration_s, shape(u), peak_displacement, peak_acceleration)`` for
    ``shape(u) = exp(-ζωu)·sin(ω_d u)·(1 - exp(-u/onset))`` (u ≥ 0 s after contact;
    the onset keeps position and velocity continuous at contact), truncated after
    ``decays`` time constants ``1/(ζω)``.
    """
    omega = 2.0 * np.pi * freq_hz
    omega_d = omega * math.sqrt(1.0 - damping ** 2)

    def shape(u):
        return np.exp(-damping * omega * u) * np.sin(omega_d * u) * (1.0 - np.exp(-u / onset_s))

    duration = decays / (damping * omega)
    du = 2e-5
    u = np.arange(0.0, duration, du)
    f = shape(u)
    acc = np.gradient(np.gradient(f, du), du)
    return duration, shape, float(np.max(np.abs(f))), float(np.max(np.abs(acc[5:])))


def swing_warp(phase, scale):
    """Gait phase (cycles) with mid swing run ``scale`` times faster, swing duration unchanged.

    Within swing (``SWING_START`` to 1 of each cycle) the phase advances at
    ``1 - (a/2)(cos θ - cos 2θ)`` times its rate (``a = scale - 1``, θ from 0 to 2π over
    swing): ``scale`` at mid swing, slower around 20 % and 80 % of swing, and 1 with zero
    slope at toe off and initial contact, so the warped curves stay C2 and stance is
    untouched.
    """
    phase = np.asarray(phase, dtype=float)
    if scale == 1.0:
        return phase
    span = 1.0 - SWING_START
    frac = np.mod(phase, 1.0)
    theta = 2.0 * np.pi * np.clip(frac - SWING_START, 0.0, span) / span
    a = scale - 1.0
    return phase - 0.5 * a * span / (2.0 * np.pi) * (np.sin(theta) - 0.5 * np.sin(2.0 * theta))


class RealismDraws:
    """One session's draws of the realism options (the subject's tissue, couplings, path).

    Draws come from generators keyed by (subject seed, session seed, segment or side),
    never from the simulator's own generator, so turning an option on changes nothing
    else in the session.
    """

    def __init__(self, realism: GaitRealism, subject_seed: int, session_seed: int):
        self.realism = realism
        self.subject_seed, self.session_seed = int(subject_seed), int(session_seed)
        r = realism
        rng = _rng(subject_seed, session_seed, 1)
        self.knee = {side: (_uniform(rng, r.knee_adduction_per_flexion), _uniform(rng, r.knee_rotation_per_flexion))
                     for side in ("r", "l")}
        turn_sign = 1 if rng.random() < 0.5 else -1
        self.curvature_rad_per_m = math.radians(_uniform(rng, r.curvature_deg_per_m)) * turn_sign
        n = 12
        f = np.exp(rng.uniform(np.log(r.meander_hz[0]), np.log(max(r.meander_hz[1], r.meander_hz[0] * 1.0001)), n))
        amp = rng.uniform(0.5, 1.0, n)
        amp *= math.sqrt(2.0) * math.radians(_uniform(rng, r.meander_deg)) / np.sqrt(np.sum(amp ** 2))
        self.meander = (f, amp, rng.uniform(0, 2 * np.pi, n))
        self.turn_rng = _rng(subject_seed, session_seed, 2)

    def turn_angle_rad(self) -> float:
        """The next walkway-end turn's angle (rad, positive)."""
        return math.radians(float(self.turn_rng.choice(np.asarray(self.realism.turn_angles_deg, dtype=float))))

    def heading_drift(self, t, envelope, speed_mps):
        """Heading change (rad) accumulated while walking: a function of time, C2 (a spline).

        ``t`` (K,) knot times (s, uniform), ``envelope`` (K,) gait intensity 0-1 there,
        ``speed_mps`` mean walking speed. The heading rate is the envelope times
        (curvature x speed + the meander's rate): standing still, the heading holds.
        """
        f, amp, ph = self.meander
        # Heading wander of RMS ``meander_deg``: its rate is the derivative of the sinusoids.
        rate = np.cos(2 * np.pi * np.outer(t, f) + ph) @ (amp * 2 * np.pi * f)
        rate = envelope * (self.curvature_rad_per_m * speed_mps + rate)
        spline = CubicSpline(t, cumulative_trapezoid(rate, t, initial=0.0))
        return lambda u: spline(np.clip(u, t[0], t[-1]))   # held outside the knots

    def summary(self, segments) -> dict:
        """What was drawn, for ``Session.info['realism']`` (degrees, mm, Hz, g)."""
        out = {"components": list(self.realism.components()), "swing_speed_scale": self.realism.swing_speed_scale,
               "knee_adduction_per_flexion": {s: c[0] for s, c in self.knee.items()},
               "knee_rotation_per_flexion": {s: c[1] for s, c in self.knee.items()},
               "curvature_deg_per_m": math.degrees(self.curvature_rad_per_m) if self.realism.curved_walking else 0.0,
               "turn_angles_deg": list(self.realism.turn_angles_deg)}
        for seg in segments:
            tissue = self.tissue(seg)
            if tissue is not None:
                out[f"tissue_{seg}"] = {"freq_hz": tissue["freq_hz"], "damping": tissue["damping"],
                                        "angle_deg": math.degrees(tissue["angle_rad"]),
                                        "disp_mm": 1e3 * tissue["disp_m"]}
        return out

    # ------------------------------------------------------------ sensor on its segment
    def tissue(self, seg):
        """Soft-tissue properties of the sensor on ``seg`` (None for pelvis and feet)."""
        cls = _segment_class(seg)
        if not self.realism.soft_tissue or cls not in ("thigh", "shank"):
            return None
        r = self.realism
        rng = _rng(self.subject_seed, zlib.crc32(seg.encode()), 3)
        freq = _uniform(rng, getattr(r, f"tissue_{cls}_hz"))
        settle = _uniform(rng, r.tissue_settle_s)
        damping = min(3.0 / (2 * np.pi * freq * settle), 0.9)
        return {"freq_hz": freq, "damping": damping,
                "angle_rad": math.radians(_uniform(rng, getattr(r, f"tissue_{cls}_deg"))),
                "disp_m": 1e-3 * _uniform(rng, getattr(r, f"tissue_{cls}_mm")),
                "axis": _unit(rng.normal(size=3)), "direction": _unit(rng.normal(size=3)),
                "slide_m_per_rad": 1e-3 * _uniform(rng, r.skin_slide_mm_per_rad) if cls == "thigh" else 0.0,
                "slide_rad_per_rad": (math.radians(_uniform(rng, r.skin_slide_deg_per_rad))
                                      * (1 if rng.random() < 0.5 else -1) if cls == "thigh" else 0.0)}

    def sensor_on_segment(self, seg, ts, contacts, events, knee_flexion, base_rot, base_soft, base_shock):
        """The sensor's motion on ``seg`` with these options: theirs replace the base model's.

        ``soft_tissue`` replaces the thigh and shank ringing (``base_rot``, ``base_soft``;
        pelvis and feet keep theirs), ``impacts`` every segment's heel-strike shock
        (``base_shock``). ``contacts``, ``events`` (with ``toe_off_r/l``), ``knee_flexion``
        as for :meth:`sensor_motion`. Returns the rotation vector (rad) and displacement (m)
        of the sensor in the segment frame, (M, 3) each.
        """
        if self.tissue(seg) is not None:
            base_rot, base_soft = np.zeros_like(base_rot), np.zeros_like(base_soft)
        if self.realism.impacts:
            base_shock = np.zeros_like(base_shock)
        rot, disp = self.sensor_motion(seg, side_of(seg), ts, contacts, {s: events[f"toe_off_{s}"] for s in ("r", "l")},
                                       knee_flexion)
        return base_rot + rot, base_soft + base_shock + disp

    def _severity(self, side, n, k):
        """Per-event draws (n, k) in [0, 1) for leg ``side``: shared by all its segments."""
        return _rng(self.subject_seed, self.session_seed, 4, 0 if side == "r" else 1).uniform(size=(n, k))

    def sensor_motion(self, seg, side, ts, contacts, toe_offs, knee_flexion):
        """Rotation vector (M, 3, rad) and displacement (M, 3, m) of the sensor on ``seg``.

        In the segment frame, at times ``ts`` (M,) s, any order. ``contacts[s]`` = (initial-contact
        times (s), gait intensity at each) per leg, ``toe_offs[s]`` toe-off times,
        ``knee_flexion[s]`` (M,) rad at ``ts`` per leg. ``side`` is the segment's leg
        (None for the pelvis, which feels both).
        """
        order = np.argsort(ts, kind="stable")   # the pulses are added over sorted windows
        t_sorted = ts[order]
        rot, disp = np.zeros((ts.size, 3)), np.zeros((ts.size, 3))
        tissue = self.tissue(seg)
        sides = ("r", "l") if side is None else (side,)
        if tissue is not None:
            _tissue_ringing(tissue, t_sorted, contacts[side],
                            self._severity(side, len(contacts[side][0]), 3)[:, 0], rot, disp)
            # Skin slide: distally along the thigh axis and about it, with knee flexion.
            disp[:, 2] -= tissue["slide_m_per_rad"] * knee_flexion[side][order]
            rot[:, 2] += tissue["slide_rad_per_rad"] * knee_flexion[side][order]
        if self.realism.impacts:
            for s in sides:
                self._impacts(seg, s, t_sorted, contacts[s], toe_offs[s], disp)
        out_rot, out_disp = np.empty_like(rot), np.empty_like(disp)
        out_rot[order], out_disp[order] = rot, disp
        return out_rot, out_disp

    def _impacts(self, seg, side, ts, contacts, toe_offs, disp):
        r = self.realism
        cls = _segment_class(seg)
        t_ic, strength = contacts
        sev = self._severity(side, len(t_ic), 3)
        broadening = {"foot": 1.0, "shank": 1.2, "thigh": 1.5, "pelvis": 2.0}[cls]
        rng = _rng(self.subject_seed, zlib.crc32(seg.encode()), 5)
        # Along the segment's long axis, the foot's tipped backwards (heel first).
        tilt = {"foot": [-0.4, 0.0, 1.0]}.get(cls, [0.0, 0.0, 1.0])
        direction = _unit(np.asarray(tilt) + rng.normal(0.0, 0.15, 3))
        peak = getattr(r, f"impact_{cls}_g")
        lo_d, hi_d = r.impact_duration_s
        for k, (t_e, a) in enumerate(zip(t_ic, strength)):
            # A harder strike is a sharper one: the velocity it takes out of the sensor
            # (~1.2 x peak x σ) stays that of a landing heel (a few tenths of a m/s).
            g = a * (peak[0] + sev[k, 1] * (peak[1] - peak[0])) * G
            sigma = broadening * (hi_d - sev[k, 1] * (hi_d - lo_d)) / 6.0
            _pulse(ts, t_e + 3.0 * sigma, sigma, g, direction, disp)
        if cls in ("foot", "shank"):
            push = getattr(r, f"push_off_{cls}_g")
            sev_to = _rng(self.subject_seed, self.session_seed, 6, 0 if side == "r" else 1).uniform(size=len(toe_offs))
            forward = _unit([1.0, 0.0, 0.6])
            for t_e, u in zip(toe_offs, sev_to):
                _pulse(ts, t_e - 0.04, PUSH_OFF_SIGMA_S, (push[0] + u * (push[1] - push[0])) * G, forward, disp)


def _pulse(ts, centre, sigma, peak_mps2, direction, disp):
    """Add a Gaussian dip of the sensor (displacement), whose acceleration peaks at ``peak_mps2``.

    ``d(τ) = -peak σ² exp(-τ²/2σ²)`` along ``direction``: the acceleration is a main lobe
    of ``peak_mps2`` between τ = ±σ with two opposite side lobes (0.45 of the peak), zero
    net velocity and displacement change; evaluated within ±7σ (the tail beyond is < 1e-10).
    """
    lo, hi = np.searchsorted(ts, [centre - 7 * sigma, centre + 7 * sigma])
    if hi <= lo:
        return
    sel = slice(lo, hi)
    tau = ts[sel] - centre
    disp[sel] -= np.outer(peak_mps2 * sigma ** 2 * np.exp(-0.5 * (tau / sigma) ** 2), direction)


def _tissue_ringing(tissue, ts, contacts, variation, rot, disp):
    """Add the damped ringing of the sensor after each initial contact (±20 % per impact)."""
    freq, zeta = tissue["freq_hz"], tissue["damping"]
    duration, shape, peak, _ = impact_shape(freq, zeta, 0.25 / freq, decays=12.0)
    t_ic, strength = contacts
    level = np.zeros(ts.size)
    for t_e, a, v in zip(t_ic, strength, variation):
        lo, hi = np.searchsorted(ts, [t_e, t_e + duration])
        if hi > lo:
            level[lo:hi] += a * (0.8 + 0.4 * v) * shape(ts[lo:hi] - t_e) / peak
    rot += np.outer(level * tissue["angle_rad"], tissue["axis"])
    disp += np.outer(level * tissue["disp_m"], tissue["direction"])


__all__ = ["GaitRealism", "RealismDraws", "COMPONENTS", "impact_shape", "swing_warp"]
