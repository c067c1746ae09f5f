"""The bus between processes on one machine, with no relay: every member sends each frame
straight to every other member's Unix datagram socket (python-can interface ``hmw_ipc``).

Why (docs/link.md, "Choosing the transport"): a frame through the python-can-remote hub
crosses two processes and four Python threads; here it crosses one ``sendto`` and one
``recv``, as a raw Unix-socket round trip does.

How it works:
- a channel is a directory (a path, or a name under ``$TMPDIR/hmw-ipc-<uid>/``); each
  member drops a marker file ``<role>-<token>.member`` in it and binds a datagram socket in
  Linux's abstract namespace (``\\0hmw-ipc/<hash of the directory>/<role>-<token>``), which
  the kernel removes when the process dies: no socket file is ever left behind, and no
  path-length limit applies to the directory;
- membership: a new member says hello to the others (they look at the directory at their
  next send); each sender also looks again when the directory changed (at most every
  ``SCAN_S``); a member that is gone answers ECONNREFUSED and is dropped, its marker removed;
- ``send`` never blocks (MSG_DONTWAIT): a member whose queue is full does not get the
  frame, counted in ``tx_dropped``; the others are not held up;
- bounded everywhere: a member's queue is the kernel's datagram queue (at most
  ``net.unix.max_dgram_qlen`` frames, 10 by default), never more; every frame carries its
  sender's sequence number, and a receiver counts the frames it missed (``rx_dropped``);
- the bus log (``IpcTap``, run by ``hmw hub --transport ipc``) is off the frames' path: it
  is never woken by a frame. Each member sends a copy to each tap first, from a socket of
  its own (``<member>/tx``, a large send buffer) to a socket the tap connected to it
  (``<tap>/rx/<member>``, so no datagram-queue limit applies: the sender's buffer bounds
  it, and a tap that falls behind makes only its own copies drop, counted); the tap reads
  every ``TAP_POLL_S`` and orders the frames by the monotonic time their sender stamped
  just before sending them, holding each ``TAP_HOLD_S`` so that a frame sent in answer to
  another is always written after it: the log has the frames in the order they went on
  the bus;
- CAN semantics: a member does not receive its own frames unless ``receive_own_messages``;
- a member opened with ``require_tap=True`` (a lockstep node of ``hmw run``) never sends a
  frame the log would miss: it opens only once a tap is on the channel and has connected
  to it, copies to the tap wait (up to ``TAP_BLOCK_S``) instead of dropping, and a send
  that finds no tap raises ``can.CanOperationError`` before any member gets the frame, so
  the node's ``NodeBus`` treats it as the bus going down (the simulated clock waits, the
  last burst is resent on the new bus);
- CAN's own timing (issue 25; ``bitrate=``, link.wire.bus_model): every frame carries the
  instant its sender queued it (``bus_clock="sim"``: the node's simulated time, set with
  ``set_time_ns``; else the monotonic clock), every member runs the same bus model over
  every frame of the channel, its own included, and ``recv`` hands a frame over when its
  last bit has crossed (exact bit length, arbitration by identifier). On the simulated
  clock a member also says how far its time has gone (``advance``: a TIME datagram, a
  promise to queue nothing earlier), and a frame is handed over only once every other
  member has promised past its start, so the schedule is the same on every member and in
  every rerun (the conservative rule of parallel discrete-event simulation). The tap runs
  the model too and stamps each frame with the instant its last bit left the bus;
- errors as CAN has them (link.wire.bus_errors): the channel's ``bus-errors`` file (written
  by `hmw run` from ``--inject bus:ber=...`` / ``bus.<node>:busoff=...``, or the
  ``bus_errors`` argument) configures every member's model the same way, so every member
  destroys the same attempts, retransmits them and takes the same nodes bus-off; a member
  whose own node (the DBC's transmitter of the frames it sends) is bus-off receives
  nothing, and the frames it queues then are discarded.

Everything is local: Unix sockets only, nothing on any network address.
"""

from __future__ import annotations

import errno
import hashlib
import heapq
import os
import secrets
import select
import socket
import struct
import tempfile
import time
from pathlib import Path

import can

from link.wire.bus_errors import BusErrors
from link.wire.bus_model import BusModel, count_latency, latency_report

