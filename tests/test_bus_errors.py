"""Errors as CAN has them on the virtual bus (link/wire/bus_errors.py, issue 25): an error's
cost worked out here from first principles (the errored bit, the error frame's 17 bits, the
retransmission re-arbitrating), the fault-confinement counters' rules (error-passive at 128,
bus-off past 255, recovery after 128 x 11 recessive bits), a forced bus-off, the same errors
on every member of a lockstep bus, and the ``--inject`` specs."""

import json
import os
import subprocess
import sys
import time

import can
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from link.errors import HmwError  # noqa: E402
from link.runtime.faults import for_node, parse_fault  # noqa: E402
from link.runtime.logstream import read_table  # noqa: E402
from link.wire.bus_errors import BusErrors, spec_text, uniform  # noqa: E402
from link.wire.bus_model import BusModel, attempt_ns, fd_phases  # noqa: E402
from link.wire.can_db import frame_names, frame_transmitters  # noqa: E402
from link.wire.can_timing import fd_frame_bits, frame_bits  # noqa: E402

US = 1000  # ns at 1 Mbit/s: one bit
NODES = frame_transmitters()
AIR = (0x100, b"\x84\x13\x84\xbb\x47\x1b\xc6")  # PLANT_AIR_DATA (PLANT)
CMD = (0x010, b"\xce\x19\x01\x00\x07")  # FSW_ELEVATOR_CMD (FSW)


def _first_bad_bit(ber, seed, can_id, queue_ns, attempt, nbits):
    """First principles: bits in error independently with probability ber; the first errored
    bit is the smallest k with P(the first k bits good) = (1 - ber)^k below u, i.e. k good bits
    then a bad one (inverse transform of the geometric law)."""
    u = uniform(seed, can_id, queue_ns, attempt)
    k = 0
    while (1 - ber) ** (k + 1) >= u and k < nbits:
        k += 1
    return k if k < nbits else None


def _seed_where(ber, *frames):
    """A seed whose attempts fail (True) or cross (False) as each frame's pattern says:
    frames = (can_id, queue_ns, nbits, pattern), ..."""
    for seed in range(100_000):
        if all(
            [_first_bad_bit(ber, seed, i, q, a, n) is not None for a in range(len(pattern))] == list(pattern)
            for i, q, n, pattern in frames
        ):
            return seed
    raise AssertionError("no seed")


def test_an_error_costs_its_bits_an_error_frame_and_a_retransmission_that_re_arbitrates():
    """The plant's air data queued at 0 is destroyed at its k-th bit: the bus carries k + 1 of
    its bits, 6 + 8 bits of error flag and delimiter, 3 of intermission; the FSW's command,
    queued meanwhile with a lower identifier, wins the bus then, and the air data crosses
    after it, at the instant worked out here. TEC +8 then -1; the FSW's REC +1 then -1."""
    ber = 0.01
    nbits = frame_bits(*AIR) - 3  # SOF to the last EOF bit (the interframe space is not a frame bit)
    cmd_bits = frame_bits(*CMD) - 3
    seed = _seed_where(ber, (AIR[0], 0, nbits, (True, False)), (CMD[0], 10 * US, cmd_bits, (False,)))
    k = _first_bad_bit(ber, seed, AIR[0], 0, 0, nbits)
    err = BusErrors(ber, seed, [], NODES)
    m = BusModel(1e6, errors=err)
    m.add(0, *AIR, sender=1, seq=0, payload="air")
    m.add(10 * US, *CMD, sender=2, seq=0, payload="cmd")  # during the first attempt
    error_end = (k + 1 + 6 + 8 + 3) * US
    cmd_end = error_end + frame_bits(*CMD) * US
    air_end = cmd_end + frame_bits(*AIR) * US
    assert m.next_end_ns() == error_end  # the next attempt's end: the error frame's
    assert m.pop(error_end - 1) is None
    assert m.pop(cmd_end)[1:] == (cmd_end, CMD[0], "cmd")
    assert err.nodes["PLANT"].tec == 8 and err.nodes["FSW"].rec == 1  # its own command: no -1
    assert m.pop(air_end)[1:] == (air_end, AIR[0], "air")
    r = m.report()["errors"]
    assert r["error_frames"] == 1 and r["retransmissions"] == 1
    assert r["nodes"]["PLANT"] == {"tec_max": 8, "rec_max": 0, "state": "error-active", "bus_off_s": 0.0}
    assert err.nodes["PLANT"].tec == 7 and r["nodes"]["FSW"]["rec_max"] == 1
    assert m.report()["latency_us"]["0x100"]["max"] == air_end / US


