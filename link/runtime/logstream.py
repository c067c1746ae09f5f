"""Per-tick logs streamed to disk: a node's shared-memory ring (link.runtime.ring) drained into an
Arrow IPC stream file (``DIR/<node>.arrows``) by a helper process, one record batch a
chunk, as the flight goes.

Why Arrow IPC stream: every batch is complete on disk as soon as it is written (no footer,
unlike Parquet or the Arrow file format), so the file is readable while the flight runs and
after any kill, up to its last complete batch; pyarrow, polars and DuckDB open it
(``pyarrow.ipc.open_stream``; buffers zstd-compressed, which they decode). One column per
channel, float64, one row per tick: row i is
tick i (a tick that did not run is a row of NaN), so two nodes' logs join by position.
Each field carries its unit in its metadata (``unit_of``: the name's suffix says it).

The writer (`python -m link.runtime.logstream`, started by the node, ``LogWriter``) wakes every
CHUNK_S of wall time, copies the rows published since its last batch out of the ring and
appends them as one batch; the node's loop only writes its row into the ring. It is the
node's child with PR_SET_PDEATHSIG = SIGTERM: when the node ends, normally or killed, it
drains what the ring still holds and closes the file, so a killed node loses nothing it
had published. A killed writer loses at most the batch it was writing. On exit it writes
``DIR/<node>_log.json``: rows, batches, bytes, rows lost (the ring lapped the writer).

Reading: ``read_table(path)`` (a pyarrow Table, up to the last complete batch) and
``read_array(path, columns)`` (numpy, rows x columns).
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from link.errors import SettingsError
from link.records import Record

CHUNK_S = 0.5                 # wall seconds between batches
RING_SECONDS = (
    60.0  # the ring holds this much flight time: its readers' slack (the recorder reads it every 0.2 s)
)
BATCH_ROWS = 2000             # rows per batch at most (a writer that fell behind writes several)
COMPRESSION = "zstd"          # per buffer: a third of the FSW log's raw size, 3/4 of the plant's


# The unit convention (docs/architecture.md, "Units"): a channel's name ends with its unit;
# SI and radians in every log. A name without a unit suffix is a number without one (a
# ratio such as chi, a count, a code). Longest suffix first.
UNIT_SUFFIXES = (("_rad_s2", "rad/s^2"), ("_rad_s", "rad/s"), ("_deg_s", "deg/s"), ("_m_s2", "m/s^2"),
                 ("_m_s", "m/s"), ("_n_m", "N m"), ("_rad", "rad"), ("_deg", "deg"), ("_pa", "Pa"),
                 ("_us", "us"), ("_ns", "ns"), ("_ticks", "tick"), ("_1_s", "1/s"), ("_s", "s"), ("_n", "N"))


def unit_of(channel: str) -> str:
    """The unit a channel's name says (UNIT_SUFFIXES); "1" for a number without one."""
    return next((u for suffix, u in UNIT_SUFFIXES if channel.endswith(suffix)), "1")


def arrow_schema(names):
    """The logs' Arrow schema: float64 columns, each with its unit in the field metadata
    (``{b"unit": ...}``, ``field.metadata``)."""
    import pyarrow as pa

    return pa.schema([pa.field(n, pa.float64(), metadata={"unit": unit_of(n)}) for n in names])


def ring_capacity(rate_hz: float, n_ticks: int) -> int:
    """Rows of a node's ring: RING_SECONDS of flight, or the whole flight if shorter."""
    return max(2, min(n_ticks + 2, int(RING_SECONDS * rate_hz)))


def log_path(out: Path, node: str) -> Path:
    return Path(out) / f"{node}.arrows"


@dataclass
class LogWriterSettings(Record):
    """A log writer's settings (link.records): the node's shared-memory ring
    (link.runtime.ring.ring_name) and the .arrows file it streams to."""

    ring: str = ""
    out: Path = Path("log.arrows")

    def check(self) -> LogWriterSettings:
        if not self.ring:
            raise SettingsError("ring: the node's ring name is required")
        if self.out.suffix != ".arrows":
            raise SettingsError(f"out: expected a .arrows file, got {str(self.out)!r}")
        return self


