"""Trace points for the whole-graph latency benchmark, off unless asked for.

The latency the joint-angle contract promises runs from a CAN frame entering ``can_bridge``
to the ``JointState`` that contains it leaving ``joint_angle_node``. Both ends live inside
the graph's processes, so they are recorded there (as ``ros2_tracing`` tracepoints would
be on a lab machine): when the environment variable ``MARCHA_LATENCY_TRACE`` names a
directory, each traced node keeps one ``(stamp ns, host wall time s)`` pair per sample in
memory and writes them at shutdown to ``<dir>/<kind>-<name>-<pid>.npz`` (arrays ``stamp_ns``
int64 and ``wall_s`` float64). Unset (the default), nodes hold ``None`` and pay one ``is
None`` test per sample.

Kinds: ``bridge_in`` (stamp of the published sample, receive time of its first data frame),
``joint_angles_out`` (stamp of the published instant, time its publish returned) and
``instant_spread`` (stamp of an instant every segment delivered, wall time from its first
sample's arrival at the joint-angle node to its last's: what a deadline has to cover),
``missed_out`` (a bridge's missed-sample report: its stamp, the time it was published) and
``missed_in`` (the same report's arrival at the joint-angle node).
:func:`load` reads a directory back. No rclpy here: the benchmark reads the files with
numpy alone.
"""
from __future__ import annotations

import array
import atexit
import glob
import os
import threading

import numpy as np

ENV = "MARCHA_LATENCY_TRACE"
KINDS = ("bridge_in", "joint_angles_out", "instant_spread", "missed_out", "missed_in")


class LatencyTrace:
    """Appends ``(stamp_ns, wall_s)`` pairs; :meth:`close` (or interpreter exit) writes them once.

    ``directory``: where to write; ``kind``: one of :data:`KINDS`; ``name``: the node's
    name (slashes become dots in the file name). Thread-safe for one writer per instance
    (a bridge's receive thread, the joint-angle node's executor)."""

    def __init__(self, directory: str, kind: str, name: str):
        if kind not in KINDS:
            raise ValueError(f"latency trace kind '{kind}' is not one of {', '.join(KINDS)}")
        os.makedirs(directory, exist_ok=True)
        safe = name.strip("/").replace("/", ".") or "node"
        self.path = os.path.join(directory, f"{kind}-{safe}-{os.getpid()}.npz")
        self._stamp_ns = array.array("q")
        self._wall_s = array.array("d")
        self._closed = False
        self._lock = threading.Lock()
        atexit.register(self.close)

    def point(self, stamp_ns: int, wall_s: float) -> None:
        self._stamp_ns.append(stamp_ns)
        self._wall_s.append(wall_s)

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            n = min(len(self._stamp_ns), len(self._wall_s))
            np.savez(self.path, stamp_ns=np.frombuffer(self._stamp_ns, dtype=np.int64)[:n],
                     wall_s=np.frombuffer(self._wall_s, dtype=np.float64)[:n])


def from_environment(kind: str, name: str):
    """A :class:`LatencyTrace` when ``MARCHA_LATENCY_TRACE`` is set, else ``None``."""
    directory = os.environ.get(ENV, "")
    return LatencyTrace(directory, kind, name) if directory else None


def close_all(*traces) -> None:
    """Close (write out) each trace of ``traces`` that is not ``None``."""
    for trace in traces:
        if trace is not None:
            trace.close()


def load(directory: str) -> dict:
    """``{kind: [(stamp_ns array, wall_s array, file name), ...]}`` of every trace file in ``directory``."""
    out = {k: [] for k in KINDS}
    for path in sorted(glob.glob(os.path.join(directory, "*.npz"))):
        kind = os.path.basename(path).split("-", 1)[0]
        if kind in out:
            with np.load(path) as z:
                out[kind].append((z["stamp_ns"].copy(), z["wall_s"].copy(), os.path.basename(path)))
    return out


def bridge_to_joint_angles_s(directory: str, period_s: float):
    """Latency of every traced joint-angle instant: ``(stamp_ns, latency_s)`` arrays, where
    latency = time its ``JointState`` left the node − the earliest first-frame receive time
    among the bridges' samples of that instant (stamps within half a period of its stamp).
    Instants with no bridge sample traced are left out."""
    traces = load(directory)
    if not traces["joint_angles_out"] or not traces["bridge_in"]:
        raise ValueError(f"{directory}: no latency trace of both kinds {KINDS}")
    b_ns = np.concatenate([s for s, _, _ in traces["bridge_in"]])
    b_rx = np.concatenate([w for _, w, _ in traces["bridge_in"]])
    order = np.argsort(b_ns, kind="stable")
    b_ns, b_rx = b_ns[order], b_rx[order]
    j_ns = np.concatenate([s for s, _, _ in traces["joint_angles_out"]])
    j_out = np.concatenate([w for _, w, _ in traces["joint_angles_out"]])
    half = int(round(0.5 * period_s * 1e9))
    lo = np.searchsorted(b_ns, j_ns - half, side="left")
    hi = np.searchsorted(b_ns, j_ns + half, side="right")
    keep = hi > lo
    earliest = np.array([b_rx[a:b].min() for a, b in zip(lo[keep], hi[keep])], dtype=float)
    return j_ns[keep], j_out[keep] - earliest
