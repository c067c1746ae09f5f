"""Errors as CAN has them on the virtual bus (issue 25; ISO 11898-1, 6.x "fault confinement"):
bit errors at a bit-error rate, error frames, automatic retransmission, the transmit and
receive error counters of each node, error-passive and bus-off, and a forced bus-off.

``BusErrors`` is configured once from a text (``BusErrors.parse``; built by ``spec_text``
from the ``--inject`` specs ``bus:ber=P`` and ``bus.<node>:busoff=HOLD@T``) and the DBC's
transmitter of each identifier; ``link.wire.bus_model.BusModel`` asks it, at each frame
it decides, whether that attempt is destroyed, and tells it what crossed.

The rules (each a simplification where it says so):
- Bits: every bit of a frame (SOF to the last EOF bit; not the interframe space) is in
  error independently with probability ``ber``. The first errored bit of an attempt is
  drawn by inverse transform from one uniform number (the exact distribution of the first
  of independent Bernoulli bits): ``k = floor(ln(u) / ln(1 - ber))`` good bits first. ``u``
  comes from a counter-based generator keyed by (seed, identifier, queued instant,
  attempt), so every member of the bus draws the same errors whatever the order it learns
  the frames, and a lockstep rerun draws them again.
- An attempt with its errored bit at index k (0-based) occupies the bus for k + 1 bits,
  then an error frame: 6 bits of error flag, 8 of delimiter, 3 of intermission
  (``ERROR_FRAME_BITS``). Simplification: every node detects the error at the errored bit
  (the transmitter by its bit monitoring; a CRC error found only after the ACK delimiter,
  and flags superposed up to 12 bits, are not modelled). Then the frame re-arbitrates
  (automatic retransmission): it stays in its sender's mailbox. A CAN FD frame with BRS
  (link.wire.bus_model.fd_phases, attempt_ns): every bit of each phase can be in error
  (SOF..BRS and CRC delimiter..EOF at the nominal rate, ESI..CRC with the stuff count and
  the fixed stuff bits at the data rate), the bits up to the errored one each last their
  phase's bit time, and the error frame is at the nominal rate (ISO 11898-1:2015: a
  controller switches back on an error).
- Counters (ISO 11898-1 rules 1-8, those this bus can produce): an error: TEC + 8 at the
  transmitter, REC + 1 at every receiver; a frame sent: TEC - 1 (if > 0); a frame received:
  REC - 1 (if 1-127; above 127 it is set to 127, the top of the standard's 119-127).
  Error-passive: TEC or REC >= 128; bus-off: TEC > 255. Not modelled: an error-passive
  transmitter's 8-bit suspend transmission.
- Bus-off: the node takes no part in the bus: a frame it queues while off is discarded
  (counted ``discarded``), it receives nothing. It recovers, error-active with both
  counters 0, after 128 occurrences of 11 consecutive recessive bits (each frame or error
  frame ends with 11: ACK delimiter, EOF, intermission, or error delimiter and
  intermission; an idle bus adds one every 11 bit times), counted from the instant it went
  off, or for a forced bus-off from the end of its hold.
- Forced bus-off (``bus.<node>:busoff=HOLD@T``): at the first frame boundary at or after T
  the node goes bus-off (TEC 256) and starts counting for its recovery HOLD later (the
  host's recovery request, as a controller with automatic recovery disabled needs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

ERROR_FRAME_BITS = 17  # error flag 6, error delimiter 8, intermission 3
IFS_BITS = 3  # the interframe space closing every frame's length (not a frame bit: no error)
RECESSIVE_RUN_BITS = 11  # bus-off recovery: occurrences of 11 consecutive recessive bits
RECOVERY_RUNS = 128
PASSIVE, BUS_OFF = 128, 256  # TEC/REC >= 128: error-passive; TEC > 255: bus-off
ACTIVE_S, PASSIVE_S, OFF_S = "error-active", "error-passive", "bus-off"
_MASK = (1 << 64) - 1


def _mix(x: int) -> int:
    """splitmix64's finaliser: a counter-based generator's step (Steele et al. 2014)."""
    x = (x + 0x9E3779B97F4A7C15) & _MASK
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
    return x ^ (x >> 31)


def uniform(seed: int, can_id: int, queue_ns: int, attempt: int) -> float:
    """A number in (0, 1], the same for the same key on every member and in every rerun (a
    tuple of ints hashes the same in every process of one Python: no hash randomisation for
    ints; then splitmix64's finaliser)."""
    x = _mix(hash((seed, can_id, queue_ns, attempt)) & _MASK)
    return ((x >> 11) + 1) / float(1 << 53)


_CROSS: dict[tuple[float, int], float] = {}  # (ber, nbits) -> (1 - ber)^nbits: P(no bit in error)


def first_error_bit(
    ber: float, seed: int, can_id: int, queue_ns: int, attempt: int, nbits: int
) -> int | None:
    """The index of the first errored bit of an attempt of ``nbits`` bits, or None. (The
    attempt crosses, k >= nbits, exactly when u <= (1 - ber)^nbits: the logarithm only for
    the attempts destroyed.)"""
    if ber <= 0.0:
        return None
    if ber >= 1.0:
        return 0
    u = uniform(seed, can_id, queue_ns, attempt)
    p_cross = _CROSS.get((ber, nbits))
    if p_cross is None:
        p_cross = _CROSS[(ber, nbits)] = (1.0 - ber) ** nbits if len(_CROSS) < 4096 else -1.0
    if u < p_cross:
        return None
    k = math.floor(math.log(u) / math.log1p(-ber))
    return k if k < nbits else None


@dataclass
class NodeCounters:
    """One node's error counters and state (``t_off_ns``: when it went bus-off;
    ``count_from_ns``: when its recovery count starts; ``runs``: occurrences counted)."""

    tec: int = 0
    rec: int = 0
    state: str = ACTIVE_S
    tec_max: int = 0
    rec_max: int = 0
    t_off_ns: int = 0
    count_from_ns: int = 0
    runs: int = 0
    off_ns: int = 0  # total time bus-off


@dataclass
class BusErrors:
    """The bus's errors (module docstring). ``node_of``: identifier -> transmitting node
    (the DBC's); ``busoff``: (node, at_ns, hold_ns) forced bus-offs, in time order."""

    ber: float = 0.0
    seed: int = 0
    busoff: list[tuple[str, int, int]] = field(default_factory=list)
    node_of: dict[int, str] = field(default_factory=dict)

    def __post_init__(self):
        if not (math.isfinite(self.ber) and 0.0 <= self.ber <= 1.0):
            raise ValueError(f"ber: expected a probability 0-1, got {self.ber!r}")
        self.nodes: dict[str, NodeCounters] = {n: NodeCounters() for n in sorted(set(self.node_of.values()))}
        for node, _, hold in self.busoff:
            if node not in self.nodes:
                raise ValueError(f"busoff: no node {node!r} on the bus (nodes: {', '.join(self.nodes)})")
            if hold < 0:
                raise ValueError(f"busoff: the hold must be 0 or more, got {hold!r}")
        self._forced = sorted(self.busoff, key=lambda b: b[1])
        self.error_frames = 0
        self.retransmissions = 0  # attempts after the first of frames that then crossed
        self.discarded: dict[str, int] = {}  # node -> frames queued while it was bus-off
        self.changes: list[dict] = []  # state changes: node, state, t_s, tec, rec (bounded below)
        self.changes_dropped = 0
        self.attempts: dict[tuple, int] = {}  # a pending frame's key -> its failed attempts
        self._n_off = 0  # nodes bus-off now
        self._memo: tuple = (None, None)  # the last attempt drawn: ((key, attempt), errored bit)

    # --- configuration as text (a settings field; the same on every member) ----------------
    @staticmethod
    def parse(text: str, node_of: dict[int, str]) -> BusErrors:
        """``ber=P;seed=N;busoff=NODE@AT_NS+HOLD_NS,...`` (``spec_text``'s format)."""
        kw = {"ber": 0.0, "seed": 0, "busoff": []}
        for part in filter(None, text.split(";")):
            name, _, value = part.partition("=")
            if name == "ber":
                kw["ber"] = float(value)
            elif name == "seed":
                kw["seed"] = int(value)
            elif name == "busoff":
                for item in filter(None, value.split(",")):
                    node, _, times = item.partition("@")
                    at, _, hold = times.partition("+")
                    kw["busoff"].append((node, int(at), int(hold)))
            else:
                raise ValueError(f"bus errors: unknown part {part!r}")
        return BusErrors(kw["ber"], kw["seed"], kw["busoff"], dict(node_of))

    # --- what the model asks -----------------------------------------------------------------
    def transmitter(self, can_id: int) -> str | None:
        return self.node_of.get(can_id)

    def is_off(self, node: str | None) -> bool:
        c = self.nodes.get(node)
        return c is not None and c.state == OFF_S

    def any_off(self) -> bool:
        return self._n_off > 0

    def off_nodes(self) -> list[str]:
        return [n for n, c in self.nodes.items() if c.state == OFF_S]

    def next_forced_ns(self) -> int | None:
        return self._forced[0][1] if self._forced else None

    def apply_forced(self, boundary_ns: int) -> None:
        """The next forced bus-off, at the frame boundary ``boundary_ns`` (its instant, or the
        end of the frame crossing then)."""
        node, at, hold = self._forced.pop(0)
        c = self.nodes[node]
        c.tec = BUS_OFF
        c.tec_max = max(c.tec_max, c.tec)
        t = max(at, boundary_ns)
        self._go_off(node, t, t + hold)

    def recovery_ns(self, node: str, run_start_ns: int, bit_ns: float) -> int:
        """When ``node`` recovers if the recessive run that began at ``run_start_ns`` goes on."""
        c = self.nodes[node]
        step = RECESSIVE_RUN_BITS * bit_ns
        first = max(1, math.ceil((c.count_from_ns - run_start_ns) / step - 1e-9))  # first completion counted
        return run_start_ns + round((first + RECOVERY_RUNS - c.runs - 1) * step)

    def count_run(self, run_start_ns: int, run_end_ns: int, bit_ns: float) -> None:
        """A recessive run [start, end] ended (a frame started at its end): its occurrences
        of 11 recessive bits, for every node counting towards its recovery."""
        step = RECESSIVE_RUN_BITS * bit_ns
        for c in self.nodes.values():
            if c.state != OFF_S or run_end_ns < c.count_from_ns:
                continue
            first = max(1, math.ceil((c.count_from_ns - run_start_ns) / step - 1e-9))
            last = math.floor((run_end_ns - run_start_ns) / step + 1e-9)
            if last >= first:
                c.runs += last - first + 1

    def recover(self, node: str, t_ns: int) -> None:
        c = self.nodes[node]
        c.tec = c.rec = c.runs = 0
        c.off_ns += t_ns - c.t_off_ns
        self._state(node, ACTIVE_S, t_ns)

    def error_bit(self, can_id: int, queue_ns: int, key: tuple, nbits: int) -> int | None:
        """The errored bit of ``key``'s next attempt (None: it crosses); the model asks twice
        (``next_end_ns``, then ``pop``): the last answer is kept."""
        memo = (key, self.attempts.get(key, 0))
        if self._memo[0] != memo:
            self._memo = (memo, first_error_bit(self.ber, self.seed, can_id, queue_ns, memo[1], nbits))
        return self._memo[1]

    def on_error(self, key: tuple, can_id: int, t_ns: int) -> None:
        """An attempt destroyed, its error frame ending at ``t_ns``."""
        self.error_frames += 1
        self.attempts[key] = self.attempts.get(key, 0) + 1
        tx = self.transmitter(can_id)
        for node, c in self.nodes.items():
            if c.state == OFF_S:
                continue
            if node == tx:
                c.tec += 8
                c.tec_max = max(c.tec_max, c.tec)
            else:
                c.rec += 1
                c.rec_max = max(c.rec_max, c.rec)
            self._update(node, t_ns, count_from_ns=t_ns)

    def on_success(self, key: tuple, can_id: int, t_ns: int) -> None:
        self.retransmissions += self.attempts.pop(key, 0)
        tx = self.transmitter(can_id)
        for node, c in self.nodes.items():
            if c.state == OFF_S:
                continue
            if node == tx:
                c.tec = max(0, c.tec - 1)
            elif c.rec > 127:
                c.rec = 127
            elif c.rec > 0:
                c.rec -= 1
            self._update(node, t_ns)

    def discard(self, key: tuple, can_id: int) -> None:
        node = self.transmitter(can_id) or "?"
        self.discarded[node] = self.discarded.get(node, 0) + 1
        self.attempts.pop(key, None)

    # --- state ---------------------------------------------------------------------------
    def _update(self, node: str, t_ns: int, count_from_ns: int | None = None) -> None:
        c = self.nodes[node]
        if c.tec >= BUS_OFF:
            self._go_off(node, t_ns, t_ns if count_from_ns is None else count_from_ns)
        elif c.tec >= PASSIVE or c.rec >= PASSIVE:
            if c.state != PASSIVE_S:
                self._state(node, PASSIVE_S, t_ns)
        elif c.state != ACTIVE_S:
            self._state(node, ACTIVE_S, t_ns)

    def _go_off(self, node: str, t_ns: int, count_from_ns: int) -> None:
        c = self.nodes[node]
        c.t_off_ns, c.count_from_ns, c.runs = t_ns, count_from_ns, 0
        if c.state != OFF_S:
            self._state(node, OFF_S, t_ns)

    def _state(self, node: str, state: str, t_ns: int) -> None:
        c = self.nodes[node]
        self._n_off += (state == OFF_S) - (c.state == OFF_S)
        c.state = state
        if len(self.changes) < MAX_CHANGES:
            self.changes.append(
                {"node": node, "state": state, "t_s": round(t_ns * 1e-9, 9), "tec": c.tec, "rec": c.rec}
            )
        else:
            self.changes_dropped += 1

    def report(self, end_ns: int | None = None) -> dict:
        """summary.json's bus_timing "errors": counts, each node's counters' maxima, its
        state changes with their instants (bus time, s), its bus-off time."""
        nodes = {}
        for n, c in self.nodes.items():
            off = c.off_ns + (max(0, end_ns - c.t_off_ns) if c.state == OFF_S and end_ns is not None else 0)
            nodes[n] = {
                "tec_max": c.tec_max,
                "rec_max": c.rec_max,
                "state": c.state,
                "bus_off_s": round(off * 1e-9, 9),
            }
        return {
            "ber": self.ber,
            "seed": self.seed,
            "error_frames": self.error_frames,
            "retransmissions": self.retransmissions,
            "discarded": dict(sorted(self.discarded.items())),
            "nodes": nodes,
            "changes": list(self.changes),
            "changes_dropped": self.changes_dropped,
        }


MAX_CHANGES = 256  # state changes kept (then counted only)


def spec_text(faults, seed: int, rate_hz: float = 1000.0) -> str:
    """The bus's share of ``--inject`` (link.runtime.faults.Fault: bus:ber, bus.<node>:busoff)
    as ``BusErrors.parse`` reads it; "" when there is none. Bus time starts at 0 with the
    flight (simulated seconds on the bus's clock)."""
    ber, forced = 0.0, []
    for f in faults:
        if (f.target, f.kind) == ("bus", "ber"):
            ber = f.value
        elif f.kind == "busoff":
            forced.append(f"{f.target.split('.', 1)[1].upper()}@{round(f.t_s * 1e9)}+{round(f.value * 1e9)}")
    if not ber and not forced:
        return ""
    return f"ber={ber!r};seed={int(seed)};busoff={','.join(forced)}"
