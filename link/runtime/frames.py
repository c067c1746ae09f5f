"""The frame table's kernels compiled (link.wire.frame_table), and the tables built with them.

link.wire lays a tick's frames out as arrays and holds the two kernels as plain Python;
compiling is the runtime's business (link.runtime.jit, the one door to numba). A node or
a benchmark asks here for its tables: ``tx_table(names)``, ``rx_batch(names)``, whose
``encode`` and ``decode`` are one compiled call each for all the frames of a tick.
"""

from __future__ import annotations

from link.runtime.jit import njit
from link.wire import frame_table as ft

encode_frames = njit(cache=True)(ft.encode_frames)
decode_batch = njit(cache=True)(ft.decode_batch)


def tx_table(names) -> ft.TxTable:
    return ft.TxTable(names, encode=encode_frames)


def rx_batch(names, capacity: int = 64) -> ft.RxBatch:
    return ft.RxBatch(names, capacity, decode=decode_batch)


def warm_up() -> None:
    """Compile (or load) the kernels before a loop calls them."""
    tx = tx_table(["SIM_TICK"])
    tx.encode(tx.all)
    rx = rx_batch(["SIM_TICK"], capacity=1)
    rx.take(tx.msgs[0])
    rx.decode()