def test_an_error_in_an_fd_frame_s_data_phase_costs_its_bits_at_each_phase_s_rate():
    """CAN FD at 1 / 5 Mbit/s: the plant's 12-byte FD frame 0x100 (0x55 x 12) destroyed in its
    data phase. Its bits, by hand: SOF 0, id 00100000000, RRS 0, IDE 0 (ten 0s in a row: two
    stuff bits), FDF 1, res 0, BRS 1: 19 bits at 1 us; ESI 0, DLC 1001, 96 alternating data
    bits (no stuff bit), stuff count 4, CRC-17, 6 fixed stuff bits: 128 bits at 0.2 us; CRC
    delimiter, ACK slot, ACK delimiter, 7 EOF: 10 bits at 1 us; IFS 3 at 1 us. Every one of
    the 157 frame bits can be in error; destroyed at bit k, the attempt lasts its first k + 1
    bits, each at its phase's rate, then a 17-bit error frame at the nominal rate; then the
    frame re-arbitrates and crosses whole."""
    frame = (0x100, b"\x55" * 12)
    head, fast, tail, ifs = 19, 1 + 4 + 96 + 4 + 17 + 6, 1 + 1 + 1 + 7, 3
    nbits = head + fast + tail
    assert fd_frame_bits(*frame) == (head + tail + ifs, fast)  # the hand count, as the code has it
    whole = (head + tail + ifs) * US + fast * US // 5
    ber = 0.005
    seed = next(
        s for s in range(100_000)
        if 60 <= (_first_bad_bit(ber, s, frame[0], 0, 0, nbits) or -1) < head + fast
        and _first_bad_bit(ber, s, frame[0], 0, 1, nbits) is None
    )
    k = _first_bad_bit(ber, seed, frame[0], 0, 0, nbits)
    err = BusErrors(ber, seed, [], NODES)
    m = BusModel(1e6, 5e6, errors=err)
    assert m.add(0, *frame, sender=1, seq=0, payload="fd", fd=True, brs=True) == whole
    error_end = (head + 17) * US + (k + 1 - head) * US // 5  # its bits to k, then the error frame
    assert m.next_end_ns() == error_end
    assert m.pop(error_end + whole - 1) is None
    assert m.pop(error_end + whole)[1:] == (error_end + whole, frame[0], "fd")
    r = m.report()
    assert (r["errors"]["error_frames"], r["errors"]["retransmissions"]) == (1, 1)
    assert r["utilisation"] == 1.0 and m.busy_ns == error_end + whole  # the bus's occupancy
    assert err.nodes["PLANT"].tec_max == 8 and err.nodes["FSW"].rec_max == 1
    # an error in each phase: the nominal head, the data phase, the nominal tail
    phases = (head, fast, tail)
    assert attempt_ns(4, phases, US, US / 5) == (5 + 17) * US
    assert attempt_ns(head + 9, phases, US, US / 5) == (head + 17) * US + 10 * US // 5
    assert attempt_ns(nbits - 1, phases, US, US / 5) == (head + tail + 17) * US + fast * US // 5
    assert fd_phases(*frame) == phases


