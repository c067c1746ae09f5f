"""The bus between processes: python-can-remote's WebSocket server over a bounded virtual
bus, on 127.0.0.1 only, with a logger tap that writes the run's ``can.log``.

What it wraps (see docs/link.md):
- python-can-remote binds 0.0.0.0 and logs at DEBUG by default: the hub binds 127.0.0.1
  and sets both loggers to WARNING;
- python-can's virtual bus buffers without bound for a client that does not read, and its
  bounded variant blocks the sender: ``BoundedVirtualBus`` drops the oldest frame of a
  full queue instead and counts it, so a stalled reader never stalls the bus;
- the virtual bus deep-copies each frame per receiver and fans out without a lock: this
  one copies the few fields a CAN frame has, and fans out under one lock, the logger tap
  first, so the log's order is the order in which frames were put on the bus;
- the server hands every frame from a receiving thread to a sending thread per client (two
  thread wake-ups per hop): this hub writes a frame straight to the receiving client's
  socket from the sender's thread when that socket can take it and nothing is queued for
  it, and queues it otherwise (the library's sending thread drains the queue). This
  halves the hop's latency (docs/link.md).

``BoundedVirtualBus`` is registered with python-can as interface ``hmw_virtual`` (an entry
point in pyproject.toml), so the remote server builds it from its ordinary config.

``hmw hub --transport ipc`` runs ``IpcHub`` instead: the bus-log tap of the ``hmw_ipc`` bus
(link/wire/ipc_bus.py), whose members send to each other with no relay. Both hubs write
the same ``can.log`` (``BusLog``) and the same ready file (``write_ready``).
"""

from __future__ import annotations

import collections
import json
import logging
import os
import queue
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus

from link.wire.codec import codec
from link.wire.hub_settings import HubSettings
from link.wire.protocol import DEFAULT_HUB_PORT

LOOPBACK = "127.0.0.1"
DEFAULT_PORT = DEFAULT_HUB_PORT
DEFAULT_CHANNEL = "hmw"
DEFAULT_QUEUE = 4096  # frames buffered per receiver before the oldest is dropped

_fanout_lock = threading.Lock()
_taps: dict[object, "queue.Queue[can.Message]"] = {}
stats = {"frames": 0, "dropped": 0}


_members: dict[object, list["BoundedVirtualBus"]] = {}  # channel -> buses, tap first


class BoundedVirtualBus(VirtualBus):
    """A virtual bus whose receive queue is bounded and never blocks a sender; frames for
    a bus with a ``peer`` (the server protocol of its remote client) go straight to it."""

    def __init__(
        self, channel=DEFAULT_CHANNEL, rx_queue_size: int = DEFAULT_QUEUE, tap: bool = False, **kwargs
    ):
        kwargs.pop("receive_own_messages", None)
        super().__init__(
            channel=channel, receive_own_messages=False, rx_queue_size=int(rx_queue_size), **kwargs
        )
        self.peer = None  # set by the hub's request handler
        self._peer_socket = None
        self.tap = collections.deque() if tap else None  # the logger's: no wake-up per frame
        with _fanout_lock:
            members = _members.setdefault(self.channel_id, [])
            members.insert(0, self) if tap else members.append(self)

    def attach(self, protocol) -> None:
        self.peer = protocol
        self._peer_socket = protocol._ws.socket

    def _deliver(self, copy: can.Message) -> None:
        if self.tap is not None:
            self.tap.append(copy)
            return
        sock = self._peer_socket
        if sock is not None and self.queue.empty():
            try:
                if select.select([], [sock], [], 0)[1]:
                    self.peer.send_msg(copy)
                    return
            except (OSError, ValueError):
                self._peer_socket = None
        try:
            self.queue.put_nowait(copy)
        except queue.Full:
            try:
                self.queue.get_nowait()
            except queue.Empty:
                pass
            self.queue.put_nowait(copy)
            stats["dropped"] += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        now = time.time()
        data = bytes(msg.data)
        with _fanout_lock:
            stats["frames"] += 1
            for bus in _members.get(self.channel_id, ()):
                if bus is self:
                    continue
                bus._deliver(
                    can.Message(
                        timestamp=now,
                        arbitration_id=msg.arbitration_id,
                        is_extended_id=msg.is_extended_id,
                        is_remote_frame=msg.is_remote_frame,
                        is_error_frame=msg.is_error_frame,
                        dlc=msg.dlc,
                        data=data,
                        channel=self.channel_id,
                        is_rx=True,
                        check=False,
                    )
                )

    def shutdown(self) -> None:
        with _fanout_lock:
            members = _members.get(self.channel_id, [])
            if self in members:
                members.remove(self)
            self._peer_socket = None
        super().shutdown()


