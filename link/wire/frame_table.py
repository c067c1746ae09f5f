"""A tick's frames in one compiled call: the frame table.

``link.wire.codec`` builds one encoder and one decoder per frame, called frame by frame
from Python. A node's tick sends and receives several frames; here the same conventions
(the DBC's signals as scaled little-endian integers, the 4-bit rolling counter, the
checksum byte, saturation at the DBC range, the ``HmwSaturates`` flag) are laid out once
as arrays, from the fields ``link.wire.codec`` derives from the DBC, and two compiled
functions do every frame of a tick at once:

- ``TxTable(names)``: ``values`` (frames x signals, float64; column j of row i is
  signal j of frame i in ``codec(name).signals`` order, named by ``link.wire.signals``),
  one reused ``can.Message`` per frame (``msgs``), their rolling counters. ``encode(mask)``
  encodes the frames of the bit mask into their messages' data in place, in one call,
  and returns the mask of the ones that had a value saturated (``values`` then holds what
  was sent, as ``FrameCodec.encode``); the counters advance. The bytes are the ones
  ``FrameCodec.encode`` writes (tests/test_frame_table.py, against cantools as well).
- ``RxBatch(names)``: ``take(msg)`` copies a received frame's id, length and bytes into
  a preallocated row (no decoding); ``decode()`` decodes every row taken since the last
  call in one compiled call, in arrival order: length, checksum and range checks, the
  rolling-counter monitor (repeats ignored, frames lost, backward steps), the saturation
  masks and counts, the newest values of each frame, and returns the mask of the frames
  that got a new valid copy. Counters: ``rx``, ``unknown``, ``invalid`` by reason.

Nothing here allocates per call. The two kernels, ``encode_frames`` and ``decode_batch``,
are plain Python here (link.wire compiles nothing and knows nothing of the runtime); the
tables call the kernels they were built with: ``link.runtime.frames`` builds them with the
kernels compiled (numba, through link.runtime.jit), which is how the nodes and the bench
use them; built with the defaults they run as Python (same results, for reading and for
a reference).
"""

from __future__ import annotations

import numpy as np

from link.wire.codec import codec

# ispec columns (per signal)
I_START, I_BITS, I_SIGNED, I_LO, I_HI, I_CHECKED, I_SATURATES = range(7)
# meta columns (per frame)
M_ID, M_LEN, M_COUNTER, M_NSIG, M_IDSUM = range(5)
# RxBatch state columns (per frame), then one saturation count per signal
R_LAST, R_REPEATS, R_LOST, R_BACKWARD, R_RECEIVED, R_SATMASK, R_SAME0 = range(7)
R_SATCOUNT = 7
# RxBatch totals
G_RX, G_UNKNOWN, G_LENGTH, G_CHECKSUM, G_RANGE, G_SATURATED = range(6)
MAX_DATA = 8  # classic CAN


def _spec(names):
    codecs = [codec(n) for n in names]
    width = max(1, max(len(c.signals) for c in codecs))
    meta = np.zeros((len(codecs), 5), np.int64)
    ispec = np.zeros((len(codecs), width, 7), np.int64)
    fspec = np.zeros((len(codecs), width, 2), np.float64)
    for i, c in enumerate(codecs):
        meta[i] = (
            c.frame_id,
            c.length,
            c._counter.start,
            len(c.signals),
            (c.frame_id & 0xFF) + (c.frame_id >> 8),
        )
        for j, f in enumerate(c._fields):
            lo, hi = f.raw_limits
            span_lo, span_hi = f.raw_span
            lo, hi = max(lo, span_lo), min(hi, span_hi)
            ispec[i, j] = (f.start, f.length, f.signed, lo, hi, lo > span_lo or hi < span_hi, f.saturates)
            fspec[i, j] = (f.scale, f.offset)
    return codecs, meta, ispec, fspec


