"""Where the recorder's memory goes, measured in one process (no flight):

    python -m tools.studies.recorder_memory footer [--rounds 1500] [--points 10] [--purge-delay MS]
    python -m tools.studies.recorder_memory feed [--from DIR] [--minutes 5] [--speed 10] [--no-release]
                                                 [--purge-delay MS] [--variant no-footer|no-send]
                                                 [--chunk-points N]

``footer``: sends ``rounds`` chunks of ``points`` points for each of the recorder's 33
entities (its timelines) to a file sink, with rerun's default footer and without
(``write_footer=False``), each in a fresh process, and prints the resident memory added per
chunk after the first 100 rounds: the index entry the file sink keeps per chunk until the
file is closed.

``feed``: the recorder (tools.system.recorder.Recorder, saving) reading two rings of this process
that are filled at ``speed`` times real time (1 kHz rows, one step per FLUSH_S), as its
loop does in a flight, with the rows of a flown flight (--from DIR, repeated) or synthetic
ones (slow sines), with or without giving glibc's free heap pages back after sending
(link.runtime.rt.release_free_heap); prints the resident memory every 30 s of wall time, and
after the first 600 simulated seconds: the growth per simulated hour (least squares, samples
every 5 s), the same through the lowest sample of each 600 simulated seconds (robust to the
few MB a send holds for a moment), and glibc's heap (mallinfo2: bytes in use, bytes free)
at the start and at the end.

``--variant no-footer``: the file sink without its footer index; ``no-send``: the chunks
counted, never sent to rerun (the recorder's own Python side); ``--chunk-points N``: points
per chunk in place of the recorder's. ``--purge-delay MS``: the purge delay of rerun's
allocator (mimalloc), in both; by default the recorder's (0, at once:
tools.system.recorder.RERUN_ALLOCATOR_ENV); mimalloc's own default is 1000.
docs/performance.md ("Long flights") has the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import ctypes.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

WARM_UP_ROUNDS = 100
WARM_UP_SIM_S = 600.0
MINIMA_SIM_S = 600.0      # the feed's second slope: through the lowest sample of each such window


def _rss_mb() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks",
                                                "fsmblks", "uordblks", "fordblks", "keepcost")]


def _heap_mb() -> tuple[float, float]:
    """glibc's heap (every arena): bytes in use and bytes free, MB (mallinfo2, glibc >= 2.33)."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        libc.mallinfo2.restype = _Mallinfo2
        m = libc.mallinfo2()
    except (OSError, AttributeError):
        return float("nan"), float("nan")
    return m.uordblks / 2**20, m.fordblks / 2**20


def footer_cost(path: Path, footer: bool, rounds: int, points: int) -> dict:
    """In this process: the resident memory per chunk sent to a file sink at ``path``."""
    from tools.system.recorder import APPLICATION_ID, FSW_SERIES, JOINED_SERIES, PLANT_SERIES, import_rerun

    rr = import_rerun()

    rec = rr.RecordingStream(APPLICATION_ID, recording_id="footer-cost")
    rec.save(path, write_footer=footer)
    entities = (*FSW_SERIES, *PLANT_SERIES, *JOINED_SERIES)
    before = None
    for k in range(rounds):
        ticks = np.arange(k * points, (k + 1) * points, dtype=np.int64)
        for entity in entities:
            idx = [rr.TimeColumn("tick", sequence=ticks), rr.TimeColumn("sim_time", duration=ticks * 1e-3)]
            if entity in FSW_SERIES:
                idx.append(rr.TimeColumn("wall_time", timestamp=1.8e9 + ticks * 1e-3))
            rr.send_columns(entity, indexes=idx, columns=rr.Scalars.columns(scalars=np.sin(ticks * 1e-3)),
                            recording=rec)
        rec.flush()
        if k + 1 == WARM_UP_ROUNDS:
            before = _rss_mb()
    after = _rss_mb()
    rec.disconnect()
    chunks = (rounds - WARM_UP_ROUNDS) * len(entities)
    return {"footer": footer, "chunks": chunks, "rss_before_mb": before, "rss_after_mb": after,
            "bytes_per_chunk": (after - before) * 1024 * 1024 / chunks}