def _handler_class():
    """python-can-remote's request handler, attaching each client's protocol to its bus."""
    from can_remote.server import ClientRequestHandler, RemoteServerProtocol
    from can_remote.websocket import WebSocket, get_accept_key

    class Handler(ClientRequestHandler):
        def start_websocket(self):  # upstream's, plus attach()
            self.send_response(101)
            self.send_header("Upgrade", "WebSocket")
            self.send_header("Connection", "Upgrade")
            self.send_header("Sec-WebSocket-Accept", get_accept_key(self.headers["Sec-WebSocket-Key"]))
            offered = [
                p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")
            ]
            protocol = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
            self.send_header("Sec-WebSocket-Protocol", protocol)
            self.end_headers()
            proto = RemoteServerProtocol(self.server.config, WebSocket(None, protocol, sock=self.request))
            if isinstance(proto.bus, BoundedVirtualBus):
                proto.bus.attach(proto)
            self.server.clients.append(proto)
            proto.run()
            self.server.clients.remove(proto)

    return Handler


class SimClock:
    """Log timestamps of a lockstep run, in simulated time, so that two runs with the same
    settings give byte-identical logs: SIM_TICK(k) sets the time to t_k, and the FSW's
    elevator command answering tick k moves it to t_k+1 (the plant flies that period
    next, and its following frames are samples of t_k+1)."""

    def __init__(self, rate_hz: float, start_tick: int = 0):
        self.period = 1.0 / rate_hz
        self._tick = codec("SIM_TICK")
        self._elev = codec("FSW_ELEVATOR_CMD")
        self._values = [0.0] * max(len(self._tick.signals), len(self._elev.signals))
        self._ticks = (
            start_tick  # unwrapped tick of the bus's present time (a restarted hub: near the last one logged)
        )

    def _unwrap(self, wire: int) -> int:
        return self._ticks + ((wire - self._ticks + 2048) % 4096) - 2048

    def stamp(self, msg: can.Message) -> float:
        fid = msg.arbitration_id
        if fid == self._tick.frame_id and self._tick.decode(msg.data, self._values) >= 0:
            self._ticks = self._unwrap(int(self._values[0]))
            t = self._ticks
        elif fid == self._elev.frame_id and self._elev.decode(msg.data, self._values) >= 0:
            t = self._ticks
            self._ticks = self._unwrap(int(self._values[1])) + 1
        else:
            t = self._ticks
        return max(t, 0) * self.period


def _logger_placement(tid: int, move: bool) -> None:
    """The logger thread never competes with the frames in flight: it runs at the default
    policy (a real-time hub's threads preempt it), and in lockstep, where the hub shares
    one CPU with both nodes, it moves to the other CPUs when there are any."""
    try:
        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    if move:
        try:
            others = set(range(os.cpu_count() or 1)) - os.sched_getaffinity(0)
            if others:
                os.sched_setaffinity(tid, others)
        except OSError:
            pass


