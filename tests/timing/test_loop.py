"""The executive holds its rate, counts slips, recovers its phase, runs its rate groups
at their divided rates and in their order; a realtime flight meets the timing figures
(generous bounds by default, the issue's figures with --timing=strict)."""

import time

import numpy as np

from link.runtime.executive import Executive, RateGroup
from tests.simclock import SimClock
from tools.system.flight import Flight, FlightSpec


def _executive(calls, dividers=(1,), capacity=10_000):
    groups = [RateGroup(f"g{d}", d, (lambda k, d=d: calls.append((k, d)))) for d in dividers]
    return Executive(1000.0, groups, capacity=capacity)


def test_loop_holds_its_rate(bounds):
    calls = []
    ex = _executive(calls)
    n = 2000
    epoch = time.monotonic_ns() + 5_000_000
    assert ex.run_realtime(epoch, n)
    elapsed = (time.monotonic_ns() - epoch) * 1e-9
    assert ex.ticks + ex.deadline_misses == n               # every deadline ran or was counted
    assert abs(elapsed - n * 1e-3) < bounds["loop_elapsed_tol_s"]
    late = ex.lateness_ns[:ex.ticks] * 1e-3
    assert np.percentile(late, 99) < bounds["loop_lateness_p99_us"]


def test_rate_groups_run_divided_and_in_order():
    calls = []
    ex = _executive(calls, dividers=(1, 10, 100))
    ticks = iter(range(1000))
    assert ex.run_lockstep(lambda: next(ticks, None), 1000)
    counts = {d: sum(1 for _, dd in calls if dd == d) for d in (1, 10, 100)}
    assert counts == {1: 1000, 10: 100, 100: 10}
    assert all(k % d == 0 for k, d in calls)
    for k in (0, 100, 500):                                  # within a tick: the wiring order
        assert [d for kk, d in calls if kk == k] == [1, 10, 100]
    assert ex.stats()["groups"]["g10"]["calls"] == 100


def _slow_from(first: int, work_ns: int, calls: list, slow: list):
    """A rate group whose first call from tick `first` on busy-waits work_ns."""
    def work(k):
        calls.append(k)
        if k >= first and not slow:
            slow.append(k)
            t_end = time.monotonic_ns() + work_ns
            while time.monotonic_ns() < t_end:
                pass
    return RateGroup("g1", 1, work)


def test_slow_tick_is_a_slip_and_the_phase_recovers_on_a_simulated_clock(monkeypatch):
    """The slip's arithmetic, exactly: tick 300 ends 3.5 ms after its deadline, so 301
    and 302 are skipped and counted, 303 runs 0.5 ms late on the original grid."""
    clock = SimClock.installed(monkeypatch)
    calls, slips = [], []
    ex = _executive(calls)
    ex.on_slip = lambda k, skipped: slips.append((k, skipped))
    ex.slow_tick_at, ex.slow_tick_ns = 300, 3_500_000
    n, epoch = 1000, clock.now + 5_000_000
    assert ex.run_realtime(epoch, n)
    ran = [k for k, _ in calls]
    assert ran == [k for k in range(n) if k not in (301, 302)]
    assert slips == [(301, 2)] and ex.deadline_misses == 2 and ex.overruns == 1
    late_303_us = ex.lateness_ns[301] * 1e-3               # ticks 0-300 ran, then 303
    assert 500 <= late_303_us < 520                        # 3.5 ms - 3 periods, plus the clock's reads
    assert ex.lateness_ns[302:ex.ticks].max() < 20_000      # every later tick on the grid again
    assert clock.now - epoch < n * 1_000_000 + 100_000      # no drift: the loop ends on the grid


def test_slow_tick_is_a_slip_and_the_phase_recovers(bounds):
    """The same on the machine's clock. A loaded machine may skip a deadline anywhere (the
    slow tick's own included) or take the CPU away right after it: what must hold on any
    machine is that the slow tick's slip skips at least the two deadlines its work covered,
    counts them, and resumes on the original grid; the exact figures are the test above."""
    calls, slips, slow = [], [], []
    ex = Executive(1000.0, [_slow_from(300, 3_500_000, calls, slow)], capacity=10_000)
    ex.on_slip = lambda k, skipped: slips.append((k, skipped))
    n = 1000
    epoch = time.monotonic_ns() + 5_000_000
    assert ex.run_realtime(epoch, n)
    elapsed = (time.monotonic_ns() - epoch) * 1e-9
    assert ex.deadline_misses >= 2 and ex.overruns >= 1
    assert ex.ticks + ex.deadline_misses == n
    assert calls == sorted(set(calls))
    ks, slip = slow[0], dict(slips)
    assert slip.get(ks + 1, 0) >= 2                          # the slow tick's slip, seen next tick
    assert calls[calls.index(ks) + 1] == ks + 1 + slip[ks + 1]   # resumed right after the skipped
    assert sum(slip.values()) == ex.deadline_misses          # every miss is a counted slip
    assert set(range(n)) - set(calls) == {k + i for k, s in slips for i in range(s)}
    assert abs(elapsed - n * 1e-3) < bounds["loop_elapsed_tol_s"]    # no drift: the original grid
    # the ticks that ran after the slip, each measured against its deadline on the original
    # grid (a starved loop may have run few of them, never none: the last deadlines are 700 on)
    after = ex.lateness_ns[calls.index(ks) + 1:ex.ticks] * 1e-3
    assert after.size > 0 and np.median(after) < bounds["recovered_lateness_us"]


