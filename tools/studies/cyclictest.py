"""cyclictest (Debian's rt-tests), the reference for what this machine's scheduler allows a
periodic real-time thread: its wake-up latency at a priority, on a CPU, at a period.

``measure`` runs one cyclictest process per (CPU, priority) at once, each one thread
pinned to its CPU (``-m -p PRIO -i PERIOD -t 1 -a CPU -D S -q -h MAX``), and returns each
one's histogram of wake-up latencies (1 us bins up to MAX, the overflows above). A loop
whose tick computes c microseconds misses its next deadline when it wakes later than
period - c: ``later_than`` counts those wake-ups; ``percentile`` reads a latency
percentile off a histogram.

``vs_cyclictest`` is `hmw bench`'s rows realtime_misses_vs_cyclictest and
realtime_lateness_vs_cyclictest: realtime flights and cyclictest interleaved;
`python -m tools.studies.cyclictest [--duration 60] [--rounds 3]` prints those two rows alone.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tools.studies.bench_rows import row

HIST_MAX_US = 10_000
INSTALL = "cyclictest is not installed (Debian: apt-get install rt-tests, as root)"


def path() -> str | None:
    return shutil.which("cyclictest")


@dataclass
class Histogram:
    cpu: int
    priority: int
    counts: np.ndarray        # counts[i]: wake-ups i..i+1 us late, i < HIST_MAX_US
    overflows: int            # wake-ups HIST_MAX_US or later
    max_us: int

    @property
    def total(self) -> int:
        return int(self.counts.sum()) + self.overflows

    def later_than(self, threshold_us: float) -> int:
        """Wake-ups later than threshold_us (a bin counts when its lower edge is above it)."""
        lo = int(np.floor(threshold_us)) + 1
        return int(self.counts[max(0, lo):].sum()) + self.overflows

    def percentile(self, q: float) -> float | None:
        """The latency (us, the bin's lower edge) below which q % of the wake-ups fall;
        HIST_MAX_US when it is among the overflows."""
        if self.total == 0:
            return None
        i = int(np.searchsorted(np.cumsum(self.counts), q / 100.0 * self.total))
        return float(min(i, HIST_MAX_US))


def pooled(hists: list[Histogram]) -> Histogram:
    """The histograms of one thread's runs as one."""
    return Histogram(hists[0].cpu, hists[0].priority, sum(h.counts for h in hists),
                     sum(h.overflows for h in hists), max(h.max_us for h in hists))


def parse(text: str, cpu: int, priority: int) -> Histogram:
    """One thread's histogram from cyclictest -q -h output."""
    counts = np.zeros(HIST_MAX_US, dtype=np.int64)
    overflows = max_us = 0
    for line in text.splitlines():
        if line.startswith("# Histogram Overflows:"):
            overflows = int(line.split(":")[1].split()[0])
        elif line.startswith("# Max Latencies:"):
            max_us = int(line.split(":")[1].split()[0])
        elif line[:1].isdigit():
            lat, n = line.split()[:2]
            if int(lat) < HIST_MAX_US:
                counts[int(lat)] = int(n)
    return Histogram(cpu, priority, counts, overflows, max_us)


def measure(threads: list[tuple[int, int]], period_us: int, duration_s: float) -> list[Histogram]:
    """One cyclictest per (cpu, priority), all at once for duration_s; RuntimeError (with
    cyclictest's own words) if one fails, FileNotFoundError if it is not installed."""
    exe = path()
    if exe is None:
        raise FileNotFoundError(INSTALL)
    procs = [(cpu, prio, subprocess.Popen(
        [exe, "-m", "-p", str(prio), "-i", str(period_us), "-t", "1", "-a", str(cpu), "-D", f"{duration_s:g}",
         "-q", "-h", str(HIST_MAX_US)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        for cpu, prio in threads]
    out = []
    for cpu, prio, p in procs:
        stdout, stderr = p.communicate(timeout=duration_s + 30)
        if p.returncode != 0:
            raise RuntimeError(f"cyclictest on CPU {cpu} at priority {prio} failed ({p.returncode}): "
                               f"{(stderr or stdout).strip().splitlines()[-1:] or ''}")
        out.append(parse(stdout, cpu, prio))
    return out


def vs_cyclictest(duration_s: float, rounds: int, work: Path) -> list[dict]:
    """The realtime flight against cyclictest (tools.studies.cyclictest) on the same CPUs, at the same
    SCHED_FIFO priorities and period, interleaved: `rounds` flights of duration_s / rounds,
    each followed by cyclictest as long, one thread per node (the FSW's CPU and priority,
    the plant's). Misses: the FSW's deadline misses against cyclictest's wake-ups later
    than (period - the FSW's tick compute p99) on its CPU; lateness: the FSW's wake-up
    lateness p99.9 against cyclictest's, all rounds pooled. Without cyclictest the rows
    say so and nothing is flown."""
    from link.runtime.logstream import log_path, read_table
    from tools.system.flight import Flight, FlightSpec

    names = ("realtime_misses_vs_cyclictest", "realtime_lateness_vs_cyclictest")
    ref = "cyclictest, same CPU, priority and period (rt-tests)"
    if path() is None:
        return [row(n, u, None, ref, None, INSTALL + ": not measured")
                for n, u in zip(names, ("ticks", "us"))]
    d = duration_s / rounds
    late, comp, misses, ticks, plant_misses, plant_p99, hists, loads = [], [], 0, 0, 0, [], [], []
    for r in range(rounds):
        s = Flight(
            FlightSpec(out=work / f"vs-cyclictest-{r}", mode="realtime", duration_s=d, quiet=True)
        ).fly()
        fsw = read_table(log_path(work / f"vs-cyclictest-{r}", "fsw"))
        late.append(fsw.column("wake_lateness_us").to_numpy())
        comp.append(fsw.column("tick_compute_us").to_numpy())
        misses, ticks = misses + s["deadline_misses"], ticks + s["ticks"]
        plant_misses += s["plant_loop"]["deadline_misses"] or 0
        plant_p99.append(s["plant_loop"]["tick_compute_us"]["p99"] or 0.0)
        sched, sched_plant = s["sched"], s["sched_plant"]
        threads = [((sched["cpus"] or [os.cpu_count() - 1])[0], sched["priority"] or 80),
                   ((sched_plant["cpus"] or [0])[0], sched_plant["priority"] or 70)]
        loads.append(os.getloadavg()[0])
        try:
            hists.append(measure(threads, round(1e6 / s["rate_hz"]), d))
        except (RuntimeError, OSError, subprocess.SubprocessError) as exc:
            return [
                row(n, u, None, ref, None, f"cyclictest failed: {exc}")
                for n, u in zip(names, ("ticks", "us"))
            ]
        loads.append(os.getloadavg()[0])
    late, comp = (np.concatenate(a) for a in (late, comp))
    late, comp = late[np.isfinite(late)], comp[np.isfinite(comp)]
    period_us = 1e6 / s["rate_hz"]
    fsw_h, plant_h = (pooled([h[i] for h in hists]) for i in (0, 1))
    c99 = float(np.percentile(comp, 99))
    p_c99 = float(np.median(plant_p99))
    fsw_late = fsw_h.later_than(period_us - c99)
    lat999 = float(np.percentile(late, 99.9))
    common = (
        f"{rounds} x ({d:g} s flight, {d:g} s cyclictest) interleaved; FSW on CPU {fsw_h.cpu} "
        f"SCHED_FIFO {fsw_h.priority} ({sched['policy']}), plant on CPU {plant_h.cpu} at {plant_h.priority}; "
        f"load {min(loads):.1f}-{max(loads):.1f}"
    )
    return [
        row(
            names[0],
            "ticks",
            float(misses),
            f"{ref}: wake-ups later than period - tick p99",
            float(fsw_late),
            f"FSW {misses} misses in {ticks} ticks, tick compute p99 {c99:.0f} us: cyclictest {fsw_late} of "
            f"{fsw_h.total} wake-ups later than {period_us - c99:.0f} us; plant {plant_misses} misses, "
            f"cyclictest on its CPU {plant_h.later_than(period_us - p_c99)} of {plant_h.total} later than "
            f"{period_us - p_c99:.0f} us; {common}",
        ),
        row(
            names[1],
            "us",
            lat999,
            f"{ref}: wake-up latency p99.9",
            fsw_h.percentile(99.9),
            f"FSW lateness p50 {np.percentile(late, 50):.1f}, p99 {np.percentile(late, 99):.1f}, max "
            f"{late.max():.0f} us; cyclictest p50 {fsw_h.percentile(50):g}, p99 {fsw_h.percentile(99):g}, "
            "max "
            f"{fsw_h.max_us} us (1 us bins); {common}",
        ),
    ]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.cyclictest",
                                description="hmw bench's two rows of the realtime flight against cyclictest")
    p.add_argument(
        "--duration", type=float, default=60.0, help="seconds of flight (and of cyclictest) in all"
    )
    p.add_argument("--rounds", type=int, default=3, help="flights, each followed by cyclictest as long")
    a = p.parse_args(argv)
    for r in vs_cyclictest(a.duration, a.rounds, Path(tempfile.mkdtemp(prefix="hmw-vs-cyclictest-"))):
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
