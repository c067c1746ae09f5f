"""`hmw bench --soak MINUTES [--soak-mode lockstep|realtime]`: a long flight with every
process's memory sampled.

Flies `hmw run --duration 0 --mode MODE` (until stopped; lockstep unless told) for MINUTES
of wall time, samples the resident memory of every process of the flight (launcher, hub,
plant, FSW, telemetry, recorder, both log writers, the resource trackers) every SAMPLE_S seconds from
/proc/PID/status (VmRSS, and its anonymous / shared-memory / file parts), then stops the
flight with SIGTERM as a user would. Writes, in DIR (default runs/soak-<timestamp>/):
``soak.csv`` (one row per sample and process), ``soak.png`` (resident memory against wall
time), ``soak.json`` (per process: memory at 1 min and at the end, growth per hour from a
least-squares line through the samples after the first minute; the flight's deadline
misses, dropped frames, log rows lost, recording and log sizes per simulated minute) and
``flight/`` (the flight itself). Prints the table.

A realtime soak's soak.json also has ``realtime``: per node (fsw, plant) its ticks, deadline
misses, overruns and wake-up lateness p50/p99/p99.9/max, both over the percentile window
the node keeps (the flight's last link.runtime.node.STATS_WINDOW_S; the max over the whole
flight) and over the whole flight from the node's lateness histogram (``flight_*``: the
upper edge of the bin the percentile falls in, 1 us bins below 100 us, 100 us bins above,
so a bound within one bin); the sensor-to-actuator max over the whole flight, commands
refused as stale and late, and frames lost (dropped, invalid, sequence gaps).
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SAMPLE_S = 5.0
WARM_UP_S = 60.0         # growth is measured after the first minute
STALLED_SAMPLES = 3      # a node gone this many samples in a row, or (lockstep) simulated time still
                         # this many sample periods of wall time: the flight stopped by itself


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                ppid = int(f.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        kids.setdefault(ppid, []).append(int(d))
    return kids


def _name(pid: int, parent: str | None) -> str | None:
    try:
        cmd = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
    except OSError:
        return None
    text = " ".join(c.decode(errors="replace") for c in cmd)
    if "resource_tracker" in text:
        return f"{parent} resource tracker"
    if "link.runtime.logstream" in text:
        return "fsw log writer" if "fsw_log.settings" in text or "fsw.arrows" in text else "plant log writer"
    if "flightsw.telemetry" in text:
        return "telemetry"
    if "tools.cli" in text:
        sub = cmd[cmd.index(b"tools.cli") + 1].decode() if b"tools.cli" in cmd else "?"
        return {"run": "launcher", "record": "recorder"}.get(sub, sub)
    return None


def processes(root: int) -> dict[str, int]:
    """The flight's processes by name: the tree under ``root``."""
    kids, out = _children(), {}
    todo = [(root, None)]
    while todo:
        pid, parent = todo.pop()
        name = _name(pid, parent)
        if name is not None:
            out[name] = pid
        todo += [(k, name or parent) for k in kids.get(pid, [])]
    return out


def memory_mb(pid: int) -> dict[str, float] | None:
    want = {"VmRSS": "rss", "RssAnon": "anon", "RssShmem": "shmem", "RssFile": "file"}
    out = {}
    try:
        for line in open(f"/proc/{pid}/status"):
            key = line.split(":", 1)[0]
            if key in want:
                out[want[key]] = int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return out if "rss" in out else None


def growth_per_hour(t_s: np.ndarray, mb: np.ndarray) -> float | None:
    late = t_s >= WARM_UP_S
    if np.count_nonzero(late) < 3:
        return None
    return float(np.polyfit(t_s[late] / 3600.0, mb[late], 1)[0])


