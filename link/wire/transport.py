"""Opening the bus, and the frame tables both nodes use on it.

A node opens its bus from python-can's ordinary configuration: ``--can-interface`` and
``--can-channel`` when given, else python-can's config file or ``CAN_INTERFACE`` /
``CAN_CHANNEL`` environment, else the hub on 127.0.0.1 (``hmw hub``). A remote hub
anywhere but the loopback address is refused: the project never sends traffic elsewhere.
``hmw_ipc`` (link.wire.ipc_bus: Unix datagrams, no relay) takes a channel directory or
name; its channel is resolved here to the directory, so both nodes name the same one.

``NodeBus`` is the bus a node flies on: when the bus goes away (the hub dies or restarts)
it reopens it with back-off from a helper thread, so the loop never waits on a
connection, and counts what was lost meanwhile.

``TxFrame`` and ``RxTable`` do the per-frame work of a tick from preallocated state: one
reused ``can.Message`` per transmitted frame, one value list per received frame, the
rolling counters and the counted reasons a frame was rejected.
"""

from __future__ import annotations

import socket
import sys
import threading
import time
from urllib.parse import urlparse

import can

from link.errors import BusDown, HmwError
from link.wire.codec import DECODE_ERRORS, SATURATED_SHIFT, CounterMonitor, codec
from link.wire.hub import DEFAULT_CHANNEL, DEFAULT_PORT, LOOPBACK

_LOOPBACK_NAMES = {LOOPBACK, "localhost"}


def hub_url(port: int = DEFAULT_PORT) -> str:
    return f"ws://{LOOPBACK}:{port}/"


def bus_config(
    interface: str | None,
    channel: str | None,
    port: int = DEFAULT_PORT,
    require_log: bool = False,
    timing: dict | None = None,
) -> dict:
    """The python-can configuration a node will use (see the module docstring).
    ``require_log``: every frame must reach the bus log too (lockstep under ``hmw run``);
    a remote hub is the log by construction, hmw_ipc is told (``require_tap``), and a bus
    whose log is not ours to know (socketcan, a user's interface) is left as it is.
    ``timing``: CAN's timing on the virtual bus (``bitrate``, ``bus_clock``; hmw_ipc only,
    link.wire.bus_model)."""
    if interface is None and channel is None:
        try:
            cfg = dict(can.util.load_config())
        except can.CanInterfaceNotImplementedError:
            cfg = {}
        if cfg.get("interface"):
            interface, channel = cfg["interface"], cfg.get("channel")
    if interface is None:
        interface, channel = "remote", channel or hub_url(port)
    if interface == "hmw_ipc":
        from link.wire.ipc_bus import channel_dir

        try:
            channel = str(channel_dir(channel or DEFAULT_CHANNEL))
        except ValueError as exc:
            raise HmwError(f"--can-channel: {exc}") from None
        cfg = {"interface": interface, "channel": channel, **(timing or {})}
        return {**cfg, "require_tap": True} if require_log else cfg
    if timing:
        raise HmwError(
            f"--bitrate: CAN's timing is modelled on the hmw_ipc bus only, not on {interface!r} "
            "(link/data/topology.toml [bus] interface)"
        )
    if interface == "remote":
        channel = channel or hub_url(port)
        host = urlparse(channel if "://" in channel else "ws://" + channel).hostname
        if host not in _LOOPBACK_NAMES:
            raise HmwError(f"--can-channel: the hub must be on {LOOPBACK}, got {channel!r}")
    return {"interface": interface, "channel": channel}


def open_bus(
    interface: str | None = None,
    channel: str | None = None,
    port: int = DEFAULT_PORT,
    connect_timeout_s: float = 10.0,
    require_log: bool = False,
    timing: dict | None = None,
) -> can.BusABC:
    """Open the node's bus, retrying for up to ``connect_timeout_s`` while the hub starts."""
    cfg = bus_config(interface, channel, port, require_log, timing)
    deadline = time.monotonic() + connect_timeout_s
    delay = 0.02
    while True:
        try:
            return _connect(cfg)
        except BUS_ERRORS as exc:
            if time.monotonic() + delay > deadline:
                raise BusDown(f"cannot open CAN bus {cfg['interface']}:{cfg['channel']}: {exc}") from None
            time.sleep(delay)
            delay = min(2 * delay, 0.5)


