"""CAN's own timing: frame lengths in bits (ISO 11898-1) and worst-case response times by
the standard analysis (issue 25; ../shared/notes/timing-limits.md); the DBC's frames go
through it in ``link.wire.can_db.schedule`` (`hmw bus-schedule`).

Frame lengths
- Classic CAN, 11-bit identifier, n data bytes: SOF, 11 ID, RTR, IDE, r0, 4 DLC, 8n data,
  15 CRC (polynomial 0x4599 over SOF..data) are bit-stuffed (a bit of opposite value after
  five equal bits); then CRC delimiter, ACK slot, ACK delimiter, 7 EOF and 3 bits of
  interframe space: 47 + 8n bits and the stuff bits. ``frame_bits`` stuffs the frame's own
  bits (the exact length); ``worst_case_bits`` (link.wire.can_db) is the bound
  47 + 8n + floor((34 + 8n - 1) / 4).
- CAN FD (base format, ``fd_worst_case_bits``): the arbitration phase (SOF, ID, RRS, IDE,
  FDF, res, BRS; CRC delimiter, ACK, ACK delimiter, EOF, IFS) at the nominal rate, the data
  phase (ESI, DLC, data, the stuff count, CRC 17 up to 16 bytes or 21 beyond, and the fixed
  stuff bits: one before the stuff count and one after every fourth bit of stuff count and
  CRC) at the data rate when BRS is set; dynamic stuff bits in SOF..data at the worst case,
  split between the phases by their share of those bits.

Response times: Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability
analysis: refuted, revisited and revised", Real-Time Systems 35 (2007) 239-272, Section 3
(the corrected Tindell analysis, no errors). Frames queue at their senders at their
periods T (jitter J); the bus is non-preemptive fixed priority by identifier. For frame m,
C its worst-case transmission time, B_m the longest lower-priority frame, tau a bit time:
  busy period  t = B_m + sum_{k in hep(m)} ceil((t + J_k) / T_k) C_k,     Q_m = ceil((t + J_m) / T_m)
  queuing      w(q) = B_m + q C_m + sum_{k in hp(m)} ceil((w + J_k + tau) / T_k) C_k
  response     R_m = max_{q < Q_m} J_m + w(q) - q T_m + C_m.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

CRC15_POLY = 0x4599
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
TAIL_BITS = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, interframe space


def crc15(bits: list[int]) -> int:
    """CAN's CRC-15 of a bit sequence (ISO 11898-1, generator 0x4599)."""
    crc = 0
    for b in bits:
        top = ((crc >> 14) & 1) ^ b
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    return crc


