"""CAN's own timing on the virtual bus (issue 25): each frame occupies the bus for its exact
length in bits, the frames waiting when the bus goes idle win it by identifier, and a
receiver gets a frame when its last bit has crossed.

``BusModel`` is the bus as a pure function of what was put on it: every member of an
``hmw_ipc`` channel (both nodes and the log tap) feeds its own model with every frame of
the channel, its own included, each stamped by its sender with the instant it was queued
(``queue_ns``: simulated time in lockstep, the monotonic clock in realtime), and every
model computes the same schedule: the frame that wins the bus next is, among the frames
queued at or before the instant the bus is idle again (``free_ns``, or the earliest
queued frame if later), the one with the lowest identifier (then the earliest queued,
then sender and sequence, so that equal keys never depend on arrival order). It starts
then and ends ``bits * bit time`` later; nothing preempts it. A sender holds one frame
per identifier (a controller's transmit mailbox): a frame still waiting when its
successor is queued is replaced by it (``overwritten``), so an overloaded bus drops its
lowest-priority frames instead of queueing without bound.

A frame is decided only once every frame queued up to its start is known; the caller says
how far its knowledge goes (``pop``'s ``known_ns``): in lockstep, the other members'
promises (link.wire.ipc_bus, TIME datagrams), so the schedule is exact and the same on
every member; in realtime, the present instant (a frame queued by another member just
before, still in its socket, may then arbitrate a little late: counted in
``late_knowledge``).

Frame lengths: classic frames with an 11-bit identifier from their own bits
(``can_timing.frame_bits_fast``: CRC-15 and stuff bits computed, interframe space
included); CAN FD frames with an 11-bit identifier from theirs too
(``can_timing.fd_frame_bits``: dynamic stuff bits in each phase, the stuff count, CRC-17
or CRC-21 with their fixed stuff bits, the data phase at the data bitrate with BRS); 29-bit
identifiers at their worst-case length.
"""

from __future__ import annotations

import math
from bisect import bisect_left

from link.wire.bus_errors import ERROR_FRAME_BITS, IFS_BITS, RECESSIVE_RUN_BITS, BusErrors
from link.wire.can_timing import (
    TAIL_BITS,
    fd_frame_bits,
    fd_worst_case_bits,
    frame_bits_fast,
    worst_case_bits,
)

EXT_EXTRA_BITS = 20  # a 29-bit identifier: SRR, IDE and 18 more identifier bits


def transmission_ns(
    can_id: int,
    data,
    bitrate: float,
    data_bitrate: float | None = None,
    fd: bool = False,
    brs: bool = False,
    extended: bool = False,
    error: bool = False,
) -> int:
    """Time a frame occupies the bus, ns (interframe space included)."""
    bit_ns = 1e9 / bitrate
    if error:
        return round(ERROR_FRAME_BITS * bit_ns)
    if fd:
        exact = not extended and can_id < 2048 and len(data) <= 64
        nominal, data_bits = fd_frame_bits(can_id, data, brs) if exact else fd_worst_case_bits(len(data))
        rate = data_bitrate if (brs and data_bitrate) else bitrate
        return round(nominal * bit_ns + data_bits * 1e9 / rate + (EXT_EXTRA_BITS * bit_ns if extended else 0))
    if extended or can_id >= 2048 or len(data) > 8:
        return round((worst_case_bits(min(len(data), 8)) + EXT_EXTRA_BITS) * bit_ns)
    return round(frame_bits_fast(can_id, data) * bit_ns)


def fd_phases(can_id: int, data, extended: bool = False) -> tuple[int, int, int]:
    """The bits of a CAN FD frame with BRS by phase, for its errors: (SOF..BRS at the nominal
    rate, its stuff bits and a 29-bit identifier's 20 more included; ESI..CRC with the stuff
    count and fixed stuff bits at the data rate; CRC delimiter, ACK and EOF at the nominal
    rate), the interframe space left out (not a frame bit). As ``transmission_ns`` counts
    them: exact for an 11-bit identifier, else the worst case."""
    exact = not extended and can_id < 2048 and len(data) <= 64
    nominal, data_bits = fd_frame_bits(can_id, data, True) if exact else fd_worst_case_bits(len(data))
    return nominal - TAIL_BITS + (EXT_EXTRA_BITS if extended else 0), data_bits, TAIL_BITS - IFS_BITS


def attempt_ns(k: int, phases: tuple[int, int, int], bit_ns: float, data_bit_ns: float) -> int:
    """An attempt destroyed at its bit ``k`` (0-based): its bits up to ``k``, those of the
    data phase (``phases[1]``, after ``phases[0]``) at the data rate, the others at the
    nominal rate, then the error frame, at the nominal rate (a controller switches back to it
    on an error, ISO 11898-1:2015). Classic frames: ``phases`` (n, 0, 0)."""
    n = k + 1
    fast = min(max(n - phases[0], 0), phases[1])
    return round((n - fast + ERROR_FRAME_BITS) * bit_ns + fast * data_bit_ns)


