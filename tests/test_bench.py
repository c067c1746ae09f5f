"""hmw bench: rows have the documented shape, and the cheap stages measure real work."""

import math
import re
import time

from tools.studies.bench import _row, bench_codecs, bench_steps

REQUIRED = {"name", "unit", "project", "reference_name", "reference", "ratio"}


def test_row_ratio_is_project_over_reference():
    r = _row("x", "us", 3.0, "ref", 1.5)
    assert REQUIRED <= set(r) and r["ratio"] == 2.0
    assert _row("x", "us", 3.0, "ref", None)["ratio"] is None


def test_step_and_codec_rows():
    rows = {r["name"]: r for r in bench_steps(500) + bench_codecs(300)}
    for name in ("control_step", "plant_step", "encode_vs_cantools", "decode_vs_cantools"):
        r = rows[name]
        assert REQUIRED <= set(r)
        assert r["project"] > 0 and r["reference"] > 0
        assert math.isclose(r["ratio"], r["project"] / r["reference"])
    # the compiled limit is below the call from Python, which pays numba's dispatch
    assert rows["control_step"]["reference"] < rows["control_step"]["project"]
    assert rows["plant_step"]["reference"] < rows["plant_step"]["project"]


def test_soak_growth_is_the_slope_after_the_first_minute():
    import numpy as np

    from tools.studies.soak import WARM_UP_S, growth_per_hour

    t = np.arange(0.0, 1800.0, 5.0)
    mb = np.where(t < WARM_UP_S, 100.0 + t, 200.0 + 10.0 * t / 3600.0)   # warm-up jump, then 10 MB/h
    assert math.isclose(growth_per_hour(t, mb), 10.0, rel_tol=1e-9)
    assert growth_per_hour(t[:10], mb[:10]) is None                      # nothing after the first minute


def test_a_soak_held_up_by_a_loaded_machine_goes_on_and_a_still_flight_stops_it():
    """A 30-minute soak stopped itself at 5.7 minutes, the flight running: its sampler, held
    up 155 s, took its missed samples back to back, each seeing the same simulated time."""
    from tools.studies.soak import SAMPLE_S, STALLED_SAMPLES, SimWatch, next_period

    watch = SimWatch()
    assert not any(watch.stalled(t, 2.0 * t) for t in (0.0, 5.0, 10.0, 185.0))  # held up, flight on
    assert not any(watch.stalled(185.0 + dt, 370.0) for dt in (0.01, 0.02, 0.03, 0.04))
    assert next_period(37, 340.0) == 68            # the next period to come, not period 38 at once
    assert next_period(37, 184.0) == 38
    limit = STALLED_SAMPLES * SAMPLE_S
    assert not watch.stalled(185.0 + limit - 0.1, 370.0) and watch.stalled(185.0 + limit, 370.0)


def test_realtime_soak_reports_each_nodes_lateness_over_the_whole_flight(tmp_path):
    """A realtime soak's soak.json ``realtime``: per node its misses and lateness (the
    window's percentiles, the whole flight's from the histogram as the upper edge of the
    percentile's bin), the sensor-to-actuator max over the flight and the frames lost."""
    import json

    from link.runtime.executive import HIST_EDGES_US
    from tools.studies.soak import hist_percentile, report

    edges = [float(e) for e in HIST_EDGES_US[:-1]]        # 1 us bins to 100 us, then 100 us
    counts = [0] * len(edges)
    counts[3], counts[150], counts[-1] = 998, 1, 1          # 998 ticks 3-4 us late, one 5 ms, one > 9.9 ms
    assert hist_percentile(edges, counts, 50) == 4.0
    assert hist_percentile(edges, counts, 99.9) == edges[151]
    assert hist_percentile(edges, counts, 100) == edges[-1]  # the open bin: its lower edge
    assert hist_percentile(edges, [0] * len(edges), 50) is None

    lat = {"p50": 3.2, "p99": 3.9, "p999": 5000.0, "max": 12000.0}
    rec = {"ticks": 1000, "deadline_misses": 2, "overruns": 1, "wake_lateness_us": lat,
           "percentile_window_ticks": 1000, "wake_lateness_hist": {"edges_us": edges, "counts": counts}}
    (tmp_path / "fsw.json").write_text(json.dumps(rec))
    (tmp_path / "plant.json").write_text(json.dumps({**rec, "sensor_to_actuator_max_us": 1500.0}))
    summary = {"frames": {"dropped": 0, "invalid": 1, "reasons": {"fsw": {"lost": 2}, "plant": {"lost": 0}}},
               "commands_stale": 0, "commands_late": 4}
    r = report([], summary, tmp_path, 1.5, 0, "realtime")
    assert r["command"] == "hmw bench --soak 1.5 --soak-mode realtime" and r["mode"] == "realtime"
    fsw = r["realtime"]["fsw"]
    assert fsw["deadline_misses"] == 2 and fsw["lateness_us"] == lat
    assert fsw["flight_lateness_us"] == {"p50_at_most": 4.0, "p99_at_most": 4.0, "p999_at_most": edges[151]}
    assert r["realtime"]["sensor_to_actuator_max_us"] == 1500.0
    assert r["realtime"]["frames_lost"] == {"dropped": 0, "invalid": 1, "sequence_gaps": 2}
    assert "realtime" not in report([], summary, tmp_path, 1.5, 0)   # lockstep: no such part


