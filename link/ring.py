"""Per-tick logs in shared memory: a node writes one row per tick; a recorder process reads
the rows as they are published, so recording never runs in a node's control loop.

Layout of the block: an int64 header [magic, rows published, columns, capacity], then a
float64 array (capacity, columns). The writer fills row k, then publishes k + 1; a reader
copies rows [last, published). The block is named after the run's output folder, so a
node and the recorder find it without a side channel (``ring_name``).
"""

from __future__ import annotations

import hashlib
from multiprocessing import resource_tracker, shared_memory
from pathlib import Path

import numpy as np

MAGIC = 0x484D5752   # "HMWR"
_HEADER = 4


def ring_name(out_dir: Path, node: str) -> str:
    digest = hashlib.sha1(str(Path(out_dir).resolve()).encode()).hexdigest()[:12]
    return f"hmw_{digest}_{node}"


class Ring:
    def __init__(self, shm: shared_memory.SharedMemory, owner: bool):
        self._shm = shm
        self.owner = owner
        self.header = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
        cols, cap = int(self.header[2]), int(self.header[3])
        self.rows = np.ndarray((cap, cols), dtype=np.float64, buffer=shm.buf, offset=8 * _HEADER)

    @classmethod
    def create(cls, name: str, capacity: int, columns: int) -> "Ring":
        try:    # a block left by a killed run of the same folder
            old = shared_memory.SharedMemory(name=name)
            old.close()
            old.unlink()
        except FileNotFoundError:
            pass
        shm = shared_memory.SharedMemory(name=name, create=True, size=8 * (_HEADER + capacity * columns))
        header = np.ndarray((_HEADER,), dtype=np.int64, buffer=shm.buf)
        header[1:] = (0, columns, capacity)
        header[0] = MAGIC               # last: a reader attaching now sees a whole header or none
        ring = cls(shm, owner=True)
        ring.rows[:] = np.nan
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
        return cls(shm, owner=False)

    @property
    def published(self) -> int:
        return int(self.header[1])

    def publish(self, rows: int) -> None:
        self.header[1] = rows

    def close(self) -> None:
        self.header = self.rows = None
        self._shm.close()
        if self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