def test_a_node_that_keeps_failing_goes_error_passive_then_bus_off_then_recovers():
    """Every bit in error: each attempt of the plant's frame is 1 bit + 17 (the error at its
    SOF). TEC 8 per attempt: error-passive at the 16th (128), bus-off at the 32nd (256 > 255),
    the frame discarded; on the idle bus it recovers after 128 occurrences of 11 recessive
    bits, the first the error frame's own delimiter and intermission: 127 x 11 bits later."""
    err = BusErrors(1.0, 0, [], NODES)
    m = BusModel(1e6, errors=err)
    m.add(0, *AIR, sender=1, seq=0, payload="air")
    attempt = 18 * US
    assert m.pop(32 * attempt) is None
    changes = [(c["node"], c["state"], round(c["t_s"] * 1e9)) for c in err.changes]
    off_at = 32 * attempt
    assert changes[:2] == [("PLANT", "error-passive", 16 * attempt), ("PLANT", "bus-off", off_at)]
    assert ("FSW", "error-passive", 128 * attempt) not in changes  # REC reached 32 only
    assert err.nodes["FSW"].rec == 32
    recovered = off_at + 127 * 11 * US
    assert m.pop(recovered - 1) is None and err.is_off("PLANT") and not err.discarded
    assert m.pop(recovered) is None and not err.is_off("PLANT") and err.discarded == {"PLANT": 1}
    assert changes[2:] == [] and err.changes[-1] == {
        "node": "PLANT", "state": "error-active", "t_s": recovered * 1e-9, "tec": 0, "rec": 0
    }
    assert m.report()["errors"]["nodes"]["PLANT"]["bus_off_s"] == pytest.approx(127 * 11e-6)


def test_a_forced_bus_off_discards_the_node_s_frames_and_counts_the_others_as_recessive_runs():
    """The plant forced bus-off at 1 ms, its recovery counted from 0.5 ms later; both nodes
    queue a frame every 500 us. While it is off, the plant's frames are discarded and the
    FSW's go on; each FSW frame ends an 11-bit recessive run that the idle bus lengthens,
    one occurrence every 11 bit times: the 128th, worked out here bit by bit, is the
    recovery; the plant's next frame crosses."""
    t_off, hold, period = 1_000 * US, 500 * US, 500 * US
    err = BusErrors(0.0, 0, [("PLANT", t_off, hold)], NODES)
    m = BusModel(1e6, errors=err)
    for j in range(20):
        m.add(j * period, *CMD, sender=2, seq=j, payload=("cmd", j))
        m.add(j * period, *AIR, sender=1, seq=j, payload=("air", j))
    got = []
    while (x := m.pop(20 * period)) is not None:
        got.append((x[3], x[1]))
    cmd = frame_bits(*CMD) * US
    count, t_rec, j = 0, None, 2  # FSW frame j starts at j * period alone on the bus, ends cmd later
    while t_rec is None:
        run_start, next_start = j * period + cmd - 11 * US, (j + 1) * period
        i = 1
        while t_rec is None and run_start + i * 11 * US <= next_start:
            if run_start + i * 11 * US >= t_off + hold:
                count += 1
                t_rec = run_start + i * 11 * US if count == 128 else None
            i += 1
        j += 1
    changes = [(c["node"], c["state"], round(c["t_s"] * 1e9)) for c in err.changes]
    assert changes == [("PLANT", "bus-off", t_off), ("PLANT", "error-active", t_rec)]
    air = [p[1] for p, _ in got if p[0] == "air"]
    off_queued = [j for j in range(20) if t_off <= j * period < t_rec]
    assert air == [j for j in range(20) if j not in off_queued] and len(off_queued) >= 3
    assert [p[1] for p, _ in got if p[0] == "cmd"] == list(range(20))
    assert err.discarded == {"PLANT": len(off_queued)}
    assert m.report()["errors"]["nodes"]["PLANT"]["bus_off_s"] == pytest.approx((t_rec - t_off) * 1e-9)