def encode_frames(meta, ispec, fspec, mask, values, counters, datas):
    """Encode the frames of ``mask`` (bit i: frame i) into ``datas[i]`` (bytearrays of the
    frames' lengths); their counters advance. Returns the mask of frames with a value
    saturated or not finite (sent as the range end, written back into ``values``)."""
    bad = 0
    for i in range(meta.shape[0]):
        if not (mask >> i) & 1:
            continue
        raw = (counters[i] & 15) << meta[i, M_COUNTER]
        for j in range(meta[i, M_NSIG]):
            lo, hi = ispec[i, j, I_LO], ispec[i, j, I_HI]
            scale, offset = fspec[i, j, 0], fspec[i, j, 1]
            x = values[i, j]
            if x == x and -1e300 < x < 1e300:
                r = int(round((x - offset) / scale))
                if r < lo:
                    r = lo
                    bad |= 1 << i
                    values[i, j] = r * scale + offset
                elif r > hi:
                    r = hi
                    bad |= 1 << i
                    values[i, j] = r * scale + offset
            else:
                r = lo
                bad |= 1 << i
                values[i, j] = r * scale + offset
            raw |= (r & ((1 << ispec[i, j, I_BITS]) - 1)) << ispec[i, j, I_START]
        n = meta[i, M_LEN]
        d = datas[i]
        s = meta[i, M_IDSUM]
        for b in range(n - 1):
            v = (raw >> (8 * b)) & 255
            d[b] = v
            s += v
        d[n - 1] = ~s & 255
        counters[i] = (counters[i] + 1) & 15
    return bad


def decode_batch(ctx):
    """Rows 0..n-1 of a batch's record (``RxBatch.ctx``), in arrival order: each validated
    (length, checksum, range: ``FrameCodec.decode``'s verdicts), counter-checked and, if new,
    stored as its frame's newest ``values``. Returns the mask of frames with a new valid
    copy. One argument: numba's dispatch cost from Python grows with each array passed."""
    b = ctx[0]
    m = b["n"]
    b["n"] = 0
    meta, ispec, fspec = b["meta"], b["ispec"], b["fspec"]
    ids, lens, raw = b["ids"], b["lens"], b["raw"]
    values, out, state, totals = b["values"], b["scratch"], b["state"], b["totals"]
    fresh = 0
    for k in range(m):
        totals[G_RX] += 1
        i = -1
        for f in range(meta.shape[0]):
            if meta[f, M_ID] == ids[k]:
                i = f
                break
        if i < 0:
            totals[G_UNKNOWN] += 1
            continue
        n = lens[k]
        if n != meta[i, M_LEN]:
            totals[G_LENGTH] += 1
            continue
        data = raw[k]
        s = meta[i, M_IDSUM] + 1
        word = 0
        for j in range(n):
            s += data[j]
            if j < n - 1:  # the last byte is the checksum's
                word |= np.int64(data[j]) << (8 * j)
        if s & 255:
            totals[G_CHECKSUM] += 1
            continue
        ok = True
        sat = 0
        for j in range(meta[i, M_NSIG]):
            mask = (1 << ispec[i, j, I_BITS]) - 1
            r = (word >> ispec[i, j, I_START]) & mask
            if ispec[i, j, I_SIGNED] and r > (mask >> 1):
                r -= mask + 1
            out[j] = r * fspec[i, j, 0] + fspec[i, j, 1]
            lo, hi = ispec[i, j, I_LO], ispec[i, j, I_HI]
            if ispec[i, j, I_CHECKED] and (r < lo or r > hi):
                ok = False
            if ispec[i, j, I_SATURATES] and (r == lo or r == hi):
                sat |= 1 << j
        if not ok:
            totals[G_RANGE] += 1
            continue
        counter = (word >> meta[i, M_COUNTER]) & 15
        last = state[i, R_LAST]
        state[i, R_LAST] = counter
        if last >= 0:
            step = (counter - last) & 15
            if step == 0:
                state[i, R_REPEATS] += 1
                continue
            if step > 8:
                state[i, R_BACKWARD] += 1
            else:
                state[i, R_LOST] += step - 1
        state[i, R_SATMASK] = sat
        if sat:
            totals[G_SATURATED] += 1
            for j in range(meta[i, M_NSIG]):
                if (sat >> j) & 1:
                    state[i, R_SATCOUNT + j] += 1
        if state[i, R_RECEIVED] > 0 and out[0] == values[i, 0]:
            state[i, R_SAME0] += 1
        else:
            state[i, R_SAME0] = 0
        for j in range(meta[i, M_NSIG]):
            values[i, j] = out[j]
        state[i, R_RECEIVED] += 1
        fresh |= 1 << i
    return fresh