NEVER = -(1 << 62)
FRAME, HELLO, TIME = 1, 2, 3
HEADER = struct.Struct("<BBBBIIIdqqIq")  # kind, flags, dlc, length, arbitration id, sender, sequence,
# time.time(), time.monotonic_ns(), bus time (queued at; TIME: promised), ns,
# time on the bus, ns (its sender's model; 0: none), promise carried, ns
MAX_DATA = 64
F_EXTENDED, F_REMOTE, F_ERROR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
SCAN_S = 0.05  # a sender looks at the channel's directory at most this often
TAP_POLL_S = 0.002  # a tap reads its sockets this often
TAP_HOLD_S = 0.010  # ... and writes a frame out this long after it was sent (realtime)
# Lockstep (sim): a frame is written once every sender has sent one stamped at or after it,
# so a sender held up between stamping a frame and sending it cannot reorder the log; a
# sender silent this long (gone, or stalled as lockstep's own watchdog would stop it) no
# longer holds the others back.
TAP_SIM_HOLD_S = 2.0
TAP_SNDBUF = 1 << 20  # asked for a member's socket to the taps (the kernel caps it)
TAP_WAIT_S = 0.25  # require_tap: how long opening waits for the taps to connect
TAP_BLOCK_S = 5.0  # require_tap: how long a copy waits for room at a tap (lockstep's bus timeout)
SUFFIX = ".member"
ERRORS_FILE = "bus-errors"  # in the channel's directory: link.wire.bus_errors.BusErrors.parse's text
FD_FILE = "bus-fd"  # in the channel's directory: CAN FD, its data phase's bitrate (bit/s)


def channel_fd(directory: Path) -> float | None:
    """CAN FD's data bitrate from the channel's ``bus-fd`` file (None: classic CAN)."""
    try:
        text = (directory / FD_FILE).read_text().strip()
    except FileNotFoundError:
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = -1.0
    if not 1e4 <= rate <= 1e7:
        raise can.CanInitializationError(
            f"hmw_ipc: {directory / FD_FILE}: expected 1e4-1e7 bit/s, got {text!r}"
        )
    return rate


def bus_model(directory: Path, bitrate, data_bitrate=None, errors: str | None = None) -> BusModel | None:
    """A member's copy of the bus (None without a bitrate), with the channel's errors
    (``errors``, else the directory's ``bus-errors`` file) when there are any."""
    if not bitrate:
        return None
    data_bitrate = channel_fd(directory) or data_bitrate
    if errors is None:
        try:
            errors = (directory / ERRORS_FILE).read_text().strip()
        except FileNotFoundError:
            errors = ""
    if not errors:
        return BusModel(float(bitrate), data_bitrate)
    from link.wire.can_db import frame_transmitters

    try:
        model_errors = BusErrors.parse(errors, frame_transmitters())
    except ValueError as exc:
        raise can.CanInitializationError(f"hmw_ipc: {directory / ERRORS_FILE}: {exc}") from None
    return BusModel(float(bitrate), data_bitrate, model_errors)


def channel_dir(channel: str | os.PathLike) -> Path:
    """The directory of a channel: a path as given, or a bare name under the user's
    temporary directory (``hmw`` -> ``$TMPDIR/hmw-ipc-<uid>/hmw``)."""
    text = os.fspath(channel)
    if not text or text in (".", ".."):
        raise ValueError(f"hmw_ipc: channel {channel!r}: expected a directory or a name")
    if os.sep in text or text.startswith("~"):
        return Path(text).expanduser().resolve()
    return Path(tempfile.gettempdir()) / f"hmw-ipc-{os.getuid()}" / text


def _address(directory: Path, stem: str) -> bytes:
    digest = hashlib.sha1(os.fsencode(str(directory))).hexdigest()[:16]
    return b"\0hmw-ipc/" + digest.encode() + b"/" + stem.encode()


def _gap(last_seq: dict[int, int], sender: int, seq: int) -> int:
    """Frames of ``sender`` missed before this one (its sequence numbers), 0 for its first."""
    last = last_seq.get(sender)
    last_seq[sender] = seq
    if last is None:
        return 0
    gap = (seq - last - 1) & 0xFFFFFFFF
    return gap if gap < 0x80000000 else 0


def _message(buf, flags: int, dlc: int, length: int, arb: int, t: float, channel: str) -> can.Message:
    return can.Message(
        timestamp=t,
        arbitration_id=arb,
        is_extended_id=bool(flags & F_EXTENDED),
        is_remote_frame=bool(flags & F_REMOTE),
        is_error_frame=bool(flags & F_ERROR),
        is_fd=bool(flags & F_FD),
        bitrate_switch=bool(flags & F_BRS),
        error_state_indicator=bool(flags & F_ESI),
        dlc=dlc,
        data=buf[HEADER.size : HEADER.size + length],
        channel=channel,
        is_rx=True,
        check=False,
    )


def _duration(ns: int) -> int:
    """A frame's time on the bus as its sender's model said (0: compute it; beyond 100 ms,
    no frame at 10 kbit/s is that long: not trusted, computed)."""
    return ns if 0 < ns <= 100_000_000 else 0