def test_the_tick_floor_is_python_cans_calls_through_a_do_nothing_bus():
    """tools.studies.tick_floor: a can.BusABC over a datagram socket pair carries a frame
    (a new message or one reused), says None when nothing waits, and the floor rows put
    the frames' calls a tick makes against the tick's limit."""
    import socket

    import can

    from tools.studies.bench import _floor_row, bench_lockstep_ceiling
    from tools.studies.tick_floor import FloorBus, api_costs_us, tick_floor_us

    for reuse in (False, True):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        tx, rx = FloorBus(a), FloorBus(b, reuse=reuse)
        assert isinstance(tx, can.BusABC) and rx.recv(0.0) is None
        tx.send(can.Message(arbitration_id=0x123, is_extended_id=False, data=b"\x01\x02\x03"))
        got = rx.recv(0.0)
        assert got.arbitration_id == 0x123 and bytes(got.data[: got.dlc]) == b"\x01\x02\x03"
        assert (got is rx._msg) == reuse
        tx.shutdown()
        rx.shutdown()
    api = api_costs_us(300)
    assert all(api[k] > 0 for k in ("send", "recv", "recv_reused", "empty")) and api["dispatch"] >= 0
    costs = {"send": 2.0, "recv": 4.0, "recv_reused": 3.0, "empty": 2.5, "dispatch": 0.1}
    # per tick: 1 frame out to 2 receivers (one more sendto), 3.5 in at the reused message's cost
    assert math.isclose(tick_floor_us(costs, 1.2, 1.0, 3.5, 2), 2.0 + 1.2 + 3.5 * 3.0 + 2.5 + 0.1)
    r = _floor_row("fsw", 14.0, 7.0, costs)
    assert r["name"] == "fsw_tick_floor_vs_limit" and math.isclose(r["ratio"], 2.0)
    limit = {"reference_name": "limit RTF", "reference": 40.0,
             "parts_us": {"raw_round_trip": 15.0, "offline_compute": 10.0}}
    c = bench_lockstep_ceiling({"ticks": 1000, "frames": {"tx": 4000, "rx": 4000}}, limit, 300)
    assert REQUIRED <= set(c) and c["name"] == "lockstep_rtf_ceiling_vs_limit"
    assert c["project"] < 1e3 / 25.0  # below period / (round trip + compute): the calls add
    assert math.isclose(c["ratio"], c["project"] / 40.0)


def test_lockstep_rtf_is_put_against_the_limit_its_parts_imply():
    """lockstep_rtf_vs_limit: the flight's RTF over period / (raw Unix-socket round trip on
    lockstep's CPU + the offline loop's compute per tick), both measured in the call."""
    from tools.studies.bench import bench_lockstep_limit

    r = bench_lockstep_limit({"real_time_factor": 2.5}, 200, 1.0)
    assert REQUIRED <= set(r) and r["name"] == "lockstep_rtf_vs_limit" and r["project"] == 2.5
    assert r["reference"] > 1.0 and math.isclose(r["ratio"], 2.5 / r["reference"])
    assert "raw round trip p50" in r["note"] and "offline compute" in r["note"]