class SimWatch:
    """A lockstep flight has stopped by itself when its simulated time has not moved for
    STALLED_SAMPLES sample periods of wall time (not samples: a sampler held up by a loaded
    machine takes its next ones close together, the flight running all along)."""

    def __init__(self):
        self.t_sim, self.since = 0.0, 0.0

    def stalled(self, t_wall: float, t_sim: float) -> bool:
        if t_sim > self.t_sim:
            self.t_sim, self.since = t_sim, t_wall
        return t_wall - self.since >= STALLED_SAMPLES * SAMPLE_S


def next_period(done: int, elapsed_s: float) -> int:
    """The sample period to sleep until after ``done``: a sampler held up skips the periods it
    missed rather than taking them back to back."""
    return max(done + 1, math.ceil(elapsed_s / SAMPLE_S))


def soak(minutes: float, out: Path, progress: bool = True, mode: str = "lockstep") -> dict:
    from tools.system.flight import _lockstep_progress

    out.mkdir(parents=True, exist_ok=True)
    flight = out / "flight"
    cmd = [sys.executable, "-m", "tools.cli", "run", "--duration", "0", "--mode", mode]
    cmd += ["--out", str(flight), "--quiet"]
    log = open(out / "run.log", "w")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    rows: list[dict] = []
    t_start = None
    t_end = None
    next_print = 0.0
    samples = 0
    gone = 0
    watch = SimWatch()
    try:
        while proc.poll() is None:
            now = time.monotonic()
            if t_start is None:
                if (flight / "start.json").exists():
                    t_start = now
                    t_end = now + minutes * 60.0
                time.sleep(0.2)
                continue
            if now >= t_end:
                break
            t = now - t_start
            t_sim = _lockstep_progress(flight / "can.log", 1000.0) if mode == "lockstep" else t
            procs = processes(proc.pid)
            stalled = watch.stalled(t, t_sim) and mode == "lockstep"
            gone = 0 if {"plant", "fsw"} <= set(procs) else gone + 1
            if stalled or gone >= STALLED_SAMPLES:
                break  # the flight stopped by itself: what follows is its collection, not a soak
            for name, pid in sorted(procs.items()):
                m = memory_mb(pid)
                if m is not None:
                    rows.append(
                        {
                            "t_wall_s": round(t, 2),
                            "t_sim_s": round(t_sim, 3),
                            "process": name,
                            "pid": pid,
                            **{k: round(v, 2) for k, v in m.items()},
                        }
                    )
            if progress and now >= next_print:
                print(f"soak: {t / 60:5.1f}/{minutes:g} min, sim {t_sim:7.1f} s", flush=True)
                next_print = now + 60.0
            samples = next_period(samples, time.monotonic() - t_start)
            time.sleep(max(0.0, t_start + samples * SAMPLE_S - time.monotonic()))
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(600)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()
    summary = json.loads((flight / "summary.json").read_text()) if (flight / "summary.json").exists() else {}
    result = report(rows, summary, flight, minutes, proc.returncode, mode)
    _write(out, rows, result)
    return result


def hist_percentile(edges_us: list[float], counts: list[int], q: float) -> float | None:
    """The q-th percentile (0-100) of a histogram, as the upper edge of the bin it falls
    in (``edges_us``: each bin's lower edge; the last bin is open: its lower edge is
    returned). None when the histogram is empty."""
    c = np.cumsum(np.asarray(counts, dtype=np.int64))
    if c.size == 0 or c[-1] == 0:
        return None
    rank = max(1, math.ceil(q / 100.0 * c[-1] - 1e-9))   # the rank-th tick, rounding aside
    i = int(np.searchsorted(c, rank))
    return float(edges_us[i + 1] if i + 1 < len(edges_us) else edges_us[i])


def node_timing(record: dict) -> dict:
    """One node's punctuality from its record (fsw.json, plant.json)."""
    lat = record.get("wake_lateness_us") or {}
    hist = record.get("wake_lateness_hist") or {}
    edges, counts = hist.get("edges_us", []), hist.get("counts", [])
    return {
        "ticks": record.get("ticks"),
        "deadline_misses": record.get("deadline_misses"),
        "overruns": record.get("overruns"),
        "lateness_us": {k: lat.get(k) for k in ("p50", "p99", "p999", "max")},
        "window_ticks": record.get("percentile_window_ticks"),
        "flight_lateness_us": {
            f"{k}_at_most": hist_percentile(edges, counts, q)
            for k, q in (("p50", 50), ("p99", 99), ("p999", 99.9))
        },
    }


