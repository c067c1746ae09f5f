"""Faults and bad input: the vehicle keeps flying or fails safe, nothing crashes, the
records stay valid, and every fault is counted or recorded."""

import json
import os
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from flightsw.telemetry import Telemetry  # noqa: E402
from link.errors import HmwError  # noqa: E402
from link.runtime.faults import parse_fault  # noqa: E402
from link.runtime.logstream import log_path, read_array  # noqa: E402
from link.wire.frames import RxTable  # noqa: E402
from tools.system.flight import Flight, FlightSpec  # noqa: E402

QUIET = {"quiet": True}


def _fly(out: Path, *inject: str, **kw) -> dict:
    return Flight(FlightSpec(out=out, inject=list(inject), **QUIET, **kw)).fly()


def _events(s: dict, kind: str) -> list[dict]:
    return [e for e in s["events"] if e["kind"] == kind]


def _records_valid(out: Path) -> list[str]:
    """The flight's records are complete: the recording verifies, the tlog parses to its
    end; the STATUSTEXTs it carries."""
    assert subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                           str(out / "flight.rrd")], capture_output=True).returncode == 0
    log = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    texts = []
    while (m := log.recv_match()) is not None:
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
    assert log.mav.total_receive_errors == 0
    return texts


@pytest.fixture(scope="module")
def clean4(tmp_path_factory) -> tuple[dict, Path]:
    out = tmp_path_factory.mktemp("clean4")
    return _fly(out, duration_s=4.0), out