class IpcBus(can.BusABC):
    """A python-can bus on a local channel (see the module docstring).

    ``channel``: directory or name; ``receive_own_messages``: also receive one's own frames.
    Counters (``counts()``): tx, tx_dropped (copies a member did not get: its queue was
    full), rx, rx_dropped (frames this member missed, from the senders' sequence numbers),
    rx_invalid (datagrams that are not frames), members (the other nodes, now), taps,
    tap_dropped (copies a tap did not get), pruned (members found gone); with a bitrate,
    ``timing``: the model's schedule and this member's latencies (queued to handed over).
    ``require_tap``: no frame goes out unless the bus log gets it too (module docstring);
    opening raises ``can.CanInitializationError`` while no tap is ready."""

    def __init__(
        self,
        channel: str = "hmw",
        receive_own_messages: bool = False,
        can_filters=None,
        role: str = "node",
        require_tap: bool = False,
        bitrate: float | None = None,
        data_bitrate: float | None = None,
        bus_clock: str = "monotonic",
        bus_errors: str | None = None,
        **kwargs,
    ):
        self.directory = channel_dir(channel)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.channel_info = f"hmw_ipc {self.directory}"
        self._name = (
            "_".join(self.directory.name.split()) or "hmw"
        )  # received frames' channel (no blanks: log files)
        self._own = bool(receive_own_messages)
        self._stem = f"{role}-{os.getpid()}-{secrets.token_hex(4)}"
        self._addr = _address(self.directory, self._stem)
        self._id = int.from_bytes(hashlib.sha1(self._stem.encode()).digest()[:4], "little")
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._tap_sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        try:
            self._sock.bind(self._addr)
            self._tap_sock.bind(self._addr + b"/tx")
            self._tap_sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, TAP_SNDBUF)
        except OSError:
            self._sock.close()
            self._tap_sock.close()
            raise
        self._poller = select.poll()
        self._poller.register(self._sock.fileno(), select.POLLIN)
        self._tx = bytearray(HEADER.size + MAX_DATA)
        self._views = [memoryview(self._tx)[: HEADER.size + n] for n in range(MAX_DATA + 1)]
        self._rx = bytearray(HEADER.size + MAX_DATA + 1)
        self._seq = 0
        self._last_seq: dict[int, int] = {}
        self._targets: tuple[bytes, ...] = ()
        self._taps: tuple[bytes, ...] = ()  # our sockets at the taps: <tap>/rx/<us>
        self._dir_mtime = -1
        self._next_scan = 0.0
        self.tx = self.tx_dropped = self.rx = self.rx_dropped = self.rx_invalid = self.pruned = 0
        self.tap_dropped = 0  # copies a tap did not get (not there yet, or behind)
        self._require_tap = bool(require_tap)
        if bus_clock not in ("monotonic", "sim"):
            raise ValueError(f"hmw_ipc: bus_clock {bus_clock!r}: expected 'monotonic' or 'sim'")
        self._model = bus_model(self.directory, bitrate, data_bitrate, bus_errors)
        self._errors = self._model.errors if self._model is not None else None
        self._node: str | None = None  # errors: our node, the DBC's transmitter of our frames
        self._fd = bool(self._model is not None and channel_fd(self.directory))  # every frame FD + BRS
        self._sim = bus_clock == "sim"
        self.time_ns = 0  # the simulated clock (bus_clock "sim"), set by the node
        self.promised_ns = NEVER  # sim: how far we promised
        self._carry = NEVER  # sim: the promise the next frame carries (promise_next)
        self._horizon: dict[int, int] = {}  # sim: each other member's promise (sender id -> ns)
        self._horizon_moved = False
        self._known = NEVER  # sim: min(_horizon.values()), kept by _promise
        self._lat: dict[int, list] = {}  # can_id -> [n, sum, min, max] ns, queued to handed over
        self._write_marker()
        self._scan(time.monotonic(), force=True)
        self._hello()
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        if self._require_tap:
            self._tap_sock.settimeout(TAP_BLOCK_S)
            if not self._taps_ready(TAP_WAIT_S):
                self.shutdown()
                raise can.CanInitializationError(
                    f"hmw_ipc: no bus log tap ready on {self.directory} "
                    "(hmw hub --transport ipc); a frame sent now would be missing from the log"
                )

    # --- membership -----------------------------------------------------------------------
    def _write_marker(self) -> None:
        (self.directory / (self._stem + SUFFIX)).touch()

    def _scan(self, now: float, force: bool = False) -> None:
        self._next_scan = now + SCAN_S
        try:
            mtime = os.stat(self.directory).st_mtime_ns
        except FileNotFoundError:  # the directory was removed under us: put it back
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
            mtime = -1
        if mtime == self._dir_mtime and not force:
            return
        stems = sorted(n[: -len(SUFFIX)] for n in os.listdir(self.directory) if n.endswith(SUFFIX))
        if self._stem not in stems:  # our marker was removed: the others could not find us
            self._write_marker()
            mtime = os.stat(self.directory).st_mtime_ns
        self._dir_mtime = mtime
        nodes = [s for s in stems if s.startswith("node-")]
        self._taps = tuple(
            _address(self.directory, f"{s}/rx/{self._stem}") for s in stems if s.startswith("tap-")
        )
        self._targets = tuple(_address(self.directory, s) for s in nodes if s != self._stem or self._own)
        if self._own and self._stem not in stems:
            self._targets += (self._addr,)

    def _taps_ready(self, wait_s: float) -> bool:
        """Every tap on the channel has connected to us, within wait_s: an empty datagram
        from our log socket reaches it (a tap ignores empty datagrams)."""
        t_end = time.monotonic() + wait_s
        while True:
            self._scan(time.monotonic(), force=True)
            try:
                for addr in self._taps:
                    self._tap_sock.sendto(b"", socket.MSG_DONTWAIT, addr)
                if self._taps:
                    return True
            except OSError:
                pass
            if time.monotonic() >= t_end:
                return False
            time.sleep(TAP_POLL_S)

    def _look(self, sending: bool) -> None:
        """The channel's directory again when due; with require_tap, no tap is an error."""
        now = time.monotonic()
        if now >= self._next_scan:
            self._scan(now)
        if self._require_tap and not self._taps:
            raise can.CanOperationError(
                "hmw_ipc: no bus log tap on the channel" + ("; nothing sent" if sending else "")
            )

    def _hello(self) -> None:
        HEADER.pack_into(self._tx, 0, HELLO, 0, 0, 0, 0, self._id, 0, 0.0, 0, 0, 0, NEVER)
        for addr in self._targets:
            if addr != self._addr:
                self._sendto(self._views[0], addr)

    def _prune(self, addr: bytes) -> None:
        self._targets = tuple(a for a in self._targets if a != addr)
        self._taps = tuple(a for a in self._taps if a != addr)
        self.pruned += 1
        stem = addr.split(b"/")[2].decode()
        try:
            (self.directory / (stem + SUFFIX)).unlink()
        except FileNotFoundError:
            pass
        try:
            self._dir_mtime = os.stat(self.directory).st_mtime_ns
        except FileNotFoundError:
            self._dir_mtime = -1

    def _send_tap(self, view, addr: bytes) -> None:
        """A copy for a tap; refused: the tap has not connected our socket yet (a new tap or a
        new member: it looks every TAP_POLL_S), or it is gone (then drop it). With
        require_tap the copy waits for room, and a copy the tap cannot get is an error."""
        try:
            self._tap_sock.sendto(view, 0 if self._require_tap else socket.MSG_DONTWAIT, addr)
            return
        except (
            BlockingIOError,
            TimeoutError,
            ConnectionRefusedError,
            FileNotFoundError,
            BrokenPipeError,
        ) as exc:
            self.tap_dropped += 1  # BrokenPipe: a tap closing (IpcTap._refuse)
            refused = isinstance(exc, (ConnectionRefusedError, FileNotFoundError, BrokenPipeError))
        except OSError as exc:
            raise can.CanOperationError(f"hmw_ipc: sending to the bus log: {exc}", exc.errno) from None
        if refused and not self._alive(addr.split(b"/rx/")[0]):
            self._prune(addr)
        if self._require_tap:
            raise can.CanOperationError(
                "hmw_ipc: the bus log tap did not take the frame (gone, restarting or stalled); nothing sent"
            )

    def _alive(self, addr: bytes) -> bool:
        try:
            self._tap_sock.sendto(b"", socket.MSG_DONTWAIT, addr)  # an empty datagram: counted invalid there
        except (ConnectionRefusedError, FileNotFoundError, BrokenPipeError):
            return False
        except OSError:
            pass
        return True

    def _sendto(self, view, addr: bytes) -> bool:
        try:
            self._sock.sendto(view, socket.MSG_DONTWAIT, addr)
            return True
        except BlockingIOError:
            self.tx_dropped += 1
        except (ConnectionRefusedError, FileNotFoundError):
            self._prune(addr)
        except OSError as exc:
            if exc.errno in (errno.ENOBUFS, errno.ENOMEM):
                self.tx_dropped += 1
            else:
                raise can.CanOperationError(f"hmw_ipc: sending: {exc}", exc.errno) from None
        return False

    # --- python-can's interface -------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send to every member without waiting (``timeout`` is not used: nothing blocks)."""
        if self._is_shutdown:
            raise can.CanOperationError("hmw_ipc: the bus is shut down")
        self._look(True)
        data = msg.data
        n = len(data)
        if n > MAX_DATA:
            raise can.CanOperationError(f"hmw_ipc: {n} data bytes, at most {MAX_DATA}")
        fd = msg.is_fd or self._fd
        brs = msg.bitrate_switch or self._fd
        flags = (
            F_EXTENDED * msg.is_extended_id
            | F_REMOTE * msg.is_remote_frame
            | F_ERROR * msg.is_error_frame
            | F_FD * fd
            | F_BRS * brs
            | F_ESI * msg.error_state_indicator
        )
        mono = time.monotonic_ns()
        bus_ns = self.time_ns if self._sim else mono
        self._tx[HEADER.size : HEADER.size + n] = data
        dur = 0
        if self._errors is not None and self._node is None:
            self._node = self._errors.transmitter(msg.arbitration_id)
        if self._model is not None:  # our own frame occupies our copy of the bus too
            own = (
                (_message(self._tx, flags, msg.dlc, n, msg.arbitration_id, time.time(), self._name), bus_ns)
                if self._own
                else None
            )
            dur = self._model.add(
                bus_ns,
                msg.arbitration_id,
                data,
                self._id,
                self._seq,
                own,
                fd,
                brs,
                msg.is_extended_id,
                msg.is_error_frame,
            )
        carry, self._carry = self._carry, NEVER
        if carry > self.promised_ns:
            self.promised_ns = carry
        HEADER.pack_into(
            self._tx,
            0,
            FRAME,
            flags,
            msg.dlc,
            n,
            msg.arbitration_id,
            self._id,
            self._seq,
            time.time(),
            mono,
            bus_ns,
            dur,
            carry,
        )
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self.tx += 1
        view = self._views[n]
        for addr in self._taps:  # first: the stamp above orders the log
            self._send_tap(view, addr)
        for addr in self._targets:
            self._sendto(view, addr)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None after ``timeout`` seconds (on the monotonic clock)."""
        if self._is_shutdown:
            raise can.CanOperationError("hmw_ipc: the bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        if self._require_tap:  # a node waiting on its peer learns the log is gone, too
            self._look(False)
        if self._model is not None:
            return self._recv_timed(deadline, timeout == 0.0)
        while True:
            try:
                n = self._sock.recv_into(self._rx, 0, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if deadline is None:
                    self._poller.poll()
                    continue
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._poller.poll(left * 1e3)
                continue
            except OSError as exc:
                raise can.CanOperationError(f"hmw_ipc: receiving: {exc}", exc.errno) from None
            msg = self._decode(n)
            if msg is not None and (self._filters is None or self._matches_filters(msg)):
                return msg

    # --- CAN's timing (module docstring) -----------------------------------------------------
    @property
    def timed(self) -> bool:
        return self._model is not None

    @property
    def bus_errors(self) -> BusErrors | None:
        """The model's errors (link.wire.bus_errors; None: an error-free bus or no timing)."""
        return self._errors

    def set_time_ns(self, t_ns: int) -> None:
        """The simulated clock: frames sent from now on are queued at ``t_ns``."""
        self.time_ns = t_ns

    def advance(self, t_ns: int) -> None:
        """The simulated clock to ``t_ns``, and the promise that nothing will be queued here
        before it (``promise``)."""
        self.time_ns = t_ns
        self.promise(t_ns)

    def promise(self, t_ns: int) -> None:
        """Tell the other members that nothing will be queued here before ``t_ns`` (a TIME
        datagram; none if already promised that far)."""
        if t_ns <= self.promised_ns:
            return
        self.promised_ns = t_ns
        self._look(True)
        HEADER.pack_into(self._tx, 0, TIME, 0, 0, 0, 0, self._id, 0, 0.0, 0, t_ns, 0, NEVER)
        for addr in self._targets:
            if addr != self._addr:
                self._sendto(self._views[0], addr)

    def promise_next(self, t_ns: int) -> None:
        """``promise``, carried by the next frame sent (a burst's last: no datagram, no
        wake-up of its own)."""
        self._carry = t_ns

    def known_ns(self) -> int:
        """Sim: how far every other member has promised (NEVER while none has been heard): it
        queues nothing before that instant, but may still queue frames at it."""
        return self._known

    def reached(self, t_ns: int) -> bool:
        """Sim: every frame crossing by ``t_ns`` is known (the others promised that far)."""
        if self._known >= t_ns:
            return True
        self._read_all(t_ns)
        return self._known >= t_ns

    def next_crossing_ns(self) -> int | None:
        """The instant the next frame known finishes crossing the bus (None: none pending).
        Sim: the socket is read only when a frame in it could cross first (the others have
        not promised past that instant: ``_recv_timed``'s rule)."""
        nxt = self._model.next_end_ns()
        if nxt is not None and self._sim and self._known > nxt:
            return nxt
        self._read_all()
        return self._model.next_end_ns()

    def _read_all(self, known_ns: int | None = None) -> int:
        """Every datagram waiting, into the model (frames) or the promises (TIME), or (sim,
        ``known_ns``) those up to the one that makes the others' promises reach it (no
        empty read then: the rest is read at the next need); how many."""
        count = 0
        while known_ns is None or self._known < known_ns:
            try:
                n = self._sock.recv_into(self._rx, 0, socket.MSG_DONTWAIT)
            except BlockingIOError:
                return count
            except OSError as exc:
                raise can.CanOperationError(f"hmw_ipc: receiving: {exc}", exc.errno) from None
            count += 1
            msg = self._decode(n)
            if msg is not None:
                fields = HEADER.unpack_from(self._rx, 0)
                sender, seq, bus_ns = fields[5], fields[6], fields[9]
                self._model.add(
                    bus_ns,
                    msg.arbitration_id,
                    msg.data,
                    sender,
                    seq,
                    (msg, bus_ns),
                    msg.is_fd,
                    msg.bitrate_switch,
                    msg.is_extended_id,
                    msg.is_error_frame,
                    _duration(fields[10]),
                )
                self._promise(sender, max(bus_ns, fields[11]))
        return count

    def _promise(self, sender: int, t_ns: int) -> None:
        if t_ns > self._horizon.get(sender, NEVER):
            self._horizon[sender] = t_ns
            self._horizon_moved = True
            self._known = min(self._horizon.values())

    def _recv_timed(self, deadline: float | None, now_only: bool = False) -> can.Message | None:
        """recv on the timed bus: the next frame whose last bit has crossed by now (the
        simulated clock, within the others' promises; or the monotonic clock), else wait for
        a datagram (realtime: or the next crossing); sim returns None early when a promise
        moved, so a node waiting for one sees it. ``now_only`` (a zero timeout, a drain's):
        sim reads no socket once the others have promised up to now (``_known`` >= now: a
        frame still in the socket was queued at or after that promise, so it cannot have
        crossed by now nor have competed with one that has; it is read at the next need)."""
        model = self._model
        # sim: what is known already first (a syscall only when that is spent: the promises keep
        # it exact); realtime: the socket first, so that what was queued before now is known
        read = False
        if not self._sim:
            self._read_all()
        while True:
            now = self.time_ns if self._sim else time.monotonic_ns()
            if now_only and self._sim and self._known >= now:
                read = True
            got = model.pop(now, min(now, self._known - 1) if self._sim else now)
            while got is not None:
                queued, end, arb, payload = got
                if payload is not None and not (self._errors is not None and self._errors.is_off(self._node)):
                    msg, _ = payload
                    if self._filters is None or self._matches_filters(msg):
                        self._took(arb, queued, end)
                        msg.timestamp = end * 1e-9 if self._sim else msg.timestamp + (end - queued) * 1e-9
                        return msg
                got = model.pop(now, min(now, self._known - 1) if self._sim else now)
            if not read:
                read = True
                if self._read_all():
                    continue
            if self._sim and self._horizon_moved:
                self._horizon_moved = False
                return None
            left = None if deadline is None else deadline - time.monotonic()
            if not self._sim:
                nxt = model.next_end_ns()
                if nxt is not None:
                    until = (nxt - time.monotonic_ns()) * 1e-9
                    left = until if left is None else min(left, until)
            if left is not None and left <= 0:
                if deadline is not None and deadline - time.monotonic() <= 0:
                    return None
                read = False
                continue
            select.select([self._sock], [], [], left)
            read = False

    def _took(self, arb: int, queued: int, end: int) -> None:
        count_latency(self._lat, arb, (end if self._sim else time.monotonic_ns()) - queued)

    def timing(self, names: dict[int, str] | None = None) -> dict | None:
        """The model's schedule (link.wire.bus_model.BusModel.report) and, per frame this
        member took, the latency from queued to handed over, us (realtime: wake-up included)."""
        if self._model is None:
            return None
        names = names or {}
        return {
            **self._model.report(names),
            "clock": "sim" if self._sim else "monotonic",
            "taken_us": latency_report(self._lat, names),
        }

    def _recv_internal(self, timeout):  # BusABC's abstract hook; recv above is used instead
        return self.recv(timeout), True

    def _decode(self, n: int) -> can.Message | None:
        buf = self._rx
        if n < HEADER.size:
            self.rx_invalid += 1
            return None
        kind, flags, dlc, length, arb, sender, seq, t, _, bus_ns, _, _ = HEADER.unpack_from(buf, 0)
        if kind == HELLO:
            self._next_scan = 0.0  # a new member: look at the directory at the next send
            return None
        if kind == TIME:
            if self._model is not None:
                self._promise(sender, bus_ns)
            return None
        if sender == self._id and self._model is not None:
            return None  # our own, on the model since we sent it
        if kind != FRAME or length != n - HEADER.size or length > MAX_DATA:
            self.rx_invalid += 1
            return None
        self.rx_dropped += _gap(self._last_seq, sender, seq)
        self.rx += 1
        return _message(buf, flags, dlc, length, arb, t, self._name)

    def fileno(self) -> int:
        return self._sock.fileno()

    def counts(self) -> dict:
        c = {
            "tx": self.tx,
            "tx_dropped": self.tx_dropped,
            "rx": self.rx,
            "rx_dropped": self.rx_dropped,
            "rx_invalid": self.rx_invalid,
            "members": len([a for a in self._targets if a != self._addr]),
            "taps": len(self._taps),
            "tap_dropped": self.tap_dropped,
            "pruned": self.pruned,
        }
        if self._model is not None:
            from link.wire.can_db import frame_names

            c["timing"] = self.timing(frame_names())
        return c

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            (self.directory / (self._stem + SUFFIX)).unlink()
        except FileNotFoundError:
            pass
        self._sock.close()
        self._tap_sock.close()

    @staticmethod
    def _detect_available_configs():
        return []


