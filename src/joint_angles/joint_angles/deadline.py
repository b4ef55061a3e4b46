"""When the live pairing's instants time out: the deadline, the arrival spreads, the all-silent time (no ROS).

The deadline is either fixed (``deadline_s`` > 0) or automatic: it follows the fastest
segment's sample period (from the stamps) and the arrival spread of recent instants, within
a floor and a ceiling. Clock times are the injected monotonic clock's, s.
"""
from __future__ import annotations

from collections import deque

__all__ = ["AUTO_DEADLINE_PERIODS", "AUTO_DEADLINE_SPREADS", "AUTO_DEADLINE_MIN_S", "AUTO_DEADLINE_MAX_S",
           "AUTO_DEADLINE_INITIAL_S", "SPREAD_MEMORY_S", "TIMING_UPDATE_S", "DEADLINE_GRACE_S", "DeadlineTiming"]

# deadline_s 0 (automatic, the default): this many sample periods of the fastest segment
# (from the stamps), or this many times the largest arrival spread of the last
# SPREAD_MEMORY_S if that is longer, within the floor (below it the executor's own
# jitter makes NaN instants) and the ceiling (a host that delivers an instant's samples
# further apart than that is overloaded: its instants go NaN, and diagnostics say why);
# the initial value until a period is measured.
AUTO_DEADLINE_PERIODS = 1.2
AUTO_DEADLINE_SPREADS = 1.5
AUTO_DEADLINE_MIN_S = 0.003
AUTO_DEADLINE_MAX_S = 0.020
AUTO_DEADLINE_INITIAL_S = 0.012
SPREAD_MEMORY_S = 5.0
TIMING_UPDATE_S = 0.5   # how often the deadline and the all-silent watch follow the measured period
# An instant found past its deadline times out this much later, after the caller has
# taken whatever samples were already queued (see InstantPairing.on_deadline).
DEADLINE_GRACE_S = 0.0003


class DeadlineTiming:
    """The deadline and all-silent timing of :class:`joint_angles.pairing.InstantPairing` (its base class).

    Reads the subclass's ``state`` (segment → an object with ``period_ns``, the latest stamp
    step in ns) and ``pending`` (instants in stamp order, each with ``first_wall``, clock s,
    and ``overdue``); ``silence_s`` is set by the subclass once ``state`` exists.

    Parameters
    ----------
    deadline_param : float
        Deadline, s; 0: automatic (``AUTO_DEADLINE_*``).

    Attributes
    ----------
    deadline_param : float
        As given (or as :meth:`set_deadline_param` set it), s.
    deadline_s : float
        The deadline in force, s.
    silence_s : float
        Time after the last published instant at which every segment counts as silent, s.
    """

    def __init__(self, deadline_param: float):
        self.deadline_param = float(deadline_param)
        self.deadline_s = self.deadline_param or AUTO_DEADLINE_INITIAL_S
        # Arrival spread (s) of the instants: the largest per TIMING_UPDATE_S, the last
        # SPREAD_MEMORY_S of them; late samples count with how late they came.
        self._spread_now = 0.0
        self._spreads = deque(maxlen=int(round(SPREAD_MEMORY_S / TIMING_UPDATE_S)))

    def stream_period_s(self):
        """Return the fastest segment's sample period from its stamps.

        The minimum over segments: one segment's gap does not stretch it.

        Returns
        -------
        float or None
            Period, s; None while none is measured.
        """
        periods = [st.period_ns for st in self.state.values() if st.period_ns > 0]
        return min(periods) * 1e-9 if periods else None

    def recent_spread_s(self) -> float:
        """Return the largest arrival spread of the last ``SPREAD_MEMORY_S``, s."""
        return max(self._spread_now, max(self._spreads, default=0.0))

    def auto_deadline_s(self) -> float:
        """Return the automatic deadline, s (see ``AUTO_DEADLINE_*``)."""
        period_s = self.stream_period_s()
        if period_s is None:
            return AUTO_DEADLINE_INITIAL_S
        wanted = max(AUTO_DEADLINE_PERIODS * period_s, AUTO_DEADLINE_SPREADS * self.recent_spread_s())
        return min(AUTO_DEADLINE_MAX_S, max(AUTO_DEADLINE_MIN_S, wanted))

    def silence_after_s(self) -> float:
        """Return the time after the last published instant at which every segment counts as silent, s.

        One sample period (or the deadline while none is measured) plus the deadline.
        """
        period_s = self.stream_period_s()
        return (self.deadline_s if period_s is None else period_s) + self.deadline_s

    def set_deadline_param(self, deadline_s: float) -> bool:
        """Set a new deadline parameter.

        Parameters
        ----------
        deadline_s : float
            Deadline, s; 0: automatic.

        Returns
        -------
        bool
            :meth:`update_timing`'s answer.
        """
        self.deadline_param = float(deadline_s)
        return self.update_timing()

    def _note_spread(self, spread_s: float) -> None:
        """An instant's samples arrived ``spread_s`` apart (or a late one that much after the
        instant's first): an automatic deadline rises at once to cover it, and falls back
        only once it is ``SPREAD_MEMORY_S`` old."""
        if spread_s > self._spread_now:
            self._spread_now = spread_s
            if not self.deadline_param and AUTO_DEADLINE_SPREADS * spread_s > self.deadline_s:
                self.deadline_s = self.auto_deadline_s()

    def timing_tick(self) -> bool:
        """Move the spreads on one slot and update the timing; call every ``TIMING_UPDATE_S``.

        Returns
        -------
        bool
            :meth:`update_timing`'s answer.
        """
        self._spreads.append(self._spread_now)
        self._spread_now = 0.0
        return self.update_timing()

    def update_timing(self) -> bool:
        """Update the deadline and the all-silent time from what was measured.

        Returns
        -------
        bool
            True when the silence time changed (by over 1 %).
        """
        self.deadline_s = self.deadline_param or self.auto_deadline_s()
        silence_s = self.silence_after_s()
        if abs(silence_s - self.silence_s) > 0.01 * self.silence_s:
            self.silence_s = silence_s
            return True
        return False

    def next_due(self, now: float):
        """Return when the oldest pending instant needs :meth:`on_deadline`.

        Parameters
        ----------
        now : float
            Clock time, s.

        Returns
        -------
        float or None
            Clock time, s; None when nothing is pending.
        """
        if not self.pending:
            return None
        inst = self.pending[0]
        return now + DEADLINE_GRACE_S if inst.overdue else inst.first_wall + self.deadline_s
