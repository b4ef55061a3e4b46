"""``ros2 run validation export BAG OUT --format mot|sto|c3d|csv``: joint angles for other tools.

Reads a bag with ``joint_angles`` (sensor_msgs/JointState, recorded or written by
``reprocess``) through :func:`validation.estimate.read_bag_angles`, and for ``sto`` the
segment orientations of ``<segment>/imu/data`` through :mod:`validation.bag_reader`; writes
(:mod:`validation.export_formats`, where the formats, the OpenSim coordinate names and
their signs are documented):

``mot``  OpenSim motion file, degrees, gait2392 / Rajagopal coordinate names and signs
         (``--model``);
``sto``  OpenSense orientation file: one ``<body>_imu`` quaternion column per segment;
``c3d``  C3D with the angles as Plug-in Gait-style model outputs (POINT, ``POINT:ANGLES``)
         and the initial contacts found from the shank (else foot) gyroscope
         (:func:`validation.gait.initial_contacts_from_gyro`) as ``Foot Strike`` events; toe
         off is not detected, so no ``Foot Off`` event is written;
``csv``  the joint angles in degrees with a units row.

Times in ``mot``, ``sto`` and ``c3d`` are seconds from the first ``joint_angles`` sample
(the first orientation sample for a bag without joint angles); the CSV keeps the bag's
stamps (an orientation before the first joint angle has a negative time, so that ``mot``
and ``sto`` share one clock). ``--start``/``--end`` cut the export on that clock. An existing OUT is refused
unless ``--force``; the file is written under a temporary name and renamed when complete.
Bad input: one ``error:`` line on stderr, exit code 2.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from marcha_common import cli_args
from marcha_common.contract import SEGMENTS, SIDES, TOPIC_IMU
from validation.estimate import CompareError
from validation.export_formats import (MODELS, ExportError, atomic_output, write_c3d, write_degrees_csv, write_mot,
                                       write_orientation_sto)

FORMATS = ("mot", "sto", "c3d", "csv")
MAX_TIME_S = 1e6            # s from the first sample (~11 days)
ON_GRID_FRACTION = 0.25     # a C3D frame takes a sample within a quarter period of its instant
MIN_GAIT_SAMPLES = 50

__all__ = ["FORMATS", "ExportError", "read_orientations", "gait_events", "grid_rate", "export_bag", "main"]


def read_orientations(bag) -> tuple:
    """Segment orientations of ``<segment>/imu/data`` at the stamps all segments share.

    Returns ``(stamps (N,) int ns, {segment: (N, 4) x, y, z, w}, notes)``; a sample whose
    quaternion is not of unit norm (REP-145: no orientation) is dropped and counted in
    ``notes``. Raises :class:`ExportError` without any such topic or shared stamp.
    """
    from marcha_common.cdr import decode_imu_batch as decode_imu
    from validation.bag_metadata import BagError
    from validation.bag_reader import BagReader
    bag = Path(bag)
    try:
        reader = BagReader(bag)
        topics = {}
        for name, info in reader.topics.items():
            parts = name.strip("/").split("/")
            if (info.type == "sensor_msgs/msg/Imu" and len(parts) == 3 and parts[0] in SEGMENTS
                    and "/".join(parts[1:]) == TOPIC_IMU):
                topics[name] = parts[0]
        if not topics:
            raise ExportError(f"{bag}: no <segment>/{TOPIC_IMU} topic (sensor_msgs/Imu) for the orientations")
        payloads = {n: [] for n in topics}
        for m in reader.messages(topics=list(topics)):
            payloads[m.topic].append(m.data)
    except BagError as exc:
        raise ExportError(str(exc)) from None
    per_seg, notes = {}, []
    for topic, seg in topics.items():
        try:
            imu = decode_imu(payloads[topic])
        except ValueError as exc:
            raise ExportError(f"{bag}: {topic} not decodable ({exc})") from None
        ok = np.abs(np.linalg.norm(imu.orientation_xyzw, axis=1) - 1.0) < 1e-3
        if (~ok).any():
            notes.append(f"{topic}: {int((~ok).sum())} of {ok.size} samples without a unit orientation dropped")
        stamps, first = np.unique(imu.stamp_ns[ok], return_index=True)
        per_seg[seg] = (stamps, imu.orientation_xyzw[ok][first])
    common = None
    for stamps, _ in per_seg.values():
        common = stamps if common is None else np.intersect1d(common, stamps)
    if common is None or common.size < 2:
        raise ExportError(f"{bag}: the {TOPIC_IMU} topics share fewer than two stamps")
    for seg, (stamps, _) in per_seg.items():
        if stamps.size > common.size:
            notes.append(f"{seg}: {stamps.size - common.size} samples at stamps other segments lack dropped")
    quats = {seg: q[np.searchsorted(stamps, common)] for seg, (stamps, q) in per_seg.items()}
    return common, quats, notes


def gait_events(series, t0: float, sides=SIDES) -> tuple:
    """``([(time s from t0, 'Right'|'Left', 'Foot Strike'), ...], notes)`` from the bag's gyroscope.

    The shank's gyroscope, else the foot's.
    """
    from validation import gait
    events, notes = [], []
    for side in sides:
        found = False
        for seg in (f"shank_{side}", f"foot_{side}"):
            if seg not in series.gyro or len(series.gyro[seg][0]) < MIN_GAIT_SAMPLES:
                continue
            t, g = series.gyro[seg]
            ev = gait.initial_contacts_from_gyro(t, g, side, seg)
            if len(ev.ic_s):
                context = "Right" if side == "r" else "Left"
                events += [(float(x - t0), context, "Foot Strike") for x in ev.ic_s]
                found = True
                break
        if not found and any(j.endswith(f"_{side}") for j in series.angles):
            notes.append(f"side {side}: no initial contact found (no shank/foot gyroscope or no walking)")
    events.sort()
    return events, notes


def _cut(t, t0, start, end):
    rel = t - t0
    keep = np.ones(t.size, bool)
    if start is not None:
        keep &= rel >= start - 1e-9
    if end is not None:
        keep &= rel <= end + 1e-9
    if keep.sum() < 2:
        raise ExportError(f"fewer than two samples between {start or 0:g} s and "
                          f"{'the end' if end is None else f'{end:g} s'} (the recording spans 0–{rel[-1]:.2f} s)")
    return keep


def grid_rate(rel, rate_hz) -> float:
    """The sampling rate (Hz) of samples at ``rel`` (s, (N,)) on a uniform grid with gaps.

    Starting from the median rate, each sample of a first stretch is placed on a frame
    and a line through (frame, time) gives the period; the stretch grows fourfold at a
    time (short enough that the period so far places every sample on its own frame)
    until it covers the recording. A rate within 1 ppm of a whole mHz is taken as that
    value.
    """
    rel = np.asarray(rel, dtype=float) - rel[0]
    span = 100.0 / rate_hz
    while True:
        m = rel <= span
        k = np.rint(rel[m] * rate_hz)
        if k[-1] > 0:
            slope = np.polyfit(k, rel[m], 1)[0]
            if slope > 0:
                rate_hz = 1.0 / slope
        if span >= rel[-1]:
            break
        span *= 4.0
    snapped = round(rate_hz, 3)
    return snapped if abs(snapped - rate_hz) <= 1e-6 * rate_hz else float(rate_hz)


def _on_grid(rel, rate):
    """Frame index (0-based) of each sample on the uniform grid, and how many sit off it."""
    k = np.rint(rel * rate).astype(np.int64)
    off = int(np.sum(np.abs(rel * rate - k) > ON_GRID_FRACTION))
    return k - k[0], off


def _export_c3d(tmp, series, keep, t0, notes):
    rel = series.t[keep] - t0
    rate = grid_rate(rel, series.rate_hz)
    k, off = _on_grid(rel - rel[0], rate)
    if off:
        notes.append(f"{off} samples more than a quarter period off the {rate:g} Hz grid, put in the nearest frame")
    n = int(k[-1]) + 1
    angles = {}
    for j, x in series.angles.items():
        col = np.full(n, np.nan)
        col[k] = x[keep]
        angles[j] = col
    if n > k.size:
        notes.append(f"{n - k.size} frames without a joint_angles message: residual -1")
    events, ev_notes = gait_events(series, t0 + rel[0])
    notes += ev_notes
    events = [e for e in events if 0.0 <= e[0] <= (n - 1) / rate]
    write_c3d(tmp, angles, rate, n, events)
    return f"{n} frames at {rate:g} Hz, {len(events)} gait events"


def export_bag(bag, out, fmt: str, *, model: str = "rajagopal", start=None, end=None, force: bool = False) -> tuple:
    """Export ``bag`` to ``out`` in ``fmt`` (:data:`FORMATS`); returns ``(what was written, notes)``.

    Raises :class:`ExportError` (or ``CompareError`` from the bag reader) on bad input.
    """
    from validation.estimate import read_bag_angles
    if fmt not in FORMATS:
        raise ExportError(f"format {fmt!r}: expected one of {', '.join(FORMATS)}")
    if start is not None and end is not None and end <= start:
        raise ExportError(f"--end {end:g} s is not after --start {start:g} s")
    bag, out = Path(bag), Path(out)
    if not bag.exists():
        raise ExportError(f"{bag}: no such file or directory")
    notes = []
    with atomic_output(out, force) as tmp:    # refuses an existing OUT before the work
        if fmt == "sto":
            ns, quats, notes = read_orientations(bag)
            t = ns * 1e-9
            try:
                t0 = float(read_bag_angles(bag).t[0])
            except CompareError:
                t0 = float(t[0])
            keep = _cut(t, t0, start, end)
            rate = 1e9 / float(np.median(np.diff(ns[keep])))
            rel = (ns[keep] - ns[keep][0]) * 1e-9 + (t[keep][0] - t0)     # no epoch-sized float in between
            labels = write_orientation_sto(tmp, rel, {s: q[keep] for s, q in quats.items()}, rate)
            what = f"{int(keep.sum())} rows of {', '.join(labels[1:])}"
        else:
            series = read_bag_angles(bag)
            notes += series.warnings
            t0 = float(series.t[0])
            keep = _cut(series.t, t0, start, end)
            if fmt == "c3d":
                what = _export_c3d(tmp, series, keep, t0, notes)
            elif fmt == "mot":
                labels = write_mot(tmp, series.t[keep] - t0, {j: x[keep] for j, x in series.angles.items()}, model)
                what = f"{int(keep.sum())} rows of {', '.join(labels[1:])} ({model})"
            else:
                labels = write_degrees_csv(tmp, series.t[keep], {j: x[keep] for j, x in series.angles.items()})
                what = f"{int(keep.sum())} rows of {', '.join(labels[1:])} (deg)"
    return what, notes


def build_parser(prog="export") -> cli_args.ArgumentParser:
    p = cli_args.ArgumentParser(prog=prog, description="Export a bag's joint angles (and, for sto, segment "
                                                     "orientations) for OpenSim, OpenSense, C3D tools or a "
                                                     "spreadsheet.")
    p.add_argument("bag", help="bag directory / .mcap with joint_angles (and <segment>/imu/data for sto)")
    p.add_argument("out", help="file to write")
    p.add_argument("--format", required=True, choices=FORMATS, help="output format")
    p.add_argument("--model", default="rajagopal", choices=MODELS,
                   help="OpenSim model whose coordinate signs the .mot follows (knee: gait2392 negative in flexion)")
    p.add_argument("--start", type=cli_args.finite_float(0.0, MAX_TIME_S, unit="s"), default=None,
                   help="first instant to export, s from the first sample")
    p.add_argument("--end", type=cli_args.finite_float(0.0, MAX_TIME_S, lo_open=True, unit="s"), default=None,
                   help="last instant to export, s from the first sample")
    p.add_argument("--force", action="store_true", help="replace an existing OUT")
    return p


def _main(args) -> int:
    ns = build_parser().parse_args(args)
    what, notes = export_bag(ns.bag, ns.out, ns.format, model=ns.model, start=ns.start, end=ns.end, force=ns.force)
    for n in notes:
        print(f"warning: {n}", file=sys.stderr)
    print(f"wrote {ns.out}: {what}")
    return 0


def main(args=None) -> int:
    """The command: from the console (``args`` None) it exits; called with ``args`` it returns the exit code."""
    return cli_args.run_cli(_main, args, expected=(ExportError, CompareError), interrupt_grace_s=0.5,
                            exit_process=args is None)


if __name__ == "__main__":
    main()