def realtime_report(flight: Path, summary: dict) -> dict:
    """soak.json ``realtime``: each node's misses and lateness, sensor-to-actuator max over
    the whole flight, commands refused and late, frames lost."""
    def read(name: str) -> dict:
        try:
            return json.loads((flight / name).read_text())
        except (OSError, ValueError):
            return {}

    fsw, plant = read("fsw.json"), read("plant.json")
    frames = summary.get("frames") or {}
    gaps = sum((r or {}).get("lost", 0) for r in (frames.get("reasons") or {}).values())
    return {
        "fsw": node_timing(fsw),
        "plant": node_timing(plant),
        "sensor_to_actuator_max_us": plant.get("sensor_to_actuator_max_us"),
        "sensor_to_actuator_window_us": plant.get("sensor_to_actuator_us"),
        "commands_stale": summary.get("commands_stale"),
        "commands_late": summary.get("commands_late"),
        "frames_lost": {
            "dropped": frames.get("dropped"),
            "invalid": frames.get("invalid"),
            "sequence_gaps": gaps,
        },
    }


def report(
    rows: list[dict], summary: dict, flight: Path, minutes: float, code: int, mode: str = "lockstep"
) -> dict:
    per: dict[str, dict] = {}
    for name in sorted({r["process"] for r in rows}):
        mine = [r for r in rows if r["process"] == name]
        t = np.array([r["t_wall_s"] for r in mine])
        rss = np.array([r["rss"] for r in mine])
        anon = np.array([r.get("anon", np.nan) for r in mine])
        at1 = rss[np.searchsorted(t, WARM_UP_S)] if t[-1] >= WARM_UP_S else None
        per[name] = {
            "samples": len(mine),
            "rss_first_mb": float(rss[0]),
            "rss_1min_mb": at1,
            "rss_end_mb": float(rss[-1]),
            "rss_max_mb": float(rss.max()),
            "growth_mb_per_h": growth_per_hour(t, rss),
            "anon_growth_mb_per_h": growth_per_hour(t, anon),
        }
    flown_min = summary.get("flown_s", 0.0) / 60.0
    size = lambda n: (flight / n).stat().st_size / 1e6 if (flight / n).exists() else None  # noqa: E731
    logs = summary.get("logs") or {}
    telemetry = summary.get("telemetry") or {}
    return {
        "command": f"hmw bench --soak {minutes:g}" + (" --soak-mode realtime" if mode == "realtime" else ""),
        "mode": mode,
        "minutes": minutes,
        "exit_code": code,
        "reason": summary.get("reason"),
        "completed": summary.get("completed"),
        "flown_s": summary.get("flown_s"),
        "wall_s": summary.get("wall_s"),
        "deadline_misses": summary.get("deadline_misses"),
        "overruns": summary.get("overruns"),
        "frames": {k: v for k, v in (summary.get("frames") or {}).items() if k != "reasons"},
        "log_rows_lost": {n: (v or {}).get("rows_lost") for n, v in logs.items()},
        "telemetry_rows_skipped": telemetry.get("rows_skipped"),
        "sizes_mb": {
            n: size(n) for n in ("flight.rrd", "fsw.arrows", "plant.arrows", "can.log", "telemetry.tlog")
        },
        "mb_per_sim_min": {
            n: (size(n) / flown_min if size(n) is not None and flown_min else None)
            for n in ("flight.rrd", "fsw.arrows", "plant.arrows", "can.log", "telemetry.tlog")
        },
        "processes": per,
        **({"realtime": realtime_report(flight, summary)} if mode == "realtime" else {}),
    }


