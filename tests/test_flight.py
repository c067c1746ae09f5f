"""Two-process flights, back to back: hub, plant and flight software as three processes.

Short flights (2 s simulated) of the flight law on the vehicle file's elevator servo;
bounds are generous where the machine's timing enters, exact where it does not (lockstep).
"""

import gc
import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import can
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from flightsw.app import FswNode
from flightsw.schema import F_DELTA_CMD, F_FAULT
from flightsw.settings import FswSettings
from link.runtime.logstream import log_path, read_array, read_table
from link.wire import signals
from link.wire.can_db import database
from link.wire.frames import TxFrame
from link.wire.hub import BoundedVirtualBus
from tools.system.flight import Flight, FlightSpec, flight_log
from tools.system.offline import RunSpec, run

DURATION = 2.0


def _fly(out: Path, **kw) -> dict:
    spec = FlightSpec(out=out, duration_s=DURATION, quiet=True, **kw)
    return Flight(spec).fly()


@pytest.fixture(scope="module")
def lockstep(tmp_path_factory):
    base = tmp_path_factory.mktemp("lockstep")
    return base, _fly(base / "a"), _fly(base / "b")


def test_lockstep_flight_completes_in_three_processes(lockstep):
    _, a, _ = lockstep
    assert a["completed"], a["events"]
    assert a["exit_codes"] == {"hub": 0, "plant": 0, "fsw": 0, "record": 0}
    pids = [a["pids"][n] for n in ("hub", "plant", "fsw")]
    assert len(set(pids)) == 3 and os.getpid() not in pids
    assert a["ticks"] == int(DURATION * 1000) + 1
    assert a["deadline_misses"] == 0 and a["frames"]["invalid"] == 0 and a["frames"]["dropped"] == 0
    assert a["real_time_factor"] > 0.3          # generous: the benchmark holds the real figure


def test_every_process_of_a_flight_takes_its_settings_as_one_file(lockstep):
    """The hub, both nodes, the recorder, the telemetry and both log writers: each started
    with ``--settings FILE`` alone, the file a record that loads back, checked."""
    from flightsw.settings import FswSettings, TelemetrySettings
    from link.runtime.logstream import LogWriterSettings
    from link.wire.hub_settings import HubSettings
    from plant_sim.settings import PlantSettings
    from tools.system.recorder_settings import RecorderSettings

    base, a, _ = lockstep
    out = base / "a"
    records = {"hub": HubSettings, "fsw": FswSettings, "plant": PlantSettings, "record": RecorderSettings,
               "telemetry": TelemetrySettings, "fsw_log": LogWriterSettings, "plant_log": LogWriterSettings}
    for name, cls in records.items():
        rec = cls.load(out / f"{name}.settings.json")
        assert getattr(rec, "out", out) in (out, out / f"{name.removesuffix('_log')}.arrows"), (name, rec)
    assert HubSettings.load(out / "hub.settings.json").sim_rate_hz == 1000.0
    assert a["exit_codes"]["record"] == 0 and (out / "telemetry.json").exists()


def test_plant_logs_each_sample_before_and_after_quantization(lockstep):
    """plant.arrows holds every sensor's sample before quantization and as sent: the first is
    the truth plus the sensor's noise, the second that rounded to the frame's LSB."""
    from plant_sim.dynamics import IALPHA
    from plant_sim.schema import TR_RAW, TR_SENT, TR_X
    from plant_sim.sensors import DEFAULT_NOISE, can_resolutions

    base, _, _ = lockstep
    truth = read_array(log_path(base / "a", "plant"))
    raw, sent = truth[:, TR_RAW], truth[:, TR_SENT]             # alpha, sampled every tick at 1 kHz
    sigma = DEFAULT_NOISE["alpha_rad"]
    assert np.std(raw - truth[:, TR_X + IALPHA]) == pytest.approx(sigma, rel=0.1)
    lsb = can_resolutions()[0]
    assert np.all(np.abs(sent - raw) <= lsb / 2 + 1e-12) and np.any(sent != raw)


