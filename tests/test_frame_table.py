"""The frame table (link.wire.frame_table): a tick's frames in one compiled call, byte for
byte what the per-frame codecs and cantools write and read, the receive side's counters
as RxTable keeps them, and no allocation per tick."""

import math
import tracemalloc

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from link.runtime.frames import rx_batch, tx_table
from link.wire import frame_table as ft
from link.wire.can_db import database
from link.wire.codec import SATURATED_SHIFT, codec
from link.wire.frame_table import (
    G_CHECKSUM,
    G_LENGTH,
    G_UNKNOWN,
    R_BACKWARD,
    R_LOST,
    R_RECEIVED,
    R_REPEATS,
    R_SAME0,
    R_SATCOUNT,
    R_SATMASK,
)
from link.wire.transport import RxTable

NAMES = [m.name for m in sorted(database().messages, key=lambda m: m.frame_id)]


def _value(draw, f):
    span = f.maximum - f.minimum
    return draw(
        st.one_of(
            st.floats(f.minimum - 0.1 * span, f.maximum + 0.1 * span),
            st.sampled_from([f.minimum, f.maximum, math.nan, math.inf, -math.inf]),
            st.integers(-5, 5).map(lambda k: (k + 0.5) * f.scale + f.offset),
        )
    )  # ties: round half even


@st.composite
def ticks(draw):
    mask = draw(st.integers(1, (1 << len(NAMES)) - 1))
    values = [[_value(draw, f) for f in codec(n)._fields] for n in NAMES]
    counters = [draw(st.integers(0, 15)) for _ in NAMES]
    return mask, values, counters


@settings(max_examples=400, deadline=None)
@given(ticks())
def test_one_call_writes_the_bytes_of_the_per_frame_codecs_and_of_cantools(tick):
    mask, values, counters = tick
    tx, plain = tx_table(NAMES), ft.TxTable(NAMES)  # compiled, and the kernel as plain Python
    for t in (tx, plain):
        t.counters[:] = counters
        for i, v in enumerate(values):
            t.values[i, : len(v)] = v
    bad = tx.encode(mask)
    assert plain.encode(mask) == bad and [bytes(m.data) for m in plain.msgs] == [
        bytes(m.data) for m in tx.msgs
    ]
    for i, n in enumerate(NAMES):
        c = codec(n)
        if not mask >> i & 1:
            assert tx.counters[i] == counters[i] and bytes(tx.msgs[i].data) == bytes(c.length)
            continue
        ref_values, msg = list(values[i]), c.new_message()
        ok = c.encode(ref_values, counters[i], msg.data)
        assert bytes(tx.msgs[i].data) == bytes(msg.data), n
        assert bool(bad >> i & 1) == (not ok)
        assert list(tx.values[i, : len(ref_values)]) == pytest.approx(
            ref_values, nan_ok=True
        )  # what was sent
        assert tx.counters[i] == (counters[i] + 1) & 15
        ref = database().get_message_by_name(n).decode(bytes(tx.msgs[i].data), decode_choices=False)
        out = [0.0] * len(c.signals)  # cantools reads what we wrote
        assert c.decode(tx.msgs[i].data, out) & 15 == ref["counter"] == counters[i]
        assert out == pytest.approx([ref[s] for s in c.signals], rel=0, abs=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(NAMES + ["?"]), st.binary(min_size=0, max_size=8)), max_size=12))
def test_the_batch_decodes_as_the_rx_table_does(frames):
    """Any bytes, valid or not, in any order: the same verdicts, counters and newest values
    as RxTable frame by frame; the kernel as plain Python (link.wire alone) agrees too."""
    valid = tx_table(NAMES)
    batch, table, plain = rx_batch(NAMES), RxTable(NAMES), ft.RxBatch(NAMES)
    msgs = []
    for k, (name, payload) in enumerate(frames):
        if name == "?":
            msgs.append(can.Message(arbitration_id=0x555, data=payload, is_extended_id=False))
        elif k % 2:  # every other one a frame with a valid checksum
            i = NAMES.index(name)
            valid.values[i] = np.frombuffer(payload.ljust(8, b"\0"), np.uint8)[: valid.values.shape[1]]
            valid.encode(1 << i)
            msgs.append(
                can.Message(
                    arbitration_id=codec(name).frame_id, data=bytes(valid.msgs[i].data), is_extended_id=False
                )
            )
        else:
            msgs.append(can.Message(arbitration_id=codec(name).frame_id, data=payload, is_extended_id=False))
    fresh_ref = 0
    for m in msgs:
        batch.take(m)
        plain.take(m)
        f = table.feed(m)
        if f is not None:
            fresh_ref |= 1 << NAMES.index(f.codec.name)
    assert batch.decode() == fresh_ref == plain.decode()
    assert (batch.state == plain.state).all() and (batch.totals == plain.totals).all()
    assert np.array_equal(batch.values, plain.values, equal_nan=True)
    assert batch.totals[G_UNKNOWN] == table.unknown
    assert (
        batch.totals[G_LENGTH] == table.invalid["length"]
        and batch.totals[G_CHECKSUM] == table.invalid["checksum"]
    )
    for i, n in enumerate(NAMES):
        f = table.by_name[n]
        s = batch.state[i]
        assert (s[R_RECEIVED], s[R_REPEATS], s[R_LOST], s[R_BACKWARD]) == (
            f.received,
            f.monitor.repeats,
            f.monitor.lost,
            f.monitor.backward,
        )
        if f.received:
            assert list(batch.values[i, : len(f.values)]) == f.values and s[R_SATMASK] == f.saturated_mask
            assert list(s[R_SATCOUNT : R_SATCOUNT + len(f.values)]) == f.saturated


def test_repeats_of_the_first_signal_and_saturation_are_counted():
    tx, rx = tx_table(["PLANT_AIR_DATA"]), rx_batch(["PLANT_AIR_DATA"])
    for k in range(5):
        tx.values[0, :3] = (1.0, 2400.0, 1e5) if k < 4 else (70.0, 2400.0, 1e5)  # 70 deg: beyond the range
        assert tx.encode(1) == (0 if k < 4 else 1)
        rx.take(tx.msgs[0])
    assert rx.decode() == 1
    assert rx.state[0, R_SAME0] == 0 and rx.values[0, 0] == pytest.approx(65.535)
    rx.state[0, R_SAME0] = 0
    for _ in range(3):
        tx.values[0, :3] = (1.0, 2400.0, 1e5)
        tx.encode(1)
        rx.take(tx.msgs[0])
    rx.decode()
    assert rx.state[0, R_SAME0] == 2  # two repeats after the first 1.0
    assert (
        rx.state[0, R_SATCOUNT] == 1
        and codec("PLANT_AIR_DATA").decode(tx.msgs[0].data, [0.0] * 3) >> SATURATED_SHIFT == 0
    )


def test_a_tick_of_frames_allocates_nothing():
    names = ["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK"]
    tx, rx = tx_table(names), rx_batch(names)

    def tick(k):
        tx.values[0, 0], tx.values[1, 2], tx.values[3, 0] = 0.001 * k, k % 4096, k % 4096
        tx.encode(tx.all)
        for m in tx.msgs:
            rx.take(m)
        rx.decode()

    for k in range(200):
        tick(k)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(200, 5200):
        tick(k)
    grown = sum(
        d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename") if d.size_diff > 0
    )
    tracemalloc.stop()
    assert grown < 8 * 1024, grown  # 5000 ticks: 2 bytes a tick would be 10 kB
    assert rx.state[:, R_RECEIVED].tolist() == [5200] * 4 and rx.state[:, R_LOST].tolist() == [0] * 4