def count_latency(table: dict[int, list], can_id: int, lat_ns: int) -> None:
    """One more latency of a frame: table[can_id] = [n, sum, min, max] ns."""
    s = table.get(can_id)
    if s is None:
        table[can_id] = [1, lat_ns, lat_ns, lat_ns]
        return
    s[0] += 1
    s[1] += lat_ns
    if lat_ns < s[2]:
        s[2] = lat_ns
    if lat_ns > s[3]:
        s[3] = lat_ns


def latency_report(table: dict[int, list], names: dict[int, str]) -> dict:
    """Per frame (by name when ``names`` has it): n, min, mean, max latency, us."""
    return {
        names.get(i, f"0x{i:03X}"): {
            "n": s[0],
            "min": round(s[2] * 1e-3, 3),
            "mean": round(s[1] / s[0] * 1e-3, 3),
            "max": round(s[3] * 1e-3, 3),
        }
        for i, s in sorted(table.items())
    }


class BusModel:
    """One member's copy of the bus (module docstring). ``add`` a frame as it becomes known,
    ``pop`` the frames that have crossed. Per-identifier latency (queue to last bit) and the
    bus's busy time are kept as it goes (``report``)."""

    def __init__(self, bitrate: float, data_bitrate: float | None = None, errors: BusErrors | None = None):
        if not (math.isfinite(bitrate) and bitrate > 0):
            raise ValueError(f"bitrate: expected a positive number of bit/s, got {bitrate!r}")
        self.bitrate = float(bitrate)
        self.data_bitrate = float(data_bitrate) if data_bitrate else None
        self.free_ns = -(1 << 62)  # the bus is idle from this instant
        self._last_start = -(1 << 62)  # the start of the last frame decided
        self.pending: list[tuple] = []  # (key, queue_ns, duration_ns, payload, fd_phases), by key
        self._n = 0  # key: (can_id, queue_ns, sender, seq, n)
        self.frames = 0  # frames that crossed
        self.busy_ns = 0  # their total time on the bus
        self.first_ns: int | None = None  # the first frame's start (utilisation's span)
        self.last_end_ns = 0
        self.late_knowledge = 0  # frames learnt after a later frame had been decided
        self.max_pending = 0
        self.latency: dict[int, list] = {}  # can_id -> [n, sum ns, min ns, max ns]
        self.overwritten: dict[int, int] = {}  # can_id -> frames replaced before they could start
        self.errors = errors  # bit errors and bus-off (link.wire.bus_errors); None: an error-free bus
        self._bit_ns = 1e9 / self.bitrate
        self._data_bit_ns = 1e9 / self.data_bitrate if self.data_bitrate else self._bit_ns
        self._dirty = False  # pending or free_ns changed since the last _purge
        # _purge removes nothing while free_ns is before this: a lower bound of the queue instant of
        # every waiting frame that follows one of its identifier and sender (1 << 62: none waits)
        self._purge_ns = 1 << 62

    def add(
        self,
        queue_ns: int,
        can_id: int,
        data,
        sender: int,
        seq: int,
        payload=None,
        fd: bool = False,
        brs: bool = False,
        extended: bool = False,
        error: bool = False,
        duration_ns: int = 0,
    ) -> int:
        """A frame queued at ``queue_ns``; its time on the bus (ns) returned. ``duration_ns``:
        as its sender computed it (0: computed here)."""
        dur = duration_ns or transmission_ns(
            can_id, data, self.bitrate, self.data_bitrate, fd, brs, extended, error
        )
        if queue_ns <= self._last_start:
            self.late_knowledge += 1  # it would have competed for a frame already decided
        self._n += 1
        self._dirty = True
        # errors on an FD frame with BRS: its bits by phase (fd_phases); else None: every bit nominal
        phases = None
        if fd and brs and self.data_bitrate and self.errors is not None:
            phases = fd_phases(can_id, data, extended)
        p, entry = self.pending, ((can_id, queue_ns, sender, seq, self._n), queue_ns, dur, payload, phases)
        i = bisect_left(p, entry)
        p.insert(i, entry)
        if (i > 0 and p[i - 1][0][0] == can_id) or (i + 1 < len(p) and p[i + 1][0][0] == can_id):
            self._purge_ns = min(self._purge_ns, queue_ns)  # a neighbour of its id: queued at or after it
        if len(self.pending) > self.max_pending:
            self.max_pending = len(self.pending)
        return dur

    def peek(self) -> tuple[int, int, tuple] | None:
        """(start, end, entry) of the frame that wins the bus next, given what is known."""
        p = self.pending
        if not p:
            return None
        q = p[0][1]
        for e in p:
            if e[1] < q:
                q = e[1]
        start = q if q > self.free_ns else self.free_ns
        for e in p:  # by priority: the first queued by then wins
            if e[1] <= start:
                return start, start + e[2], e
        return None  # not reached: the earliest queued is always eligible

    def next_end_ns(self) -> int | None:
        """When the bus's next attempt ends (with errors: an error frame's end, if destroyed)."""
        if self.errors is not None:
            nxt = self._peek_alive()
            return None if nxt is None else self._attempt(nxt[2], nxt[0])[1]
        nxt = self.peek()
        return None if nxt is None else nxt[1]

    def _attempt(self, e: tuple, start: int) -> tuple[int | None, int]:
        """The attempt of ``e`` starting at ``start``: its errored bit (None: it crosses) and end
        (destroyed: ``attempt_ns``; an FD frame's bits by phase, ``e[4]``)."""
        phases = e[4] or (round(e[2] / self._bit_ns) - IFS_BITS, 0, 0)
        k = self.errors.error_bit(e[0][0], e[1], e[0], phases[0] + phases[1] + phases[2])
        return k, start + (e[2] if k is None else attempt_ns(k, phases, self._bit_ns, self._data_bit_ns))

    def pop(self, until_ns: int, known_ns: int | None = None) -> tuple[int, int, int, object] | None:
        """The next frame whose last bit has crossed by ``until_ns`` and whose start is no later
        than ``known_ns`` (every frame queued up to there is known; default ``until_ns``):
        (queue_ns, end_ns, can_id, payload), the bus then busy until its end; or None.
        With ``errors``: the attempts destroyed by then, and the bus-off nodes' recoveries,
        are decided on the way (``_pop_errors``)."""
        known = until_ns if known_ns is None else known_ns
        if self.errors is not None:
            return self._pop_errors(until_ns, known)
        p = self.pending
        if self._dirty:  # nothing to purge unless a frame came or one crossed, nor in one frame,
            if self.free_ns >= self._purge_ns and len(p) > 1:  # nor before a successor was queued
                self._purge()
            else:
                self._dirty = False
        while p:  # peek's rule, inline (the hot path: every frame, on every member)
            q = p[0][1]
            for e in p:
                if e[1] < q:
                    q = e[1]
            start = q if q > self.free_ns else self.free_ns
            i = 0
            for e in p:  # by priority: the first queued by then wins (the earliest always is)
                if e[1] <= start:
                    break
                i += 1
            end = start + e[2]
            if end > until_ns or start > known:
                return None
            if i + 1 == len(p) or p[i + 1][0][0] != e[0][0] or not self._replaced(i, start):
                return self._cross(e, start, end, i)  # (no successor of its id: nothing replaces it)
        return None

    def _cross(self, e: tuple, start: int, end: int, i: int | None = None) -> tuple[int, int, int, object]:
        """``e`` (at ``i`` in pending, when known) has crossed the bus, from ``start`` to ``end``."""
        p = self.pending
        if i is None:
            p.remove(e)
        else:
            del p[i]
            if 0 < i < len(p) and p[i - 1][0][0] == p[i][0][0]:  # two of one id now side by side
                self._purge_ns = min(self._purge_ns, p[i][1])
        self.free_ns = end
        self._dirty = True
        self._last_start = start
        self.frames += 1
        self.busy_ns += e[2]
        if self.first_ns is None:
            self.first_ns = start
        self.last_end_ns = end
        can_id, queued = e[0][0], e[1]
        count_latency(self.latency, can_id, end - queued)
        return queued, end, can_id, e[3]

    # --- errors (link.wire.bus_errors) -------------------------------------------------------
    def _pop_errors(self, until_ns: int, known_ns: int) -> tuple[int, int, int, object] | None:
        """``pop`` on a bus with errors: forced bus-offs and recoveries in time order, the
        frames of bus-off nodes discarded, destroyed attempts as error frames (the frame
        re-arbitrates), until a frame crosses (returned) or the next decision is not known."""
        err, bit = self.errors, self._bit_ns
        while True:
            self._purge()
            nxt = self._peek_alive()
            start = known_ns if nxt is None else nxt[0]
            forced = err.next_forced_ns()
            if forced is not None and forced <= min(start, known_ns):
                err.apply_forced(self.free_ns)
                continue
            off = err.any_off()
            if off and self._recover_idle(start if nxt is not None else None, known_ns):
                continue
            if nxt is None or start > known_ns:
                return None
            if off:
                self._discard_off(start)
                nxt = self.peek()
                if nxt is None:
                    continue
            start, end, e = nxt
            if self._overwritten(e, start):
                continue
            k, end = self._attempt(e, start)
            can_id = e[0][0]
            if end > until_ns:
                return None
            if off:
                err.count_run(self.free_ns - RECESSIVE_RUN_BITS * bit, start, bit)
            if k is None:
                err.on_success(e[0], can_id, end)
                return self._cross(e, start, end)
            self.free_ns, self._last_start = end, start  # the error frame's bus time
            self.busy_ns += end - start
            if self.first_ns is None:  # the utilisation's span starts with the first attempt
                self.first_ns = start
            err.on_error(e[0], can_id, end)

    def _peek_alive(self) -> tuple[int, int, tuple] | None:
        """``peek`` among the frames of nodes not bus-off (theirs will be discarded)."""
        err = self.errors
        if not err.any_off():
            return self.peek()
        off = err.off_nodes()
        live = [e for e in self.pending if err.transmitter(e[0][0]) not in off]
        saved, self.pending = self.pending, live
        try:
            return self.peek()
        finally:
            self.pending = saved

    def _recover_idle(self, next_start: int | None, known_ns: int) -> bool:
        """A bus-off node whose recovery completes on the idle bus before ``next_start`` (None:
        no frame waiting) and within what is known: recovered, and True."""
        err, bit = self.errors, self._bit_ns
        run_start = self.free_ns - RECESSIVE_RUN_BITS * bit
        for node in err.off_nodes():
            t = err.recovery_ns(node, run_start, bit)
            if (next_start is None or t <= next_start) and t <= known_ns:
                self._discard_off(t - 1, node)  # a frame queued at t finds it recovered
                err.recover(node, t)
                # the run so far counted for the nodes still off: it goes on from here
                return True
        return False

    def _discard_off(self, t_ns: int, node: str | None = None) -> None:
        """Frames queued by ``t_ns`` by bus-off nodes (``node``: that one only) are discarded."""
        err = self.errors
        off = err.off_nodes() if node is None else [node]
        keep = []
        for e in self.pending:
            if e[1] <= t_ns and err.transmitter(e[0][0]) in off:
                err.discard(e[0], e[0][0])
            else:
                keep.append(e)
        self.pending = keep

    def _purge(self) -> None:
        """Mailboxes of frames that cannot win (a busy bus starves them): a waiting frame
        whose successor was queued while the bus was still busy with decided frames
        (before ``free_ns``) never started before it, and is replaced (``_overwritten``'s
        rule, for any frame, not only the next winner: the pending list stays bounded)."""
        self._dirty = False
        low = 1 << 62
        p, free = self.pending, self.free_ns
        i = 0
        while i + 1 < len(p):
            e, f = p[i], p[i + 1]
            if e[0][0] == f[0][0]:
                if e[0][2] == f[0][2] and f[1] <= free:
                    p.pop(i)
                    self.overwritten[e[0][0]] = self.overwritten.get(e[0][0], 0) + 1
                    continue
                if e[0][2] == f[0][2]:
                    low = min(low, f[1])
            i += 1
        self._purge_ns = low

    def _overwritten(self, e: tuple, start: int) -> bool:
        """A sender's controller holds one frame per identifier (a transmit mailbox): a newer
        frame of the same identifier from the same sender, queued before this one could
        start, replaces it. Then it is dropped (counted in ``overwritten``; its receivers
        see the gap in its counter) and True."""
        return self._replaced(self.pending.index(e), start)

    def _replaced(self, i: int, start: int) -> bool:
        """``_overwritten`` for the frame at ``i`` in pending."""
        p = self.pending
        key = p[i][0]
        can_id, sender = key[0], key[2]
        for j in range(i + 1, len(p)):
            f = p[j]
            if f[0][0] != can_id:
                break
            if f[0][2] == sender and f[1] <= start:
                del p[i]
                if 0 < i < len(p) and p[i - 1][0][0] == p[i][0][0]:
                    self._purge_ns = min(self._purge_ns, p[i][1])
                self._dirty = True
                self.overwritten[can_id] = self.overwritten.get(can_id, 0) + 1
                return True
        return False

    def report(self, names: dict[int, str] | None = None) -> dict:
        """Bitrate, frames, utilisation over the span flown, and per frame (by name when
        ``names`` has it) the latency from queued to its last bit, us."""
        span = self.last_end_ns - self.first_ns if self.first_ns is not None else 0
        names = names or {}
        return {
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "frames": self.frames,
            "utilisation": round(self.busy_ns / span, 4) if span > 0 else None,
            "late_knowledge": self.late_knowledge,
            "max_pending": self.max_pending,
            "overwritten": {names.get(i, f"0x{i:03X}"): n for i, n in sorted(self.overwritten.items())},
            "latency_us": latency_report(self.latency, names),
            **({"errors": self.errors.report(self.last_end_ns)} if self.errors is not None else {}),
        }
