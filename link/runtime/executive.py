"""The fixed-rate executive: one base tick, rate groups called in a fixed order, and the
loop's accounting.

Like F Prime's rate groups and PX4's work queue, the executive owns time and the
components own work: a rate group is a callable run every ``divider`` base ticks, in the
order of the list it was wired in (each node wires its own, in one place). Both nodes
stand on it (link.runtime.node), so both summaries carry the same accounting.

Time source:
- realtime: absolute deadlines ``epoch + k * period + phase`` on the monotonic clock,
  sleep-then-spin wake-up (link.runtime.rt.wait_until). A tick that starts after its successor's
  deadline is a slip: the skipped deadlines are counted as deadline misses and the loop
  resumes on the original phase (no drift). A tick whose work ends after the next
  deadline is an overrun. A node that must run every tick (the plant: its physics cannot
  skip a period) is built with ``catch_up=True``: a late tick runs at once, the ones behind
  it back to back until the loop is on time again, and each tick that started after its
  successor's deadline counts as a deadline miss.
- lockstep: ``wait_tick`` blocks until the next tick may run (the FSW: the plant announced
  it; the plant, the lockstep clock: the command of the last one came); the tick is the
  clock, there are no deadlines to miss, and compute time is still measured.

The groups due at each tick come from a schedule precomputed over the hyperperiod (the
dividers' least common multiple: ``rate_schedule``), in wiring order: a tick looks its
tuple up instead of testing every group's divider.

Tick compute is the time the groups of a tick took, less the time a group declared it
waited for input (``io_wait_ns``: the control group's wait for its sensor sample).

Accounting, preallocated for ``capacity`` ticks (beyond it the per-tick arrays wrap and
the histogram keeps counting): wake-up lateness and tick compute per tick, a wake-up
lateness histogram, ticks, misses and overruns; and each rate group's CPU budget, as F
Prime's rate groups and PX4's perf counters keep it: the compute of each call (its I/O
wait excluded) in a preallocated array of the group's last calls of the window, its sum
and maximum over the whole flight. ``stats()["groups"]`` gives per group its period
(divider / rate), mean (whole flight), p99 (the window) and max compute, and their
shares of that period: the group's CPU budget.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from link.runtime.rt import DEFAULT_SPIN_NS, wait_until

# Wake-up lateness histogram: 1 us bins to 100 us, then 100 us bins to 10 ms, then overflow.
HIST_EDGES_US = np.concatenate([np.arange(0, 100, 1.0), np.arange(100, 10_000, 100.0), [np.inf]])


def percentiles_us(ns: np.ndarray) -> dict:
    """p50, p99 and max of durations in nanoseconds, in microseconds (None when empty)."""
    if ns.size == 0:
        return {"p50": None, "p99": None, "max": None}
    us = ns * 1e-3
    p50, p99 = np.percentile(us, (50, 99))
    return {"p50": round(float(p50), 2), "p99": round(float(p99), 2), "max": round(float(us.max()), 2)}


@dataclass
class RateGroup:
    name: str
    divider: int                 # runs when tick % divider == 0
    run: Callable[[int], None]   # called with the tick number
    calls: int = 0
    errors: int = 0              # calls that raised (the first is reported through on_error)
    # CPU budget (the executive's accounting; compute excludes the group's declared I/O wait)
    compute_ns: np.ndarray | None = None   # the last calls' compute, ns (a window, wraps)
    sum_ns: int = 0              # over the whole flight
    max_ns: int = 0
    last_ns: int = 0             # the last call's compute ...
    last_tick: int = -1          # ... and its tick


def group_budget(g: RateGroup, period_ns: int) -> dict:
    """One rate group's CPU budget: its period (divider base periods), mean compute over the
    flight, p99 over its window of calls, max over the flight (us), and each as a share of
    the period (1.0: the whole period)."""
    period_us = g.divider * period_ns * 1e-3
    n = min(g.calls, g.compute_ns.size) if g.compute_ns is not None else 0
    if n == 0:
        comp = {"mean": None, "p99": None, "max": None}
    else:
        comp = {"mean": round(g.sum_ns / g.calls * 1e-3, 3),
                "p99": round(float(np.percentile(g.compute_ns[:n], 99)) * 1e-3, 3),
                "max": round(g.max_ns * 1e-3, 3)}
    return {"divider": g.divider, "period_us": round(period_us, 3), "calls": g.calls, "errors": g.errors,
            "compute_us": comp,
            "share": {k: (round(v / period_us, 9) if v is not None else None) for k, v in comp.items()}}


def rate_schedule(groups: list[RateGroup]) -> tuple[int, tuple | None]:
    """The rate groups' dispatch, precomputed: over the hyperperiod (the dividers' least
    common multiple, in ticks), the tuple of the groups due at each tick in wiring order
    (one tuple per distinct set, shared). None past MAX_SCHEDULE_TICKS (dividers with a
    huge common multiple): the executive then tests each group's divider every tick."""
    hyper = math.lcm(*(g.divider for g in groups)) if groups else 1
    if hyper > MAX_SCHEDULE_TICKS:
        return hyper, None
    shared: dict[tuple, tuple] = {}
    due = [tuple(g for g in groups if k % g.divider == 0) for k in range(hyper)]
    return hyper, tuple(shared.setdefault(tuple(id(g) for g in d), d) for d in due)


