"""CAN's own timing on the virtual bus (link/wire/bus_model.py, hmw_ipc with a bitrate,
issue 25): the table-driven frame length against the bit-by-bit one, arbitration and
crossing times against a schedule worked out here from first principles, and lockstep
delivering exactly that schedule, on the simulated clock, across two members."""

import json
import random
import subprocess
import sys
import time

import can
import pytest

from link.errors import HmwError
from link.wire.bus_model import BusModel, transmission_ns
from link.wire.can_db import database
from link.wire.can_timing import fd_frame_bits, fd_payload, fd_worst_case_bits, frame_bits, frame_bits_fast
from link.wire.ipc_bus import IpcBus
from link.wire.transport import bus_config

US = 1000  # ns at 1 Mbit/s: one bit


def test_the_table_driven_length_is_the_bit_by_bit_one():
    rng = random.Random(25)
    for _ in range(5000):
        fid, n = rng.randrange(2048), rng.randrange(9)
        data = bytes(rng.choice((0x00, 0xFF, 0x0F, rng.randrange(256))) for _ in range(n))
        assert frame_bits_fast(fid, data) == frame_bits(fid, data), (fid, data)
    with pytest.raises(ValueError):
        frame_bits_fast(2048, b"")


def _expected(frames: list[tuple[int, int, bytes]], bit_ns: int) -> list[tuple[int, int]]:
    """First principles: (queued ns, id, data) -> [(id, last bit's instant)] in bus order. The
    bus goes idle, every frame queued by then competes, the lowest identifier wins and holds
    the bus for its bits (frame_bits: the frame's own stuff bits, interframe space included)."""
    waiting = sorted(frames)
    t, out = 0, []
    while waiting:
        t = max(t, min(q for q, _, _ in waiting))
        q, fid, data = min((f for f in waiting if f[0] <= t), key=lambda f: f[1])
        waiting.remove((q, fid, data))
        t += frame_bits(fid, data) * bit_ns
        out.append((fid, t))
    return out


def test_the_model_arbitrates_by_identifier_and_never_preempts():
    m = BusModel(1e6)
    plant = [
        (0, 0x100, b"\x90\x13\x7a\xbb\x45\x0b\xd6"),
        (0, 0x101, b"\xff\xff\x0f\x27\x00\x00\x00\xc9"),
        (0, 0x110, b"\xce\x19\x7c\x13\x91\x13\x00\xd4"),
        (0, 0x020, b"\x00\x00\xdf"),
    ]
    fsw = [(250 * US, 0x010, b"\xce\x19\x01\x00\x07")]  # queued while 0x101 is on the bus
    for i, (q, fid, data) in enumerate(plant + fsw):
        m.add(q, fid, data, sender=1 if i < 4 else 2, seq=i, payload=fid)
    got = []
    while (x := m.pop(10_000 * US)) is not None:
        got.append((x[2], x[1]))
    want = _expected(plant + fsw, US)
    assert got == want
    assert [fid for fid, _ in got] == [0x020, 0x100, 0x101, 0x010, 0x110]  # 0x010 waits, then beats 0x110
    assert m.report()["latency_us"]["0x010"]["max"] == (want[3][1] - 250 * US) / US


def test_nothing_is_handed_over_before_its_last_bit_nor_before_it_is_known():
    m = BusModel(5e5)  # 2 us a bit
    m.add(0, 0x100, b"\x01", 1, 0, "a")
    end = frame_bits(0x100, b"\x01") * 2 * US
    assert m.pop(end - 1) is None
    assert m.pop(end, known_ns=-1) is None  # its start not yet covered by what is known
    assert m.pop(end)[1:] == (end, 0x100, "a")


def _pair(tmp_path):
    chan = str(tmp_path / "bus")
    a = can.Bus(interface="hmw_ipc", channel=chan, bitrate=1e6, bus_clock="sim")
    b = can.Bus(interface="hmw_ipc", channel=chan, bitrate=1e6, bus_clock="sim")
    time.sleep(0.06)  # past SCAN_S: each has seen the other
    a.send(can.Message(arbitration_id=0x7FF, data=b"", is_extended_id=False))  # hello traffic, at t = 0
    return a, b


def _take_until(bus: IpcBus, t_ns: int, timeout_s: float = 5.0) -> list[can.Message]:
    """The lockstep rule: the clock to t_ns, then wait until the other member has promised that
    far, and take every frame crossed by then."""
    bus.advance(t_ns)
    t_end = time.monotonic() + timeout_s
    while not bus.reached(t_ns):
        assert time.monotonic() < t_end, "the other member never promised that far"
        bus.recv(0.01)
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(m)
    return out