def test_lockstep_frame_counts_match_the_rates(lockstep):
    base, a, _ = lockstep
    n = int(DURATION * 1000)
    fsw = json.loads((base / "a" / "fsw.json").read_text())["frames"]["per_frame"]
    assert fsw["PLANT_INERTIAL"] == fsw["PLANT_AIR_DATA"] == fsw["SIM_TICK"] == n + 1
    assert fsw["PLANT_ACTUATORS"] == n // 4 + 1
    plant = json.loads((base / "a" / "plant.json").read_text())["frames"]["per_frame"]
    assert plant["FSW_ELEVATOR_CMD"] == n and plant["FSW_MORPH_CMD"] == n // 10
    # every frame on the bus is in the log, decodable with the DBC
    db = database()
    msgs = list(can.LogReader(str(base / "a" / "can.log")))
    assert len(msgs) == a["frames"]["hub_routed"] == a["frames"]["tx"]
    assert all(db.decode_message(m.arbitration_id, m.data) for m in msgs[:2000])
    assert msgs[-1].timestamp == pytest.approx(DURATION)


def test_lockstep_reruns_are_byte_identical(lockstep):
    base, a, b = lockstep
    la, lb = ((base / r / "can.log").read_text().splitlines() for r in "ab")
    first = next((i for i, (x, y) in enumerate(zip(la, lb)) if x != y), None)
    assert la == lb, (
        f"{len(la)} / {len(lb)} lines; first difference at line {first}: "
        f"{la[first - 2 : first + 3] if first is not None else la[len(lb) :][:3] or lb[len(la) :][:3]} / "
        f"{lb[first - 2 : first + 3] if first is not None else ''}; "
        f"bus a {a['bus']['fsw']}, {a['bus']['plant']}; b {b['bus']['fsw']}, {b['bus']['plant']}"
    )
    assert a["metrics"] == b["metrics"]


def test_lockstep_agrees_with_the_offline_realistic_run(lockstep):
    _, a, _ = lockstep
    off = run(RunSpec(scenario=2, case="symmetric", controller="fixed-time", uncertainty=0.2,
                      realistic=True, duration_s=DURATION)).metrics
    assert a["metrics"]["rms_err_deg"] == pytest.approx(off["rms_err_deg"], rel=0.10)
    assert a["metrics"]["max_abs_err_deg"] == pytest.approx(off["max_abs_err_deg"], rel=0.25)


def test_flight_log_joins_the_two_nodes(lockstep):
    base, _, _ = lockstep
    log = flight_log(base / "a")                 # a named pyarrow Table, units in the field metadata
    from tools.system.schema import LOG_CHANNELS

    assert log.column_names == list(LOG_CHANNELS) and log.num_rows == int(DURATION * 1000)
    assert all(np.all(np.isfinite(c.to_numpy())) for c in log.columns)
    assert log.schema.field("alpha_rad").metadata == {b"unit": b"rad"}
    assert log.schema.field("m_sg_n_m").metadata == {b"unit": b"N m"}
    alpha_deg = np.degrees(log.column("alpha_rad").to_numpy())         # from 5 deg at the start, in radians
    assert alpha_deg[0] == pytest.approx(5.0, abs=0.01) and np.all(np.abs(alpha_deg) < 20.0)
    plant = read_table(log_path(base / "a", "plant"))                   # the truth log's names are dynamics'
    from plant_sim.dynamics import STATE_NAMES

    assert all(n in plant.column_names for n in STATE_NAMES) and "x_1" not in plant.column_names
    assert plant.schema.field("omega_z_rad_s").metadata == {b"unit": b"rad/s"}
    assert np.allclose(
        plant.column("alpha_rad").to_numpy()[: len(alpha_deg)],
        log.column("alpha_rad").to_numpy(),
        equal_nan=True,
    )