class _Table:
    def __init__(self, names):
        self.names = tuple(names)
        self.codecs, self.meta, self.ispec, self.fspec = _spec(self.names)
        self.index = {n: i for i, n in enumerate(self.names)}
        self.values = np.zeros((len(self.names), self.ispec.shape[1]), np.float64)

    def bit(self, name: str) -> int:
        return 1 << self.index[name]


class TxTable(_Table):
    """The frames a node sends: see the module docstring."""

    def __init__(self, names, encode=encode_frames):
        super().__init__(names)
        self._encode = encode
        self.msgs = [c.new_message() for c in self.codecs]
        self.datas = tuple(m.data for m in self.msgs)
        self.counters = np.zeros(len(self.names), np.int64)
        self.all = (1 << len(self.names)) - 1

    def encode(self, mask: int) -> int:
        return self._encode(self.meta, self.ispec, self.fspec, mask, self.values, self.counters, self.datas)


class RxBatch(_Table):
    """The frames a node receives, decoded a tick at a time: see the module docstring.
    Its arrays are views of one record (``ctx``), the compiled call's only argument."""

    def __init__(self, names, capacity: int = 64, decode=decode_batch):
        super().__init__(names)
        self._decode = decode
        n, width = len(self.names), self.ispec.shape[1]
        self.capacity = capacity
        self.ctx = np.zeros(
            1,
            np.dtype(
                [
                    ("meta", "i8", self.meta.shape),
                    ("ispec", "i8", self.ispec.shape),
                    ("fspec", "f8", self.fspec.shape),
                    ("ids", "i8", (capacity,)),
                    ("lens", "i8", (capacity,)),
                    ("raw", "u1", (capacity, MAX_DATA)),
                    ("n", "i8"),
                    ("values", "f8", (n, width)),
                    ("scratch", "f8", (width,)),
                    ("state", "i8", (n, R_SATCOUNT + width)),
                    ("totals", "i8", (6,)),
                ]
            ),
        )
        rec = self.ctx[0]
        rec["meta"], rec["ispec"], rec["fspec"] = self.meta, self.ispec, self.fspec
        self.meta, self.ispec, self.fspec = rec["meta"], rec["ispec"], rec["fspec"]
        self.ids, self.lens, self.raw = rec["ids"], rec["lens"], rec["raw"]
        self.values, self.scratch, self.state, self.totals = (
            rec["values"],
            rec["scratch"],
            rec["state"],
            rec["totals"],
        )
        self.ids[:] = -1
        self.state[:, R_LAST] = -1
        self._rows = [memoryview(self.raw[k]) for k in range(capacity)]
        self._n = self.ctx["n"]  # the record's row count (a view, made once)
        self.n = 0  # rows taken since the last decode
        self.overflow = 0  # frames taken beyond the capacity between two decodes (dropped, counted)

    def take(self, msg) -> None:
        """A received frame's id and bytes into the next row (decoded at ``decode``)."""
        k = self.n
        if k >= self.capacity:
            self.overflow += 1
            return
        data = msg.data
        n = len(data)
        self.ids[k] = (
            -1 if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame else msg.arbitration_id
        )
        self.lens[k] = n
        if n <= MAX_DATA:
            self._rows[k][:n] = data
        self.n = k + 1

    def decode(self) -> int:
        """Every row taken since the last call, in one compiled call: the mask of the frames
        with a new valid copy."""
        if self.n == 0:
            return 0
        self._n[0], self.n = self.n, 0
        return self._decode(self.ctx)
