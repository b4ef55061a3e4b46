"""Opening python-can buses the way every marcha node does, and unplugging virtual ones.

``open_bus`` builds a real python-can ``Bus`` (any interface) with the bitrate and
acceptance filters. For the ``virtual`` interface (buses connected inside one
process) :func:`unplug_virtual` emulates an adapter being pulled out: every bus
opened through :func:`open_bus` on that channel is shut down (their ``recv`` raises
``can.CanError``) and re-opening fails until the given time has passed. Tests and
the simulated rig use it to exercise the bridge's reopen-with-back-off path.
"""
from __future__ import annotations

import threading
import time
import weakref

import can

VALID_INTERFACES = tuple(sorted(can.VALID_INTERFACES))

_lock = threading.Lock()
_virtual_buses: dict = {}          # channel -> WeakSet of buses
_unplugged_until: dict = {}        # channel -> monotonic time


def open_bus(interface: str, channel: str, bitrate: int = 1000000, can_filters=None):
    """A python-can bus; raises ``can.CanError`` (or OSError) when it cannot be opened."""
    if interface == "virtual":
        with _lock:
            until = _unplugged_until.get(channel, 0.0)
            if time.monotonic() < until:
                raise can.CanInitializationError(f"virtual channel {channel!r} is unplugged")
        bus = can.Bus(interface="virtual", channel=channel, bitrate=bitrate, can_filters=can_filters,
                      receive_own_messages=False)
        with _lock:
            _virtual_buses.setdefault(channel, weakref.WeakSet()).add(bus)
        return bus
    kwargs = {"interface": interface, "channel": channel, "can_filters": can_filters}
    if interface not in ("socketcan", "socketcand", "udp_multicast"):
        kwargs["bitrate"] = bitrate   # socketcan's bitrate is set with `ip link`
    return can.Bus(**kwargs)


def unplug_virtual(channel: str, duration_s: float, keep=()) -> int:
    """Shut down every bus on virtual ``channel`` except ``keep``; refuse re-opening for
    ``duration_s``. Returns how many buses were shut down."""
    with _lock:
        _unplugged_until[channel] = time.monotonic() + duration_s
        buses = [b for b in _virtual_buses.get(channel, ()) if b not in keep]
    for bus in buses:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001 - a bus already shut down may complain; it is down either way
            pass
    return len(buses)


def frame_sender(bus):
    """``send(can_id, payload)`` for 11-bit data frames on ``bus``; raises ``can.CanError``.

    On python-can's virtual bus, ``VirtualBus.send`` deep-copies the message once per
    receiver (~25 µs each), which alone would keep a simulated 4-board rig from
    keeping 500 Hz on a loaded host. The same delivery (one fresh ``Message`` per
    receiver queue, one timestamp for all) is done here with plain constructors.
    Other interfaces use ``bus.send``.
    """
    from can.interfaces.virtual import VirtualBus

    if isinstance(bus, VirtualBus) and hasattr(bus, "channel") and hasattr(bus, "queue"):
        def send(can_id, payload):
            if not bus._open:   # noqa: SLF001 - the same check VirtualBus.send makes
                raise can.CanOperationError("Cannot operate on a closed bus")
            ts = time.time()
            for q in list(bus.channel):
                if q is not bus.queue:
                    q.put_nowait(can.Message(timestamp=ts, arbitration_id=can_id, data=payload,
                                             is_extended_id=False, is_rx=True, channel=bus.channel_id))
        return send

    def send(can_id, payload):
        bus.send(can.Message(arbitration_id=can_id, data=payload, is_extended_id=False))
    return send


def filters_match(filters, can_id: int, is_extended: bool) -> bool:
    """python-can acceptance-filter semantics: no filters accept everything."""
    if not filters:
        return True
    for f in filters:
        if "extended" in f and f["extended"] != is_extended:
            continue
        if (can_id & f["can_mask"]) == (f["can_id"] & f["can_mask"]):
            return True
    return False


