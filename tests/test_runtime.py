"""The node runtime: bounded events, the plant's catch-up executive, the settings records."""

import json
import time
import tracemalloc

import pytest

from flightsw.settings import FswSettings
from link.errors import SettingsError
from link.runtime.events import EventLog
from link.runtime.executive import Executive, RateGroup
from plant_sim.settings import PlantSettings


def test_a_slip_storm_is_bounded_and_counted():
    log = EventLog(capacity=64, per_kind_per_s=10)
    for k in range(200):                      # warm: the kinds' entries exist
        log.admit("slip", k * 1e-3)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(200, 100_200):             # a slip every tick for 100 s of node time
        t = k * 1e-3
        if log.admit("slip", t):
            log.record(t, "slip", "x")
    grown = sum(
        s.size_diff for s in tracemalloc.take_snapshot().compare_to(before, "filename") if s.size_diff > 0
    )
    tracemalloc.stop()
    r = log.report()
    assert r["counts"]["slip"] == 100_200
    assert log.seq <= 10 * 101 and log.seq >= 10 * 99          # 10 a second, recorded
    assert r["suppressed"]["slip"] + log.seq + 10 == 100_200    # (10 admitted, not recorded, while warming)
    assert len(log.kept()) == 64 and r["overwritten"] == log.seq - 64
    assert grown < 64 * 1024, grown                           # the ring's slots, not the storm


def test_events_of_other_kinds_still_get_through_a_storm():
    log = EventLog(per_kind_per_s=5)
    for k in range(1000):
        log.add(k * 1e-3, "slip", "s")
    assert log.add(0.5, "mode", "failsafe")
    assert [e["kind"] for e in log.kept()].count("mode") == 1


def test_the_plants_executive_runs_every_tick_and_counts_the_late_ones():
    calls = []
    ex = Executive(1000.0, [RateGroup("step", 1, calls.append)], capacity=1000, catch_up=True)
    ex.slow_tick_at, ex.slow_tick_ns = 50, 5_000_000              # one tick takes 5 periods
    assert ex.run_realtime(time.monotonic_ns() + 5_000_000, 200)
    assert calls == list(range(200))                              # no period skipped
    assert ex.deadline_misses >= 3                                # the ones run back to back after it
    assert ex.stats()["deadline_misses"] == ex.deadline_misses      # (and any a busy machine adds)


def test_the_plants_catch_up_on_a_simulated_clock_counts_exactly_the_ticks_behind(monkeypatch):
    """Tick 50 takes 5 periods: 51-54 start after their successors' deadlines (4 misses),
    run back to back, and 55 is on time again."""
    from tests.simclock import SimClock

    clock = SimClock.installed(monkeypatch)
    calls = []
    ex = Executive(1000.0, [RateGroup("step", 1, calls.append)], capacity=1000, catch_up=True)
    ex.slow_tick_at, ex.slow_tick_ns = 50, 5_000_000
    assert ex.run_realtime(clock.now + 5_000_000, 200)
    assert calls == list(range(200)) and ex.deadline_misses == 4
    assert ex.lateness_ns[55:].max() < 20_000


def test_settings_records_round_trip_through_one_file(tmp_path):
    s = FswSettings(
        out=tmp_path, duration_s=3.0, law="paper", params={"FLT_K1": 5.0}, inject=["fsw:kill@2s"]
    ).check()
    path = s.save(tmp_path / "fsw.settings.json")
    assert FswSettings.load(path) == s
    p = PlantSettings(out=tmp_path, seed=7, uncertainty=-0.2).check()
    assert PlantSettings.load(p.save(tmp_path / "plant.settings.json")) == p


BAD_SETTINGS = [
    ("rate_hz", 3000.0),
    ("mode", "fast"),
    ("duration_s", -1.0),
    ("law", "magic"),
    ("sysid", 0),
    ("phase_us", 5000.0),
    ("spin_us", 2000.0),
    ("mavlink", "udpout:10.0.0.1:14550"),
    ("case", "nine"),
]


@pytest.mark.parametrize("field, value", BAD_SETTINGS)
def test_a_bad_setting_is_named(tmp_path, field, value):
    s = FswSettings(out=tmp_path)
    setattr(s, field, value)
    with pytest.raises(Exception) as e:
        s.check()
    assert field.split("_")[0] in str(e.value) or "mavlink" in str(e.value), str(e.value)


def test_a_hand_edited_settings_file_is_checked(tmp_path):
    f = tmp_path / "plant.settings.json"
    f.write_text(json.dumps({"seed": 1, "servo_wn_rad_s": -5}))
    with pytest.raises(SettingsError, match="servo_wn_rad_s"):
        PlantSettings.load(f)
    f.write_text(json.dumps({"warp": 9}))
    with pytest.raises(SettingsError, match="warp"):
        PlantSettings.load(f)


@pytest.mark.parametrize("field, value", [("command_max_age_periods", 0.5), ("command_max_age_periods", True),
                                          ("bus_log_required", "yes")])