def _bits_of(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def stuff_count(bits: list[int]) -> int:
    """Stuff bits a transmitter inserts into ``bits``: one after every run of five equal bits
    (the stuff bit itself starts the next run)."""
    count, run, last = 0, 0, None
    for b in bits:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:
            count += 1
            run, last = 1, 1 - b  # the stuff bit, of the opposite value
    return count


def frame_bits(can_id: int, data: bytes) -> int:
    """Exact bits on the wire of a classic data frame with an 11-bit identifier, interframe
    space included."""
    n = len(data)
    if not 0 <= can_id < 2048 or n > 8:
        raise ValueError(f"classic CAN frame: id {can_id} (11 bits) and {n} data bytes (at most 8)")
    head = [0] + _bits_of(can_id, 11) + [0, 0, 0] + _bits_of(n, 4)
    for byte in data:
        head += _bits_of(byte, 8)
    stuffed = head + _bits_of(crc15(head), 15)
    return len(stuffed) + stuff_count(stuffed) + TAIL_BITS


def worst_case_bits(data_bytes: int) -> int:
    """Bits of a classic frame of ``data_bytes`` with worst-case stuffing (IFS included)."""
    n = data_bytes
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def fd_payload(data_bytes: int) -> int:
    """The smallest CAN FD payload that holds ``data_bytes``."""
    for n in FD_LENGTHS:
        if n >= data_bytes:
            return n
    raise ValueError(f"CAN FD carries at most 64 bytes, not {data_bytes}")


def fd_worst_case_bits(data_bytes: int) -> tuple[int, int]:
    """(nominal-rate bits, data-rate bits) of a CAN FD frame with an 11-bit identifier and
    BRS, worst-case dynamic stuffing, IFS included."""
    n = fd_payload(data_bytes)
    arb, dat = 17, 5 + 8 * n  # SOF..BRS; ESI, DLC, data
    dynamic = (arb + dat - 1) // 4
    arb_stuff = round(dynamic * arb / (arb + dat))
    crc = 17 if n <= 16 else 21
    fixed = 1 + (4 + crc) // 4
    return arb + arb_stuff + TAIL_BITS, dat + (dynamic - arb_stuff) + 4 + crc + fixed


def fd_frame_bits(can_id: int, data: bytes, brs: bool = True) -> tuple[int, int]:
    """Exact (nominal-rate bits, data-rate bits) of a CAN FD data frame with an 11-bit
    identifier (ISO 11898-1:2015), IFS included: SOF, 11 ID, RRS, IDE, FDF, res, BRS at the
    nominal rate; ESI, 4 DLC, the data (padded with zero bytes to the next FD length) at the
    data rate when ``brs``; dynamic stuff bits from the frame's own bits over SOF..data, each
    in the phase where it falls; then the stuff count (4 bits), CRC-17 (up to 16 bytes) or
    CRC-21 and their fixed stuff bits (one before the stuff count, one after every fourth
    bit), whose length does not depend on the CRC's value; CRC delimiter, ACK, EOF and IFS
    at the nominal rate. Without BRS every bit is at the nominal rate (the data-rate bits
    are then sent at it too)."""
    n = fd_payload(len(data))
    if not 0 <= can_id < 2048:
        raise ValueError(f"CAN FD frame: id {can_id} (11 bits)")
    bits = [0] + _bits_of(can_id, 11) + [0, 0, 1, 0, int(bool(brs))]  # SOF..BRS: 17 bits
    bits += [0] + _bits_of(FD_LENGTHS.index(n), 4)  # ESI, DLC
    for byte in bytes(data) + bytes(n - len(data)):
        bits += _bits_of(byte, 8)
    arb_stuff = stuff_count(bits[:17])
    all_stuff = stuff_count(bits)
    crc = 17 if n <= 16 else 21
    fixed = 1 + (4 + crc) // 4
    return 17 + arb_stuff + TAIL_BITS, len(bits) - 17 + (all_stuff - arb_stuff) + 4 + crc + fixed


@dataclass(frozen=True)
class Frame:
    name: str
    can_id: int
    period_s: float
    c_s: float  # worst-case transmission time
    deadline_s: float
    jitter_s: float = 0.0
    sender: str = ""


def response_times(frames: list[Frame], bit_s: float, max_iter: int = 10_000) -> dict[str, float]:
    """Each frame's worst-case response time (s) by Davis et al. (2007); inf where the busy
    period does not close (utilisation >= 1) or the iteration passes 10 x its deadline."""
    out = {}
    for m in frames:
        hp = [k for k in frames if k.can_id < m.can_id]
        hep = hp + [m]
        lower = [k.c_s for k in frames if k.can_id > m.can_id]
        block = max(lower) if lower else 0.0
        t = m.c_s
        for _ in range(max_iter):
            nxt = block + sum(math.ceil((t + k.jitter_s) / k.period_s - 1e-12) * k.c_s for k in hep)
            if nxt <= t + 1e-15:
                break
            t = nxt
            if t > 10 * max(m.deadline_s, m.period_s) + 1.0:
                t = math.inf
                break
        if not math.isfinite(t):
            out[m.name] = math.inf
            continue
        worst = 0.0
        for q in range(math.ceil((t + m.jitter_s) / m.period_s - 1e-12)):
            w = block + q * m.c_s
            for _ in range(max_iter):
                nxt = (
                    block
                    + q * m.c_s
                    + sum(math.ceil((w + k.jitter_s + bit_s) / k.period_s - 1e-12) * k.c_s for k in hp)
                )
                if abs(nxt - w) <= 1e-15:
                    break
                w = nxt
            worst = max(worst, m.jitter_s + w - q * m.period_s + m.c_s)
        out[m.name] = worst
    return out


def format_schedule(s: dict, fsw_phase_s: float | None = None) -> list[str]:
    """The analysis as the lines `hmw bus-schedule` prints."""
    kind = (
        f"CAN FD {s['bitrate'] / 1e6:g}/{s['data_bitrate'] / 1e6:g} Mbit/s"
        + (", the FD DBC (a tick's plant frames packed)" if s.get("dbc") == "fd" else "")
        if s["fd"]
        else f"classic CAN {s['bitrate'] / 1e6:g} Mbit/s"
    )
    us = lambda v: "inf" if not math.isfinite(v) else f"{v * 1e6:.0f}"  # noqa: E731
    lines = [
        f"{kind}, {'lockstep' if s['lockstep'] else 'realtime'} at {s['control_rate_hz']:g} Hz, worst-case "
        "stuffing; response times by Davis et al. (2007)",
        f"{'id':>6} {'frame':<18} {'from':<6} {'period us':>9} {'C us':>6} {'R us':>7} {'deadline':>8}  "
        "meets",
    ]
    for x in s["rows"]:
        lines.append(
            f"0x{x['id']:03X} {x['name']:<18} {x['sender']:<6} {x['period_s'] * 1e6:>9.0f} "
            f"{x['c_s'] * 1e6:>6.1f} "
            f"{us(x['response_s']):>7} {x['deadline_s'] * 1e6:>8.0f}  {'yes' if x['meets'] else 'NO'}"
        )
    lines.append(
        f"utilisation {100 * s['utilisation']:.1f} %; every sensor frame of a tick has arrived "
        f"{us(s['sensor_offset_s'])} us after the plant's tick at worst (their own burst alone: "
        f"{us(s['sensor_burst_s'])} us)"
    )
    if fsw_phase_s is not None:
        ok = s["sensor_offset_s"] <= fsw_phase_s
        lines.append(
            f"the FSW's phase offset, {fsw_phase_s * 1e6:.0f} us, is {'long enough' if ok else 'TOO SHORT'}"
        )
    lines.append("frames that miss their deadlines: " + (", ".join(s["missing"]) if s["missing"] else "none"))
    return lines


# --- the same exact length, table-driven (the bus timing model's per-frame cost) ----------------
def _crc_byte(i: int) -> int:
    """The CRC-15 register after shifting in byte ``i`` from 0 (MSB first)."""
    crc = 0
    for b in _bits_of(i, 8):
        top = ((crc >> 14) & 1) ^ b
        crc = (crc << 1) & 0x7FFF
        if top:
            crc ^= CRC15_POLY
    return crc


def _stuff_next(state: int, bit: int) -> tuple[int, int]:
    """The stuffing state machine: state 0 nothing sent yet, else 1 + 4 * last + (run - 1) with
    run 1-4 equal bits of value last; returns (state after bit, stuff bits inserted)."""
    if state == 0:
        return 1 + 4 * bit, 0
    last, run = divmod(state - 1, 4)
    if bit != last:
        return 1 + 4 * bit, 0
    if run + 2 == 5:  # the fifth equal bit: a stuff bit of the other value follows
        return 1 + 4 * (1 - bit), 1
    return 1 + 4 * bit + run + 1, 0


def _stuff_table(nbits: int, states: range = range(9)) -> list[tuple[int, int]]:
    """(state after, stuff bits) for each state and each ``nbits``-bit chunk, MSB first."""
    table = []
    for state in states:
        for chunk in range(1 << nbits):
            s, n = state, 0
            for b in _bits_of(chunk, nbits):
                s, c = _stuff_next(s, b)
                n += c
            table.append((s, n))
    return table


_CRC_T = [_crc_byte(i) for i in range(256)]
_STUFF_T = _stuff_table(8)  # index state * 256 + byte
_STUFF_HEAD = _stuff_table(3, range(1))  # the first 3 bits, from nothing sent
_STUFF_TAIL = _stuff_table(7)  # the CRC's last 7 bits: state * 128 + chunk


def frame_bits_fast(can_id: int, data) -> int:
    """``frame_bits`` by tables (a byte at a time): the same number, several times faster.
    The CRC over SOF..data is computed with 5 leading zero bits (which leave CRC-15 from 0
    unchanged) so that it falls on byte boundaries."""
    n = len(data)
    if not 0 <= can_id < 2048 or n > 8:
        raise ValueError(f"classic CAN frame: id {can_id} (11 bits) and {n} data bytes (at most 8)")
    head = (can_id << 7) | n  # SOF (0), 11 id bits, RTR, IDE, r0 (0), 4 DLC: 19 bits
    crc_t, stuff_t = _CRC_T, _STUFF_T
    b1, b2 = (head >> 8) & 0xFF, head & 0xFF
    crc = crc_t[head >> 16]
    crc = ((crc << 8) & 0x7FFF) ^ crc_t[((crc >> 7) ^ b1) & 0xFF]
    crc = ((crc << 8) & 0x7FFF) ^ crc_t[((crc >> 7) ^ b2) & 0xFF]
    state, stuff = _STUFF_HEAD[head >> 16]
    state, c = stuff_t[state * 256 + b1]
    stuff += c
    state, c = stuff_t[state * 256 + b2]
    stuff += c
    for byte in data:
        crc = ((crc << 8) & 0x7FFF) ^ crc_t[((crc >> 7) ^ byte) & 0xFF]
        state, c = stuff_t[state * 256 + byte]
        stuff += c
    state, c = stuff_t[state * 256 + (crc >> 7)]
    stuff += c
    stuff += _STUFF_TAIL[state * 128 + (crc & 0x7F)][1]
    return 34 + 8 * n + stuff + TAIL_BITS
