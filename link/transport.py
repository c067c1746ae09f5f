"""Opening the bus, and the frame tables both nodes use on it.

A node opens its bus from python-can's ordinary configuration: ``--can-interface`` and
``--can-channel`` when given, else python-can's config file or ``CAN_INTERFACE`` /
``CAN_CHANNEL`` environment, else the hub on 127.0.0.1 (``hmw hub``). A remote hub
anywhere but the loopback address is refused: the project never sends traffic elsewhere.

``TxFrame`` and ``RxTable`` do the per-frame work of a tick from preallocated state: one
reused ``can.Message`` per transmitted frame, one value list per received frame, the
rolling counters and the counted reasons a frame was rejected.
"""

from __future__ import annotations

import socket
import time
from urllib.parse import urlparse

import can

from link.codec import DECODE_ERRORS, CounterMonitor, codec
from link.errors import HmwError
from link.hub import DEFAULT_PORT, LOOPBACK

_LOOPBACK_NAMES = {LOOPBACK, "localhost"}


class BusDown(HmwError):
    """The bus went away (hub closed, adapter unplugged)."""


def hub_url(port: int = DEFAULT_PORT) -> str:
    return f"ws://{LOOPBACK}:{port}/"


def bus_config(interface: str | None, channel: str | None, port: int = DEFAULT_PORT) -> dict:
    """The python-can configuration a node will use (see the module docstring)."""
    if interface is None and channel is None:
        try:
            cfg = dict(can.util.load_config())
        except can.CanInterfaceNotImplementedError:
            cfg = {}
        if cfg.get("interface"):
            interface, channel = cfg["interface"], cfg.get("channel")
    if interface is None:
        interface, channel = "remote", channel or hub_url(port)
    if interface == "remote":
        channel = channel or hub_url(port)
        host = urlparse(channel if "://" in channel else "ws://" + channel).hostname
        if host not in _LOOPBACK_NAMES:
            raise HmwError(f"--can-channel: the hub must be on {LOOPBACK}, got {channel!r}")
    return {"interface": interface, "channel": channel}


def open_bus(interface: str | None = None, channel: str | None = None, port: int = DEFAULT_PORT,
             connect_timeout_s: float = 10.0) -> can.BusABC:
    """Open the node's bus, retrying for up to ``connect_timeout_s`` while the hub starts."""
    cfg = bus_config(interface, channel, port)
    deadline = time.monotonic() + connect_timeout_s
    delay = 0.02
    while True:
        try:
            bus = can.Bus(**cfg)
            _tune_remote(bus)
            return bus
        except (OSError, can.CanError) as exc:
            if time.monotonic() + delay > deadline:
                raise BusDown(f"cannot open CAN bus {cfg['interface']}:{cfg['channel']}: {exc}") from None
            time.sleep(delay)
            delay = min(2 * delay, 0.5)


def _tune_remote(bus: can.BusABC) -> None:
    """Two settings of a python-can-remote client socket, for a hub on the loopback:
    - TCP_NODELAY: the client leaves Nagle's algorithm on, so the second of two frames
      sent back to back can wait for the first one's (delayed) acknowledgement; a node
      that sends several frames in a tick groups them with ``Burst`` instead;
    - no masking: RFC 6455 masking exists for proxies between browser and server, and
      python-can-remote masks byte by byte in Python (15 us a frame); the hub accepts
      unmasked frames."""
    ws = getattr(getattr(bus, "remote_protocol", None), "_ws", None)
    if ws is None:
        return
    if hasattr(ws, "mask"):
        ws.mask = False
    sock = getattr(ws, "socket", None)
    if sock is not None:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


class Burst:
    """Frames sent inside ``with Burst(bus):`` leave in one TCP segment (TCP_CORK) when the
    bus is a remote hub client: one wake-up of the hub for a tick's frames instead of one
    per frame. A no-op on any other bus."""

    __slots__ = ("_sock",)

    def __init__(self, bus: can.BusABC):
        ws = getattr(getattr(bus, "remote_protocol", None), "_ws", None)
        self._sock = getattr(ws, "socket", None)

    def __enter__(self):
        if self._sock is not None:
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 1)
        return self

    def __exit__(self, *exc):
        if self._sock is not None:
            try:
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 0)
            except OSError:
                pass
        return False


def _bus_errors() -> tuple[type[BaseException], ...]:
    errors: list[type[BaseException]] = [OSError, can.CanError]
    try:
        from can_remote.websocket import WebsocketClosed
        errors.append(WebsocketClosed)
    except ImportError:
        pass
    return tuple(errors)


BUS_ERRORS = _bus_errors()   # what a bus may raise when it goes away


class TxFrame:
    """One transmitted frame: ``values`` (in ``codec(name).signals`` order), then ``send``."""

    __slots__ = ("codec", "msg", "values", "counter", "sent", "saturated")

    def __init__(self, name: str):
        self.codec = codec(name)
        self.msg = self.codec.new_message()
        self.values = [0.0] * len(self.codec.signals)
        self.counter = 0
        self.sent = 0
        self.saturated = 0

    def send(self, bus: can.BusABC, corrupt: bool = False) -> None:
        """Encode and send; ``corrupt`` flips the first byte after encoding (fault injection)."""
        if not self.codec.encode(self.values, self.counter, self.msg.data):
            self.saturated += 1
        if corrupt:
            self.msg.data[0] ^= 0xFF
        self.counter = (self.counter + 1) & 15
        try:
            bus.send(self.msg)
        except BUS_ERRORS as exc:
            raise BusDown(f"sending {self.codec.name}: {exc}") from None
        self.sent += 1


class RxFrame:
    """The newest valid copy of one received frame."""

    __slots__ = ("codec", "values", "monitor", "received", "fresh", "t_rx", "rx_tick")

    def __init__(self, name: str):
        self.codec = codec(name)
        self.values = [0.0] * len(self.codec.signals)
        self.monitor = CounterMonitor()
        self.received = 0      # valid frames
        self.fresh = False     # set on each valid frame; the consumer clears it
        self.t_rx = 0.0        # time.monotonic() of the last valid frame
        self.rx_tick = -1      # the receiver's tick of the last valid frame (set by the node)


class RxTable:
    """Dispatch of received frames by id, with validation and counters."""

    def __init__(self, names: list[str]):
        self.frames = {}
        for n in names:
            f = RxFrame(n)
            self.frames[f.codec.frame_id] = f
        self.by_name = {f.codec.name: f for f in self.frames.values()}
        self.rx = 0
        self.unknown = 0
        self.invalid = {reason: 0 for reason in DECODE_ERRORS.values()}
        self._scratch = {fid: [0.0] * len(f.values) for fid, f in self.frames.items()}

    def feed(self, msg: can.Message) -> RxFrame | None:
        """Validate and store one frame; the RxFrame updated, or None (ignored, counted)."""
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
        if not f.monitor.update(counter):
            return None           # a repeat: counted by the monitor, not used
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
        return {"rx": self.rx, "unknown": self.unknown, "lost": self.lost(),
                "repeats": self.repeats(), "invalid": dict(self.invalid),
                "backward": sum(f.monitor.backward for f in self.frames.values()),
                "per_frame": {f.codec.name: f.received for f in self.frames.values()}}


def poll(bus: can.BusABC, timeout: float | None) -> can.Message | None:
    """bus.recv, with the bus's going away raised as BusDown."""
    try:
        return bus.recv(timeout)
    except BUS_ERRORS as exc:
        raise BusDown(f"receiving: {exc}") from None