def test_a_bad_plant_setting_is_named(tmp_path, field, value):
    s = PlantSettings(out=tmp_path)
    setattr(s, field, value)
    with pytest.raises(SettingsError, match=field):
        s.check()


def test_the_command_gate_refuses_a_late_command_and_counts_it():
    """A command is taken only within max_age of its sample's instant (plant_sim.commands);
    the sample-to-actuator time of each one taken is kept, a refused one is counted."""
    from plant_sim.commands import CommandGate

    gate = CommandGate(1000.0, 3.0, window=16)
    gate.epoch_ns = time.monotonic_ns() - 10_000_000          # tick 10 is now
    assert gate.take(10, 9)                                    # the sample of tick 9: 1 ms ago
    assert 0.99e3 <= gate.last_s2a_us < 3e3 and gate.last_age == 1.0 and gate.late == 0
    assert not gate.take(10, 5)                                # 5 ms old: refused, and late
    assert gate.stale == 1 and gate.late == 1 and gate.n == 1
    gate.epoch_ns = time.monotonic_ns() - 4106_000_000       # past the 12-bit wrap: tick 4106 is now
    assert gate.take(4106, 4105 % 4096) and gate.last_age == 1.0 and 0.99e3 <= gate.last_s2a_us < 3e3
    r = gate.report()
    assert r["commands_stale"] == 1 and r["command_max_age_us"] == 3000.0
    assert r["sensor_to_actuator_us"]["max"] <= 3000.0


def test_a_realtime_flight_reports_the_plants_loop_like_the_fsws(tmp_path):
    from tools.system.flight import Flight, FlightSpec

    s = Flight(FlightSpec(out=tmp_path, mode="realtime", duration_s=1.0, quiet=True, rerun="off",
                          fsw={"mavlink": "off"})).fly()
    assert s["completed"], s["events"]
    p = s["plant_loop"]
    assert p["ticks"] == 1001 and p["deadline_misses"] >= 0 and p["wake_lateness_us"]["p50"] is not None
    assert set(p["wake_lateness_us"]) == set(s["wake_lateness_us"]) and set(p["tick_compute_us"]) == set(
        s["tick_compute_us"]
    )
    for node in ("fsw", "plant"):
        rec = json.loads((tmp_path / f"{node}.settings.json").read_text())
        assert rec["mode"] == "realtime" and rec["rate_hz"] == 1000.0       # one record per node, one file


def test_the_topology_places_and_prioritises_and_names_a_bad_entry(tmp_path):
    """link/data/topology.toml: the bus and the two nodes come first on a busy machine
    (negative nice), their helpers do not; a bad value is named."""
    from link.errors import DataFileError
    from tools.system.topology import TOPOLOGY_FILE, load_topology

    t = load_topology()
    assert t.interface == "hmw_ipc" and t.bus_log == "can.log"
    assert all(t[n].nice < 0 for n in ("hub", "plant", "fsw", "record"))
    assert t["fsw"].realtime_priority("realtime", True) > t["plant"].realtime_priority("realtime", True) > 0
    assert t["fsw"].realtime_priority("lockstep", True) is None
    bad = tmp_path / "topology.toml"
    bad.write_text(TOPOLOGY_FILE.read_text().replace("nice = -10", "nice = -30", 1))
    with pytest.raises(DataFileError, match="process.hub.nice"):
        load_topology(bad)


def test_a_helper_goes_back_to_the_launchers_niceness():
    """become_background: a node's helper (telemetry, log writer) runs at the niceness of
    `hmw run` (HMW_BASE_NICE), never below the one it has; in a child 3 above ours."""
    import os
    import subprocess
    import sys

    code = ("import os; os.nice(3); from link.runtime.rt import become_background; "
            "become_background(); print(os.getpriority(os.PRIO_PROCESS, 0))")
    ours = os.getpriority(os.PRIO_PROCESS, 0)
    for base in (ours + 5, ours + 1):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                             env={**os.environ, "HMW_BASE_NICE": str(base)})
        assert out.returncode == 0, out.stderr
        assert int(out.stdout) == max(base, ours + 3)


def test_a_helper_process_given_a_bad_settings_file_names_the_field_and_exits_2(tmp_path):
    """The log writer and the telemetry take one argument, --settings FILE (link.records)."""
    import json
    import subprocess
    import sys

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"ring": "r", "out": str(tmp_path / "x.csv")}))
    r = subprocess.run([sys.executable, "-m", "link.runtime.logstream", "--settings", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "out: expected a .arrows file" in r.stdout, (r.stdout, r.stderr)
    bad.write_text(json.dumps({"out": str(tmp_path), "url": "udpout:10.0.0.1:14550", "rate_hz": 1000.0}))
    r = subprocess.run([sys.executable, "-m", "flightsw.telemetry", "--settings", str(bad)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "url: the ground station must be on 127.0.0.1" in r.stdout, r.stdout