_CYCLICTEST_OUT = """# /dev/cpu_dma_latency set to 0us
# Histogram
000000 000000
000003 000900
000004 000090
000800 000005
000900 000004
# Total: 000001000
# Min Latencies: 00003
# Avg Latencies: 00004
# Max Latencies: 12000
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00517
"""


def test_cyclictest_histogram_is_read_and_counted():
    from tools.studies.cyclictest import HIST_MAX_US, parse, pooled

    h = parse(_CYCLICTEST_OUT, 1, 80)
    assert h.total == 1000 and h.overflows == 1 and h.max_us == 12000
    assert (
        h.later_than(835.0) == 4 + 1
        and h.later_than(799.5) == 5 + 4 + 1
        and h.later_than(3) == 100
        and h.later_than(0) == 1000
    )
    assert (
        h.percentile(50) == 3.0
        and h.percentile(99) == 4.0
        and h.percentile(99.5) == 800.0
        and h.percentile(99.95) == HIST_MAX_US
    )
    two = pooled([h, h])
    assert two.total == 2000 and two.later_than(835.0) == 10 and two.percentile(99.5) == 800.0


def _not_installed(rows):
    assert [r["name"] for r in rows] == ["realtime_misses_vs_cyclictest", "realtime_lateness_vs_cyclictest"]
    for r in rows:
        assert REQUIRED <= set(r) and r["project"] is None and r["reference"] is None and r["ratio"] is None
        assert "not installed" in r["note"] and "rt-tests" in r["note"]


def test_without_cyclictest_the_rows_say_so(monkeypatch, tmp_path):
    from tools.studies import cyclictest
    from tools.studies.cyclictest import vs_cyclictest as bench_vs_cyclictest

    monkeypatch.setattr(cyclictest.shutil, "which", lambda name: None)
    t0 = time.monotonic()
    _not_installed(bench_vs_cyclictest(2.0, 1, tmp_path))
    assert time.monotonic() - t0 < 1.0 and not list(tmp_path.iterdir())    # nothing flown


def test_realtime_flight_against_cyclictest(tmp_path):
    """A short interleaved run (a 2 s realtime flight, then cyclictest as long on the FSW's
    and the plant's CPUs): the rows' structure, and bounds no machine that runs the
    flight misses. Without cyclictest (CI), the rows that say so."""
    from tools.studies import cyclictest
    from tools.studies.cyclictest import vs_cyclictest as bench_vs_cyclictest

    rows = bench_vs_cyclictest(2.0, 1, tmp_path)
    if cyclictest.path() is None:
        _not_installed(rows)
        return
    misses, lateness = rows
    assert [r["name"] for r in rows] == ["realtime_misses_vs_cyclictest", "realtime_lateness_vs_cyclictest"]
    assert all(REQUIRED <= set(r) for r in rows), rows
    if misses["project"] is None:                        # cyclictest refused (no root): said, not faked
        assert "cyclictest failed" in misses["note"] and lateness["project"] is None
        return
    m = re.search(r"FSW (\d+) misses in (\d+) ticks.*cyclictest (\d+) of (\d+) wake-ups later than (\d+) us",
                  misses["note"])
    assert m, misses["note"]
    n_miss, ticks, late, wakeups, threshold = map(int, m.groups())
    assert misses["project"] == n_miss and misses["reference"] == late <= wakeups
    assert ticks + n_miss >= 2001 and n_miss <= ticks // 10           # generous: a loaded 2-core machine
    assert 1000 <= wakeups <= 2100 and 0 < threshold < 1000         # 2 s at 1 ms; period less the tick's p99
    assert 0 <= lateness["project"] < 100_000 and 0 <= lateness["reference"] <= cyclictest.HIST_MAX_US
    assert lateness["ratio"] is None or math.isclose(
        lateness["ratio"], lateness["project"] / lateness["reference"]
    )


def test_the_planner_bench_sees_its_slices_as_the_law_spreads_them():
    """Held engaged at 1 kHz, FLT_MPC_LAT = 2 ms: every 10 ms one step builds the QP and the
    next two run its iterations (the rest fly the plan): the bench's kinds count exactly that."""
    from tools.studies.bench import _engaged_controller, _slices

    ctrl = _engaged_controller({})
    ts, kind = _slices(ctrl, 200)
    assert (ts > 0).all()
    assert int((kind == 1).sum()) == 20 and int((kind == 2).sum()) == 40