def test_lockstep_delivers_each_frame_of_a_tick_when_its_last_bit_has_crossed(tmp_path):
    """Two members on the simulated clock, a tick as hmw run flies it: the plant queues its
    sensors and SIM_TICK at t_k, the FSW its command at its phase; each member gets exactly
    the frames whose last bit crossed by its instant, stamped with that instant."""
    plant, fsw = _pair(tmp_path)
    try:
        tick = 1_000_000  # t_1 = 1 ms
        burst = [
            (0x100, b"\x84\x13\x84\xbb\x47\x1b\xc6"),
            (0x101, b"\x04\x00\x14\x27\x00\x01\x10\xad"),
            (0x110, b"\xce\x19\x7c\x13\x91\x13\x00\xd4"),
            (0x020, b"\x01\x10\xce"),
        ]
        plant.set_time_ns(tick)
        for fid, data in burst:
            plant.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
        plant.promise(2 * tick)  # nothing more before t_2
        phase = tick + 250 * US
        hello_end = frame_bits(0x7FF, b"") * US
        want = _expected(
            [(0, 0x7FF, b"")] + [(tick, f, d) for f, d in burst] + [(phase, 0x010, b"\xce\x19\x01\x00\x07")],
            US,
        )
        early = _take_until(fsw, phase)  # the FSW at its phase: what has crossed by then
        assert [(m.arbitration_id, round(m.timestamp * 1e9)) for m in early] == [
            (f, t) for f, t in want if t <= phase
        ]
        assert early[0].arbitration_id == 0x7FF and round(early[0].timestamp * 1e9) == hello_end
        fsw.send(can.Message(arbitration_id=0x010, data=b"\xce\x19\x01\x00\x07", is_extended_id=False))
        fsw.promise(2 * tick + 250 * US)
        late = _take_until(fsw, 2 * tick)  # the rest of the plant's burst
        assert [(m.arbitration_id, round(m.timestamp * 1e9)) for m in early + late] == [
            (f, t) for f, t in want if f != 0x010
        ]
        cmd = _take_until(plant, 2 * tick)  # the plant gets the command by t_2
        assert [(m.arbitration_id, round(m.timestamp * 1e9)) for m in cmd] == [
            (f, t) for f, t in want if f == 0x010
        ]
        t_cmd = dict(want)[0x010]
        assert t_cmd > dict(want)[0x101]  # it waited for the frame on the bus, then won
        assert plant.counts()["timing"]["late_knowledge"] == 0 == fsw.counts()["timing"]["late_knowledge"]
    finally:
        plant.shutdown()
        fsw.shutdown()