def _connect(cfg: dict) -> can.BusABC:
    bus = can.Bus(**cfg)
    _tune_remote(bus)
    return bus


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
    per frame. A no-op on any other bus, a NodeBus included whose bus is not a hub client."""

    __slots__ = ("_bus", "_sock")

    def __init__(self, bus):
        self._bus = bus
        self._sock = None

    def __enter__(self):
        sock = _socket_of(self._bus)
        self._sock = sock
        if sock is not None:
            try:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 1)
            except OSError:
                self._sock = None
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


BUS_ERRORS = _bus_errors()  # what a bus may raise when it goes away
BURST_MAX = 16  # frames one node sends in a tick, at most
RESEND_S = 0.05  # lockstep, after a reconnection: the last burst again this often
GIL_SWITCH_S = 2e-4  # the GIL switch interval of a node with a reconnection helper


class NodeBus(can.BusABC):
    """The bus a node flies on, reopened with back-off when it goes away: a python-can bus
    (BusABC) around the bus it opened, so a caller holds a bus whichever it is.

    Only the loop's thread uses it. A send or receive that finds the bus gone closes it
    (an ``on_change("down", why)`` call) and wakes a helper thread, started with the bus
    at the default scheduling policy, that reopens it with exponential back-off
    (``backoff_s``: first delay, cap). The loop adopts the new bus at its next send or receive
    (``on_change("up", why)``), so it never waits on a connection: while the bus is down a
    send counts the frame in ``tx_lost`` and returns, and a receive returns None (after
    waiting up to its timeout for the reconnection, as a receive on a quiet bus would).

    Lockstep needs more than reconnection: a frame lost with the hub would stall both
    nodes. A node marks the start of each burst (``mark``); after a reconnection
    ``resend_if_reconnected`` sends that burst's frames again, unchanged, counters
    included, until the node's next burst, so a receiver that had them counts a repeat and
    ignores it, and one that had not takes them as new.
    """

    def __init__(
        self,
        bus: can.BusABC,
        cfg: dict | None = None,
        backoff_s: tuple[float, float] = (0.01, 0.05),
        on_change=None,
        helper_setup=None,
    ):
        super().__init__(channel=getattr(bus, "channel_info", type(bus).__name__))
        self.channel_info = f"{getattr(bus, 'channel_info', type(bus).__name__)}, reopened when it goes away"
        self.bus = bus
        self.helper_setup = helper_setup  # called first in the reconnection helper's thread
        self.cfg = cfg  # None: a bus given by the caller, never reopened
        self.backoff_s = backoff_s
        self.on_change = on_change or (lambda kind, text: None)
        self.up = True
        self.generation = 0  # +1 per reconnection
        self.outages = 0
        self.tx_lost = 0  # frames not sent because the bus was down
        self.attempts = 0  # connection attempts of the current outage
        self.last_error = ""
        self.down_since = 0.0  # time.monotonic() when it went down
        self.history: list[tuple[float, float]] = []  # (down, up) monotonic times, first 16
        self._pending: can.BusABC | None = None
        self._ready = threading.Event()
        self._closing = False
        self._wake = threading.Event()
        self._burst: list[can.Message | None] = [None] * BURST_MAX
        self._burst_n = 0
        self._burst_gen = 0
        self._last_resend = 0.0
        self.resends = 0  # bursts sent again after a reconnection
        self.tcp_socket = _socket_of(bus)  # a hub client's socket (Burst), else None
        self._thread: threading.Thread | None = None
        if cfg is not None:
            # The helper runs Python (the WebSocket handshake) while the loop ticks: a short
            # GIL switch interval bounds the loop's wait for the interpreter (default 5 ms).
            sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_S))
            self._thread = threading.Thread(target=self._reconnector, name="bus-reconnect", daemon=True)
            self._thread.start()

    @classmethod
    def open(
        cls,
        interface: str | None,
        channel: str | None,
        port: int = DEFAULT_PORT,
        on_change=None,
        connect_timeout_s: float = 10.0,
        require_log: bool = False,
        helper_setup=None,
        timing: dict | None = None,
    ) -> "NodeBus":
        cfg = bus_config(interface, channel, port, require_log, timing)
        bus = open_bus(interface, channel, port, connect_timeout_s, require_log, timing)
        return cls(bus, cfg, on_change=on_change, helper_setup=helper_setup)

    # --- CAN's timing (hmw_ipc with a bitrate; link.wire.bus_model) ---------------------------
    @property
    def timed(self) -> bool:
        return bool(getattr(self.bus, "timed", False))

    @property
    def time_ns(self) -> int:
        return self.bus.time_ns

    def set_time_ns(self, t_ns: int) -> None:
        self.bus.set_time_ns(t_ns)

    def advance(self, t_ns: int) -> None:
        """The simulated bus time to t_ns, promised to the others (IpcBus.advance)."""
        try:
            self.bus.advance(t_ns)
        except BUS_ERRORS as exc:
            self._down(f"sending: {exc}")

    def promise(self, t_ns: int) -> None:
        """Nothing will be sent before t_ns (IpcBus.promise): the other node may go on."""
        try:
            self.bus.promise(t_ns)
        except BUS_ERRORS as exc:
            self._down(f"sending: {exc}")

    def promise_next(self, t_ns: int) -> None:
        """The next frame sent carries the promise (IpcBus.promise_next)."""
        self.bus.promise_next(t_ns)

    def reached(self, t_ns: int) -> bool:
        try:
            return self.up and self.bus.reached(t_ns)
        except BUS_ERRORS as exc:
            self._down(f"receiving: {exc}")
            return False

    def next_crossing_ns(self) -> int | None:
        try:
            return self.bus.next_crossing_ns() if self.up else None
        except BUS_ERRORS as exc:
            self._down(f"receiving: {exc}")
            return None

    # --- the loop's side ------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> bool:
        """Send one frame; False (counted) if the bus is down (BusABC.send returns None: a
        caller that tells the two apart checks ``is not False``)."""
        if self._pending is not None:
            self._adopt()
        if self._burst_n < BURST_MAX:
            self._burst[self._burst_n] = msg
            self._burst_n += 1
        if not self.up:
            self.tx_lost += 1
            return False
        try:
            self.bus.send(msg)
        except BUS_ERRORS as exc:
            self._down(f"sending: {exc}")
            self.tx_lost += 1
            return False
        return True

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None after ``timeout``; while the bus is down, None after waiting
        up to ``timeout`` for the reconnection (as a receive on a quiet bus would). The bus
        it holds has applied its own filters."""
        if self._pending is not None:
            self._adopt()
        if not self.up:
            if timeout and self._ready.wait(timeout):
                self._adopt()
            return None
        try:
            return self.bus.recv(timeout)
        except BUS_ERRORS as exc:
            self._down(f"receiving: {exc}")
            return None

    def _recv_internal(self, timeout: float | None):
        return self.recv(timeout), True

    def set_filters(self, filters=None) -> None:
        """Filters go to the bus it holds (and to each one it reopens), which applies them."""
        self._node_filters = filters
        inner = getattr(self, "bus", None)  # None while BusABC.__init__ runs
        if inner is not None:
            inner.set_filters(filters)

    def fileno(self) -> int:
        """The present bus's descriptor (hmw_ipc's datagram socket, a hub client's TCP one)."""
        fileno = getattr(self.bus, "fileno", None) if self.up else None
        if fileno is None:
            raise NotImplementedError("the bus is down")
        return fileno()

    def mark(self) -> None:
        """A burst starts: the frames sent from here on are the ones a reconnection resends."""
        self._burst_n = 0
        self._burst_gen = self.generation

    def resend_if_reconnected(self) -> bool:
        """After a reconnection, until the next ``mark``: the last burst's frames again,
        unchanged, every ``RESEND_S`` (the peer may reconnect after this node did, and a
        frame sent before it is back reaches nobody)."""
        if self._pending is not None:
            self._adopt()
        if not self.up or self.generation == self._burst_gen:
            return False
        now = time.monotonic()
        if now - self._last_resend < RESEND_S:
            return False
        self._last_resend = now
        self.resends += 1
        for i in range(self._burst_n):
            try:
                self.bus.send(self._burst[i])
            except BUS_ERRORS as exc:
                self._down(f"sending: {exc}")
                return False
        return True

    def counts(self) -> dict:
        """The link's counts; with a bus that counts too (hmw_ipc), its counts as ``bus``
        (of the bus now open: a reconnection starts them over)."""
        c = {
            "outages": self.outages,
            "reconnects": self.generation,
            "tx_lost": self.tx_lost,
            "resends": self.resends,
            "down_s": round(sum(up - down for down, up in self.history if up), 4),
            "up": self.up,
            "history_monotonic_s": [list(h) for h in self.history],
        }
        bus_counts = getattr(self.bus, "counts", None)
        if callable(bus_counts):
            c["bus"] = bus_counts()
        return c

    def shutdown(self) -> None:
        self._closing = True
        self._ready.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(2.0)
        for bus in (self.bus, self._pending):
            if bus is not None:
                _close_quietly(bus, graceful=True)
        super().shutdown()

    # --- going down and coming back ---------------------------------------------------------
    def _down(self, why: str) -> None:
        self.up = False
        self.outages += 1
        self.down_since = time.monotonic()
        self.attempts = 0
        self.last_error = why
        _close_quietly(self.bus, graceful=False)
        self.tcp_socket = None
        if len(self.history) < 16:
            self.history.append((self.down_since, 0.0))
        if self.cfg is None:
            self.on_change("down", f"{why}; the bus was given, not opened: no reconnection")
            return
        self.on_change("down", f"{why}; reconnecting")
        self._ready.clear()
        self._wake.set()

    def _reconnector(self) -> None:
        """The helper thread, started with the bus (a thread started later, in a process
        that has locked its memory, faults in and locks a whole stack in the loop's time)."""
        if self.helper_setup is not None:
            self.helper_setup()
        while True:
            self._wake.wait()
            if self._closing:
                return
            self._wake.clear()
            self._reconnect()

    def _reconnect(self) -> None:
        delay, cap = self.backoff_s
        while not self._closing:
            time.sleep(delay)
            if self._closing:
                return
            self.attempts += 1
            try:
                self._pending = _connect(self.cfg)
            except BUS_ERRORS as exc:
                self.last_error = f"{type(exc).__name__}: {exc}"
                delay = min(2 * delay, cap)
                continue
            self._ready.set()
            return

    def _adopt(self) -> None:
        bus, self._pending = self._pending, None
        if self._closing:
            _close_quietly(bus, graceful=True)
            return
        self._ready.clear()
        self.bus = bus
        if self._node_filters is not None:
            bus.set_filters(self._node_filters)
        self.tcp_socket = _socket_of(bus)
        self.up = True
        self.generation += 1
        now = time.monotonic()
        if self.history and self.history[-1][1] == 0.0:
            self.history[-1] = (self.history[-1][0], now)
        self.on_change(
            "up",
            f"reconnected after {(now - self.down_since) * 1e3:.0f} ms, "
            f"{self.attempts} attempt(s), {self.tx_lost} frames lost so far",
        )


