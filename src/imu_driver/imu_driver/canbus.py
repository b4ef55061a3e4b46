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