def test_the_timing_model_is_hmw_ipc_s_and_its_settings_are_checked(tmp_path):
    with pytest.raises(HmwError, match="--bitrate"):
        bus_config("remote", None, timing={"bitrate": 1e6})
    assert bus_config("hmw_ipc", str(tmp_path), timing={"bitrate": 1e6, "bus_clock": "sim"})["bitrate"] == 1e6
    with pytest.raises(ValueError, match="bus_clock"):
        IpcBus(channel=str(tmp_path / "x"), bitrate=1e6, bus_clock="wall")
    bad = subprocess.run(
        [sys.executable, "-m", "tools.cli", "run", "--bitrate", "5", "--duration", "1"],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "--bitrate" in bad.stderr and "10000 to 1e7" in bad.stderr


def test_a_lockstep_flight_on_can_timing_logs_the_bus_as_it_was(tmp_path):
    """A short flight at 1 Mbit/s: can.log in bus order, each frame stamped with its last bit's
    instant, tick by tick the schedule worked out from first principles from the plant's
    frames (queued at t_k) and the FSW's (queued when its inertial sample had crossed);
    summary.json has every frame's latency within the analysis' bounds, and what each node
    took is the model's schedule."""
    out = tmp_path / "f"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "--duration",
            "0.3",
            "--quiet",
            "--rerun",
            "off",
            "--mavlink",
            "off",
            "--bitrate",
            "1e6",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    log = list(can.LogReader(str(out / "can.log")))
    stamps = [round(m.timestamp * 1e9) for m in log]
    assert stamps == sorted(stamps) and len(log) > 300 * 4
    fsw_ids = {m.frame_id for m in database().messages if m.senders == ["FSW"]}
    for k in (100, 201, 250):  # ticks with and without the slower frames
        t_k = k * 1_000_000
        tick = [(m, t) for m, t in zip(log, stamps) if t_k < t <= t_k + 1_000_000]
        inertial = next(t for m, t in tick if m.arbitration_id == 0x101)
        q_fsw = max(inertial, t_k + 250 * US)  # its phase, or its sample's arrival if later
        queued = [
            (q_fsw if m.arbitration_id in fsw_ids else t_k, m.arbitration_id, bytes(m.data)) for m, _ in tick
        ]
        assert [(m.arbitration_id, t) for m, t in tick] == _expected(queued, US), k
    s = json.loads((out / "summary.json").read_text())
    bt = s["bus_timing"]
    assert bt["bitrate"] == 1e6 and bt["late_knowledge"] == {"hub": 0, "fsw": 0, "plant": 0}
    for name, f in bt["frames"].items():
        a = f["analysis_us"]
        assert a["best_us"] <= f["model_us"]["min"] and f["model_us"]["max"] <= a["worst_us"], name
        for took in (v for k, v in f.items() if k.endswith("_took_us")):  # the same schedule (the last
            m = f["model_us"]  # tick's frames not taken)
            assert m["min"] <= took["min"] <= took["max"] <= m["max"] and took["n"] >= m["n"] - 2, name
    assert s["completed"] and s["frames"]["dropped"] == 0


def test_an_overloaded_bus_drops_a_waiting_frame_for_its_successor():
    """One mailbox per identifier: a low-priority frame still waiting when its sender queues
    the next one of that identifier is replaced (counted), so nothing queues without bound."""
    m = BusModel(1e6)
    for k in range(5):  # every 100 us: a high-priority frame of 100+ us
        m.add(k * 100 * US, 0x010, b"\x00" * 8, 1, 2 * k, ("hi", k))
        m.add(k * 100 * US, 0x700, b"\x00" * 8, 2, 2 * k + 1, ("lo", k))
    got = []
    while (x := m.pop(10_000 * US)) is not None:
        got.append(x[3])
    assert got[:5] == [("hi", k) for k in range(5)] and got[5:] == [("lo", 4)]
    assert m.report()["overwritten"] == {"0x700": 4}


def test_a_frame_that_never_wins_keeps_one_mailbox_not_a_queue():
    """A bus over-full with high-priority frames: the starved identifier holds one frame,
    the newest, however long the flight (each older one replaced, counted)."""
    m = BusModel(2.5e5)  # 4 us a bit: 0x010 with 8 bytes takes > 440 us
    for k in range(200):
        for j in range(3):  # three every 1 ms: more than the bus carries
            m.add(k * 1000 * US + j, 0x010 + j, b"\x00" * 8, 1, 4 * k + j)
        m.add(k * 1000 * US, 0x700, b"\x00" * 8, 2, 4 * k + 3)
        while m.pop(k * 1000 * US) is not None:
            pass
        ids = [e[0][0] for e in m.pending]
        assert all(ids.count(i) <= 2 for i in ids), ids  # the newest, and one still undecided at most
    assert m.report()["overwritten"]["0x700"] >= 190


def test_a_can_fd_frame_s_exact_length_is_worked_out_bit_by_bit_and_within_the_worst_case():
    """CAN FD (ISO 11898-1:2015) from first principles for one frame, then random frames: never
    longer than the worst case the schedule analysis uses, the data phase at the data rate."""
    # id 0x7FF, 12 bytes of 0x55: SOF 0 then eleven 1s (stuff after the 5th and the 10th 1),
    # RRS 0, IDE 0, FDF 1, res 0, BRS 1: 17 bits, 2 stuff bits in the arbitration phase
    nominal, data_bits = fd_frame_bits(0x7FF, b"\x55" * 12)
    assert nominal == 17 + 2 + 13
    # ESI 0, DLC 1001 (12 bytes), 96 alternating data bits: no run of five, so no stuff bit;
    # stuff count 4, CRC-17, fixed stuff bits 1 + 21 // 4 = 6
    assert data_bits == 1 + 4 + 96 + 4 + 17 + 6
    at = transmission_ns(0x7FF, b"\x55" * 12, 1e6, 5e6, fd=True, brs=True)
    assert at == round(nominal * 1000 + data_bits * 200)
    assert transmission_ns(0x7FF, b"\x55" * 12, 1e6, 5e6, fd=True, brs=False) == (nominal + data_bits) * 1000
    rng = random.Random(26)
    for _ in range(2000):
        fid, n = rng.randrange(2048), rng.choice((0, 3, 8, 12, 20, 33, 64))
        data = bytes(rng.choice((0x00, 0xFF, rng.randrange(256))) for _ in range(n))
        nom, dat = fd_frame_bits(fid, data)
        wn, wd = fd_worst_case_bits(n)
        assert nom + dat <= wn + wd and dat >= 5 + 8 * fd_payload(n) + 4 + 17 + 6, (fid, data)


def test_bus_exchange_cost_study_flies_every_frame():
    """tools.studies.bus_exchange_cost: both members' lockstep ticks run to the end, timed
    and untimed, every frame copied to the tap (3 burst frames + SIM_TICK + the command a
    tick, the actuators every 4th), and a finite CPU cost comes out."""
    import math

    from tools.studies.bus_exchange_cost import cpu_us_per_tick

    for rate in (0.0, 1e6):
        cost, logged = cpu_us_per_tick(rate, 100)
        assert math.isfinite(cost) and cost > 0
        assert logged == 150 * 4 + 150 // 4 + (150 % 4 > 0), (rate, logged)