class LogWriter:
    """Owned by a node: starts and stops its log-writer process, its settings handed over
    as DIR/<node>_log.settings.json."""

    def __init__(self, out: Path, node: str, ring_name: str):
        from link.runtime.rt import die_with_parent

        self.out, self.node = Path(out), node
        settings = LogWriterSettings(ring_name, log_path(out, node)).check()
        path = settings.save(self.out / f"{node}_log.settings.json")
        log = open(self.out / f"{node}_log.log", "w")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "link.runtime.logstream", "--settings", str(path)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            preexec_fn=die_with_parent,
        )
        log.close()

    def stop(self, ring, timeout_s: float = 10.0) -> dict | None:
        """After the node's last row: mark the ring finished, wait for the last batch."""
        ring.finish()
        for sig in (None, signal.SIGTERM, signal.SIGKILL):     # asked, then told, then killed
            if sig is not None:
                self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout_s)
                break
            except subprocess.TimeoutExpired:
                continue
        path = self.out / f"{self.node}_log.json"
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            return None


def drain(ring, path: Path, stop: list, chunk_s: float = CHUNK_S) -> dict:
    """Append the ring's rows to ``path`` batch by batch until the ring is finished or
    ``stop`` is set, then the rest. Returns the counts."""
    import pyarrow as pa

    schema = arrow_schema(ring.names)
    counts = {"rows": 0, "batches": 0, "bytes": 0, "rows_lost": 0, "path": str(path)}
    options = pa.ipc.IpcWriteOptions(compression=COMPRESSION)
    with open(path, "wb") as sink, pa.ipc.new_stream(sink, schema, options=options) as writer:
        sink.flush()                         # the schema on disk: the file reads (0 rows) from now
        done = 0
        while True:
            last = bool(stop) or ring.finished
            n = ring.published
            while n > done:                  # at most BATCH_ROWS a batch: memory bounded when behind
                hi = min(n, done + BATCH_ROWS)
                first, block = ring.read(done, hi)
                if first > done:             # lapped: the gap is kept as NaN rows, counted
                    counts["rows_lost"] += first - done
                    block = np.concatenate((np.full((first - done, block.shape[1]), np.nan), block))
                cols = np.ascontiguousarray(block.T)
                writer.write_batch(pa.RecordBatch.from_arrays([pa.array(c) for c in cols], schema=schema))
                sink.flush()
                counts["rows"] += len(block)
                counts["batches"] += 1
                done = hi
            if last:
                break
            t_next = time.monotonic() + chunk_s
            while not (stop or ring.finished) and time.monotonic() < t_next:
                time.sleep(0.02)             # the node's end is seen within 20 ms: its exit waits on us
        counts["bytes"] = sink.tell()
    return counts


def read_table(path: Path, columns: list[str] | None = None):
    """The log at ``path`` as a pyarrow Table: every complete batch, so a file still being
    written or cut by a kill reads up to its last complete batch."""
    import pyarrow as pa

    batches, schema = [], None
    with pa.OSFile(str(path), "rb") as f:
        try:
            reader = pa.ipc.open_stream(f)
        except pa.ArrowInvalid:                 # not even a schema yet
            raise ValueError(f"{path}: not an Arrow IPC stream (or empty)") from None
        schema = reader.schema
        while True:
            try:
                batches.append(reader.read_next_batch())
            except StopIteration:
                break
            except (pa.ArrowInvalid, OSError):  # a batch cut short: the file ends before it
                break
    table = pa.Table.from_batches(batches, schema=schema)
    return table.select(columns) if columns is not None else table


def read_array(path: Path, columns: list[str] | None = None) -> np.ndarray:
    """The log (or the named columns) as a float64 array, rows x columns."""
    t = read_table(path, columns)
    if t.num_rows == 0:
        return np.empty((0, t.num_columns))
    return np.column_stack([t.column(i).to_numpy() for i in range(t.num_columns)])


def main(argv=None) -> int:

    from link.runtime.ring import Ring
    from link.runtime.rt import become_background, return_large_allocations

    a = LogWriterSettings.from_command_line(argv, "link.runtime.logstream", __doc__)
    become_background()
    return_large_allocations()
    stop: list = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.append(1))
    t_end = time.monotonic() + 60.0
    while True:                                  # the node creates the ring before it starts us
        try:
            ring = Ring.attach(a.ring)
            break
        except FileNotFoundError:
            if stop or time.monotonic() > t_end:
                print(f"logstream: no ring {a.ring}", flush=True)
                return 1
            time.sleep(0.05)
    counts = drain(ring, a.out, stop)
    ring.close()
    node = a.out.stem
    (a.out.parent / f"{node}_log.json").write_text(json.dumps(counts))
    print(f"logstream: {counts['rows']} rows in {counts['batches']} batches -> {a.out}"
          + (f"; {counts['rows_lost']} rows lost" if counts["rows_lost"] else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