def _socket_of(bus: can.BusABC):
    """A hub client's TCP socket (a NodeBus: of the bus it holds now), else None."""
    if isinstance(getattr(bus, "tcp_socket", None), socket.socket):
        return bus.tcp_socket
    ws = getattr(getattr(bus, "remote_protocol", None), "_ws", None)
    return getattr(ws, "socket", None)


def _close_quietly(bus: can.BusABC, graceful: bool) -> None:
    """Close a bus that may already be gone. A remote bus whose hub died is closed at its
    socket (its own shutdown waits for a closing handshake nobody will answer)."""
    sock = _socket_of(bus)
    if sock is not None and not graceful:
        try:
            sock.close()
        except OSError:
            pass
        bus._is_shutdown = True  # python-can's flag: no "not shut down" warning
        return
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - closing a dead bus must not raise
        if sock is not None:
            sock.close()
        bus._is_shutdown = True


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
        try:
            ok = bus.send(self.msg)
        except BUS_ERRORS as exc:
            raise BusDown(f"sending {self.codec.name}: {exc}") from None
        if ok is not False:  # a NodeBus says False when the bus is down (counted there)
            self.sent += 1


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
    )

    def __init__(self, name: str):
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
        self.saturated_frames = 0  # valid frames with a signal at a range end (link.wire.codec)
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
        sat = counter >> SATURATED_SHIFT
        if not f.monitor.update(counter & 15):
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


def poll(bus: can.BusABC, timeout: float | None) -> can.Message | None:
    """bus.recv, with the bus's going away raised as BusDown."""
    try:
        return bus.recv(timeout)
    except BUS_ERRORS as exc:
        raise BusDown(f"receiving: {exc}") from None
