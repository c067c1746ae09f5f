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
  last burst is resent on the new bus).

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

FRAME, HELLO = 1, 2
HEADER = struct.Struct("<BBBBIIIdq")    # kind, flags, dlc, length, arbitration id, sender, sequence,
                                         # time.time(), time.monotonic_ns()
MAX_DATA = 64
F_EXTENDED, F_REMOTE, F_ERROR, F_FD, F_BRS, F_ESI = 1, 2, 4, 8, 16, 32
SCAN_S = 0.05                            # a sender looks at the channel's directory at most this often
TAP_POLL_S = 0.002                       # a tap reads its sockets this often
TAP_HOLD_S = 0.010                       # ... and writes a frame out this long after it was sent
TAP_SNDBUF = 1 << 20                     # asked for a member's socket to the taps (the kernel caps it)
TAP_WAIT_S = 0.25                        # require_tap: how long opening waits for the taps to connect
TAP_BLOCK_S = 5.0  # require_tap: how long a copy waits for room at a tap (lockstep's bus timeout)
SUFFIX = ".member"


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
    return can.Message(timestamp=t, arbitration_id=arb, is_extended_id=bool(flags & F_EXTENDED),
                       is_remote_frame=bool(flags & F_REMOTE), is_error_frame=bool(flags & F_ERROR),
                       is_fd=bool(flags & F_FD), bitrate_switch=bool(flags & F_BRS),
                       error_state_indicator=bool(flags & F_ESI), dlc=dlc,
                       data=buf[HEADER.size:HEADER.size + length], channel=channel, is_rx=True, check=False)


