"""Frame codecs generated from the CAN database at start-up, for the hot path.

cantools reads ``link/data/hmw.dbc`` once; for each frame this module generates and
compiles a small encoder and decoder (plain integer arithmetic on one little-endian word),
so a control tick never walks cantools' signal tables. ``tests/test_link.py`` proves the
bytes identical to cantools' over random values.

Conventions every frame of the DBC follows (checked when a codec is built):
- a 4-bit ``counter`` signal, the rolling counter, incremented by the sender per frame;
- an 8-bit ``checksum`` signal in the last byte: the one's complement of the byte sum of
  the 11-bit id (low and high byte) and every other data byte, so that the sum of id
  bytes and all data bytes is 0xFF modulo 256;
- every other signal little-endian (Intel), scaled integer, physical = raw * scale + offset.

Encoding rounds like cantools (``round((value - offset) / scale)``) and saturates at the
signal's DBC range; a non-finite value is sent as the range's lower end and reported; the
value sent (the range end) is written back in place of the one asked for, so that a log of
what was sent is what the bus carried. Decoding checks the length and the checksum, and
reports a value outside the DBC range. A signal with the DBC attribute ``HmwSaturates`` = 1
(the physical measurements and commands, whose ranges cover every scenario with margin) at
either end of its range is a saturated one: decode says so in the bits above the counter
(``counter | mask << SATURATED_SHIFT``, bit i for data signal i).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import can
import cantools

from link.wire.can_db import database

COUNTER = "counter"
CHECKSUM = "checksum"

# decode() results below zero: why the frame was rejected
BAD_LENGTH = -1
BAD_CHECKSUM = -2
OUT_OF_RANGE = -3
DECODE_ERRORS = {BAD_LENGTH: "length", BAD_CHECKSUM: "checksum", OUT_OF_RANGE: "range"}
SATURATED_SHIFT = 4          # decode() >= 0: counter | (saturated-signal mask << 4)
SATURATES = "HmwSaturates"   # DBC signal attribute: a value at a range end is a saturated one


def checksum_of(frame_id: int, data: bytes | bytearray, checksum_byte: int) -> int:
    """The checksum byte for ``data`` (whose checksum byte is ignored)."""
    s = (frame_id & 0xFF) + (frame_id >> 8) + sum(data) - data[checksum_byte]
    return ~s & 0xFF


@dataclass(frozen=True)
class _Field:
    name: str
    start: int
    length: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    saturates: bool = False

    @property
    def raw_limits(self) -> tuple[int, int]:
        if not (math.isfinite(self.minimum) and math.isfinite(self.maximum)):
            return self.raw_span
        lo = round((self.minimum - self.offset) / self.scale)
        hi = round((self.maximum - self.offset) / self.scale)
        return (min(lo, hi), max(lo, hi))

    @property
    def raw_span(self) -> tuple[int, int]:
        if self.signed:
            return (-(1 << (self.length - 1)), (1 << (self.length - 1)) - 1)
        return (0, (1 << self.length) - 1)


class FrameCodec:
    """Encoder and decoder of one frame.

    ``signals``: the data signals in DBC order (counter and checksum excluded).
    ``encode(values, counter, data) -> bool``: write the frame into ``data`` (a bytearray
    of the frame's length, e.g. a reused ``can.Message.data``); False if a value had to be
    saturated or was not finite (``values`` then holds what was sent). ``decode(data, out)
    -> int``: write the physical values in ``out`` (a list of len(signals)) and return the
    rolling counter (0-15) with the mask of saturated signals above it (``SATURATED_SHIFT``),
    or BAD_LENGTH, BAD_CHECKSUM, OUT_OF_RANGE.
    """

    def __init__(self, message: cantools.database.can.Message):
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.cycle_time_s = (message.cycle_time or 0) * 1e-3
        fields = []
        counter = checksum = None
        for s in message.signals:
            if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer:
                raise ValueError(f"{message.name}.{s.name}: only little-endian scaled integers")
            attrs = s.dbc.attributes if s.dbc is not None else {}
            f = _Field(s.name, s.start, s.length, s.is_signed, s.scale, s.offset,
                       s.minimum if s.minimum is not None else -math.inf,
                       s.maximum if s.maximum is not None else math.inf,
                       bool(attrs[SATURATES].value) if SATURATES in attrs else False)
            if s.name == COUNTER:
                counter = f
            elif s.name == CHECKSUM:
                checksum = f
            else:
                fields.append(f)
        if counter is None or counter.length != 4:
            raise ValueError(f"{message.name}: needs a 4-bit '{COUNTER}' signal")
        if checksum is None or checksum.length != 8 or checksum.start != 8 * (self.length - 1):
            raise ValueError(f"{message.name}: needs an 8-bit '{CHECKSUM}' in the last byte")
        self.signals = tuple(f.name for f in fields)
        self.saturating = tuple(f.name for f in fields if f.saturates)
        self.index = {n: i for i, n in enumerate(self.signals)}
        self.checksum_byte = self.length - 1
        self._fields = tuple(fields)
        self._counter = counter
        self.encode, self.decode = self._compile(fields, counter)

    def _compile(self, fields, counter):
        id_sum = (self.frame_id & 0xFF) + (self.frame_id >> 8)
        n, cb = self.length, self.checksum_byte
        enc = [
            "def encode(v, counter, data):",
            "    ok = True",
            "    raw = (counter & 15) << %d" % counter.start,
        ]
        dec = ["def decode(data, out):",
               f"    if len(data) != {n}:", "        return BAD_LENGTH",
               f"    if (sum(data) + {id_sum + 1}) & 255:", "        return BAD_CHECKSUM",
               "    raw = int.from_bytes(data, 'little')", "    ok = True", "    sat = 0"]
        consts = {"BAD_LENGTH": BAD_LENGTH, "BAD_CHECKSUM": BAD_CHECKSUM, "OUT_OF_RANGE": OUT_OF_RANGE}
        for i, f in enumerate(fields):
            lo, hi = f.raw_limits
            span_lo, span_hi = f.raw_span
            lo, hi = max(lo, span_lo), min(hi, span_hi)
            mask = (1 << f.length) - 1
            consts[f"S{i}"], consts[f"O{i}"] = f.scale, f.offset
            enc += [f"    x = v[{i}]",
                    "    if x == x and -1e300 < x < 1e300:",
                    f"        r = round((x - O{i}) / S{i})",
                    f"        if r < {lo}:", f"            r = {lo}; ok = False; v[{i}] = r * S{i} + O{i}",
                    f"        elif r > {hi}:", f"            r = {hi}; ok = False; v[{i}] = r * S{i} + O{i}",
                    "    else:", f"        r = {lo}; ok = False; v[{i}] = r * S{i} + O{i}",
                    f"    raw |= (r & {mask}) << {f.start}"]
            dec += [f"    r = (raw >> {f.start}) & {mask}"]
            if f.signed:
                dec += [f"    if r > {mask >> 1}:", f"        r -= {mask + 1}"]
            dec += [f"    out[{i}] = r * S{i} + O{i}"]
            if lo > span_lo or hi < span_hi:
                dec += [f"    if r < {lo} or r > {hi}:", "        ok = False"]
            if f.saturates:
                dec += [f"    if r == {lo} or r == {hi}:", f"        sat |= {1 << i}"]
        enc += [f"    data[0:{n}] = raw.to_bytes({n}, 'little')",
                f"    data[{cb}] = ~(sum(data) + {id_sum}) & 255",
                "    return ok"]
        dec += ["    if not ok:", "        return OUT_OF_RANGE",
                f"    return ((raw >> {counter.start}) & 15) | (sat << {SATURATED_SHIFT})"]
        namespace = dict(consts)
        exec(compile("\n".join(enc) + "\n\n" + "\n".join(dec) + "\n", f"<codec {self.name}>", "exec"),
             namespace)
        return namespace["encode"], namespace["decode"]

    def new_message(self) -> can.Message:
        """A message of this frame with zeroed data, to be reused for every send."""
        return can.Message(arbitration_id=self.frame_id, is_extended_id=False,
                           data=bytearray(self.length))


class CounterMonitor:
    """Rolling-counter check of one received frame: counts repeats and frames lost, and
    backward steps (a step of more than half the counter's range), which a single sender
    never makes and two senders on one id make about every other frame.

    A 4-bit counter alone cannot tell a gap of more than 8 frames from a step back (a gap
    of 13 frames is a step of 14, i.e. -2). ``update``'s ``periods``, the frame's periods
    elapsed on the receiver's clock since its last copy, resolves it: after more than
    ``HALF`` periods of silence (an outage: a bus-off, a hub restart, a stalled sender) the
    frames lost are the count the counter's step allows that is nearest the time elapsed,
    and no step is backward. A repeat (step 0) stays a repeat (a lockstep node's resend
    after a reconnection repeats its burst, counters included)."""

    __slots__ = ("last", "repeats", "lost", "backward")
    HALF = 8  # periods: up to here the counter's step alone says what was lost

    def __init__(self):
        self.last = -1
        self.repeats = 0
        self.lost = 0
        self.backward = 0

    def update(self, counter: int, periods: float = 0.0) -> bool:
        """Record a received counter (``periods``: as in the class docstring; 0: unknown);
        False if it repeats the previous one."""
        last, self.last = self.last, counter
        if last < 0:
            return True
        step = (counter - last) & 15
        if step == 0:
            self.repeats += 1
            return False
        if periods > self.HALF:  # an outage: the step modulo 16 nearest the time elapsed
            self.lost += step - 1 + 16 * max(0, round((periods - step) / 16))
            return True
        if step > 8:
            self.backward += 1
            return True
        self.lost += step - 1
        return True


_CODECS: dict[str, FrameCodec] = {}


def codec(name: str) -> FrameCodec:
    """The codec of one frame of the DBC, built on first use."""
    c = _CODECS.get(name)
    if c is None:
        c = _CODECS[name] = FrameCodec(database().get_message_by_name(name))
    return c


def all_codecs() -> dict[int, FrameCodec]:
    """Every frame of the DBC, by id."""
    return {m.frame_id: codec(m.name) for m in database().messages}
