"""The frame table's kernels compiled (link.wire.frame_table), and the tables built with them.

link.wire lays a tick's frames out as arrays and holds the two kernels as plain Python;
compiling is the runtime's business (link.runtime.jit, the one door to numba). A node or
a benchmark asks here for its tables: ``tx_table(names)``, ``rx_batch(names)``, whose
``encode`` and ``decode`` are one compiled call each for all the frames of a tick.
"""

from __future__ import annotations

from link.runtime.jit import njit
from link.wire import frame_table as ft
from link.wire.frames import put_on_bus

encode_frames = njit(cache=True)(ft.encode_frames)
decode_batch = njit(cache=True)(ft.decode_batch)


def tx_table(names) -> ft.TxTable:
    return ft.TxTable(names, encode=encode_frames)


def rx_batch(names, capacity: int = 64) -> ft.RxBatch:
    return ft.RxBatch(names, capacity, decode=decode_batch)


class TableTxFrame:
    """One frame of a shared ``TxTable``, as a node sends it: ``link.wire.frames.TxFrame``'s
    interface (``values``, ``codec``, ``msg``, ``counter``, ``sent``, ``saturated``,
    ``last_saturated``, ``send(bus, corrupt)``), the frame encoded in place into its
    preallocated message by the table's compiled call, the same bytes
    (tests/test_frame_table.py). ``values`` is the frame's row of the table (its first
    ``len(codec.signals)`` columns are the signals)."""

    __slots__ = ("table", "index", "bit", "codec", "msg", "values", "sent", "saturated", "last_saturated")

    def __init__(self, table: ft.TxTable, index: int):
        self.table, self.index, self.bit = table, index, 1 << index
        self.codec, self.msg, self.values = table.codecs[index], table.msgs[index], table.values[index]
        self.sent = 0
        self.saturated = 0  # frames with a value beyond its DBC range (sent as the range end)
        self.last_saturated = False  # the last one did; ``values`` then holds what was sent

    @property
    def counter(self) -> int:
        return int(self.table.counters[self.index])

    @counter.setter
    def counter(self, value: int) -> None:
        self.table.counters[self.index] = value

    def send(self, bus, corrupt: bool = False) -> None:
        """Encode (one compiled call) and send; ``corrupt`` flips the first byte after encoding."""
        self.last_saturated = self.table.encode(self.bit) != 0
        if self.last_saturated:
            self.saturated += 1
        if corrupt:
            self.msg.data[0] ^= 0xFF
        if put_on_bus(bus, self.msg, self.codec.name):
            self.sent += 1


def tx_frames(names) -> tuple[TableTxFrame, ...]:
    """A node's transmitted frames on one compiled table, each sent as a TxFrame is."""
    table = tx_table(names)
    table.encode(0)  # compiled (or loaded) now for this table's types: the frame count is one
    return tuple(TableTxFrame(table, i) for i in range(len(table.names)))


def warm_up() -> None:
    """Compile (or load) the kernels before a loop calls them."""
    tx = tx_table(["SIM_TICK"])
    tx.encode(tx.all)
    rx = rx_batch(["SIM_TICK"], capacity=1)
    rx.take(tx.msgs[0])
    rx.decode()