MAX_SCHEDULE_TICKS = 100_000   # a precomputed dispatch up to this hyperperiod (0.8 MB of references)


class Executive:
    def __init__(self, rate_hz: float, groups: list[RateGroup], capacity: int,
                 phase_ns: int = 0, spin_ns: int = DEFAULT_SPIN_NS, catch_up: bool = False):
        if any(g.divider < 1 for g in groups):
            raise ValueError("rate group dividers must be >= 1")
        self.rate_hz = rate_hz
        self.period_ns = round(1e9 / rate_hz)
        self.groups = list(groups)
        self.phase_ns = phase_ns
        self.spin_ns = spin_ns
        self.catch_up = catch_up
        self.capacity = max(1, capacity)
        for g in self.groups:            # each group's window: its calls in `capacity` ticks
            g.compute_ns = np.zeros(-(-self.capacity // g.divider), dtype=np.int64)
            g.compute_ns.fill(0)         # pages touched now
        self.lateness_ns = np.zeros(self.capacity, dtype=np.int64)
        self.compute_ns = np.zeros(self.capacity, dtype=np.int64)
        self.lateness_ns.fill(0)         # pages touched now: memory flat as the flight goes
        self.compute_ns.fill(0)
        self.max_lateness_ns = 0         # over the whole flight (the arrays: the last capacity ticks)
        self.max_compute_ns = 0
        self.sum_compute_ns = 0          # over the whole flight (the mean)
        self.hist = np.zeros(HIST_EDGES_US.size - 1, dtype=np.int64)
        self.ticks = 0
        self.deadline_misses = 0
        self.overruns = 0
        self.tick = 0
        self.io_wait_ns = 0              # time a group of this tick spent waiting for input
        self.stop_requested = False
        self.on_error: Callable[[RateGroup, Exception], None] | None = None
        self.on_tick_done: Callable[[int, int, int], None] | None = None   # (tick, lateness, compute) ns
        self.on_slip: Callable[[int, int], None] | None = None             # (tick, deadlines skipped)
        self.slow_tick_ns = 0            # test hook: extra busy time injected in one tick
        self.slow_tick_at = -1
        self.hyperperiod, self.schedule = rate_schedule(self.groups)

    # --- one tick ---------------------------------------------------------------------
    def _run_groups(self, k: int) -> None:
        clock = time.monotonic_ns
        t = clock()
        sched = self.schedule
        for g in sched[k % self.hyperperiod] if sched is not None else self.groups:
            if sched is not None or k % g.divider == 0:
                waited = self.io_wait_ns
                try:
                    g.run(k)
                except Exception as exc:   # noqa: BLE001 - a fault of one group never stops the loop
                    if g.errors == 0 and self.on_error is not None:
                        self.on_error(g, exc)
                    g.errors += 1
                t_end = clock()
                ns = t_end - t - (self.io_wait_ns - waited)
                t = t_end
                g.compute_ns[g.calls % g.compute_ns.size] = ns
                g.sum_ns += ns
                if ns > g.max_ns:
                    g.max_ns = ns
                g.last_ns, g.last_tick = ns, k
                g.calls += 1
        if k == self.slow_tick_at:
            t_end = time.monotonic_ns() + self.slow_tick_ns
            while time.monotonic_ns() < t_end:
                pass

    def _account(self, lateness_ns: int, compute_ns: int) -> None:
        if self.on_tick_done is not None:
            self.on_tick_done(self.tick, lateness_ns, compute_ns)
        i = self.ticks % self.capacity
        self.lateness_ns[i] = lateness_ns
        self.compute_ns[i] = compute_ns
        if lateness_ns > self.max_lateness_ns:
            self.max_lateness_ns = lateness_ns
        if compute_ns > self.max_compute_ns:
            self.max_compute_ns = compute_ns
        self.sum_compute_ns += compute_ns
        us = lateness_ns * 1e-3
        b = int(us) if us < 100 else (100 + int((us - 100) // 100) if us < 10_000 else self.hist.size - 1)
        self.hist[max(0, min(b, self.hist.size - 1))] += 1
        self.ticks += 1

    # --- loops ------------------------------------------------------------------------
    def run_realtime(self, epoch_ns: int, n_ticks: int) -> bool:
        """Tick at epoch + k * period + phase through tick n_ticks - 1, or until stop().
        True if the loop reached its end (missed deadlines included)."""
        period = self.period_ns
        k = 0
        while k < n_ticks and not self.stop_requested:
            deadline = epoch_ns + k * period + self.phase_ns
            woke = wait_until(deadline, self.spin_ns)
            late = woke - deadline
            if late >= period and self.catch_up:   # late: run it now, count the miss
                self.deadline_misses += 1
                if self.on_slip is not None and (
                    self.ticks == 0 or self.lateness_ns[(self.ticks - 1) % self.capacity] < period
                ):
                    self.on_slip(k, 0)       # once per episode of lateness
            elif late >= period:             # slipped: skip the deadlines already past (none beyond the last)
                skipped = min(late // period, n_ticks - k)
                self.deadline_misses += skipped
                if self.on_slip is not None:
                    self.on_slip(k, skipped)
                k += skipped
                if k >= n_ticks:
                    break
                deadline += skipped * period
                late = woke - deadline
            self.tick = k
            self.io_wait_ns = 0
            self._run_groups(k)
            done = time.monotonic_ns()
            if done > deadline + period:
                self.overruns += 1
            self._account(late, done - woke - self.io_wait_ns)
            k += 1
        return k >= n_ticks and not self.stop_requested

    def run_lockstep(self, wait_tick: Callable[[], int | None], n_ticks: int) -> bool:
        """Run each tick the plant announces (wait_tick returns it, or None to stop).
        True if n_ticks ticks ran."""
        while self.ticks < n_ticks and not self.stop_requested:
            k = wait_tick()
            if k is None:
                break
            woke = time.monotonic_ns()
            self.tick = k
            self.io_wait_ns = 0
            self._run_groups(k)
            self._account(0, time.monotonic_ns() - woke - self.io_wait_ns)
        return self.ticks >= n_ticks and not self.stop_requested

    def stop(self) -> None:
        self.stop_requested = True

    # --- results ----------------------------------------------------------------------
    def stats(self) -> dict:
        n = min(self.ticks, self.capacity)
        lat = self.lateness_ns[:n] * 1e-3
        comp = self.compute_ns[:n] * 1e-3

        def pct(a, qs):
            if a.size == 0:
                return {k: None for k in qs}
            return {k: round(float(np.percentile(a, q)), 2) for k, q in qs.items()}

        return {
            "ticks": self.ticks, "deadline_misses": int(self.deadline_misses), "overruns": int(self.overruns),
            "wake_lateness_us": {**pct(lat, {"p50": 50, "p99": 99, "p999": 99.9}),
                                 "max": round(self.max_lateness_ns * 1e-3, 2) if n else None},
            "tick_compute_us": {**pct(comp, {"p50": 50, "p99": 99}),
                                "max": round(self.max_compute_ns * 1e-3, 2) if n else None,
                                "mean": round(self.sum_compute_ns / self.ticks * 1e-3, 2) if n else None},
            "percentile_window_ticks": n,
            "wake_lateness_hist": {"edges_us": [float(e) for e in HIST_EDGES_US[:-1]],
                                   "counts": [int(c) for c in self.hist]},
            "groups": {g.name: group_budget(g, self.period_ns) for g in self.groups},
        }