def _write(out: Path, rows: list[dict], result: dict) -> None:
    if rows:
        keys = ["t_wall_s", "t_sim_s", "process", "pid", "rss", "anon", "shmem", "file"]
        with open(out / "soak.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=keys, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(9, 5))
        for name in sorted({r["process"] for r in rows}):
            mine = [r for r in rows if r["process"] == name]
            ax.plot([r["t_wall_s"] / 60 for r in mine], [r["rss"] for r in mine], label=name)
        ax.axvline(WARM_UP_S / 60, color="grey", lw=0.8, ls=":")
        ax.set_xlabel("wall time (min)")
        ax.set_ylabel("resident memory (MB)")
        ax.set_title(f"{result['command']}: resident memory of every process")
        ax.legend(fontsize=8, ncol=2)
        fig.tight_layout()
        fig.savefig(out / "soak.png", dpi=110)
        plt.close(fig)
    (out / "soak.json").write_text(json.dumps(result, indent=1))


def print_report(result: dict, out: Path) -> None:
    fmt = lambda v, spec=".1f": "-" if v is None else format(v, spec)  # noqa: E731
    print(f"\n{result['command']}: {fmt(result['flown_s'])} sim s in {fmt(result['wall_s'])} wall s, "
          f"exit {result['exit_code']}, reason {result['reason']}")
    print(
        f"{'process':<28} {'first MB':>9} {'1 min MB':>9} {'end MB':>9} {'max MB':>9} {'MB/h':>8} "
        f"{'anon MB/h':>10}"
    )
    for name, p in result["processes"].items():
        print(
            f"{name:<28} {fmt(p['rss_first_mb']):>9} {fmt(p['rss_1min_mb']):>9} {fmt(p['rss_end_mb']):>9} "
            f"{fmt(p['rss_max_mb']):>9} {fmt(p['growth_mb_per_h'], '+.2f'):>8} "
            f"{fmt(p['anon_growth_mb_per_h'], '+.2f'):>10}"
        )
    print(f"deadline misses {result['deadline_misses']}, frames {result['frames']}, log rows lost "
          f"{result['log_rows_lost']}, telemetry rows skipped {result['telemetry_rows_skipped']}")
    print(
        "MB per simulated minute: "
        + ", ".join(f"{n} {fmt(v, '.2f')}" for n, v in result["mb_per_sim_min"].items())
    )
    if "realtime" in result:
        print_realtime(result["realtime"])
    print(f"-> {out}/soak.json, soak.csv, soak.png")


def print_realtime(rt: dict) -> None:
    fmt = lambda v, spec=".1f": "-" if v is None else format(v, spec)  # noqa: E731
    for name in ("fsw", "plant"):
        n, lat, whole = rt[name], rt[name]["lateness_us"], rt[name]["flight_lateness_us"]
        print(
            f"{name}: ticks {n['ticks']}, deadline misses {n['deadline_misses']}, overruns {n['overruns']}; "
            f"lateness p50 {fmt(lat['p50'])}, p99 {fmt(lat['p99'])}, p99.9 {fmt(lat['p999'])} us "
            f"(last {n['window_ticks']} ticks), max {fmt(lat['max'])} us (whole flight); whole flight "
            f"p50/p99/p99.9 <= {fmt(whole['p50_at_most'], '.0f')}/{fmt(whole['p99_at_most'], '.0f')}/"
            f"{fmt(whole['p999_at_most'], '.0f')} us"
        )
    print(
        f"sensor->actuator max {fmt(rt['sensor_to_actuator_max_us'])} us (whole flight), commands stale "
        f"{rt['commands_stale']}, late {rt['commands_late']}; frames lost {rt['frames_lost']}"
    )


def main(minutes: float, out: Path, mode: str = "lockstep") -> int:
    result = soak(minutes, out, mode=mode)
    print_report(result, out)
    return 0 if result["completed"] else 1
