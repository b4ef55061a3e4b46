"""Per-topic flow watch: a stream that was flowing and stops is noticed (no rclpy).

The recorder sees every recorded topic, so it is the node that can say on ``/diagnostics``
that another process died (its streams stop) even when that process cannot say it itself.

:class:`FlowWatch` keeps, per topic, a message count and the arrival time of the last
message; ``seen(topic, t_s)`` is called per message (a dict lookup, two stores: it sits on
the recorder's per-message path). ``check(now_s)`` (a timer) measures each topic's period
over windows of at least ``rate_window_s`` (messages per window: arrival bursts do not
bias it) and finds the stalled ones. A topic is *flowing* once it has delivered
``min_messages`` (latched or one-off topics never are); a flowing topic with no message
for longer than ``max(stall_periods × period, min_stall_s)`` is *stalled* until its next
message. Times are seconds of one monotonic clock.
"""
from __future__ import annotations

__all__ = ["FlowWatch", "TopicFlow"]


class TopicFlow:
    """One topic: ``messages``, ``last_s`` (last arrival), ``period_s`` (None until a rate
    window closed), the open rate window (start s, message count at its start) and
    ``stalled`` (True from the check that found it silent to its next message)."""
    __slots__ = ("messages", "last_s", "period_s", "window_s", "window_count", "stalled")

    def __init__(self, t_s: float):
        self.messages = 1
        self.last_s = t_s
        self.period_s = None
        self.window_s = t_s
        self.window_count = 1
        self.stalled = False


class FlowWatch:
    """See the module docstring."""

    def __init__(self, stall_periods: float = 25.0, min_stall_s: float = 0.2, min_messages: int = 20,
                 rate_window_s: float = 1.0):
        if not (stall_periods > 0 and min_stall_s >= 0 and min_messages >= 2 and rate_window_s > 0):
            raise ValueError("FlowWatch: stall_periods > 0, min_stall_s >= 0, min_messages >= 2, "
                             "rate_window_s > 0")
        self.stall_periods = float(stall_periods)
        self.min_stall_s = float(min_stall_s)
        self.min_messages = int(min_messages)
        self.rate_window_s = float(rate_window_s)
        self.topics: dict = {}
        self.stalls = 0          # times a topic was found stalled
        self.returns = 0         # times a stalled topic delivered again

    def seen(self, topic: str, t_s: float) -> bool:
        """A message of ``topic`` arrived at ``t_s``; True if the topic was stalled (it is back:
        the caller may report that at once)."""
        f = self.topics.get(topic)
        if f is None:
            self.topics[topic] = TopicFlow(t_s)
            return False
        f.last_s = t_s
        f.messages += 1
        if f.stalled:
            f.stalled = False
            f.window_s, f.window_count = t_s, f.messages   # the silence is no rate sample
            self.returns += 1
            return True
        return False

    def limit_s(self, f: TopicFlow) -> float:
        """Silence (s) after which the flowing topic ``f`` counts as stalled."""
        return max(self.stall_periods * f.period_s, self.min_stall_s)

    def check(self, now_s: float) -> list:
        """Topics found stalled by this check (newly): list of (topic, silent s, period s)."""
        new = []
        for topic, f in self.topics.items():
            if f.stalled:
                continue
            n = f.messages - f.window_count
            if n > 0 and f.last_s - f.window_s >= self.rate_window_s:
                # the window ends at its last message: messages / time between first and last
                f.period_s = (f.last_s - f.window_s) / n
                f.window_s, f.window_count = f.last_s, f.messages
            if f.period_s is None or f.messages < self.min_messages:
                continue
            silent = now_s - f.last_s
            if silent > self.limit_s(f):
                f.stalled = True
                self.stalls += 1
                new.append((topic, silent, f.period_s))
        return new

    def stalled(self, now_s: float) -> list:
        """(topic, silent s, period s) of every topic stalled now, in first-seen order."""
        return [(t, now_s - f.last_s, f.period_s) for t, f in self.topics.items() if f.stalled]

    def flowing(self) -> int:
        """Number of topics flowing and not stalled."""
        return sum(1 for f in self.topics.values()
                   if not f.stalled and f.period_s is not None and f.messages >= self.min_messages)

    def describe(self, now_s: float, limit: int = 8) -> str:
        """'' when nothing is stalled, else ``stopped: /thigh_r/imu/data_raw (was 100 Hz), ...``.
        No durations: the text changes only when the set of stopped topics does."""
        st = self.stalled(now_s)
        if not st:
            return ""
        parts = [f"{t} (was {1.0 / p:.3g} Hz)" for t, _, p in st[:limit]]
        more = f" and {len(st) - limit} more" if len(st) > limit else ""
        return "stopped: " + ", ".join(parts) + more
