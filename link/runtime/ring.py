"""Per-tick logs in shared memory: a node writes one row per tick; helper processes (the
log writer, the recorder, telemetry) read the rows as they are published, so logging and
recording never run in a node's control loop.

Layout of the block: an int64 header [magic, rows published, columns, capacity, finished,
names bytes, tick column, 0], the channel names (UTF-8, one per line), then a float64
array (capacity, columns). The ring wraps: row k lives in slot k % capacity, so its size
is fixed whatever the flight's length. The writer fills row k, then publishes k + 1;
while it fills row k the slot of row k - capacity is being overwritten, so a reader may
copy rows [published - capacity + 1, published) (``read``). The block is named after the
run's output folder, so a node and its readers find it without a side channel
(``ring_name``).
"""

from __future__ import annotations

import hashlib
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

MAGIC = 0x484D5752   # "HMWR"
_HEADER = 8
H_PUBLISHED, H_COLUMNS, H_CAPACITY, H_FINISHED, H_NAMES, H_TICK = 1, 2, 3, 4, 5, 6


def ring_name(out_dir: Path, node: str) -> str:
    digest = hashlib.sha1(str(Path(out_dir).resolve()).encode()).hexdigest()[:12]
    return f"hmw_{digest}_{node}"


class Ring:
    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm = shm
        self.owner = owner
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
        cols, cap, nbytes = (
            int(self.header[H_COLUMNS]),
            int(self.header[H_CAPACITY]),
            int(self.header[H_NAMES]),
        )
        self.capacity = cap
        raw = bytes(shm.buf[8 * _HEADER:8 * _HEADER + nbytes])
        self.names = tuple(raw.decode().split("\n")) if nbytes else tuple(f"c{i}" for i in range(cols))
        self.tick_column = int(self.header[H_TICK])
        self.rows = np.ndarray((cap, cols), dtype=np.float64, buffer=shm.buf,
                               offset=8 * _HEADER + _padded(nbytes))

    @classmethod
    def create(cls, name: str, capacity: int, columns: int, names: tuple[str, ...] | None = None,
               tick_column: int = -1) -> "Ring":
        """``names``: the channels (the log writer's schema); ``tick_column``: a column that
        holds the row's own index when the row was written (a slot left from an earlier lap
        is then told apart from a fresh row: realtime ticks skipped after a slip)."""
        try:    # a block left by a killed run of the same folder
            old = shared_memory.SharedMemory(name=name)
            old.close()
            old.unlink()
        except FileNotFoundError:
            pass
        raw = "\n".join(names).encode() if names else b""
        if names is not None and len(names) != columns:
            raise ValueError(f"{name}: {len(names)} names for {columns} columns")
        size = 8 * _HEADER + _padded(len(raw)) + 8 * capacity * columns
        shm = shared_memory.SharedMemory(name=name, create=True, size=size)
        header = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
        header[1:] = (0, columns, capacity, 0, len(raw), tick_column, 0)
        shm.buf[8 * _HEADER:8 * _HEADER + len(raw)] = raw
        header[0] = MAGIC               # last: a reader attaching now sees a whole header or none
        ring = cls(shm, owner=True)
        ring.rows[:] = np.nan        # every page touched now: the block's memory is flat from here
        return ring

    @classmethod
    def attach(cls, name: str) -> "Ring":
        shm = shared_memory.SharedMemory(name=name)
        try:   # Python 3.11 registers attached blocks too, and would unlink the owner's at exit
            resource_tracker.unregister(shm._name, "shared_memory")
        except Exception:   # noqa: BLE001 - the tracker's private API; nothing to undo
            pass
        if int(np.ndarray((1,), dtype=np.int64, buffer=shm.buf)[0]) != MAGIC:
            shm.close()
            raise ValueError(f"{name}: not an hmw ring")
        ring = cls(shm, owner=False)
        ring.rows[:, 0].sum()  # every page mapped now, not as the first lap is read: memory flat from here
        return ring

    @property
    def published(self) -> int:
        return int(self.header[H_PUBLISHED])

    def publish(self, rows: int) -> None:
        self.header[H_PUBLISHED] = rows

    def slot(self, k: int) -> np.ndarray:
        """Row k (a view of its slot)."""
        return self.rows[k % self.capacity]

    @property
    def finished(self) -> bool:
        """The writer has published its last row."""
        return bool(self.header[H_FINISHED])

    def finish(self) -> None:
        self.header[H_FINISHED] = 1

    def oldest(self, published: int | None = None) -> int:
        """The first row still intact in the ring."""
        p = self.published if published is None else published
        return max(0, p - self.capacity + 1)

    def read(self, lo: int, hi: int) -> tuple[int, np.ndarray]:
        """A copy of rows [lo, hi) as far as the ring still holds them: (first, rows) with
        first >= lo; rows first..lo-1 were overwritten before they were read (a reader more
        than a lap behind). Stale slots (``tick_column`` not the row's index) come out NaN."""
        first = max(lo, self.oldest())
        if first >= hi:
            return hi, np.empty((0, self.rows.shape[1]))
        cap = self.capacity
        a, b = first % cap, (hi - 1) % cap + 1
        block = np.array(self.rows[a:b]) if a < b else np.concatenate((self.rows[a:], self.rows[:b]))
        again = self.oldest()            # the writer may have lapped the copy meanwhile
        if again > first:
            block = block[min(again, hi) - first:]
            first = min(again, hi)
        if self.tick_column >= 0 and len(block):
            tick = block[:, self.tick_column]
            stale = np.isfinite(tick) & (tick != np.arange(first, first + len(block)))
            block[stale] = np.nan
        return first, block

    def close(self) -> None:
        self.header = self.rows = None
        self._shm.close()
        if self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass


def _padded(n: int) -> int:
    return (n + 7) // 8 * 8