def test_each_rate_group_reports_its_cpu_budget(lockstep, capsys):
    """fsw.json and plant.json give each rate group's CPU budget (mean, p99, max compute and
    their shares of the group's period), summary.json both, the summary table a line per
    node; the FSW's log holds each group's compute per tick, and the budget is that log's."""
    from flightsw.schema import FSW_GROUPS
    from link.runtime.logstream import read_table
    from tools.system.flight import print_summary

    base, a, _ = lockstep
    fsw, plant = (json.loads((base / "a" / f"{n}.json").read_text())["groups"] for n in ("fsw", "plant"))
    assert list(fsw) == list(FSW_GROUPS) and list(plant) == ["faults", "sensors", "dynamics"]
    assert a["rate_groups"] == {"fsw": fsw, "plant": plant}
    n = int(DURATION * 1000) + 1
    for groups in (fsw, plant):
        for name, g in groups.items():
            c, sh = g["compute_us"], g["share"]
            assert g["calls"] == -(-n // g["divider"]), (name, g)
            assert g["period_us"] == pytest.approx(1000.0 * g["divider"])
            assert 0 < c["mean"] <= c["max"] and 0 < c["p99"] <= c["max"], (name, c)
            assert all(
                sh[q] == pytest.approx(c[q] / g["period_us"], rel=1e-3) for q in ("mean", "p99", "max")
            )
    log = read_table(log_path(base / "a", "fsw"))
    for name, g in fsw.items():
        col = log.column(f"compute_{name}_us").to_numpy()
        ran = col[np.isfinite(col)]
        assert ran.size == g["calls"], name                   # a value in each tick it ran, NaN in the others
        assert ran.mean() == pytest.approx(g["compute_us"]["mean"], rel=1e-3, abs=1e-3)
        assert ran.max() == pytest.approx(g["compute_us"]["max"], abs=1e-3)
        assert np.percentile(ran, 99) == pytest.approx(g["compute_us"]["p99"], rel=1e-3, abs=1e-3)
    # the groups' compute is within the tick's (the executive's dispatch and accounting outside them)
    tick_mean = json.loads((base / "a" / "fsw.json").read_text())["tick_compute_us"]["mean"]
    assert sum(g["compute_us"]["mean"] * g["calls"] for g in fsw.values()) <= tick_mean * n * 1.001
    print_summary(a, base / "a")
    lines = {ln.strip().split("  ")[0]: ln for ln in capsys.readouterr().out.splitlines()}
    assert all(f"{name} {100 * g['share']['mean']:.1f}%" in lines["cpu fsw"] for name, g in fsw.items())
    assert "cpu plant" in lines and "dynamics" in lines["cpu plant"]


def test_realtime_flight_with_generous_bounds(tmp_path):
    s = _fly(tmp_path, mode="realtime")
    assert s["completed"], s["events"]
    n = int(DURATION * 1000) + 1
    assert s["ticks"] + s["deadline_misses"] >= n
    assert s["deadline_misses"] < n // 10
    assert s["metrics"]["rms_err_deg"] < 0.5
    assert 0 < s["sensor_to_actuator_us"]["p50"] < 5000
    assert s["wake_lateness_us"]["p50"] < 500
    assert 0.5 < s["real_time_factor"] < 1.5


def test_sigterm_stops_all_three_and_leaves_records(tmp_path):
    p = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", "--duration", "60", "--out", str(tmp_path), "--quiet"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )
    t_end = time.monotonic() + 120
    while not (tmp_path / "start.json").exists():
        assert p.poll() is None and time.monotonic() < t_end
        time.sleep(0.05)
    time.sleep(1.0)
    p.send_signal(signal.SIGTERM)
    p.wait(30)
    assert p.returncode == 1
    s = json.loads((tmp_path / "summary.json").read_text())
    assert not s["completed"] and 0 < s["ticks"] < 60_000
    for pid in s["pids"].values():
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    assert len(list(can.LogReader(str(tmp_path / "can.log")))) == s["frames"]["logged"] > 0
    assert read_array(log_path(tmp_path, "plant")).shape[0] > 0
    rerun = Path(sys.executable).with_name("rerun")       # the interrupted recording is complete
    assert subprocess.run([str(rerun), "rrd", "verify", str(tmp_path / "flight.rrd")]).returncode == 0
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))   # the tlog parses to its end
    kinds = set()
    while (m := log.recv_match()) is not None:
        kinds.add(m.get_type())
    assert {"HEARTBEAT", "ATTITUDE", "NAMED_VALUE_FLOAT"} <= kinds