def test_two_lockstep_members_see_the_same_errors_and_the_receiver_gets_the_retransmission(tmp_path):
    """On hmw_ipc with the simulated clock and the channel's bus-errors file: the FSW takes the
    plant's air data at its retransmission's last bit, as worked out above; both members'
    error reports are the same."""
    ber = 0.01
    nbits = frame_bits(*AIR) - 3
    tick = 1_000_000
    seed = _seed_where(ber, (AIR[0], tick, nbits, (True, False)))
    k = _first_bad_bit(ber, seed, AIR[0], tick, 0, nbits)
    chan = tmp_path / "bus"
    chan.mkdir()
    (chan / "bus-errors").write_text(f"ber={ber};seed={seed};busoff=\n")
    plant = can.Bus(interface="hmw_ipc", channel=str(chan), bitrate=1e6, bus_clock="sim")
    fsw = can.Bus(interface="hmw_ipc", channel=str(chan), bitrate=1e6, bus_clock="sim")
    try:
        time.sleep(0.06)
        plant.set_time_ns(tick)
        plant.send(can.Message(arbitration_id=AIR[0], data=AIR[1], is_extended_id=False))
        plant.promise(2 * tick)
        want = tick + (k + 1 + 17) * US + frame_bits(*AIR) * US
        fsw.advance(2 * tick)
        t_end = time.monotonic() + 5
        while not fsw.reached(2 * tick):
            assert time.monotonic() < t_end
            fsw.recv(0.01)
        got = fsw.recv(0)
        assert got.arbitration_id == AIR[0] and round(got.timestamp * 1e9) == want
        plant.advance(2 * tick)
        fsw.promise(3 * tick)
        while plant.recv(0.01) is not None or not plant.reached(2 * tick):
            pass
        a, b = plant.counts()["timing"]["errors"], fsw.counts()["timing"]["errors"]
        assert a == b and a["error_frames"] == 1 and a["retransmissions"] == 1
    finally:
        plant.shutdown()
        fsw.shutdown()


def test_the_bus_fault_specs_are_parsed_and_bad_ones_refused():
    ber = parse_fault("bus:ber=1e-4")
    off = parse_fault("bus.plant:busoff=50ms@1.5s")
    assert (ber.node, ber.value) == ("bus", 1e-4) and (off.node, off.value, off.t_s) == ("bus", 0.05, 1.5)
    assert spec_text(for_node(["bus:ber=1e-4", "bus.plant:busoff=50ms@1.5s", "fsw:kill@2s"], "bus"), 7) == (
        "ber=0.0001;seed=7;busoff=PLANT@1500000000+50000000"
    )
    assert spec_text([], 7) == ""
    parsed = BusErrors.parse("ber=0.0001;seed=7;busoff=PLANT@1500000000+50000000", NODES)
    assert (parsed.ber, parsed.seed, parsed.busoff) == (1e-4, 7, [("PLANT", 1_500_000_000, 50_000_000)])
    for bad, why in (
        ("bus:ber=2", "bit-error probability"),
        ("bus:ber=1%", "bit-error probability"),
        ("bus:ber", "needs =VALUE"),
        ("bus.plant:busoff=50@1s", "hold"),
        ("bus.hub:busoff=50ms@1s", "no fault"),
    ):
        with pytest.raises(HmwError, match=why):
            parse_fault(bad)
    with pytest.raises(ValueError, match="node"):
        BusErrors(0.0, 0, [("HUB", 0, 0)], NODES)


def _fly(out, *extra):
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "--quiet", "--rerun", "off", "--bitrate", "1e6",
         "--out", str(out), *extra],
        capture_output=True,
        text=True,
        timeout=900,
    )
    return r, (json.loads((out / "summary.json").read_text()) if (out / "summary.json").exists() else None)