def write_ready(ready_file: Path | None, info: dict) -> None:
    """The hub's ready file: whole or absent (the launcher reads it as soon as it exists)."""
    if ready_file is not None:
        tmp = ready_file.with_suffix(".tmp")
        tmp.write_text(json.dumps(info))
        tmp.replace(ready_file)


class BusLog:
    """The bus-log tap's writer: a thread that writes the frames a tap collected (a deque,
    in bus order) to ``can.log`` (python-can ``CanutilsLogWriter``) in batches every 20 ms,
    each batch flushed; in lockstep (``sim_rate_hz``) stamped with ``SimClock``."""

    def __init__(
        self,
        tap: collections.deque,
        log_path: Path | None,
        channel: str,
        sim_rate_hz: float | None = None,
        sim_start_s: float = 0.0,
        append: bool = False,
    ):
        self.tap = tap
        self.path = log_path
        self.channel = channel
        self.clock = SimClock(sim_rate_hz, round(sim_start_s * sim_rate_hz)) if sim_rate_hz else None
        self.append = append
        self.running = True
        self.logged = 0
        self._thread = threading.Thread(target=self._loop, name="hub-log", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self.running = False
        if self._thread.is_alive():
            self._thread.join(5.0)

    def _loop(self) -> None:
        writer = (
            can.CanutilsLogWriter(self.path, channel=self.channel, append=self.append) if self.path else None
        )
        tap = self.tap
        _logger_placement(threading.get_native_id(), move=self.clock is not None)
        try:
            while True:
                running = self.running
                while tap:
                    msg = tap.popleft()
                    if writer is not None:
                        if self.clock is not None:
                            msg.timestamp = self.clock.stamp(msg)
                        writer.on_message_received(msg)
                        self.logged += 1
                if writer is not None:
                    writer.file.flush()
                if not running:
                    return
                time.sleep(0.02)
        finally:
            if writer is not None:
                writer.stop()


class Hub:
    """The hub server and its logger tap, run until ``stop()``."""

    def __init__(
        self,
        port: int = DEFAULT_PORT,
        channel: str = DEFAULT_CHANNEL,
        log_path: Path | None = None,
        sim_rate_hz: float | None = None,
        queue_size: int = DEFAULT_QUEUE,
        append: bool = False,
        sim_start_s: float = 0.0,
    ):
        from can_remote.server import RemoteServer  # import here: it configures logging

        # Short GIL switch interval: a reader thread woken by a frame must not wait 5 ms
        # (the default) for the logger thread to let go of the interpreter.
        sys.setswitchinterval(2e-4)
        for name in ("can_remote", "can_remote.server", "can_remote.protocol", "can"):
            logging.getLogger(name).setLevel(logging.WARNING)
        self.channel = channel
        self._tap = BoundedVirtualBus(channel=channel, tap=True)
        self._server = RemoteServer(
            host=LOOPBACK, port=port, interface="hmw_virtual", channel=channel, rx_queue_size=queue_size
        )
        self._server.RequestHandlerClass = _handler_class()
        self.port = self._server.server_port
        self.log = BusLog(self._tap.tap, log_path, channel, sim_rate_hz, sim_start_s, append)

    @property
    def url(self) -> str:
        return f"ws://{LOOPBACK}:{self.port}/"

    def serve(self, ready_file: Path | None = None) -> None:
        """Serve until stop() (or SIGTERM/SIGINT when run as the main thread)."""
        self.log.start()
        write_ready(
            ready_file,
            {
                "transport": "remote",
                "url": self.url,
                "port": self.port,
                "interface": "remote",
                "channel": self.url,
            },
        )
        try:
            self._server.serve_forever(poll_interval=0.05)
        finally:
            self.log.stop()
            self._server.server_close()
            self._tap.shutdown()

    def stop(self) -> None:
        """Stop serving: the clients' connections are closed at once (a restart is seen by
        the nodes now, not when this process has finished exiting), then the server."""
        self.log.running = False
        for proto in list(getattr(self._server, "clients", ())):
            try:
                proto._ws.socket.shutdown(socket.SHUT_RDWR)
            except (OSError, AttributeError):
                pass
        threading.Thread(target=self._server.shutdown, daemon=True).start()


class IpcHub:
    """The hub of the ``hmw_ipc`` bus (link.wire.ipc_bus). It relays nothing (the members send
    to each other directly) and is never woken by a frame: it is the bus log, an
    ``IpcTap`` read every ``TAP_POLL_S`` by one thread that hands the frames, in bus order,
    to the log writer (``BusLog``). The nodes do not need it: they fly on while it is down,
    and a new one joins the channel. Counts: ``frames`` (seen by the tap), ``dropped``
    (frames the tap missed), ``late`` (frames written out of order), ``logged``."""

    def __init__(
        self,
        channel: str = DEFAULT_CHANNEL,
        log_path: Path | None = None,
        sim_rate_hz: float | None = None,
        append: bool = False,
        sim_start_s: float = 0.0,
        bitrate: float | None = None,
    ):
        from link.wire.ipc_bus import IpcTap

        # with a bitrate the tap stamps each frame itself (its last bit's instant, bus_model)
        self.tap = IpcTap(channel, bitrate, sim=sim_rate_hz is not None)
        self.channel = str(self.tap.directory)
        self.log = BusLog(
            collections.deque(),
            log_path,
            self.tap.name,
            None if bitrate else sim_rate_hz,
            sim_start_s,
            append,
        )
        self._stopping = threading.Event()
        self._reader = threading.Thread(target=self._read, name="hub-tap", daemon=True)

    def _read(self) -> None:
        from link.wire.ipc_bus import TAP_POLL_S

        out = self.log.tap
        while not self._stopping.wait(TAP_POLL_S):
            out.extend(self.tap.poll())
        out.extend(self.tap.poll(final=True))

    def counts(self) -> dict:
        c = self.tap.counts()
        return {
            "frames": c["frames"],
            "dropped": c["dropped"],
            "late": c["late"],
            "logged": self.log.logged,
            **({"timing": c["timing"]} if "timing" in c else {}),
        }

    def serve(self, ready_file: Path | None = None) -> None:
        self._reader.start()
        self.log.start()
        write_ready(
            ready_file,
            {"transport": "ipc", "interface": "hmw_ipc", "channel": self.channel, "url": None, "port": 0},
        )
        try:
            while not self._stopping.wait(0.1):
                pass
        finally:
            self._stopping.set()
            self._reader.join(2.0)
            self.log.stop()
            self.tap.close()

    def stop(self) -> None:
        self._stopping.set()


def run_hub(s: HubSettings) -> int:
    """`hmw hub`: serve until SIGTERM or SIGINT, then flush the log and write the stats.
    With a bitrate (hmw_ipc only), the log is in the order the frames' last bits left the
    bus, each stamped with that instant."""
    s.check()
    log = dict(channel=s.channel, log_path=s.log, sim_rate_hz=s.sim_rate_hz, append=s.append,
               sim_start_s=s.sim_start_s)
    if s.transport == "ipc":
        hub = IpcHub(**log, bitrate=s.bitrate or None)
        where = f"hmw_ipc channel {hub.channel} (Unix datagrams, no relay)"
        counts = hub.counts
    else:
        hub = Hub(port=s.port, **log)
        where = f"{hub.url} (python-can-remote, virtual channel {s.channel!r})"
        counts = lambda: {"frames": stats["frames"], "dropped": stats["dropped"], "logged": hub.log.logged}  # noqa: E731
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: hub.stop())
    print(f"hmw hub: serving {where}", flush=True)
    hub.serve(s.ready_file)
    result = counts()
    if s.stats is not None:
        s.stats.write_text(json.dumps(result))
    print(
        f"hmw hub: stopped; {result['frames']} frames, {result['dropped']} dropped, "
        f"{result['logged']} logged",
        flush=True,
    )
    return 0