def test_a_slip_past_the_last_tick_counts_only_the_deadlines_of_the_flight():
    """A slow tick near the end: the deadlines it makes miss stop at the flight's last one
    (a slip of 5 periods there used to count 5, ticks + misses > n). Whichever tick from
    n - 50 on runs first (a loaded machine may skip many: under cpu-hog and a load of 20 all
    of the last 3 were skipped once), 60 ms of work covers the rest and 10 periods more."""
    calls, slow = [], []
    n = 300
    ex = Executive(1000.0, [_slow_from(n - 50, 60_000_000, calls, slow)], capacity=10_000)
    assert ex.run_realtime(time.monotonic_ns() + 5_000_000, n)
    assert ex.ticks + ex.deadline_misses == n                # not n + 3
    assert slow and calls[-1] == slow[0]                     # nothing ran after the slow tick


def test_group_that_raises_is_counted_and_the_loop_goes_on():
    errors = []
    boom = RateGroup("boom", 2, lambda k: 1 / 0)
    ex = Executive(1000.0, [boom], capacity=100)
    ex.on_error = lambda g, exc: errors.append((g.name, type(exc).__name__))
    ticks = iter(range(100))
    assert ex.run_lockstep(lambda: next(ticks, None), 100)
    assert boom.errors == 50 and errors == [("boom", "ZeroDivisionError")]


def test_realtime_flight_timing(bounds, tmp_path):
    """The issue's realtime figures (strict), or bounds no healthy machine misses."""
    d = bounds["flight_s"]
    s = Flight(FlightSpec(out=tmp_path, mode="realtime", duration_s=d, quiet=True)).fly()
    assert s["completed"], s["events"]
    assert s["ticks"] + s["deadline_misses"] >= int(d * 1000) + 1
    assert s["deadline_misses"] <= bounds["misses_per_s"] * d
    assert s["wake_lateness_us"]["p999"] <= bounds["lateness_p999_us"]
    s2a = s["sensor_to_actuator_us"]           # the sample's instant to the plant taking its command
    assert 0 < s2a["p50"] <= s2a["max"] <= s["command_max_age_us"] == 3000.0  # never acted on late
    assert s["commands_stale"] <= bounds["stale_per_s"] * d  # ... refused and counted instead
    assert 0 < s["sensor_to_command_us"]["p99"] <= bounds["s2c_p99_us"]
    assert s["tick_compute_us"]["p99"] <= bounds["compute_p99_us"]
    if bounds["level"] == "strict":
        assert s["sched"]["policy"] == "SCHED_FIFO"


def test_each_group_has_its_cpu_budget_on_a_simulated_clock(monkeypatch):
    """Each group's compute, exactly: a group that takes 200 us every tick, one that takes
    300 us every 10th tick (and 5 ms once), one that waits 400 us for input (declared) and
    computes 50 us. Mean over the flight, p99 over the window, max, and the shares of each
    group's period (divider / rate); the ticks allocate nothing."""
    import tracemalloc

    clock = SimClock.installed(monkeypatch)

    def busy(ns):
        clock.now += ns - 1_000                  # the executive's read after the call adds 1 us

    def slow(k):
        busy(5_000_000 if k == 500 else 300_000)

    def waits(k):
        clock.now += 400_000
        ex.io_wait_ns += 400_000                 # declared: not compute
        busy(50_000)

    ex = Executive(1000.0, [RateGroup("fast", 1, lambda k: busy(200_000)), RateGroup("slow", 10, slow),
                            RateGroup("io", 1, waits)], capacity=1000)
    ticks = iter(range(10_000))
    assert ex.run_lockstep(lambda: next(ticks, None), 200)     # warm
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    assert ex.run_lockstep(lambda: next(ticks, None), 2000)
    grown = sum(
        d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename") if d.size_diff > 0
    )
    tracemalloc.stop()
    assert grown < 16 * 1024, grown  # per tick would be >= 1.8 ticks x 28 bytes x 1800
    g = ex.stats()["groups"]
    assert g["fast"]["calls"] == 2000 and g["slow"]["calls"] == 200 and g["io"]["calls"] == 2000
    assert g["fast"]["period_us"] == 1000.0 and g["slow"]["period_us"] == 10_000.0
    assert g["fast"]["compute_us"] == {"mean": 200.0, "p99": 200.0, "max": 200.0}
    assert g["io"]["compute_us"] == {"mean": 50.0, "p99": 50.0, "max": 50.0}
    slow_mean = (199 * 300.0 + 5000.0) / 200
    assert g["slow"]["compute_us"] == {"mean": slow_mean, "p99": 300.0, "max": 5000.0}
    assert g["slow"]["share"] == {"mean": slow_mean / 10_000, "p99": 0.03, "max": 0.5}
    assert g["fast"]["share"]["mean"] == 0.2 and g["io"]["share"]["max"] == 0.05
    assert ex.groups[1].compute_ns.size == 100  # the window: its calls in 1000 ticks
    tick = ex.stats()["tick_compute_us"]  # the tick: the groups, no wait, the clock's reads
    assert 250.0 + slow_mean / 10 <= tick["mean"] <= 250.0 + slow_mean / 10 + 3