def test_a_forced_bus_off_in_flight_degrades_the_fsw_recovers_and_loses_nothing_from_the_logs(tmp_path):
    """Lockstep, the plant bus-off at 0.1 s for 50 ms: it recovers by the standard rule (128 x
    11 recessive bits after the hold: at least 1.408 ms later), the FSW's watchdog sees its
    inputs stale and degrades, then recovers; the ground station gets the bus states as
    STATUSTEXT. Nothing lost: every frame a node sent is in can.log once, or was discarded
    while its node was bus-off (counted); both logs have every tick."""
    out = tmp_path / "f"
    r, s = _fly(out, "--duration", "0.4", "--inject", "bus.plant:busoff=50ms@0.1s",
                "--mavlink", "udpout:127.0.0.1:14593")
    assert r.returncode == 0 and s["completed"], r.stdout + r.stderr
    e = s["bus_timing"]["errors"]
    ch = [(c["node"], c["state"], c["t_s"]) for c in e["changes"]]
    assert [c[:2] for c in ch] == [("PLANT", "bus-off"), ("PLANT", "error-active")]
    t_off, t_on = ch[0][2], ch[1][2]
    assert 0.1 <= t_off < 0.1011 and 0.15 + 128 * 11e-6 <= t_on < 0.151 + 0.01
    assert e["nodes"]["PLANT"]["bus_off_s"] == pytest.approx(t_on - t_off, abs=1e-9)
    fsw = [(x["t_s"], x["kind"]) for x in s["events"] if x["node"] == "fsw"]
    stale = [t for t, k in fsw if k == "stale-input"]
    assert stale and t_off < stale[0] < t_off + 0.005  # its watchdog: as for any outage
    assert any(k == "recovered" and t > t_on for t, k in fsw)
    # and stays recovered: the actuator monitor re-arms after the law's reset (actuator_rearm_s),
    # so the servo still on its way to the failsafe's trim is not taken for a jam
    assert "actuator-mismatch" not in {k for _, k in fsw} and s["failsafe"]["recovered_t_s"] > t_on
    assert [k for t, k in fsw if k == "bus-state"] == ["bus-state", "bus-state"]
    log = list(can.LogReader(str(out / "can.log")))
    ids = {}
    for m in log:
        ids[m.arbitration_id] = ids.get(m.arbitration_id, 0) + 1
    crossed = {name: v["model_us"]["n"] for name, v in s["bus_timing"]["frames"].items()}
    names = frame_names()
    assert {names[i]: n for i, n in ids.items()} == crossed  # each frame that crossed, logged once
    plant_ids = {i for i, n in NODES.items() if n == "PLANT"}
    node = {n: json.loads((out / f"{n}.json").read_text())["bus"]["bus"]["tx"] for n in ("plant", "fsw")}
    in_log = {n: sum(c for i, c in ids.items() if (i in plant_ids) == (n == "plant")) for n in node}
    assert node["plant"] == in_log["plant"] + e["discarded"]["PLANT"] and e["discarded"]["PLANT"] > 40
    assert node["fsw"] == in_log["fsw"] and "FSW" not in e["discarded"]
    # and the receivers count exactly that: the FSW, each plant frame discarded, as lost (the
    # 250 Hz actuator frame's 13-frame gap, a counter step of 14, not as a step back); the
    # plant, each FSW frame that crossed while it was bus-off
    reasons = s["frames"]["reasons"]
    assert reasons["fsw"]["backward"] == reasons["plant"]["backward"] == 0
    assert reasons["fsw"]["lost"] == e["discarded"]["PLANT"]
    fsw_ids = {i for i, n in NODES.items() if n == "FSW"}
    crossed_off = [m for m in log if m.arbitration_id in fsw_ids and t_off < m.timestamp <= t_on]
    assert reasons["plant"]["lost"] == len(crossed_off) > 40
    for n in ("fsw", "plant"):
        assert read_table(str(out / f"{n}.arrows")).num_rows == 401
    tlog = mavutil.mavlink_connection(str(out / "telemetry.tlog"))
    seen = []
    while (m := tlog.recv_match(type="STATUSTEXT", blocking=False)) is not None:
        seen.append(m.text)
    assert any("bus-state" in t and "PLANT bus-off" in t for t in seen), seen


def test_ber_1e4_flies_with_its_retransmissions_counted_and_reruns_byte_identical(tmp_path):
    """Lockstep at 1 Mbit/s with one bit in 10^4 in error: error frames and retransmissions
    counted, the flight completes, and a rerun's can.log is byte-identical."""
    runs = []
    for i in range(2):
        r, s = _fly(tmp_path / f"r{i}", "--duration", "0.5", "--mavlink", "off", "--inject", "bus:ber=1e-4")
        assert r.returncode == 0 and s["completed"], r.stdout + r.stderr
        runs.append(s)
    e = runs[0]["bus_timing"]["errors"]
    assert e["error_frames"] == e["retransmissions"] > 0 and e["discarded"] == {}
    assert e == runs[1]["bus_timing"]["errors"]
    assert (tmp_path / "r0" / "can.log").read_bytes() == (tmp_path / "r1" / "can.log").read_bytes()
    bad = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "--duration", "1", "--inject", "bus:ber=1e-4"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "--bitrate" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