@pytest.fixture
def start_run():
    """_start_run, and at the end of the test the launcher killed if it still runs (its
    children follow it: PR_SET_PDEATHSIG), so that a failing test leaves no flight behind
    (a `--duration 0` flight would fly on, and load the machine, for the rest of the suite)."""
    procs = []

    def start(out: Path, *args: str) -> subprocess.Popen:
        procs.append(_start_run(out, *args))
        return procs[-1]

    yield start
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(30)


def _start_run(out: Path, *args: str) -> subprocess.Popen:
    p = subprocess.Popen([sys.executable, "-m", "tools.cli", "run", "--out", str(out), "--quiet",
                          "--servo-wn", "600", "--servo-rate", "2000", *args],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    t_end = time.monotonic() + 120
    while not (out / "start.json").exists():
        assert p.poll() is None and time.monotonic() < t_end
        time.sleep(0.05)
    return p


def _rows_while_flying(out: Path, want: int) -> int:
    """The logs are readable while the flight runs: wait until both hold ``want`` rows (a busy
    machine may fly slower than real time)."""
    t_end = time.monotonic() + 180
    while True:
        try:
            n = min(read_array(log_path(out, n), ["t_s"]).shape[0] for n in ("plant", "fsw"))
        except (FileNotFoundError, ValueError):       # the writers not started yet
            n = 0
        if n >= want:
            return n
        assert time.monotonic() < t_end, n
        time.sleep(0.2)


def test_duration_0_flies_until_stopped_then_exits_0(tmp_path, start_run):
    p = start_run(tmp_path, "--duration", "0")
    seen = _rows_while_flying(tmp_path, 1500)
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 0, out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] and s["reason"] == "stopped" and s["duration_s"] == 0
    assert b"stopped after" in out
    fsw, truth = read_array(log_path(tmp_path, "fsw")), read_array(log_path(tmp_path, "plant"))
    assert (
        len(truth) >= seen
        and len(truth) == s["logs"]["plant"]["rows"]
        and s["logs"]["plant"]["rows_lost"] == 0
    )
    assert len(fsw) == s["logs"]["fsw"]["rows"] == s["ticks"] and s["logs"]["fsw"]["rows_lost"] == 0
    assert np.array_equal(fsw[:, 0], np.arange(len(fsw)))      # one row per tick, in order
    assert s["metrics"]["rms_err_deg"] < 0.5
    rerun = Path(sys.executable).with_name("rerun")
    assert subprocess.run([str(rerun), "rrd", "verify", str(tmp_path / "flight.rrd")]).returncode == 0


def test_a_killed_launcher_leaves_logs_up_to_the_kill(tmp_path, start_run):
    """SIGKILL of `hmw run`: its children get SIGTERM (PR_SET_PDEATHSIG), the nodes stop and
    the log writers drain their rings: the logs hold at least what was on disk before."""
    p = start_run(tmp_path, "--duration", "0")
    seen = _rows_while_flying(tmp_path, 1000)
    p.kill()
    p.wait(10)
    t_end = time.monotonic() + 30
    while not all((tmp_path / f"{n}_log.json").exists() for n in ("plant", "fsw")):
        assert time.monotonic() < t_end
        time.sleep(0.1)
    for node in ("plant", "fsw"):
        counts = json.loads((tmp_path / f"{node}_log.json").read_text())
        log = read_array(log_path(tmp_path, node))
        assert len(log) == counts["rows"] >= seen and counts["rows_lost"] == 0
        assert np.all(np.isfinite(log[:seen, 0]))


def test_a_killed_recorder_costs_the_recording_not_the_logs(tmp_path, start_run):
    from tools.studies.soak import processes

    p = start_run(tmp_path, "--duration", "3")
    _rows_while_flying(tmp_path, 500)
    os.kill(processes(p.pid)["recorder"], signal.SIGKILL)
    out, _ = p.communicate(timeout=60)
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["completed"] and s["exit_codes"]["record"] == -9, out
    assert [e["kind"] for e in s["events"]].count("recorder-died") == 1
    for node in ("plant", "fsw"):
        assert read_array(log_path(tmp_path, node)).shape[0] == 3001