class IpcBus(can.BusABC):
    """A python-can bus on a local channel (see the module docstring).

    ``channel``: directory or name; ``receive_own_messages``: also receive one's own frames.
    Counters (``counts()``): tx, tx_dropped (copies a member did not get: its queue was
    full), rx, rx_dropped (frames this member missed, from the senders' sequence numbers),
    rx_invalid (datagrams that are not frames), members (the other nodes, now), taps,
    tap_dropped (copies a tap did not get), pruned (members found gone).
    ``require_tap``: no frame goes out unless the bus log gets it too (module docstring);
    opening raises ``can.CanInitializationError`` while no tap is ready."""

    def __init__(self, channel: str = "hmw", receive_own_messages: bool = False, can_filters=None,
                 role: str = "node", require_tap: bool = False, **kwargs):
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
        self._views = [memoryview(self._tx)[:HEADER.size + n] for n in range(MAX_DATA + 1)]
        self._rx = bytearray(HEADER.size + MAX_DATA + 1)
        self._seq = 0
        self._last_seq: dict[int, int] = {}
        self._targets: tuple[bytes, ...] = ()
        self._taps: tuple[bytes, ...] = ()      # our sockets at the taps: <tap>/rx/<us>
        self._dir_mtime = -1
        self._next_scan = 0.0
        self.tx = self.tx_dropped = self.rx = self.rx_dropped = self.rx_invalid = self.pruned = 0
        self.tap_dropped = 0                 # copies a tap did not get (not there yet, or behind)
        self._require_tap = bool(require_tap)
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
        except FileNotFoundError:          # the directory was removed under us: put it back
            self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
            mtime = -1
        if mtime == self._dir_mtime and not force:
            return
        stems = sorted(n[:-len(SUFFIX)] for n in os.listdir(self.directory) if n.endswith(SUFFIX))
        if self._stem not in stems:        # our marker was removed: the others could not find us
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
        HEADER.pack_into(self._tx, 0, HELLO, 0, 0, 0, 0, self._id, 0, 0.0, 0)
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
            self._tap_sock.sendto(b"", socket.MSG_DONTWAIT, addr)   # an empty datagram: counted invalid there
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
        flags = (
            F_EXTENDED * msg.is_extended_id
            | F_REMOTE * msg.is_remote_frame
            | F_ERROR * msg.is_error_frame
            | F_FD * msg.is_fd
            | F_BRS * msg.bitrate_switch
            | F_ESI * msg.error_state_indicator
        )
        HEADER.pack_into(self._tx, 0, FRAME, flags, msg.dlc, n, msg.arbitration_id, self._id, self._seq,
                         time.time(), time.monotonic_ns())
        self._tx[HEADER.size:HEADER.size + n] = data
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        self.tx += 1
        view = self._views[n]
        for addr in self._taps:              # first: the stamp above orders the log
            self._send_tap(view, addr)
        for addr in self._targets:
            self._sendto(view, addr)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame, or None after ``timeout`` seconds (on the monotonic clock)."""
        if self._is_shutdown:
            raise can.CanOperationError("hmw_ipc: the bus is shut down")
        deadline = None if timeout is None else time.monotonic() + timeout
        if self._require_tap:                # a node waiting on its peer learns the log is gone, too
            self._look(False)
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

    def _recv_internal(self, timeout):        # BusABC's abstract hook; recv above is used instead
        return self.recv(timeout), True

    def _decode(self, n: int) -> can.Message | None:
        buf = self._rx
        if n < HEADER.size:
            self.rx_invalid += 1
            return None
        kind, flags, dlc, length, arb, sender, seq, t, _ = HEADER.unpack_from(buf, 0)
        if kind == HELLO:
            self._next_scan = 0.0            # a new member: look at the directory at the next send
            return None
        if kind != FRAME or length != n - HEADER.size or length > MAX_DATA:
            self.rx_invalid += 1
            return None
        self.rx_dropped += _gap(self._last_seq, sender, seq)
        self.rx += 1
        return _message(buf, flags, dlc, length, arb, t, self._name)

    def fileno(self) -> int:
        return self._sock.fileno()

    def counts(self) -> dict:
        return {"tx": self.tx, "tx_dropped": self.tx_dropped, "rx": self.rx, "rx_dropped": self.rx_dropped,
                "rx_invalid": self.rx_invalid, "members": len([a for a in self._targets if a != self._addr]),
                "taps": len(self._taps), "tap_dropped": self.tap_dropped, "pruned": self.pruned}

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
    earlier; ``poll(final=True)`` returns all the rest. Counters: frames, dropped (frames
    it missed, from the senders' sequence numbers), late (frames that arrived after a
    later frame had been written: written as they came), invalid, members."""

    def __init__(self, channel: str = "hmw"):
        self.directory = channel_dir(channel)
        self.directory.mkdir(parents=True, exist_ok=True, mode=0o700)
        self.name = "_".join(self.directory.name.split()) or "hmw"
        self._stem = f"tap-{os.getpid()}-{secrets.token_hex(4)}"
        self._main = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)   # our name, alive while we are
        self._main.bind(_address(self.directory, self._stem))
        self._socks: dict[str, socket.socket] = {}
        self._last_seq: dict[int, int] = {}
        self._held: list = []
        self._order = 0
        self._written_ns = 0
        self._dir_mtime = -1
        self._buf = bytearray(HEADER.size + MAX_DATA + 1)
        self.frames = self.dropped = self.late = self.invalid = 0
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
        stems = {n[:-len(SUFFIX)] for n in os.listdir(self.directory) if n.endswith(SUFFIX)}
        for stem in [s for s in self._socks if s not in stems]:
            self._drain(self._socks[stem])
            self._socks.pop(stem).close()
        for stem in stems:
            if stem.startswith("node-") and stem not in self._socks:
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                try:
                    sock.bind(_address(self.directory, f"{self._stem}/rx/{stem}"))
                    sock.connect(_address(self.directory, stem) + b"/tx")
                except OSError:          # gone already (its marker is stale): look again next change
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
                self.invalid += n > 0            # empty: a member asking whether we are connected
                continue
            kind, flags, dlc, length, arb, sender, seq, t, t_ns = HEADER.unpack_from(buf, 0)
            if kind != FRAME or length != n - HEADER.size or length > MAX_DATA:
                self.invalid += 1
                continue
            self.dropped += _gap(self._last_seq, sender, seq)
            self.frames += 1
            self._order += 1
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
            while True:                  # the members' "are you there" datagrams (IpcBus._alive)
                self._main.recv_into(self._buf, 0, socket.MSG_DONTWAIT)
        except OSError:
            pass
        for sock in self._socks.values():
            self._drain(sock)
        limit = None if final else time.monotonic_ns() - round(TAP_HOLD_S * 1e9)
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
        return {"frames": self.frames, "dropped": self.dropped, "late": self.late, "invalid": self.invalid,
                "members": len(self._socks)}

    def close(self) -> None:
        try:
            (self.directory / (self._stem + SUFFIX)).unlink()
        except FileNotFoundError:
            pass
        for sock in self._socks.values():
            sock.close()
        self._main.close()