class IpcTap:
    """The bus log's side of a channel (run by ``hmw hub --transport ipc``): a member of
    role ``tap`` that is never woken by a frame. ``poll()`` (call it every ``TAP_POLL_S``)
    connects a socket to each new member's ``/tx`` socket, reads what they sent, and
    returns, in the order they went on the bus, the frames sent ``TAP_HOLD_S`` ago or
    earlier (lockstep, ``sim``: those every sender has sent past; TAP_SIM_HOLD_S);
    ``poll(final=True)`` returns all the rest. Counters: frames, dropped (frames
    it missed, from the senders' sequence numbers), late (frames that arrived after a
    later frame had been written: written as they came), invalid, members.

    With a ``bitrate`` the tap runs the bus model (link.wire.bus_model) over every frame
    and returns them in the order their last bits left the bus, each stamped with that
    instant (``sim``: the senders' simulated time, seconds; else wall-clock time). A
    frame is decided once every sender has queued a later one (their clocks only go
    forward), in realtime also once it was queued ``TAP_HOLD_S`` ago."""

    def __init__(
        self,
        channel: str = "hmw",
        bitrate: float | None = None,
        sim: bool = False,
        data_bitrate: float | None = None,
    ):
        self.directory = channel_dir(channel)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.name = "_".join(self.directory.name.split()) or "hmw"
        self._stem = f"tap-{os.getpid()}-{secrets.token_hex(4)}"
        self._main = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)  # our name, alive while we are
        self._main.bind(_address(self.directory, self._stem))
        self._socks: dict[str, socket.socket] = {}
        self._last_seq: dict[int, int] = {}
        self._held: list = []
        self._order = 0
        self._written_ns = 0
        self._dir_mtime = -1
        self._buf = bytearray(HEADER.size + MAX_DATA + 1)
        self.frames = self.dropped = self.late = self.invalid = 0
        self.model = bus_model(self.directory, bitrate, data_bitrate)
        self._sim = bool(sim)
        self._sender_ns: dict[int, int] = {}  # each sender's latest queue instant
        (self.directory / (self._stem + SUFFIX)).touch()

    def _scan(self) -> None:
        try:
            mtime = os.stat(self.directory).st_mtime_ns
        except FileNotFoundError:
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
            (self.directory / (self._stem + SUFFIX)).touch()
            return
        if mtime == self._dir_mtime:
            return
        self._dir_mtime = mtime
        stems = {n[: -len(SUFFIX)] for n in os.listdir(self.directory) if n.endswith(SUFFIX)}
        for stem in [s for s in self._socks if s not in stems]:
            self._drain(self._socks[stem])
            self._socks.pop(stem).close()
        for stem in stems:
            if stem.startswith("node-") and stem not in self._socks:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                try:
                    sock.bind(_address(self.directory, f"{self._stem}/rx/{stem}"))
                    sock.connect(_address(self.directory, stem) + b"/tx")
                except OSError:  # gone already (its marker is stale): look again next change
                    sock.close()
                    self._dir_mtime = -1
                    continue
                self._socks[stem] = sock

    def _drain(self, sock: socket.socket) -> None:
        buf = self._buf
        while True:
            try:
                n = sock.recv_into(buf, 0, socket.MSG_DONTWAIT)
            except (BlockingIOError, ConnectionRefusedError):
                return
            except OSError:
                return
            if n < HEADER.size:
                self.invalid += n > 0  # empty: a member asking whether we are connected
                continue
            kind, flags, dlc, length, arb, sender, seq, t, t_ns, bus_ns, dur, _ = HEADER.unpack_from(buf, 0)
            if kind != FRAME or length != n - HEADER.size or length > MAX_DATA:
                self.invalid += 1
                continue
            self.dropped += _gap(self._last_seq, sender, seq)
            self.frames += 1
            self._order += 1
            if self.model is not None:
                msg = _message(buf, flags, dlc, length, arb, t, self.name)
                self.model.add(
                    bus_ns,
                    arb,
                    msg.data,
                    sender,
                    seq,
                    msg,
                    msg.is_fd,
                    msg.bitrate_switch,
                    msg.is_extended_id,
                    msg.is_error_frame,
                    _duration(dur),
                )
                if bus_ns > self._sender_ns.get(sender, NEVER):
                    self._sender_ns[sender] = bus_ns
                continue
            if t_ns > self._sender_ns.get(sender, NEVER):
                self._sender_ns[sender] = t_ns
            heapq.heappush(
                self._held, (t_ns, self._order, _message(buf, flags, dlc, length, arb, t, self.name))
            )

    def poll(self, final: bool = False) -> list[can.Message]:
        """The frames due for the log; ``final``: the tap closes to new copies first (a
        member's next copy fails at once, EPIPE), then everything it holds is returned."""
        if final:
            self._refuse()
        else:
            self._scan()
        try:
            while True:  # the members' "are you there" datagrams (IpcBus._alive)
                self._main.recv_into(self._buf, 0, socket.MSG_DONTWAIT)
        except OSError:
            pass
        for sock in self._socks.values():
            self._drain(sock)
        if self.model is not None:
            return self._timed(final)
        limit = None if final else self._untimed_limit()
        out = []
        held = self._held
        while held and (limit is None or held[0][0] <= limit):
            t_ns, _, msg = heapq.heappop(held)
            if t_ns < self._written_ns:
                self.late += 1
            else:
                self._written_ns = t_ns
            out.append(msg)
        return out

    def _untimed_limit(self) -> int:
        """The latest send instant whose frames are decided: realtime, those sent TAP_HOLD_S
        ago; lockstep, those at or before every sender's newest frame (their clocks only go
        forward, and a frame a sender has stamped reaches us before its next one), or held
        TAP_SIM_HOLD_S."""
        now = time.monotonic_ns()
        if not self._sim:
            return now - round(TAP_HOLD_S * 1e9)
        known = min(self._sender_ns.values()) if self._sender_ns else NEVER
        return max(known, now - round(TAP_SIM_HOLD_S * 1e9))

    def _timed(self, final: bool) -> list[can.Message]:
        known = min(self._sender_ns.values()) if self._sender_ns else NEVER
        if final:
            known = 1 << 62
        elif self._sim:
            known -= 1  # a sender may have more frames queued at its latest instant
        else:
            known = max(known, time.monotonic_ns() - round(TAP_HOLD_S * 1e9))
        out = []
        while (got := self.model.pop(1 << 62, known)) is not None:
            queued, end, _, msg = got
            msg.timestamp = end * 1e-9 if self._sim else msg.timestamp + (end - queued) * 1e-9
            out.append(msg)
        return out

    def _refuse(self) -> None:
        """No copy is taken from now on: our marker goes, and each socket stops receiving,
        so a member sending finds it at once (EPIPE) instead of its copy being lost when we
        close; what is already queued is still read."""
        try:
            (self.directory / (self._stem + SUFFIX)).unlink()
        except FileNotFoundError:
            pass
        for sock in (self._main, *self._socks.values()):
            try:
                sock.shutdown(socket.SHUT_RD)
            except OSError:
                pass

    def counts(self) -> dict:
        c = {
            "frames": self.frames,
            "dropped": self.dropped,
            "late": self.late,
            "invalid": self.invalid,
            "members": len(self._socks),
        }
        if self.model is not None:
            from link.wire.can_db import frame_names

            c["timing"] = self.model.report(frame_names())
        return c

    def close(self) -> None:
        try:
            (self.directory / (self._stem + SUFFIX)).unlink()
        except FileNotFoundError:
            pass
        for sock in self._socks.values():
            sock.close()
        self._main.close()
