"""Pairing the segments' orientation samples into instants, and the uncertainty rule (no ROS).

Shared by the joint-angle node (sample by sample, as messages arrive) and ``validation
reprocess`` (a whole recording), so offline angles come from the very same instants.

An *instant* collects at most one sample per segment whose stamps all lie within
``tol_ns`` (ns, sample time) of each other. A sample joins the pending instant that lacks
its segment and whose stamp span including the sample is smallest and ``<= tol_ns``;
otherwise it opens a new instant, kept in the pending list in order of its earliest stamp.
The live node's :class:`InstantPairing` adds arrival times, late and absent segments; when
its instants time out is :mod:`joint_angles.deadline`.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from joint_angles.deadline import (AUTO_DEADLINE_INITIAL_S, AUTO_DEADLINE_MAX_S, AUTO_DEADLINE_MIN_S,
                                   AUTO_DEADLINE_PERIODS, AUTO_DEADLINE_SPREADS, DEADLINE_GRACE_S, SPREAD_MEMORY_S,
                                   TIMING_UPDATE_S, DeadlineTiming)

__all__ = ["PendingInstant", "instant_for", "cluster_instants", "suppress_uncertain", "Instant", "SegmentState",
           "InstantPairing", "STAMP_JUMP_NS", "AUTO_DEADLINE_PERIODS", "AUTO_DEADLINE_SPREADS", "AUTO_DEADLINE_MIN_S",
           "AUTO_DEADLINE_MAX_S", "AUTO_DEADLINE_INITIAL_S", "SPREAD_MEMORY_S", "TIMING_UPDATE_S", "DEADLINE_GRACE_S",
           "DeadlineTiming"]


class PendingInstant:
    """Hold an instant being filled.

    Parameters
    ----------
    key_ns : int
        Stamp of the first member, ns.

    Attributes
    ----------
    key_ns : int
        Earliest member stamp, ns.
    max_ns : int
        Latest member stamp, ns.
    samples : dict
        Segment → whatever the caller stores for that segment's sample.
    """
    __slots__ = ("key_ns", "max_ns", "samples")

    def __init__(self, key_ns: int):
        self.key_ns = key_ns
        self.max_ns = key_ns
        self.samples = {}


def instant_for(pending: list, t_ns: int, seg: str, tol_ns: int, open_instant=PendingInstant):
    """Find the instant a sample of ``seg`` belongs to.

    The chosen instant's ``key_ns``/``max_ns`` take the sample in; a new one is made by
    ``open_instant(t_ns)`` and inserted in order. The caller stores the sample in
    ``samples[seg]`` (an empty ``samples`` tells it the instant is new).

    Parameters
    ----------
    pending : list
        The open instants (objects with ``key_ns``, ``max_ns``, ``samples``) in ``key_ns``
        order, modified in place.
    t_ns : int
        Sample stamp, ns.
    seg : str
        Segment of the sample.
    tol_ns : int
        Largest stamp span of an instant, ns.
    open_instant : callable, optional
        ``open_instant(t_ns)`` makes a new instant.

    Returns
    -------
    PendingInstant
        The instant (of ``open_instant``'s type).
    """
    best, best_span = None, None
    for inst in pending:
        span = max(inst.max_ns, t_ns) - min(inst.key_ns, t_ns)
        if span <= tol_ns and seg not in inst.samples and (best_span is None or span < best_span):
            best, best_span = inst, span
    if best is not None:
        if t_ns < best.key_ns:
            best.key_ns = t_ns  # stays in order: the span is far below the sample period
        best.max_ns = max(best.max_ns, t_ns)
        return best
    inst = open_instant(t_ns)
    i = len(pending)
    while i > 0 and pending[i - 1].key_ns > t_ns:
        i -= 1
    pending.insert(i, inst)
    return inst


def cluster_instants(stamps: list, labels: list, tol_ns: int):
    """Apply the :func:`instant_for` rule in bulk over whole recordings, where it reduces to clusters.

    Samples taken in stamp order (ties: segment order) form clusters of consecutive stamps
    ``<= tol_ns`` apart; when every cluster spans at most ``tol_ns`` and holds each segment at
    most once, the rule makes exactly one instant of each (its first sample opens it, the others
    join it, the next cluster is farther than ``tol_ns``).

    Parameters
    ----------
    stamps : list of ndarray of int64, shape (n_k,)
        Per segment (in the segments' order) the stamps of its samples, ns, each increasing.
    labels : list of ndarray of int64, shape (n_k,)
        Per segment, values carried along (e.g. the sample indices).
    tol_ns : int
        Largest stamp span of an instant, ns.

    Returns
    -------
    tuple of 4 ndarray of int64, or None
        ``(segment index (E,), label (E,), instant of each sample (E,), first sample of each
        instant (M,))`` in stamp order; None where the clusters do not apply (then pair sample
        by sample with :func:`instant_for`).
    """
    order = [np.full(len(s), k, np.int64) for k, s in enumerate(stamps)]
    st, order, lab = (np.concatenate(x) if len(x) else np.zeros(0, np.int64) for x in (stamps, order, labels))
    if not len(st):
        return order, lab, np.zeros(0, np.int64), np.zeros(0, np.int64)
    srt = np.lexsort((order, st))
    st, order, lab = st[srt], order[srt], lab[srt]
    new = np.concatenate([[True], np.diff(st) > tol_ns])
    inst = np.cumsum(new) - 1
    first = np.flatnonzero(new)
    last = np.concatenate([first[1:], [len(st)]]) - 1
    if np.any(st[last] - st[first] > tol_ns):
        return None
    if np.any(np.bincount(inst * len(stamps) + order, minlength=len(first) * len(stamps)) > 1):
        return None
    return order, lab, inst, first


def suppress_uncertain(angles: np.ndarray, sigma: np.ndarray, valid: np.ndarray, max_sigma: float):
    """Suppress the angles too uncertain to publish.

    A valid angle whose 1-sigma uncertainty exceeds ``max_sigma`` becomes NaN, and so does its
    uncertainty: an angle that looks valid and is not is never published.

    Parameters
    ----------
    angles : ndarray
        Angles, rad, any shape.
    sigma : ndarray
        1-sigma uncertainty of each angle, rad, same shape.
    valid : ndarray of bool
        Same shape.
    max_sigma : float
        Largest uncertainty published, rad.

    Returns
    -------
    angles, sigma : ndarray
        New arrays, NaN where suppressed.
    over : ndarray of bool
        The angles so suppressed.
    """
    a = np.array(angles, dtype=float)
    e = np.array(sigma, dtype=float)
    over = np.asarray(valid, dtype=bool) & (e > max_sigma)
    a[over] = np.nan
    e[over] = np.nan
    return a, e, over


# --- the live pairing: instants, late and absent segments (the deadlines: joint_angles.deadline)

_RECENT_INSTANTS = 16   # published instants remembered, to tell how late a late sample was
# A stamp this far from the segments streaming right now is a clock fault, not a sample
# time: accepting it would make every later sample of the others look late (or stale).
STAMP_JUMP_NS = 1_000_000_000
_STREAMING_WALL_S = 0.5  # a segment is "streaming" if it delivered this recently


class Instant(PendingInstant):
    """Hold a pending instant of the live pairing.

    Parameters
    ----------
    key_ns : int
        Stamp of the first member, ns.
    first_wall : float
        Arrival of the first sample, clock s.

    Attributes
    ----------
    samples : dict
        Segment → the caller's sample.
    first_wall, last_wall : float
        Arrival of its first and latest sample, clock s.
    overdue : bool
        Past its deadline when last looked at (it times out a grace later).
    """
    __slots__ = ("first_wall", "last_wall", "overdue")

    def __init__(self, key_ns: int, first_wall: float):
        super().__init__(key_ns)
        self.first_wall = first_wall
        self.last_wall = first_wall
        self.overdue = False


class SegmentState:
    """Hold what the pairing knows of one segment.

    Newest stamp (``newest_ns``, ns, -1: none), arrivals (``last_wall``, ``last_accept_wall``,
    clock s), counts (``received``, ``late``, ``non_finite``, ``timeouts``, ``bad_stamp``,
    ``missed_reports``), whether it is ``absent`` (not waited for), its latest stamp step
    (``period_ns``) and from which stamp its bridge reported it missed (``missed_from_ns``).
    """
    __slots__ = ("newest_ns", "last_wall", "received", "late", "non_finite", "timeouts", "absent",
                 "last_late_wall", "bad_stamp", "last_accept_wall", "period_ns", "missed_from_ns",
                 "missed_reports")

    def __init__(self):
        self.newest_ns = -1
        self.last_wall = None
        self.received = 0
        self.late = 0
        self.non_finite = 0
        self.timeouts = 0
        self.absent = False
        self.last_late_wall = -math.inf
        self.bad_stamp = 0
        self.last_accept_wall = -math.inf
        self.period_ns = 0        # the latest stamp step, for the tolerance check
        self.missed_from_ns = None   # its bridge reported the sample of this stamp missed
        self.missed_reports = 0


def _ignore(*_args):
    return None


class InstantPairing(DeadlineTiming):
    """Which samples of which segments form one instant, and when an instant goes out.

    No ROS: stamps in ns, arrival times from ``clock()`` (monotonic s, injected). Instants
    leave through ``publish(instant, now)``, oldest first, once each segment has delivered
    its sample, or a newer one (delivery is in order per segment), or is absent, or was
    reported missed; else at :meth:`on_deadline` one deadline after its first sample arrived
    (plus a grace), its silent segments then absent until they send again. ``report(kind,
    seg, **info)`` hears each event worth a warning (see :meth:`_report` callers).

    Parameters
    ----------
    segments : sequence of str
        Segments in order; the first present one stamps an instant.
    tol_ns : int
        Largest stamp difference (ns) within one instant.
    deadline_param : float
        Deadline (s); 0: automatic (``AUTO_DEADLINE_*``).
    clock : callable
        () -> monotonic time (s).
    publish, report : callable
        See above.
    """

    def __init__(self, segments, tol_ns: int, deadline_param: float, clock, publish, report=_ignore):
        self.segments = tuple(segments)
        self.tol_ns = int(tol_ns)
        super().__init__(deadline_param)
        self._clock, self._publish, self._report = clock, publish, report
        self.state = {s: SegmentState() for s in self.segments}
        self.pending = []                 # Instant, sorted by key_ns
        self.last_published_ns = None
        self.published = 0
        self.incomplete = 0
        self._recent = deque(maxlen=_RECENT_INSTANTS)
        # A bridge reported the SYNC of this stamp overdue (no board sampled), and how often.
        self.no_sync_from_ns = None
        self.no_sync_reports = 0
        # Every segment went absent at once: the first sample back makes them all waited for.
        self._absent_by_silence = False
        self.all_silent = False
        self.silence_s = self.silence_after_s()

    # --- input -----------------------------------------------------------------------------
    def streaming(self, now: float) -> bool:
        """Tell whether any segment delivered within the last ``_STREAMING_WALL_S``.

        Parameters
        ----------
        now : float
            Clock time, s; see :meth:`next_due`.

        Returns
        -------
        bool
        """
        return any(now - st.last_accept_wall < _STREAMING_WALL_S for st in self.state.values())

    def _stamp_plausible(self, seg: str, t_ns: int, now: float) -> bool:
        """False for a stamp far from those of the other segments streaming right now.

        When nobody else is streaming (start, or all boards restarted together) any stamp
        is accepted, and a common jump back in time restarts the pairing.
        """
        newest = -1
        for s, st in self.state.items():
            if s != seg and st.newest_ns > newest and now - st.last_accept_wall < _STREAMING_WALL_S:
                newest = st.newest_ns
        if newest >= 0:
            return abs(t_ns - newest) <= STAMP_JUMP_NS
        if self.last_published_ns is not None and t_ns < self.last_published_ns - STAMP_JUMP_NS:
            self._report("stamps_jumped_back", seg, t_ns=t_ns)
            self.last_published_ns = None
            self.pending.clear()
            for st in self.state.values():
                st.newest_ns = -1
        return True

    def _end_absence(self, st: SegmentState, seg: str, t_ns: int) -> bool:
        """A sample stamped ``t_ns`` from ``seg``: if the segment was absent, or reported
        missed from that stamp or an earlier one, it is back. Returns whether it was."""
        back = st.absent or (st.missed_from_ns is not None and t_ns >= st.missed_from_ns - self.tol_ns)
        if back:
            st.absent = False
            st.missed_from_ns = None
            self._report("back", seg, t_ns=t_ns)
        return back

    def _note_late_arrival(self, t_ns: int, now: float) -> None:
        """A sample for an instant already published: how long after that instant's first
        sample it came counts as an arrival spread."""
        for inst in reversed(self._recent):
            if abs(t_ns - inst.key_ns) <= self.tol_ns:
                self._note_spread(now - inst.first_wall)
                return

    def take(self, seg: str, t_ns: int, sample) -> bool:
        """Take a sample of ``seg`` and publish what is complete.

        Parameters
        ----------
        seg : str
            Segment of the sample.
        t_ns : int
            Sample stamp, ns.
        sample : object
            What ``publish`` gets back in ``instant.samples[seg]``.

        Returns
        -------
        bool
            Whether it was paired (False: dropped as implausible or late, counted and reported).
        """
        now = self._clock()
        st = self.state[seg]
        st.received += 1
        st.last_wall = now
        if not self._stamp_plausible(seg, t_ns, now):
            st.bad_stamp += 1
            self._report("bad_stamp", seg, t_ns=t_ns, count=st.bad_stamp)
            return False
        if self.no_sync_from_ns is not None and t_ns >= self.no_sync_from_ns - self.tol_ns:
            self.no_sync_from_ns = None     # that SYNC came (late), or SYNC is back
        if self.last_published_ns is not None and t_ns <= self.last_published_ns + self.tol_ns:
            self._note_late_arrival(t_ns, now)
            if self._end_absence(st, seg, t_ns):
                # Back from silence: its first sample may be for an instant already out.
                st.newest_ns = max(st.newest_ns, t_ns)
                return False
            st.late += 1
            st.last_late_wall = now
            self._report("late", seg, t_ns=t_ns, count=st.late)
            return False
        self._end_absence(st, seg, t_ns)
        if self._absent_by_silence:
            # Back after every segment was silent: wait (a deadline at most) for all of them.
            self._absent_by_silence = False
            for other in self.state.values():
                other.absent = False
        st.last_accept_wall = now
        if t_ns > st.newest_ns:
            if st.newest_ns > 0:
                st.period_ns = t_ns - st.newest_ns
            st.newest_ns = t_ns
        inst = instant_for(self.pending, t_ns, seg, self.tol_ns, lambda key_ns: Instant(key_ns, now))
        inst.last_wall = now
        inst.samples[seg] = sample
        self.flush(now)
        return True

    def missed(self, seg: str, t_ns: int) -> bool:
        """Note that ``seg``'s bridge reports the sample stamped ``t_ns`` missed.

        The instants from that stamp on do not wait for ``seg`` until it sends again.

        Parameters
        ----------
        seg : str
        t_ns : int
            Stamp of the missed sample, ns.

        Returns
        -------
        bool
            Whether this was news (not known already, nor the sample in, nor its instant out).
        """
        st = self.state[seg]
        if st.absent or st.missed_from_ns is not None or t_ns <= st.newest_ns:
            return False
        if self.last_published_ns is not None and t_ns <= self.last_published_ns + self.tol_ns:
            return False
        st.missed_from_ns = t_ns
        st.missed_reports += 1
        self._report("missed", seg, t_ns=t_ns)
        self.flush(self._clock())
        return True

    def no_sync(self, seg: str, t_ns: int) -> bool:
        """Note that ``seg``'s bridge reports the SYNC of stamp ``t_ns`` overdue (no board sampled).

        Changes no waiting.

        Parameters
        ----------
        seg : str
        t_ns : int
            Stamp of the SYNC, ns.

        Returns
        -------
        bool
            Whether this was news (not known already, no sample of that stamp or later in, some
            segment streaming).
        """
        if self.no_sync_from_ns is not None or self.last_published_ns is None:
            return False
        now = self._clock()
        if t_ns <= self.last_published_ns + self.tol_ns or not self.streaming(now):
            return False
        if t_ns <= max(st.newest_ns for st in self.state.values()) + self.tol_ns:
            return False
        self.no_sync_from_ns = t_ns
        self.no_sync_reports += 1
        self._report("no_sync", seg, t_ns=t_ns, count=self.no_sync_reports)
        return True

    # --- output ----------------------------------------------------------------------------
    def on_deadline(self) -> None:
        """Time out what is overdue.

        Two-phase: an instant found past its deadline is only marked, and times out a grace later
        (:meth:`next_due`), so samples already queued behind the caller's timer get one pass to
        complete it.
        """
        now = self._clock()
        self.flush(now, timeouts=True)
        for inst in self.pending:
            if now - inst.first_wall >= self.deadline_s - 1e-4:   # 0.1 ms: clock reads apart
                inst.overdue = True

    def flush(self, now: float, timeouts: bool = False) -> None:
        """Publish the oldest instants that wait for nothing (or, with ``timeouts``, are overdue).

        Parameters
        ----------
        now : float
            Clock time, s.
        timeouts : bool, optional
            Also publish overdue instants.
        """
        while self.pending:
            inst = self.pending[0]
            limit = inst.key_ns + self.tol_ns
            if len(inst.samples) == len(self.segments):
                waiting = ()
            else:
                waiting = [s for s in self.segments if s not in inst.samples and self._waited_for(s, limit)]
            if waiting:
                if not (timeouts and inst.overdue):
                    return
                for s in waiting:
                    st = self.state[s]
                    st.timeouts += 1
                    st.absent = True
                    self._report("deadline", s, t_ns=inst.key_ns, deadline_s=self.deadline_s)
            self.pending.pop(0)
            self._out(inst, now)

    def _waited_for(self, seg: str, limit: int) -> bool:
        """Whether an instant of stamps up to ``limit`` (not holding ``seg``) waits for it:
        not if it is absent, sent a newer sample already, or was reported missed since."""
        st = self.state[seg]
        if st.absent or st.newest_ns > limit:
            return False
        return st.missed_from_ns is None or limit < st.missed_from_ns

    def _out(self, inst: Instant, now: float) -> None:
        if self.last_published_ns is None or inst.key_ns > self.last_published_ns:
            self.last_published_ns = inst.key_ns
        self._recent.append(inst)
        if len(inst.samples) < len(self.segments):
            self.incomplete += 1
        else:
            spread_s = inst.last_wall - inst.first_wall
            if spread_s > self._spread_now:
                self._note_spread(spread_s)
        self.published += 1
        self.all_silent = False
        self._publish(inst, now)

    def missed_after(self, key_ns: int) -> list:
        """List the segments reported missed from an instant later than ``key_ns`` on.

        Parameters
        ----------
        key_ns : int
            Instant stamp, ns.

        Returns
        -------
        list of str
        """
        return [s for s in self.segments if self.state[s].missed_from_ns is not None
                and self.state[s].missed_from_ns > key_ns + self.tol_ns]

    def no_sync_after(self, key_ns: int) -> bool:
        """Tell whether a SYNC of a stamp later than the instant ``key_ns`` (ns) is reported overdue.

        Parameters
        ----------
        key_ns
            Instant stamp, ns (as in :meth:`missed_after`).

        Returns
        -------
        bool
        """
        return self.no_sync_from_ns is not None and self.no_sync_from_ns > key_ns + self.tol_ns

    def check_all_silent(self):
        """Check, at the all-silent watch's expiry (``silence_s`` after the last published instant).

        Returns
        -------
        float or None
            None if an instant is pending or all are silent already; the time (s) to look again
            if some sample came meanwhile; else 0.0: every segment is now absent (reported).
        """
        if self.pending or self.all_silent:
            return None
        now = self._clock()
        last = max((st.last_wall for st in self.state.values() if st.last_wall is not None), default=None)
        if last is not None and now - last < self.silence_s - 1e-4:
            return self.silence_s - (now - last)
        self.all_silent = True
        for st in self.state.values():
            if not st.absent:
                st.absent = True
                st.timeouts += 1
        self._absent_by_silence = True
        self._report("all_silent", None, t_ns=max((st.newest_ns for st in self.state.values()), default=0),
                     silence_s=self.silence_s)
        return 0.0