def test_bad_arguments_exit_2(tmp_path):
    for args in (["--case", "nine"], ["--rate", "3000"], ["--uncertainty", "nan"], ["--scenario", "7"]):
        r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--out", str(tmp_path), *args],
                           capture_output=True, text=True)
        assert r.returncode == 2, args
        assert args[0] in r.stderr, r.stderr


def _plant_stand_in(node, plant, sensors, state, inputs):
    """A lockstep plant in the test's process: each tick drops the FSW's commands, sets the
    sensor frames (``inputs(k)``), sends them and SIM_TICK(k), until tick ``state["stop"]``."""
    def wait_tick():
        k = state["k"]
        if k >= state["stop"]:
            return None
        while plant.recv(0.0) is not None:        # the commands, read and dropped
            pass
        inputs(k)
        sensors["SIM_TICK"].values[0] = k % 4096
        for f in sensors.values():
            f.send(plant)
        node.drain()
        state["k"] = k + 1
        return k
    return wait_tick


def test_fsw_ticks_allocate_nothing(tmp_path):
    """In-process ticks over a virtual bus, with the collector off as in flight (so cyclic
    garbage would show too): no retained growth that scales with the count. The bus is
    the hub's (python-can's own virtual bus deep-copies each frame, which makes cycles)."""
    bus = BoundedVirtualBus(channel="t-alloc")
    plant = BoundedVirtualBus(channel="t-alloc")
    node = FswNode(FswSettings(out=tmp_path, duration_s=40.0), bus=bus)
    node.warm_up()
    sensors = {n: TxFrame(n) for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")}
    sensors["PLANT_AIR_DATA"].values[:] = [5.0, 2400.0, 100000.0]
    sensors["PLANT_ACTUATORS"].values[:] = [6.0, 0.1, 0.1, 0]
    state = {"k": 0, "stop": 0}

    def inputs(k):
        sensors["PLANT_INERTIAL"].values[:] = [0.5 * np.sin(k * 1e-3), 5.0, k % 4096]
        sensors["PLANT_AIR_DATA"].values[0] = 5.0 + 0.002 * (
            k % 2
        )  # alive: never 25 equal samples (flatline)
        # an elevator that does what the law's servo model says: the actuator monitor compares
        # every tick and never trips, so its hot path is in what is measured
        sensors["PLANT_ACTUATORS"].values[0] = math.degrees(node.ctl.outputs[0]["delta_model"]) if k else 6.0

    wait_tick = _plant_stand_in(node, plant, sensors, state, inputs)

    def ticks(n):
        state["stop"] = state["k"] + n
        node.exec.run_lockstep(wait_tick, node.n_ticks + 1)

    try:
        ticks(1000)
        gc.collect()
        gc.disable()
        tracemalloc.start()
        grown = []
        for n in (10_000, 20_000):
            before = tracemalloc.take_snapshot()
            ticks(n)
            after = tracemalloc.take_snapshot()
            ours = [tracemalloc.Filter(False, tracemalloc.__file__)]
            diff = after.filter_traces(ours).compare_to(before.filter_traces(ours), "filename")
            grown.append(sum(d.size_diff for d in diff if d.size_diff > 0))
        tracemalloc.stop()
    finally:
        gc.enable()
        node.release()
        bus.shutdown()
        plant.shutdown()
    assert node.exec.ticks == 31_000 and node.ctl.outputs[0]["fault"] == 0
    mon = node.monitor.actuator_report()
    assert (
        mon["on"] and not mon["tripped"] and node.mode != 4 and mon["residual_max_deg"] > 0
    )  # no FAILSAFE: the law ran
    # one retained object per tick would be >= 300 kB over 10 000 ticks
    assert grown[0] < 64 * 1024 and grown[1] < 64 * 1024, grown


def _fly_on_a_stand_in(out, channel, inputs, ticks):
    """An FSW node flown in this process for ``ticks`` lockstep ticks against a stand-in
    plant whose elevator never moves (a jam to the actuator monitor: the monitor off);
    ``inputs(node, sensors, k)`` sets the sensor frames of tick k. Returns the node."""
    bus = BoundedVirtualBus(channel=channel)
    plant = BoundedVirtualBus(channel=channel)
    node = FswNode(FswSettings(out=out, duration_s=1.0, actuator_residual_deg=0.0), bus=bus)
    node.warm_up()
    sensors = {n: TxFrame(n) for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")}
    sensors["PLANT_ACTUATORS"].values[:] = [6.0, 0.1, 0.1, 0]
    state = {"k": 0, "stop": ticks}
    wait_tick = _plant_stand_in(node, plant, sensors, state, lambda k: inputs(node, sensors, k))
    try:
        node.exec.run_lockstep(wait_tick, ticks)
    finally:
        node.release()
        bus.shutdown()
        plant.shutdown()
    return node


def test_law_guard_holds_the_command_and_records_an_event(tmp_path):
    """Airspeed near zero makes g1 vanish: the law holds its last good command, says so
    once (an event, not one per tick), re-initialises, and computes again when the
    airspeed is back."""
    def inputs(node, sensors, k):
        v = 0.2 if 100 <= k < 200 else 2400.0          # 100 ticks without pitch authority
        sensors["PLANT_AIR_DATA"].values[:] = [5.0 + 0.05 * np.sin(k * 5e-2), v, 0.5 * 0.02 * v * v]
        sensors["PLANT_INERTIAL"].values[:] = [0.0, 5.0, k % 4096]

    node = _fly_on_a_stand_in(tmp_path, "t-guard", inputs, 400)
    kinds = [(e["kind"], round(e["t_s"], 3)) for e in node.events.kept() if e["kind"].startswith("law-")]
    assert kinds == [("law-fault", 0.1), ("law-ok", 0.2)], node.events.kept()
    assert node.law_fault_ticks == 100
    cmd, fault = node.log[:400, F_DELTA_CMD], node.log[:400, F_FAULT]
    assert np.all(fault[100:200] != 0) and np.all(fault[200:400] == 0) and np.all(fault[:100] == 0)
    assert np.all(cmd[100:200] == cmd[99])            # the last good command, held
    assert np.isfinite(cmd).all()


def test_warm_up_leaves_nothing_to_load_in_the_loop(tmp_path):
    """A compiled function first called inside the loop is loaded from numba's cache there,
    milliseconds of one tick: after the warm-up no tick of either node may load one. In a
    fresh interpreter (this one has called them all by now): tests/warm_check.py."""
    r = subprocess.run(
        [sys.executable, "-m", "tests.warm_check", str(tmp_path)],
        capture_output=True,
        text=True,
        cwd=Path(__file__).resolve().parents[1],
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "no compiled function first called in 300 ticks" in r.stdout


def test_the_failsafes_trim_reaches_the_frame_through_the_laws_clamp(tmp_path, monkeypatch):
    """FAILSAFE flies the trim of the flight condition; a trim beyond the elevator's travel
    (here 1 rad, forced) reaches the frame and the log clamped at the vehicle file's limit
    by the control path (the node itself clamps nothing), and the encoder never saturates."""
    import flightsw.monitor

    monkeypatch.setattr(flightsw.monitor, "onboard_trim", lambda *args: 1.0)
    sent = []

    def inputs(node, sensors, k):
        if k == 100:
            node.monitor.latched = "test: latched"       # FAILSAFE from tick 100 on
        if k > 0:
            sent.append(node.tx_elev.values[signals.FSW_ELEVATOR_CMD.delta_cmd])
        sensors["PLANT_AIR_DATA"].values[:] = [5.0, 2400.0, 100000.0]
        sensors["PLANT_INERTIAL"].values[:] = [0.0, 5.0, k % 4096]

    node = _fly_on_a_stand_in(tmp_path, "t-trim", inputs, 200)
    lim = node.vehicle.elevator_limit_rad
    lim_deg = math.degrees(lim)
    cmd = node.log[:200, F_DELTA_CMD]
    assert np.nanmax(np.abs(cmd[:100])) <= lim                         # the law's own, clamped
    assert np.all(cmd[100:200] == lim), cmd[95:105]
    assert sent[-1] == pytest.approx(lim_deg, abs=1e-9) and max(abs(v) for v in sent) <= lim_deg + 1e-9
    assert node.tx_elev.saturated == 0