def test_fault_specs_are_parsed_and_checked():
    f = parse_fault("bus:drop=5%")
    assert (f.target, f.kind, f.value, f.t_s, f.node) == ("bus", "drop", 0.05, 0.0, "plant")
    assert parse_fault("timing:slow_tick=3ms@6s").value == pytest.approx(0.003)
    assert parse_fault("plant:kill@5s").t_s == 5.0
    for bad in ("bus:drop", "bus:drop=5", "sensor.beta:stuck", "elevator:jam=3", "nonsense", "bus:drop=150%",
                "plant:kill@2+", "plant:kill@1e999s", "sensor.alpha:noise=1e999", "sensor.alpha:noise=-1",
                "timing:slow_tick=0ms@1s"):
        with pytest.raises(HmwError, match="--inject"):
            parse_fault(bad)
    r = subprocess.run([sys.executable, "-m", "tools.cli", "run", "--inject", "wing.up:stuck@1s"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "expected TARGET:FAULT" in r.stderr


def test_plant_death_is_detected_and_fails_safe_within_20_ms(tmp_path):
    s = _fly(tmp_path, "plant:kill@1.5s", mode="realtime", duration_s=3.0)
    assert not s["completed"] and "plant process died" in s["reason"]
    failsafe = _events(s, "failsafe")
    assert failsafe and failsafe[0]["t_s"] - 1.5 <= 0.020, s["events"]
    assert s["exit_codes"]["fsw"] == 0                       # the FSW kept its loop to the end
    assert subprocess.run([str(Path(sys.executable).with_name("rerun")), "rrd", "verify",
                           str(tmp_path / "flight.rrd")]).returncode == 0
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    texts = []
    while (m := log.recv_match()) is not None:
        if m.get_type() == "STATUSTEXT":
            texts.append(m.text)
    assert any(t.startswith("failsafe") for t in texts)


def test_plant_death_in_lockstep_is_seen_on_the_wall_clock(tmp_path, capsys):
    """The simulated clock stops with the plant; the FSW's wall-clock watchdog sees it,
    fails safe and ends its loop itself (exit 1, not the launcher's SIGTERM). The summary
    leads with it, the injection before what it caused."""
    s = _fly(tmp_path, "plant:kill@1s", duration_s=2.0)
    assert not s["completed"] and "plant process died" in s["reason"]
    silent, failsafe = _events(s, "plant-silent"), _events(s, "failsafe")
    assert silent and failsafe and "wall clock" in silent[0]["text"]
    order = [(e["node"], e["kind"]) for e in s["events"]]
    assert (
        order.index(("plant", "fault"))
        < order.index(("fsw", "plant-silent"))
        < order.index(("fsw", "failsafe"))
    )
    assert silent[0]["t_s"] == 1.0  # stamped with the tick the FSW waited for
    assert [(e["node"], e["kind"]) for e in s["problems"]][:3] == [
        ("plant", "fault"),
        ("fsw", "plant-silent"),
        ("fsw", "failsafe"),
    ]   # then the launcher's
    assert s["failsafe"] == {"t_s": 1.0, "text": "lockstep: plant-silent", "recovered_t_s": None}
    from tools.system.flight import print_summary
    print_summary(s, tmp_path)
    rows = capsys.readouterr().out.splitlines()
    assert rows[1].split()[0] == "result" and "FAILSAFE from 1 s" in rows[1]
    assert rows[2].split()[:5] == ["went", "wrong", "plant", "fault", "@1s"], rows[2]
    assert s["exit_codes"]["fsw"] == 1
    assert any(t.startswith("failsafe") for t in _records_valid(tmp_path))
    truth = read_array(log_path(tmp_path, "plant"))          # the killed node's log: every row it published
    assert len(truth) >= 1000
    assert np.all(np.isfinite(truth[:1000, 0])) and truth[999, 0] == pytest.approx(0.999)


def test_five_percent_frame_loss_keeps_tracking(tmp_path, clean4):
    clean = clean4[0]
    lossy = _fly(tmp_path / "lossy", "bus:drop=5%", duration_s=4.0)
    assert lossy["completed"] and not _events(lossy, "failsafe")
    plant = json.loads((tmp_path / "lossy" / "plant.json").read_text())
    sensor_frames = 4001 * 2 + 1001     # 4 s: air data and inertial at 1 kHz, actuators at 250 Hz
    assert plant["faults"]["dropped"] == pytest.approx(0.05 * sensor_frames, rel=0.25)
    assert lossy["frames"]["dropped"] >= plant["faults"]["dropped"]          # the FSW saw the gaps
    assert lossy["metrics"]["max_abs_err_deg"] <= 2 * clean["metrics"]["max_abs_err_deg"]


def test_corrupt_frames_are_counted_and_ignored(tmp_path):
    s = _fly(tmp_path, "bus:corrupt=1%", duration_s=2.0)
    assert s["completed"], (s["reason"], s["events"])  # once under cpu-hog 2: not completed (why unknown)
    assert s["frames"]["invalid"] > 20, s["frames"]
    fsw = json.loads((tmp_path / "fsw.json").read_text())
    bad = fsw["frames"]["invalid"]["checksum"]
    assert bad > 20 and s["frames"]["reasons"]["fsw"]["checksum"] == bad      # by reason in summary.json
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    told = [
        m.value for m in iter(lambda: log.recv_match(type="NAMED_VALUE_INT"), None) if m.name == "rx_cksum"
    ]
    assert told == sorted(told) and 0.5 * bad <= told[-1] <= bad             # and in telemetry (1 Hz)


def test_hub_restart_in_lockstep_resumes_on_the_same_trajectory(tmp_path, clean4):
    """The hub (the bus log tap on hmw_ipc) stops at 2.5 s (past the 12-bit tick's half
    range, so the new hub's clock has to start where the old one was) and comes back; a
    lockstep node sends no frame the log would miss, so the simulated clock waits: the
    node that sends next finds the tap gone, holds its frames until the new tap is up and
    resends them; the log is complete and the flight is the clean one, to the bit."""
    s = _fly(tmp_path, "hub:restart@2.5s", duration_s=4.0)
    assert s["completed"], s["reason"]
    (restart,) = s["bus"]["hub_restarts"]
    assert restart["kind"] == "restart" and restart["exit_code"] == 0
    assert 0 < restart["hub_ready_s"] <= restart["resumed_s"] < 2.0    # target 1 s; CI machines are noisy
    nodes = [s["bus"][n] for n in ("fsw", "plant")]
    assert all(n["outages"] == n["reconnects"] <= 1 for n in nodes) and sum(n["outages"] for n in nodes) >= 1
    assert all(n["resends"] >= 1 for n in nodes if n["outages"])
    backs = [restart[f"{n}_back_s"] for n in ("fsw", "plant") if restart[f"{n}_back_s"] is not None]
    assert backs and min(backs) >= restart["hub_ready_s"] - 0.05     # back once the new tap was
    assert all(n["bus"]["tap_dropped"] == 0 for n in nodes)         # on the bus now: every copy taken
    clean_truth = read_array(log_path(clean4[1], "plant"))
    assert np.array_equal(read_array(log_path(tmp_path, "plant")), clean_truth, equal_nan=True)
    stamps = [m.timestamp for m in can.LogReader(tmp_path / "can.log") if m.arbitration_id == 0x020]
    assert len(stamps) >= 4001 and stamps == sorted(stamps) and stamps[-1] == pytest.approx(4.0)
    texts = _records_valid(tmp_path)
    assert any(t.startswith("bus-up") for t in texts) == bool(
        s["bus"]["fsw"]["outages"]
    )  # the FSW's events go to the ground


def test_hub_death_in_realtime_costs_only_the_log(tmp_path):
    """On hmw_ipc the hub is the bus log tap, off the frames' path: killed at 1 s and
    restarted, it takes the log of its outage with it, and the vehicle does not notice:
    no outage, no failsafe, the flight law's tracking unchanged (issue 11's 1 deg through a
    hub restart); the new hub logs from its start on, after the old one's last lines."""
    s = _fly(tmp_path, "hub:kill@1s", mode="realtime", duration_s=2.5)
    assert s["completed"], s["reason"]
    (restart,) = s["bus"]["hub_restarts"]
    assert restart["kind"] == "kill" and restart["exit_code"] == -9
    assert 0 < restart["hub_ready_s"] == restart["resumed_s"] < 2.0
    assert restart["fsw_back_s"] is None and restart["plant_back_s"] is None     # nobody lost the bus
    nodes = [s["bus"][n] for n in ("fsw", "plant")]
    assert all(n["outages"] == 0 for n in nodes)
    # the dead tap dropped (by whichever node found it first: its marker goes with it)
    assert sum(n["bus"]["pruned"] for n in nodes) >= 1
    assert s["bus"]["tx_lost_bus_down"] == 0
    fsw, plant = (
        s["bus"]["fsw"]["bus"],
        s["bus"]["plant"]["bus"],
    )  # a full queue (a stalled node) is counted twice
    assert fsw["rx_dropped"] == plant["tx_dropped"] and plant["rx_dropped"] == fsw["tx_dropped"]
    assert not _events(s, "failsafe") and not _events(s, "bus-down")
    assert s["metrics"]["max_abs_err_deg"] < 0.2
    t = np.array([m.timestamp for m in can.LogReader(tmp_path / "can.log") if m.arbitration_id == 0x101])
    gaps = np.diff(t)
    assert gaps.max() > 0.1 and np.sum(gaps > 0.1) == 1          # one hole: the outage of the log
    assert t[-1] - t[0] > 2.0                                      # and the log goes on after it
    assert s["exit_codes"]["fsw"] == 0 and s["exit_codes"]["plant"] == 0
    _records_valid(tmp_path)


def test_stuck_alpha_sensor_is_detected_and_fails_safe(tmp_path, clean4):
    """The frames of a stuck sensor stay valid; the flatline monitor catches it. Without the
    monitor the law flies on the frozen value and the error grows past 20 deg."""
    assert not _events(clean4[0], "sensor-stuck")                  # no false alarm on a live sensor
    s = _fly(tmp_path / "on", "sensor.alpha:stuck@2s", duration_s=4.0)
    stuck, failsafe = _events(s, "sensor-stuck"), _events(s, "failsafe")
    assert stuck and 2.0 < stuck[0]["t_s"] <= 2.03 and failsafe and failsafe[0]["t_s"] <= 2.031
    assert not _events(s, "recovered")                              # latched for the flight
    off = _fly(tmp_path / "off", "sensor.alpha:stuck@2s", duration_s=4.0, fsw={"stuck_samples": 0})
    assert not _events(off, "sensor-stuck")
    assert off["metrics"]["max_abs_err_deg"] > 20.0
    assert s["metrics"]["max_abs_err_deg"] < 0.5 * off["metrics"]["max_abs_err_deg"]


def test_fsw_death_puts_the_plant_actuators_in_their_safe_state(tmp_path):
    s = _fly(tmp_path, "fsw:kill@1s", mode="realtime", duration_s=2.0)
    assert not s["completed"] and "fsw process died" in s["reason"]
    kinds = [e["kind"] for e in s["events"]]
    assert "fsw-silent" in kinds and "actuator-safe" in kinds
    hold = _events(s, "fsw-silent")[0]["t_s"]
    assert 1.05 < hold < 1.2                                  # the plant's 0.1 s hold
    _records_valid(tmp_path)                                  # the telemetry process closed its log
    fsw = read_array(log_path(tmp_path, "fsw"))               # the killed node's log: up to the kill
    assert 950 <= np.nanmax(fsw[:, 0]) <= 1001


def test_slow_tick_is_a_recorded_slip(tmp_path):
    s = _fly(tmp_path, "timing:slow_tick=3ms@1s", mode="realtime", duration_s=2.0)
    assert s["completed"]
    assert any(abs(e["t_s"] - 1.0) < 0.01 for e in _events(s, "slip")), s["events"]
    injected = [i for i, e in enumerate(s["events"]) if e["text"] == "injected timing:slow_tick=3ms@1s"]
    assert len(injected) == 1 and s["events"][injected[0]]["node"] == "fsw", s["events"]
    slip = next(i for i, e in enumerate(s["events"]) if e["kind"] == "slip" and abs(e["t_s"] - 1.0) < 0.01)
    assert injected[0] < slip                       # the cause first


def test_random_frames_never_crash_the_receiver():
    rx = RxTable(["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS"])
    rng = np.random.default_rng(1)
    ids = rng.choice([0x20, 0x100, 0x101, 0x110, 0x701, 0x7FF, 0x123], size=100_000)
    lengths = rng.integers(0, 9, size=100_000)
    payload = rng.integers(0, 256, size=(100_000, 8), dtype=np.uint8)
    for i in range(100_000):
        rx.feed(can.Message(arbitration_id=int(ids[i]), data=payload[i, :lengths[i]].tobytes(),
                            is_extended_id=False, check=False))
    c = rx.counts()
    assert c["rx"] == 100_000
    assert c["unknown"] + sum(c["invalid"].values()) + sum(c["per_frame"].values()) + c["repeats"] == 100_000
    assert c["invalid"]["length"] > 50_000 and c["invalid"]["checksum"] > 5_000


def test_coverage_guided_fuzzing_finds_no_crash(tmp_path):
    """A short atheris run of every target (the long one is `hmw fuzz`, docs/reliability.md):
    every input executed (libFuzzer counts the seed inputs it loads too: at least ``runs``),
    coverage gained beyond the seeds, no crash."""
    from tools.studies.fuzz import TARGETS, fuzz_target

    for target in TARGETS:
        runs = 300 if target == "files" else 3000
        r = fuzz_target(target, tmp_path, runs=runs, seconds=120)
        assert r["crashes"] == 0 and r["exit_code"] == 0, (target, Path(r["log"]).read_text()[-3000:])
        assert r["execs"] >= runs and r["coverage"] and r["coverage"] > 10, r
        assert r["corpus"] > 1, r


def test_random_mavlink_bytes_never_crash_telemetry(tmp_path):
    class Node:
        params = {p.name: p.default for p in PARAMS}
        requests: list = []

        def new_acks(self):
            return ()

        def new_events(self):
            return ()

        def request_param_set(self, index, name, value):
            self.requests.append((index, name, value))

    tm = Telemetry(Node(), "udpout:127.0.0.1:9", tmp_path / "t.tlog", 1000.0)
    rng = np.random.default_rng(2)
    good = [tm.mav.param_set_encode(1, 1, b"CTL_TAU", float("nan"), 9).pack(tm.mav),
            tm.mav.param_request_list_encode(1, 1).pack(tm.mav)]
    try:
        for i in range(10_000):
            blob = bytes(rng.integers(0, 256, size=int(rng.integers(1, 280)), dtype=np.uint8))
            if i % 100 == 0:
                blob = good[i // 100 % 2]
            tm._receive(blob, ("127.0.0.1", 5555))
    finally:
        tm.close()
    assert tm.bad_bytes > 0 and len(Node.requests) >= 40 and tm.received >= 90


def test_a_jammed_elevator_is_caught_within_50_ms_and_fails_the_run_on_request(tmp_path, clean4):
    """The actuator monitor (flightsw.monitor): the measured elevator against the flight
    law's onboard servo model. A jam trips it within 50 ms, latches FAILSAFE with the fault
    bit, and `hmw run --fail-on failsafe` exits 1; the clean flight never comes near it."""
    out = tmp_path / "jam"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "--duration",
            "3.5",
            "--inject",
            "elevator:jam@3s",
            "--fail-on",
            "failsafe",
            "--out",
            str(out),
            "--rerun",
            "off",
            "--mavlink",
            "off",
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    s = json.loads((out / "summary.json").read_text())
    assert s["completed"] and r.returncode == 1 and "--fail-on failsafe: FAILSAFE from" in r.stdout, r.stdout
    trip = _events(s, "actuator-mismatch")
    assert trip and 3.0 < trip[0]["t_s"] <= 3.050, s["events"]   # the command moves then (at 2 s: 148 ms)
    assert s["failsafe"]["text"] == "elevator mismatch (latched)" and s["failsafe"]["t_s"] <= 3.051
    fsw = json.loads((out / "fsw.json").read_text())
    assert fsw["actuator_monitor"]["tripped"] and fsw["actuator_monitor"]["frames_beyond"] >= 2
    assert "went wrong  plant fault @3s (injected elevator:jam@3s); fsw actuator-mismatch" in r.stdout
    clean = json.loads((clean4[1] / "fsw.json").read_text())["actuator_monitor"]
    assert clean["on"] and not clean["tripped"] and clean["frames_beyond"] == 0
    # Clean, the residual stays inside what the rate allowance gives (no frame beyond, above);
    # with F11 the start transient reaches past the monitor's arming at 0.1 s (measured 0.246 deg
    # at 0.112 s; 0.053 without F11): docs/reliability.md
    assert clean["residual_max_deg"] < 3 * clean["limit_deg"]
    from link.wire.can_db import database  # the fault bit went out in FSW_STATUS, named by the DBC
    status = database().get_message_by_name("FSW_STATUS")
    with can.LogReader(str(out / "can.log")) as log:
        faults = {str(status.decode(m.data)["faults"]) for m in log if m.arbitration_id == status.frame_id}
    assert "elevator_mismatch" in faults


def test_a_runaway_elevator_is_caught_within_50_ms(tmp_path):
    s = _fly(tmp_path, "elevator:runaway@2s", duration_s=2.5, rerun="off", fsw={"mavlink": "off"})
    trip = _events(s, "actuator-mismatch")
    assert trip and 2.0 < trip[0]["t_s"] <= 2.050, s["events"]
    assert s["failsafe"] and s["failsafe"]["t_s"] <= 2.051


def test_the_actuator_monitor_is_off_for_a_servo_the_law_does_not_model(tmp_path):
    """Validated on the campaign's servo spread (70-90 about 80 rad/s and 80 deg/s); a flight
    on another servo (the paper law's 600 rad/s) is flown without it unless asked for."""
    on = lambda **kw: FlightSpec(out=tmp_path, **kw).node_settings("fsw").actuator_residual_deg  # noqa: E731
    assert on() == on(servo_wn_rad_s=70.0, servo_rate_deg_s=90.0) == 0.1
    assert on(servo_wn_rad_s=600.0) == on(servo_rate_deg_s=2000.0) == 0.0
    assert on(servo_wn_rad_s=600.0, fsw={"actuator_residual_deg": 0.3}) == 0.3


def test_an_elevator_at_a_shorter_travel_than_the_model_is_at_its_stop_not_jammed(tmp_path):
    """Run 45 of a seed-7 campaign: 15.6 deg of travel where the onboard servo model has the
    vehicle file's 20 deg, and the engagement asks for more. The elevator sits at its stop
    short of the model: no FAILSAFE (it tripped at 0.30 s before actuator_stop_deg), and the
    comparisons at the stop are counted."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tools.analysis.campaign import draw, inputs_of, load_config
    from tools.system.flight_case import FlightCase

    row = {"run": 45, **inputs_of(draw(load_config(None), 7, 45, "fixed-time", 10.0))}
    assert row["delta_limit_deg"] < 16.0
    pq.write_table(pa.Table.from_pylist([row]), tmp_path / "runs.parquet")
    case = FlightCase.campaign_run(tmp_path, 45)
    case.duration_s = 1.5
    s = Flight(FlightSpec.of(case, out=tmp_path / "f", quiet=True, rerun="off", fsw={"mavlink": "off"})).fly()
    assert s["completed"] and s["failsafe"] is None, s["problems"]
    mon = s["actuator_monitor"]
    assert mon["on"] and not mon["tripped"] and mon["frames_at_stop"] > 0, mon