def synthetic_rows(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """FSW and plant log rows for ticks ``k``: slow sines around a trimmed flight."""
    from flightsw import schema as fsw_app
    from plant_sim import schema as plant_app
    from plant_sim.dynamics import IALPHA, ICHI1, ICHI2, IOMEGA, ITHETA, IV

    t = k * 1e-3
    wave = np.sin(0.7 * t)
    f = np.zeros((len(k), fsw_app.N_FSW))
    f[:, fsw_app.F_TICK], f[:, fsw_app.F_T], f[:, fsw_app.F_WALL] = k, t, 1.8e9 + t / 3.0
    f[:, fsw_app.F_ALPHA], f[:, fsw_app.F_ALPHA_REF] = (
        0.09 + 0.01 * wave,
        0.09 + 0.01 * np.sin(0.7 * t - 0.01),
    )
    f[:, fsw_app.F_DELTA_CMD], f[:, fsw_app.F_COMPUTE] = (
        0.1 + 0.02 * wave,
        150.0 + 40.0 * np.sin(3.1 * t) ** 2,
    )
    p = np.zeros((len(k), plant_app.N_TRUTH))
    p[:, plant_app.TR_T] = t
    x = plant_app.TR_X
    p[:, x + IV], p[:, x + IALPHA], p[:, x + ITHETA] = (
        2400.0 - 0.01 * t,
        0.09 + 0.01 * wave,
        0.09 + 0.01 * wave,
    )
    p[:, x + IOMEGA], p[:, x + ICHI1], p[:, x + ICHI2] = 0.007 * np.cos(0.7 * t), 0.5, 0.5
    p[:, plant_app.TR_DX:plant_app.TR_DX + 8] = 1e-3 * wave[:, None]
    return f, p


@contextlib.contextmanager
def node_rings(out: Path, capacity: int):
    """The two nodes' rings, created in this process for a Recorder of this process:
    yields (fsw, plant); closes and unlinks them at the end."""
    from multiprocessing import resource_tracker

    from flightsw import schema as fsw_app
    from link.runtime.ring import Ring, ring_name
    from plant_sim import schema as plant_app

    fsw = Ring.create(
        ring_name(out, "fsw"), capacity, fsw_app.N_FSW, fsw_app.FSW_CHANNELS, tick_column=fsw_app.F_TICK
    )
    plant = Ring.create(ring_name(out, "plant"), capacity, plant_app.N_TRUTH, plant_app.TRUTH_CHANNELS)
    try:
        yield fsw, plant
    finally:
        for ring in (
            fsw,
            plant,
        ):  # the recorder's attach in this process took the blocks off the tracker's list
            resource_tracker.register(ring._shm._name, "shared_memory")
            ring.close()


def publish(rings, k: np.ndarray, rows) -> None:
    """Rows ``rows(k)`` of ticks ``k`` (consecutive, from the last published) into both rings."""
    fsw, plant = rings
    fsw.rows[k % fsw.capacity], plant.rows[k % plant.capacity] = rows(k)
    fsw.publish(int(k[-1]) + 1)
    plant.publish(int(k[-1]) + 1)


def finish(rec, rings) -> None:
    """Both nodes done: the recorder sends what is left and closes the recording (its SIGTERM path)."""
    for ring in rings:
        ring.finish()
    rec.stop_requested = True
    rec.run()


def _flight_rows(flight: Path):
    """Rows for ticks ``k`` from a flown flight's logs (DIR/fsw.arrows, DIR/plant.arrows),
    its ticks repeated, the tick and time columns continued."""
    from flightsw import schema as fsw_app
    from link.runtime.logstream import log_path, read_array
    from plant_sim import schema as plant_app

    fsw, plant = read_array(log_path(flight, "fsw")), read_array(log_path(flight, "plant"))
    n = min(len(fsw), len(plant)) - 1              # the plant's last row has no flown period
    if n < 1000:
        raise ValueError(f"{flight}: logs of at least 1 s of flight needed")
    fsw, plant = fsw[:n], plant[:n]

    def rows(k: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        f, p = fsw[k % n], plant[k % n]
        f[:, fsw_app.F_TICK], f[:, fsw_app.F_T] = k, k * 1e-3
        f[:, fsw_app.F_WALL] = fsw[0, fsw_app.F_WALL] + k * 1e-3 / 3.0
        p[:, plant_app.TR_T] = k * 1e-3
        return f, p
    return rows


def feed(out: Path, minutes: float, speed: float, release: bool, flight: Path | None = None,
         variant: str | None = None, chunk_points: int | None = None) -> dict:
    """In this process: the recorder against rings filled at ``speed`` times real time, with
    a flown flight's rows (``flight``) or synthetic ones; ``variant`` "no-footer" (the file
    sink without its footer index) or "no-send" (the chunks counted, not sent to rerun);
    ``chunk_points`` in place of recorder.CHUNK_POINTS."""
    from link.runtime.logstream import ring_capacity
    from link.runtime.rt import release_free_heap, return_large_allocations
    from tools.system import recorder

    rows = _flight_rows(flight) if flight is not None else synthetic_rows
    if chunk_points is not None:
        recorder.CHUNK_POINTS = chunk_points
    with node_rings(out, ring_capacity(1000.0, 10**9)) as rings:
        return_large_allocations()              # as tools.system.recorder.main
        rec = recorder.Recorder(out, "save")
        if variant == "no-footer":
            rec.rec.save(out / "no-footer.rrd", write_footer=False)
        elif variant == "no-send":
            rec._send = lambda *_: setattr(rec, "chunks", rec.chunks + 1)
        step = int(round(speed * 1000.0 * recorder.FLUSH_S))
        n, samples = 0, []
        t0 = time.monotonic()
        next_sample, next_print, t_release, released = t0, t0, t0, 0
        while time.monotonic() - t0 < minutes * 60.0:
            publish(rings, np.arange(n, n + step), rows)
            n += step
            rec.flush()
            now = time.monotonic()
            if (
                release and rec.chunks != released and now - t_release >= recorder.RELEASE_S
            ):  # as Recorder.run
                release_free_heap()
                released, t_release = rec.chunks, now
            if now >= next_sample:
                samples.append((n / 1000.0, _rss_mb(), *_heap_mb()))
                next_sample += 5.0
            if now >= next_print:
                print(
                    f"feed: {(now - t0) / 60:4.1f} min wall, {n / 1000:7.0f} sim s, {samples[-1][1]:.1f} MB",
                    flush=True,
                )
                next_print += 30.0
            time.sleep(max(0.0, recorder.FLUSH_S - (time.monotonic() - now)))
        finish(rec, rings)
    s = np.array(samples)
    late = s[:, 0] >= WARM_UP_SIM_S
    slope = float(np.polyfit(s[late, 0] / 3600.0, s[late, 1], 1)[0]) if np.count_nonzero(late) >= 3 else None
    window = (s[late, 0] // MINIMA_SIM_S).astype(np.int64)
    lows = [(s[late][window == w, 1].min(), (w + 0.5) * MINIMA_SIM_S) for w in np.unique(window)[:-1]]
    slope_lows = None
    if len(lows) >= 3:
        slope_lows = float(np.polyfit([t / 3600.0 for _, t in lows], [m for m, _ in lows], 1)[0])
    first = s[late][0] if late.any() else s[0]
    return {
        "release": release,
        "variant": variant,
        "chunk_points": recorder.CHUNK_POINTS,
        "speed": speed,
        "sim_s": n / 1000.0,
        "chunks": rec.chunks,
        "rss_after_warm_up_mb": float(first[1]),
        "rss_end_mb": float(s[-1, 1]),
        "heap_used_mb": (float(first[2]), float(s[-1, 2])),
        "heap_free_mb": (float(first[3]), float(s[-1, 3])),
        "growth_mb_per_sim_h": slope,
        "growth_of_minima_mb_per_sim_h": slope_lows,
    }


def feed_line(r: dict) -> str:
    """The feed's result in one line."""
    growth = r["growth_mb_per_sim_h"]
    return (
        f"feed ({'release' if r['release'] else 'no release'}, {r['speed']:g}x, {r['variant'] or 'as flown'},"
        " "
        f"rerun's purge delay {os.environ.get('MIMALLOC_PURGE_DELAY', '0')} ms): {r['sim_s']:.0f} sim s, "
        f"{r['chunks']} chunks of {r['chunk_points']} points; "
        f"{f'after {WARM_UP_SIM_S:g} sim s' if growth is not None else 'from the start'}: "
        f"RSS {r['rss_after_warm_up_mb']:.1f} -> "
        f"{r['rss_end_mb']:.1f} MB, glibc heap in use {r['heap_used_mb'][0]:.1f} -> "
        f"{r['heap_used_mb'][1]:.1f} MB, "
        f"free {r['heap_free_mb'][0]:.1f} -> {r['heap_free_mb'][1]:.1f} MB; growth "
        + ("-" if growth is None else f"{growth:+.2f} MB per simulated hour")
        + ("" if r["growth_of_minima_mb_per_sim_h"] is None
           else f" ({r['growth_of_minima_mb_per_sim_h']:+.2f} through the {MINIMA_SIM_S:g} s minima)")
    )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.recorder_memory", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="what", required=True)
    f = sub.add_parser("footer", help="resident memory per chunk, with and without the .rrd footer")
    f.add_argument("--rounds", type=int, default=1500, help="chunks per entity (default 1500)")
    f.add_argument("--points", type=int, default=10, help="points per chunk (default 10)")
    f.add_argument("--one", choices=("footer", "no-footer"), help=argparse.SUPPRESS)   # the child's part
    purge_help = "rerun's mimalloc purge delay (default: the recorder's, 0; mimalloc's own default is 1000)"
    f.add_argument("--purge-delay", type=int, default=None, metavar="MS", help=purge_help)
    d = sub.add_parser("feed", help="the recorder against rings filled faster than real time")
    d.add_argument("--minutes", type=float, default=5.0, help="wall minutes (default 5)")
    d.add_argument("--speed", type=float, default=10.0,
                   help="simulated seconds per wall second, at most 200 (default 10)")
    d.add_argument("--variant", choices=("no-footer", "no-send"), default=None,
                   help="the file sink without its footer, or the chunks not sent to rerun at all")
    d.add_argument("--chunk-points", type=int, default=None, metavar="N",
                   help="points per chunk (default the recorder's CHUNK_POINTS)")
    d.add_argument("--no-release", action="store_true", help="never give glibc's free heap pages back")
    d.add_argument("--from", dest="flight", type=Path, default=None, metavar="DIR",
                   help="repeat the rows of the flight in DIR (its fsw.arrows, plant.arrows; e.g. `hmw run "
                        "--duration 6 --out DIR`) instead of synthetic ones")
    d.add_argument("--purge-delay", type=int, default=None, metavar="MS", help=purge_help)
    a = p.parse_args(argv)
    if a.purge_delay is not None:
        if a.purge_delay < 0:
            print("recorder_memory: --purge-delay must be 0 or more (ms)", file=sys.stderr)
            return 2
        os.environ["MIMALLOC_PURGE_DELAY"] = str(a.purge_delay)  # before rerun loads; the children inherit it
    from link.runtime.logstream import log_path

    if a.what == "footer":
        if a.rounds <= WARM_UP_ROUNDS or a.points < 1:
            print(
                f"recorder_memory: --rounds must be above {WARM_UP_ROUNDS} and --points at least 1",
                file=sys.stderr,
            )
            return 2
        if a.one:
            with tempfile.TemporaryDirectory() as tmp:
                print(json.dumps(footer_cost(Path(tmp) / "cost.rrd", a.one == "footer", a.rounds, a.points)))
            return 0
        for one in ("footer", "no-footer"):      # each in a fresh process: nothing carried over
            r = subprocess.run([sys.executable, "-m", "tools.studies.recorder_memory", "footer", "--one", one,
                                "--rounds", str(a.rounds), "--points", str(a.points)],
                               capture_output=True, text=True, check=True)
            row = json.loads(r.stdout.strip().splitlines()[-1])
            print(
                f"{'with footer' if row['footer'] else 'no footer':<12} {row['chunks']:>7} chunks of "
                f"{a.points} points: "
                f"{row['rss_before_mb']:.1f} -> {row['rss_after_mb']:.1f} MB, {row['bytes_per_chunk']:.0f} "
                "bytes per chunk"
            )
        return 0
    if not (a.minutes > 0 and 0 < a.speed <= 200) or (a.chunk_points is not None and a.chunk_points < 1):
        print("recorder_memory: --minutes must be positive, --speed in (0, 200], --chunk-points at least 1",
              file=sys.stderr)
        return 2
    if a.flight is not None and not all(log_path(a.flight, n).is_file() for n in ("fsw", "plant")):
        print(f"recorder_memory: --from: no fsw.arrows and plant.arrows in {a.flight}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        try:
            r = feed(Path(tmp), a.minutes, a.speed, not a.no_release, a.flight, a.variant, a.chunk_points)
        except ValueError as e:
            print(f"recorder_memory: --from: {e}", file=sys.stderr)
            return 2
    print(feed_line(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
