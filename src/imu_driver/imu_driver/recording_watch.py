"""Is this topic being recorded? Decided from who subscribes to it (no rclpy).

A bridge feeds :class:`RecordingWatch` the subscribers of its own ``imu/data_raw`` (node
names and endpoint ids, from the ROS graph) once per diagnostics period; the watch says
whether a recorder is among them, and WARNs when the recording stopped.

What the graph can and cannot tell (measured here, rclpy 7.1 / Fast DDS 2.14, loopback):

* a recorder that stops cleanly (Ctrl-C, SIGTERM) leaves the graph at once (~0.1 s);
* a recorder killed with SIGKILL (or crashed, or its host lost) stays listed until its DDS
  participant's liveliness lease expires: Fast DDS's default lease is 20 s with an
  announcement every 3 s, so it is noticed 17-20 s late (19.3 s measured). Nothing in
  rclpy tells sooner: the publisher's ``matched`` event fires at the same lease expiry;
* a recorder restarted at once under the same node name shows up (its node name resolved
  0.5-3 s after its endpoint) while the killed one is still listed. Two endpoints of one
  node name on the topic, the newer one appearing later, is how a restart looks, so the
  watch reports a likely gap then, without waiting for the lease. Two recorders started
  by mistake under one name look the same; once both have been listed together for longer
  than a lease, the older one is alive and the suspicion is dropped.

``validation record`` also publishes a heartbeat per recorded raw stream
(``<seg>/imu/recording``, liveliness lease 2 s: ``qos.RECORDING_HEARTBEAT_QOS``). A
bridge passes the recorders whose heartbeat lost its liveliness as ``silent``: they no
longer count as recording although still listed, so a killed ``validation record`` is
reported within the heartbeat lease (~2 s) instead of the DDS lease. ``ros2 bag record``
has no heartbeat and is still judged from the graph alone.

Times are seconds on any monotonic clock (the caller's); endpoint ids are any hashable
value unique per subscription (the node passes the DDS endpoint GID).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable

# Node names of the recorders people use: ``validation record`` (RecorderNode) and
# ``ros2 bag record`` (rosbag2_transport::Recorder's default node name).
DEFAULT_RECORDER_NODES = ("recorder", "rosbag2_recorder")
# Fast DDS's default participant lease (rmw_fastrtps keeps it): the longest a killed
# recorder stays in the graph. Only used in messages and to tell a live duplicate
# from a dead recorder.
DDS_LEASE_S = 20.0

OK, WARN = "ok", "warn"
# States: no recorder ever seen; recorded; restarted while the old one is still listed;
# no recorder any more.
NEVER, RECORDED, RESTARTED, NOT_RECORDED, OFF = "never", "recorded", "restarted", "not recorded", "off"


@dataclass(frozen=True)
class RecordingStatus:
    """One verdict. ``level`` is :data:`OK` or :data:`WARN`; ``message`` is the text for the
    diagnostics status (a problem when WARN, an addition to the OK message otherwise);
    ``recorders`` the fully qualified names of the recorders subscribed now (live ones)."""
    level: str
    state: str
    message: str
    recorders: tuple = ()
    values: dict = field(default_factory=dict)


@dataclass
class _Endpoint:
    node: str
    first_seen_s: float
    superseded_s: float | None = None   # a newer endpoint of the same node name appeared
    duplicate: bool = False             # listed with the newer one for > a lease: alive


def _fqn_matcher(names):
    bare, qualified = set(), set()
    for n in names:
        if not isinstance(n, str) or not n.strip() or any(c.isspace() for c in n):
            raise ValueError(f"{n!r} is not a node name")
        if "/" in n:
            if not n.startswith("/") or n.endswith("/"):
                raise ValueError(f"{n!r}: a fully qualified node name starts with '/' and ends with the name")
            qualified.add(n)
        else:
            bare.add(n)
    return bare, qualified


def node_fqn(namespace: str, name: str) -> str:
    """``/ns`` + ``name`` → ``/ns/name`` (``/`` + ``name`` → ``/name``)."""
    return f"{namespace.rstrip('/')}/{name}"


class RecordingWatch:
    """Whether a topic is recorded, from successive snapshots of its subscribers.

    ``recorder_nodes``: node names counted as recorders; a bare name (``recorder``)
    matches that node name in any namespace, a fully qualified one (``/lab/recorder``)
    only that node. Empty: the watch is off (``update`` returns state :data:`OFF`).
    ``require_recording``: also WARN while no recorder was ever seen (default: only once a
    recorder was seen and is gone). ``lease_s``: the DDS liveliness lease assumed for
    messages and for telling a live duplicate from a dead recorder.
    Raises ``ValueError`` for a malformed name.
    """

    def __init__(self, recorder_nodes: Iterable[str] = DEFAULT_RECORDER_NODES, require_recording: bool = False,
                 lease_s: float = DDS_LEASE_S):
        self.recorder_nodes = tuple(recorder_nodes)
        self._bare, self._qualified = _fqn_matcher(self.recorder_nodes)
        self.require_recording = bool(require_recording)
        self.lease_s = float(lease_s)
        self._endpoints: dict = {}      # endpoint id -> _Endpoint, recorders listed now
        self._ever_recorded = False
        self._unrecorded_since: float | None = None
        self._gone: tuple = ()          # names of the recorders whose going left none
        self.interruptions = 0          # times the recording was seen to stop or restart
        self._heartbeat_lost = False    # the stop was seen from the heartbeat, not the graph
        self._last_state = NEVER

    @property
    def enabled(self) -> bool:
        return bool(self.recorder_nodes)

    def is_recorder(self, fqn: str) -> bool:
        return fqn in self._qualified or fqn.rsplit("/", 1)[-1] in self._bare

    def update(self, t_s: float, subscribers: Iterable[tuple], silent: Iterable[str] = ()) -> RecordingStatus:
        """``subscribers``: ``(node fully qualified name, endpoint id)`` per subscription of
        the topic now (unresolved names such as ``/_NODE_NAME_UNKNOWN_`` are simply not
        recorders yet). ``silent``: fully qualified names of recorders whose heartbeat lost
        its liveliness (killed or stalled): listed or not, they do not record. Returns the
        verdict at ``t_s``."""
        if not self.enabled:
            return RecordingStatus(OK, OFF, "", values={"recording": OFF})
        gone, restarted = self._track_endpoints(t_s, subscribers)
        silent = set(silent)
        live = sorted({ep.node for ep in self._endpoints.values() if ep.node not in silent})
        stopped = sorted({ep.node for ep in self._endpoints.values() if ep.node in silent})
        self._note_recorders(t_s, live, stopped, gone)
        state = self._next_state(restarted, live)
        names = ", ".join(live)
        values = {"recording": state, "recorders": names or "none", "recording_interruptions": self.interruptions}
        return self._verdict(t_s, state, live, restarted, values)

    def _track_endpoints(self, t_s, subscribers):
        """Update the recorder endpoints listed now: ``(endpoints gone, newest endpoints of restarts)``."""
        listed = {eid: fqn for fqn, eid in subscribers if self.is_recorder(fqn)}
        eps = self._endpoints
        gone = [eps.pop(eid) for eid in list(eps) if eid not in listed]
        for eid, fqn in listed.items():
            if eid not in eps:
                eps[eid] = _Endpoint(fqn, t_s)
        # An endpoint is superseded once a later one of the same node name is listed.
        newest = {}
        for ep in eps.values():
            if ep.node not in newest or ep.first_seen_s > newest[ep.node].first_seen_s:
                newest[ep.node] = ep
        restarted = []
        for ep in eps.values():
            if ep is newest[ep.node] or ep.first_seen_s == newest[ep.node].first_seen_s or ep.duplicate:
                continue
            if ep.superseded_s is None:
                ep.superseded_s = t_s
            if t_s - ep.superseded_s > self.lease_s:
                ep.duplicate = True     # a dead one would have left the graph by now
            else:
                restarted.append(newest[ep.node])
        return gone, restarted

    def _note_recorders(self, t_s, live, stopped, gone):
        """Remember whether a recorder records, and since when and which ones stopped if none does."""
        if live:
            self._ever_recorded = True
            self._unrecorded_since = None
            self._gone = ()
            self._heartbeat_lost = False
        elif self._ever_recorded and self._unrecorded_since is None:
            self._unrecorded_since = t_s
            self._gone = tuple(stopped) or tuple(sorted({ep.node for ep in gone}))
            self._heartbeat_lost = bool(stopped)

    def _next_state(self, restarted, live):
        """The recording state now, counting each new interruption."""
        if restarted:
            state = RESTARTED
        elif live:
            state = RECORDED
        elif self._ever_recorded:
            state = NOT_RECORDED
        else:
            state = NEVER
        if state in (RESTARTED, NOT_RECORDED) and self._last_state not in (RESTARTED, NOT_RECORDED):
            self.interruptions += 1
        self._last_state = state
        return state

    def _verdict(self, t_s, state, live, restarted, values):
        """The status of ``state``, with its message."""
        names = ", ".join(live)
        if state == RESTARTED:
            ep = max(restarted, key=lambda e: e.first_seen_s)
            return RecordingStatus(
                WARN, state,
                f"recording interrupted: recorder {ep.node} restarted {t_s - ep.first_seen_s:.1f} s ago while its "
                f"earlier subscription is still listed (a killed recorder stays listed until its DDS lease "
                f"expires, ~{self.lease_s:g} s): likely not recorded in between; recorded by {names}",
                tuple(live), values)
        if state == RECORDED:
            return RecordingStatus(OK, state, f"recorded by {names}", tuple(live), values)
        if state == NOT_RECORDED:
            who = ", ".join(self._gone) or "recorder"
            if self._heartbeat_lost:
                return RecordingStatus(
                    WARN, state,
                    f"not recorded for {t_s - self._unrecorded_since:.1f} s: recorder {who} stopped its heartbeat "
                    f"(killed, unable to write, or stalled for more than its liveliness lease)", (), values)
            return RecordingStatus(
                WARN, state,
                f"not recorded for {t_s - self._unrecorded_since:.1f} s: recorder {who} gone (a killed recorder "
                f"is noticed only when its DDS lease expires, up to ~{self.lease_s:g} s after)", (), values)
        expected = ", ".join(self.recorder_nodes)
        if self.require_recording:
            return RecordingStatus(WARN, state, f"not recorded: no recorder ({expected}) has subscribed", (), values)
        return RecordingStatus(OK, state, "not recorded", (), values)