class BusReader:
    """One receive thread for one bus, handing each frame to the listeners whose
    acceptance filters match it; a bus that fails is reported, closed and reopened
    with exponential back-off.

    Bridges composed in one process share one reader per (interface, channel)
    (:func:`shared_reader`): one thread wake-up per frame instead of one per bridge
    (python-can's virtual bus filters in ``recv``, after it woke the thread; a
    SocketCAN socket per bridge costs one syscall per bridge and frame). Listener
    callbacks run on the reader's thread: ``on_frame(msg)`` and ``on_state(state,
    reason)`` with state ``"up"`` or ``"down"``; an exception in one listener is
    passed to ``on_error(exc)`` and does not stop the others.

    Timed checks (a SYNC window closing): a listener's ``on_frame`` calls
    :meth:`wake_by` with a host time (s, ``time.time()``); once that has passed and a
    receive found the queue empty, every listener's ``on_idle(now)`` runs (every frame
    received before ``now`` was handled) and returns the next time it wants, or None.
    """

    def __init__(self, interface: str, channel: str, bitrate: int, backoff_min_s: float,
                 backoff_max_s: float, name: str = ""):
        self.interface, self.channel, self.bitrate = interface, channel, bitrate
        self.backoff_min_s, self.backoff_max_s = backoff_min_s, backoff_max_s
        self._listeners = []            # (filters, on_frame, on_state, on_error); copied on change
        self._lock = threading.Lock()
        self._bus = None
        self._state = "opening"
        self._filters_changed = False
        self._wake_at = None            # reader thread only (wake_by is called from on_frame)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name or f"can_reader_{channel}", daemon=True)
        self._started = False

    def _union_filters(self):
        filters = []
        for flt, *_ in self._listeners:
            if not flt:
                return None      # one listener takes everything
            filters.extend(flt)
        return filters

    def attach(self, filters, on_frame, on_state, on_error, on_idle=None) -> None:
        with self._lock:
            self._listeners = self._listeners + [(filters, on_frame, on_state, on_error, on_idle)]
            self._filters_changed = True
            up = self._state == "up"
            if not self._started:
                self._started = True
                self._thread.start()
        if up:
            on_state("up", "")

    def detach_listener(self, on_frame) -> int:
        """Remove a listener; returns how many remain."""
        with self._lock:
            self._listeners = [ls for ls in self._listeners if ls[1] != on_frame]  # bound methods: ==, not is
            self._filters_changed = True
            return len(self._listeners)

    def wake_by(self, when_s: float) -> None:
        """Run the listeners' ``on_idle`` once host time ``when_s`` (s) has passed and the
        queue is empty. Only from a listener callback (the reader's thread)."""
        if self._wake_at is None or when_s < self._wake_at:
            self._wake_at = when_s

    def _run_idle(self) -> None:
        now = time.time()
        self._wake_at = None
        for _, _, _, on_error, on_idle in self._listeners:
            if on_idle is None:
                continue
            try:
                when = on_idle(now)
            except Exception as exc:  # noqa: BLE001 - one listener's bug must not stop the bus
                on_error(exc)
                continue
            if when is not None:
                self.wake_by(when)

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and close the bus."""
        self._stop.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)

    def _notify_state(self, state: str, reason: str) -> None:
        with self._lock:
            self._state = state
            listeners = self._listeners
        for _, _, on_state, on_error, _ in listeners:
            try:
                on_state(state, reason)
            except Exception as exc:  # noqa: BLE001 - one listener's bug must not stop the bus
                on_error(exc)

    def _run(self) -> None:
        backoff = self.backoff_min_s
        bus = None
        while not self._stop.is_set():
            if bus is None:
                try:
                    with self._lock:
                        filters = self._union_filters()
                        self._filters_changed = False
                    bus = open_bus(self.interface, self.channel, self.bitrate, filters)
                    backoff = self.backoff_min_s
                    self._notify_state("up", "")
                except (can.CanError, OSError, ValueError) as exc:
                    self._notify_state("down", f"cannot open: {exc}")
                    self._stop.wait(backoff)
                    backoff = min(backoff * 2, self.backoff_max_s)
                    continue
            if self._filters_changed:
                with self._lock:
                    filters = self._union_filters()
                    self._filters_changed = False
                bus.set_filters(filters)
            timeout = 0.1
            if self._wake_at is not None:
                timeout = min(timeout, max(0.0, self._wake_at - time.time()))
            try:
                msg = bus.recv(timeout=timeout)
            except (can.CanError, OSError, ValueError) as exc:
                self._notify_state("down", f"receive failed: {exc}")
                try:
                    bus.shutdown()
                except Exception:  # noqa: BLE001 - the bus is gone either way
                    pass
                bus = None
                self._stop.wait(backoff)
                backoff = min(backoff * 2, self.backoff_max_s)
                continue
            if msg is None:
                if self._wake_at is not None and time.time() >= self._wake_at:
                    self._run_idle()
                continue
            can_id, ext = msg.arbitration_id, msg.is_extended_id
            for filters, on_frame, _, on_error, _ in self._listeners:
                if msg.is_error_frame or filters_match(filters, can_id, ext):
                    try:
                        on_frame(msg)
                    except Exception as exc:  # noqa: BLE001 - a bug must not kill the receive thread
                        on_error(exc)
        if bus is not None:
            bus.shutdown()


_readers: dict = {}   # (interface, channel) -> BusReader


def attach_reader(interface: str, channel: str, bitrate: int, backoff_min_s: float, backoff_max_s: float,
                  filters, on_frame, on_state, on_error, shared: bool = True, on_idle=None) -> BusReader:
    """Attach a listener to the process's :class:`BusReader` for (interface, channel),
    created by the first caller (whose bitrate and back-off it keeps), or, with
    ``shared=False``, to a reader of its own. Release it with :func:`release_reader`."""
    with _lock:
        reader = _readers.get((interface, channel)) if shared else None
        if reader is None:
            reader = BusReader(interface, channel, bitrate, backoff_min_s, backoff_max_s,
                               name=f"can_reader_{channel}")
            if shared:
                _readers[(interface, channel)] = reader
        reader.attach(filters, on_frame, on_state, on_error, on_idle)
        return reader


def release_reader(reader: BusReader, on_frame) -> None:
    """Detach ``on_frame`` from ``reader``; the last listener stops it and closes the bus."""
    with _lock:
        left = reader.detach_listener(on_frame)
        if not left and _readers.get((reader.interface, reader.channel)) is reader:
            del _readers[(reader.interface, reader.channel)]
    if not left:
        reader.stop()
