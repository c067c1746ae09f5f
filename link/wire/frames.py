"""The frame tables both nodes use on the bus: the per-frame work of a tick from
preallocated state. ``TxFrame``: one reused ``can.Message`` per transmitted frame, its
values in the DBC's signal order (link.wire.signals names the positions), the rolling
counter and the saturation count; ``RxTable``: one value list per received frame, the
counter monitor, the counted reasons a frame was rejected. (link.wire.frame_table does a
tick's frames in one compiled call.)
"""

from __future__ import annotations

import time

import can

from link.errors import BusDown
from link.wire.codec import DECODE_ERRORS, SATURATED_SHIFT, CounterMonitor, codec
from link.wire.transport import BUS_ERRORS


class TxFrame:
    """One transmitted frame: ``values`` (in ``codec(name).signals`` order), then ``send``."""

    __slots__ = ("codec", "msg", "values", "counter", "sent", "saturated", "last_saturated")

    def __init__(self, name: str):
        self.codec = codec(name)
        self.msg = self.codec.new_message()
        self.values = [0.0] * len(self.codec.signals)
        self.counter = 0
        self.sent = 0
        self.saturated = 0  # frames with a value beyond its DBC range (sent as the range end)
        self.last_saturated = False  # the last one did; ``values`` then holds what was sent

    def send(self, bus: can.BusABC, corrupt: bool = False) -> None:
        """Encode and send; ``corrupt`` flips the first byte after encoding (fault injection)."""
        self.last_saturated = not self.codec.encode(self.values, self.counter, self.msg.data)
        if self.last_saturated:
            self.saturated += 1
        if corrupt:
            self.msg.data[0] ^= 0xFF
        self.counter = (self.counter + 1) & 15
        if put_on_bus(bus, self.msg, self.codec.name):
            self.sent += 1


def put_on_bus(bus: can.BusABC, msg: can.Message, name: str) -> bool:
    """One frame sent: BusDown on a bus error; False when a NodeBus says the bus is down
    (counted there), True otherwise."""
    try:
        ok = bus.send(msg)
    except BUS_ERRORS as exc:
        raise BusDown(f"sending {name}: {exc}") from None
    return ok is not False


class RxFrame:
    """The newest valid copy of one received frame."""

    __slots__ = (
        "codec",
        "values",
        "monitor",
        "received",
        "fresh",
        "t_rx",
        "rx_tick",
        "saturated",
        "saturated_mask",
        "reported_mask",
        "period_ticks",
        "seen_tick",
    )

    def __init__(self, name: str, rate_hz: float = 0.0):
        self.codec = codec(name)
        self.values = [0.0] * len(self.codec.signals)
        self.monitor = CounterMonitor()
        self.received = 0  # valid frames
        self.fresh = False  # set on each valid frame; the consumer clears it
        self.t_rx = 0.0  # time.monotonic() of the last valid frame
        self.rx_tick = -1  # the receiver's tick of the last valid frame (set by the node)
        self.saturated = [0] * len(self.codec.signals)  # frames with signal i at a range end
        self.saturated_mask = 0  # ... in the newest frame (bit i: signal i)
        self.reported_mask = 0  # signals the node has reported (its business)
        self.period_ticks = self.codec.cycle_time_s * rate_hz  # its period in receiver ticks (0: unknown)
        self.seen_tick = -1  # the receiver's tick of its last copy the counter monitor saw


class RxTable:
    """Dispatch of received frames by id, with validation and counters. ``rate_hz``: the
    receiver's tick rate, so that ``feed``'s ``tick`` tells the counter monitor how many of a
    frame's periods passed since its last copy (link.wire.codec.CounterMonitor: a gap of more
    than 8 frames is then counted as lost, not as a step back)."""

    def __init__(self, names: list[str], rate_hz: float = 0.0):
        self.frames = {}
        for n in names:
            f = RxFrame(n, rate_hz)
            self.frames[f.codec.frame_id] = f
        self.by_name = {f.codec.name: f for f in self.frames.values()}
        self.rx = 0
        self.unknown = 0
        self.invalid = {reason: 0 for reason in DECODE_ERRORS.values()}
        self.saturated_frames = 0  # valid frames with a signal at a range end (link.wire.codec)
        self._scratch = {fid: [0.0] * len(f.values) for fid, f in self.frames.items()}

    def feed(self, msg: can.Message, tick: int = -1) -> RxFrame | None:
        """Validate and store one frame (``tick``: the receiver's, -1: unknown); the RxFrame
        updated, or None (ignored, counted)."""
        self.rx += 1
        f = self.frames.get(msg.arbitration_id)
        if f is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self.unknown += 1
            return None
        scratch = self._scratch[msg.arbitration_id]
        counter = f.codec.decode(msg.data, scratch)
        if counter < 0:
            self.invalid[DECODE_ERRORS[counter]] += 1
            return None
        sat = counter >> SATURATED_SHIFT
        periods = 0.0
        if tick >= 0:
            if f.seen_tick >= 0 and f.period_ticks > 0:
                periods = (tick - f.seen_tick) / f.period_ticks
            f.seen_tick = tick
        if not f.monitor.update(counter & 15, periods):
            return None  # a repeat: counted by the monitor, not used
        f.saturated_mask = sat
        if sat:
            self.saturated_frames += 1
            for i in range(len(f.saturated)):
                if sat >> i & 1:
                    f.saturated[i] += 1
        f.values[:] = scratch
        f.received += 1
        f.fresh = True
        f.t_rx = time.monotonic()
        return f

    def lost(self) -> int:
        return sum(f.monitor.lost for f in self.frames.values())

    def repeats(self) -> int:
        return sum(f.monitor.repeats for f in self.frames.values())

    def counts(self) -> dict:
        return {
            "rx": self.rx,
            "unknown": self.unknown,
            "lost": self.lost(),
            "repeats": self.repeats(),
            "invalid": dict(self.invalid),
            "backward": sum(f.monitor.backward for f in self.frames.values()),
            "saturated": self.saturated_frames,
            "saturated_signals": {
                f"{f.codec.name}.{n}": c
                for f in self.frames.values()
                for n, c in zip(f.codec.signals, f.saturated)
                if c
            },
            "per_frame": {f.codec.name: f.received for f in self.frames.values()},
        }
