"""The interface: DBC conventions, codecs against cantools, frame validation, the bus
budget, the hub's bounded queues, the loopback-only rule."""

import math
import time

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from link.errors import HmwError
from link.runtime.peers import LockstepWatch
from link.wire.can_db import bus_load, database, worst_case_bits
from link.wire.codec import BAD_CHECKSUM, BAD_LENGTH, SATURATED_SHIFT, CounterMonitor, all_codecs, codec
from link.wire.frames import RxTable, TxFrame
from link.wire.hub import BoundedVirtualBus, SimClock, stats
from link.wire.transport import bus_config

MESSAGES = sorted(database().messages, key=lambda m: m.frame_id)
MESSAGES_BY_NAME = {m.name: m for m in MESSAGES}


def test_every_frame_follows_the_conventions():
    ids = [m.frame_id for m in MESSAGES]
    assert all(i < 0x800 for i in ids) and len(set(ids)) == len(ids)
    kinds = {m.name: m.frame_id for m in MESSAGES}
    # priority: commands before the tick before sensors before status
    assert max(kinds["FSW_ELEVATOR_CMD"], kinds["FSW_MORPH_CMD"]) < kinds["SIM_TICK"]
    assert kinds["SIM_TICK"] < min(kinds["PLANT_AIR_DATA"], kinds["PLANT_INERTIAL"], kinds["PLANT_ACTUATORS"])
    assert max(kinds["PLANT_AIR_DATA"], kinds["PLANT_ACTUATORS"]) < min(
        kinds["FSW_STATUS"], kinds["PLANT_STATUS"]
    )
    for m in MESSAGES:
        assert m.cycle_time and m.cycle_time > 0, m.name
        names = [s.name for s in m.signals]
        assert "counter" in names and "checksum" in names, m.name
        codec(m.name)   # raises if the counter / checksum layout is off


def _value_strategy(message, name):
    s = message.get_signal_by_name(name)
    raw = st.integers(min_value=round((s.minimum - s.offset) / s.scale),
                      max_value=round((s.maximum - s.offset) / s.scale))
    return raw.map(lambda r: r * s.scale + s.offset)


def _raw_ends(s) -> tuple[int, int]:
    return round((s.minimum - s.offset) / s.scale), round((s.maximum - s.offset) / s.scale)


@st.composite
def frames(draw):
    m = draw(st.sampled_from(MESSAGES))
    c = codec(m.name)
    values = [draw(_value_strategy(m, n)) for n in c.signals]
    jitter = [draw(st.floats(-0.49, 0.49)) * m.get_signal_by_name(n).scale for n in c.signals]
    return m, c, values, jitter, draw(st.integers(0, 15))


@settings(max_examples=600, deadline=None)
@given(frames())
def test_codecs_are_byte_identical_to_cantools(frame):
    m, c, values, jitter, counter = frame
    # any in-range value, not only exact multiples of the resolution
    s_min = [m.get_signal_by_name(n).minimum for n in c.signals]
    s_max = [m.get_signal_by_name(n).maximum for n in c.signals]
    physical = [min(max(v + j, lo), hi) for v, j, lo, hi in zip(values, jitter, s_min, s_max)]
    msg = c.new_message()
    assert c.encode(physical, counter, msg.data)
    data = {n: v for n, v in zip(c.signals, physical)}
    data["counter"] = counter
    data["checksum"] = msg.data[-1]
    assert bytes(msg.data) == m.encode(data)
    out = [0.0] * len(c.signals)
    ends = [_raw_ends(m.get_signal_by_name(n)) for n in c.signals]
    saturated = sum(
        1 << i
        for i, (n, v) in enumerate(zip(c.signals, physical))
        if n in c.saturating
        and round((v - m.get_signal_by_name(n).offset) / m.get_signal_by_name(n).scale) in ends[i]
    )
    assert c.decode(msg.data, out) == counter | saturated << SATURATED_SHIFT
    ref = m.decode(bytes(msg.data), decode_choices=False)
    assert out == pytest.approx([ref[n] for n in c.signals], rel=0, abs=1e-12)


# signals that are numbers, not enumerations (scaled, or counts and stamps)
_NUMERIC = {"counter", "checksum", "tick"}


def _enumerated(m):
    return [s for s in m.signals if s.scale == 1 and s.offset == 0 and not s.unit and s.name not in _NUMERIC]


def test_every_enumerated_signal_has_a_val_table_that_decodes_the_codes_the_software_sends():
    from flightsw.laws import FAULT_LOW_G1, FAULT_NON_FINITE
    from link.wire import protocol as pr

    assert all(s.choices for m in MESSAGES for s in _enumerated(m)), \
        [f"{m.name}.{s.name}" for m in MESSAGES for s in _enumerated(m) if not s.choices]
    act_bits = {
        pr.ACT_ELEVATOR_AT_LIMIT: "elevator_at_limit",
        pr.ACT_ELEVATOR_RATE_LIMITED: "elevator_rate_limited",
        pr.ACT_LEFT_AT_LIMIT: "left_wing_at_limit",
        pr.ACT_RIGHT_AT_LIMIT: "right_wing_at_limit",
    }
    from flightsw.schema import FAULT_BIT_ELEVATOR

    fault_bits = {1 << FAULT_LOW_G1: "law_low_g1", 1 << FAULT_NON_FINITE: "law_non_finite",
                  FAULT_BIT_ELEVATOR: "elevator_mismatch"}
    cases = [("FSW_STATUS", "mode", pr.NODE_MODE_NAMES), ("PLANT_STATUS", "mode", pr.NODE_MODE_NAMES),
             ("PLANT_STATUS", "faults", {0: "none"}), ("FSW_MORPH_CMD", "morph_enable", {0: "off", 1: "on"})]
    for bits, frame, sig in ((act_bits, "PLANT_ACTUATORS", "status"), (fault_bits, "FSW_STATUS", "faults")):
        every = {0: "none"}                      # every combination of the bits, named bit by bit
        for value in range(1, sum(bits) + 1):
            if value & ~sum(bits) == 0:
                every[value] = "|".join(n for b, n in sorted(bits.items()) if value & b)
        cases.append((frame, sig, every))
    for frame, sig, names in cases:
        c, m = codec(frame), MESSAGES_BY_NAME[frame]
        for value, name in names.items():  # the frame as the software encodes it, as cantools reads it
            values = [0.0] * len(c.signals)
            values[c.signals.index(sig)] = value
            msg = c.new_message()
            c.encode(values, 0, msg.data)
            decoded = m.decode(bytes(msg.data), decode_choices=True)[sig]
            assert str(decoded) == name, (frame, sig, value, decoded)
        assert set(m.get_signal_by_name(sig).choices) == set(names), (frame, sig)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(MESSAGES), st.binary(min_size=0, max_size=8))
def test_decoder_rejects_what_it_should_and_never_raises(m, payload):
    c = codec(m.name)
    out = [0.0] * len(c.signals)
    r = c.decode(bytearray(payload), out)
    if len(payload) != m.length:
        assert r == BAD_LENGTH
    elif (sum(payload) + (m.frame_id & 0xFF) + (m.frame_id >> 8) + 1) & 0xFF:
        assert r == BAD_CHECKSUM
    else:
        assert r >= -3 and r >> SATURATED_SHIFT < 1 << len(c.signals)


def test_encoder_saturates_and_reports_bad_values():
    c = codec("FSW_ELEVATOR_CMD")
    msg = c.new_message()
    out = [0.0, 0.0]
    for bad, sent in ((1e9, 32.767), (-1e9, -32.767), (math.nan, -32.767), (math.inf, -32.767)):
        values = [bad, 7]
        assert not c.encode(values, 0, msg.data)
        assert values[0] == pytest.approx(sent)                  # what went out, in place of what was asked
        assert c.decode(msg.data, out) == 1 << SATURATED_SHIFT   # counter 0, delta_cmd at a range end
        assert out[0] == pytest.approx(sent)
    values = [32.766, 7]                                         # one LSB inside: not saturated
    assert c.encode(values, 3, msg.data) and c.decode(msg.data, out) == 3


def test_rx_table_counts_every_reason():
    tx = TxFrame("PLANT_INERTIAL")
    rx = RxTable(["PLANT_INERTIAL"])
    bus_a = can.Bus(interface="virtual", channel="t-rx")
    bus_b = can.Bus(interface="virtual", channel="t-rx")
    try:
        for k in range(5):
            tx.values[:] = [1.0 * k, 2.0, k]
            tx.send(bus_a)
        tx.counter = (tx.counter + 3) & 15        # three frames lost
        tx.send(bus_a)
        tx.counter = (tx.counter - 1) & 15        # a repeat
        tx.send(bus_a)
        bad = can.Message(arbitration_id=0x101, data=bytes(8), is_extended_id=False)
        bus_a.send(bad)                           # checksum
        bus_a.send(can.Message(arbitration_id=0x101, data=bytes(3), is_extended_id=False))
        bus_a.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
        while (msg := bus_b.recv(0.1)) is not None:
            rx.feed(msg)
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    f = rx.by_name["PLANT_INERTIAL"]
    assert f.received == 6 and f.values[0] == pytest.approx(4.0)
    assert rx.lost() == 3 and rx.repeats() == 1
    assert rx.invalid["checksum"] == 1 and rx.invalid["length"] == 1 and rx.unknown == 1


def test_a_saturated_value_is_sent_as_the_range_end_and_known_to_the_receiver():
    tx = TxFrame("PLANT_INERTIAL")
    rx = RxTable(["PLANT_INERTIAL"])
    bus_a = can.Bus(interface="virtual", channel="t-sat")
    bus_b = can.Bus(interface="virtual", channel="t-sat")
    try:
        for theta in (-108.8, -5000.0, 50.0, 1e6):
            tx.values[:] = [10.0, theta, 0]
            tx.send(bus_a)
            assert tx.last_saturated == (abs(theta) > 4194.302)
            assert tx.values[1] == pytest.approx(max(-4194.302, min(4194.302, theta)))   # as sent
            rx.feed(bus_b.recv(1.0))
            f = rx.by_name["PLANT_INERTIAL"]
            assert f.values[1] == pytest.approx(tx.values[1]) and f.saturated_mask == (
                2 if tx.last_saturated else 0
            )
    finally:
        bus_a.shutdown()
        bus_b.shutdown()
    assert tx.saturated == 2 and rx.counts()["saturated"] == 2
    assert rx.counts()["saturated_signals"] == {"PLANT_INERTIAL.theta": 2}


def test_counter_monitor_wraps():
    mon = CounterMonitor()
    for c in [14, 15, 0, 1, 3]:
        mon.update(c)
    assert mon.lost == 1 and mon.repeats == 0


def test_counter_monitor_counts_an_outage_longer_than_half_the_counter_as_lost_not_backward():
    """A 4-bit counter alone takes a gap of 13 frames (a step of 14) for a step back; with the
    periods elapsed on the receiver's clock it is 13 frames lost (the bus-off of issue 25: the
    250 Hz actuator frame silent 56 ms), a 52-frame gap is 52 lost, not 4, and a tick or two of
    jitter changes nothing; within 8 periods the counter decides, as before."""
    alone, timed = CounterMonitor(), CounterMonitor()
    for mon, periods in ((alone, 0.0), (timed, 14.0)):
        mon.update(9)
        mon.update((9 + 14) & 15, periods)
    assert (alone.backward, alone.lost) == (1, 0)
    assert (timed.backward, timed.lost) == (0, 13)
    for periods in (51.0, 53.0, 54.5):
        mon = CounterMonitor()
        mon.update(7)
        assert mon.update((7 + 53) & 15, periods) and (mon.lost, mon.backward) == (52, 0)
    mon = CounterMonitor()
    mon.update(3)
    assert not mon.update(3, 40.0) and mon.repeats == 1 and mon.lost == 0  # a resent burst: a repeat
    mon.update(1, 2.0)  # a step back within 8 periods: backward, as before
    assert mon.backward == 1


def test_rx_table_gives_the_monitor_the_periods_elapsed_from_the_receiver_s_ticks():
    tx = TxFrame("PLANT_ACTUATORS")
    rx = RxTable(["PLANT_ACTUATORS"], rate_hz=1000.0)  # a 4 ms frame: 4 ticks a period

    class Bus:
        def send(self, msg):
            rx.feed(msg, self.tick)

    bus = Bus()
    for k in range(0, 1000, 4):
        if 500 <= k < 556:  # 14 frames never reach the receiver (its counter still advances)
            tx.counter = (tx.counter + 1) & 15
            continue
        bus.tick = k
        tx.send(bus)
    f = rx.by_name["PLANT_ACTUATORS"]
    assert (f.monitor.lost, f.monitor.backward) == (14, 0) and f.received == 250 - 14


def test_bus_load_budget_is_under_half_at_1khz():
    assert worst_case_bits(8) == 135 and worst_case_bits(0) == 55
    for lockstep in (True, False):
        assert bus_load(1000.0, lockstep)["load"] <= 0.5
    assert bus_load(1000.0, True)["load"] > bus_load(1000.0, False)["load"]


def test_hub_queue_is_bounded_and_never_blocks_the_sender():
    before = stats["dropped"]
    sender = BoundedVirtualBus(channel="t-bounded", rx_queue_size=8)
    stalled = BoundedVirtualBus(channel="t-bounded", rx_queue_size=8)
    try:
        for i in range(20):
            sender.send(can.Message(arbitration_id=0x10, data=bytes([i]), is_extended_id=False))
        got = [stalled.recv(0.0).data[0] for _ in range(8)]
        assert stalled.recv(0.0) is None
    finally:
        sender.shutdown()
        stalled.shutdown()
    assert got == list(range(12, 20))              # the oldest were dropped
    assert stats["dropped"] - before == 12


def test_sim_clock_stamps_in_simulated_time():
    clock = SimClock(1000.0)
    tick, elev = TxFrame("SIM_TICK"), TxFrame("FSW_ELEVATOR_CMD")
    stamps = []
    for k in range(4100):                          # across the 12-bit wrap
        tick.values[0] = k % 4096
        tick.codec.encode(tick.values, 0, tick.msg.data)
        stamps.append(clock.stamp(tick.msg))
        elev.values[:] = [0.0, k % 4096]
        elev.codec.encode(elev.values, 0, elev.msg.data)
        clock.stamp(elev.msg)
    assert stamps[:2] == pytest.approx([0.0, 0.001])
    assert stamps[4094:4098] == pytest.approx([4.094, 4.095, 4.096, 4.097])


def test_only_the_loopback_hub_is_accepted():
    assert bus_config("remote", "ws://127.0.0.1:1234/")["channel"] == "ws://127.0.0.1:1234/"
    assert bus_config("socketcan", "vcan0") == {"interface": "socketcan", "channel": "vcan0"}
    with pytest.raises(HmwError, match="127.0.0.1"):
        bus_config("remote", "ws://10.0.0.5:54701/")


def test_every_frame_has_a_codec():
    assert set(all_codecs()) == {m.frame_id for m in MESSAGES}


def test_two_senders_on_one_id_show_as_backward_steps():
    one, two = CounterMonitor(), CounterMonitor()
    for k in range(40):
        one.update(k & 15)
    a, b = 0, 9                                   # two senders, interleaved, out of phase
    for _ in range(20):
        two.update(a & 15)
        two.update(b & 15)
        a, b = a + 1, b + 1
    assert one.backward == 0 and one.lost == 0
    assert two.backward >= 19


def test_node_bus_reconnects_with_backoff_and_resends_its_last_burst():
    import socket
    import threading

    from link.wire.hub import Hub
    from link.wire.transport import NodeBus, bus_config

    with socket.socket() as probe:                 # a port nothing listens on, yet
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gone = can.Bus(interface="virtual", channel="nodebus-gone")
    gone.shutdown()                                # the bus the node had has gone away
    seen = []
    nb = NodeBus(gone, bus_config("remote", f"ws://127.0.0.1:{port}/"), backoff_s=(0.01, 0.04),
                 on_change=lambda kind, text: seen.append(kind))
    frame = can.Message(arbitration_id=0x101, data=b"\x01\x02", is_extended_id=False)
    nb.mark()
    assert nb.send(frame) is False and not nb.up and nb.tx_lost == 1 and seen == ["down"]
    time.sleep(0.3)
    assert 3 <= nb.attempts <= 12                  # 10, 20, 40, 40 ... ms: backing off
    assert nb.recv(0.01) is None and not nb.resend_if_reconnected()
    hub = Hub(port=port)
    threading.Thread(target=hub.serve, daemon=True).start()
    peer = can.Bus(interface="remote", channel=hub.url)
    try:
        t_end = time.monotonic() + 5.0
        while not nb.up and time.monotonic() < t_end:
            nb.recv(0.05)
        assert nb.up and nb.generation == 1 and seen == ["down", "up"]
        assert nb.history[0][1] > nb.history[0][0]
        assert nb.resend_if_reconnected()          # the frame lost with the old bus goes again
        got = peer.recv(2.0)
        assert got is not None and got.arbitration_id == 0x101 and bytes(got.data) == b"\x01\x02"
        assert not nb.resend_if_reconnected()      # not again within RESEND_S
        nb.mark()
        time.sleep(0.06)
        assert not nb.resend_if_reconnected()      # a new burst: nothing to resend
        assert nb.send(frame) and nb.counts()["tx_lost"] == 1
    finally:
        peer.shutdown()
        nb.shutdown()
        hub.stop()


def test_lockstep_watch_names_a_silent_peer_and_a_lost_bus(monkeypatch):
    """A lockstep node stops with a clear message: the other node silent with the bus up,
    or the bus not back within its time; a reconnection starts the silence over."""
    import socket

    from link.wire import protocol as pr
    from link.wire.transport import NodeBus, bus_config

    monkeypatch.setattr(pr, "LOCKSTEP_TIMEOUT_S", 0.1)
    monkeypatch.setattr(pr, "LOCKSTEP_BUS_TIMEOUT_S", 0.2)
    quiet = can.Bus(interface="virtual", channel="watch-quiet")
    up = NodeBus(quiet)
    watch = LockstepWatch(up)
    assert watch.expired("plant") is None
    time.sleep(0.12)
    kind, text = watch.expired("plant")
    assert kind == "plant-silent" and "nothing from the plant for 0.1 s" in text
    other = can.Bus(interface="virtual", channel="watch-quiet")
    other.send(can.Message(arbitration_id=0x020, data=b"\x00\x00\x00", is_extended_id=False))
    assert watch.recv(0.5) is not None               # a frame from the other node ...
    assert watch.expired("plant") is None            # ... starts the silence over
    other.shutdown()
    up.shutdown()

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gone = can.Bus(interface="virtual", channel="watch-gone")
    gone.shutdown()
    down = NodeBus(gone, bus_config("remote", f"ws://127.0.0.1:{port}/"), backoff_s=(0.01, 0.02))
    try:
        watch = LockstepWatch(down)
        down.recv(0.0)                              # finds the bus gone
        time.sleep(0.15)
        assert watch.expired("fsw") is None         # down, but not for long yet (and not "silent")
        time.sleep(0.1)
        kind, text = watch.expired("fsw")
        assert kind == "bus-lost" and "did not come back within 0.2 s" in text and "attempts" in text
    finally:
        down.shutdown()


@pytest.mark.parametrize("realistic", [False, True], ids=["ideal", "realistic"])
def test_every_scenario_fits_the_dbc_ranges(realistic):
    """The plant's truth over every case of the paper's five scenarios (all controllers, both
    signs of the uncertainty; lost runs up to the loss), plus 6 sigma of sensor noise, stays
    strictly inside the range of the signal that carries it (tools.analysis.signal_ranges), so no
    frame of a flight is clipped; the elevator's travel is inside delta's range."""
    from link.model.vehicle import load_vehicle
    from tools.analysis.signal_ranges import extremes

    worst, runs = extremes(realistic)
    assert runs == 33 and len(worst) == (9 if realistic else 7)
    for (frame, name), (lo, hi, _, _) in worst.items():
        s = MESSAGES_BY_NAME[frame].get_signal_by_name(name)
        saturates = name in codec(frame).saturating          # at a range end: saturated
        inside = (s.minimum < lo and hi < s.maximum) if saturates else (s.minimum <= lo and hi < s.maximum)
        assert inside, f"{frame}.{name}: {lo:.3f}..{hi:.3f} outside [{s.minimum}, {s.maximum}]"
    limit_deg = math.degrees(load_vehicle().elevator_limit_rad)
    for frame, name in (("PLANT_ACTUATORS", "delta"), ("FSW_ELEVATOR_CMD", "delta_cmd")):
        s = MESSAGES_BY_NAME[frame].get_signal_by_name(name)
        assert s.minimum < -limit_deg and limit_deg < s.maximum


def test_the_node_bus_is_a_python_can_bus():
    """NodeBus is a BusABC around the bus it opened: send, recv, filters, iteration and the
    context manager as python-can's own buses have them."""
    from link.wire.transport import NodeBus

    other = can.Bus(interface="virtual", channel="nodebus-abc")
    with NodeBus(can.Bus(interface="virtual", channel="nodebus-abc")) as nb:
        assert isinstance(nb, can.BusABC) and "reopened" in nb.channel_info
        assert nb.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False)) is True
        assert other.recv(1.0).arbitration_id == 0x100
        nb.set_filters([{"can_id": 0x020, "can_mask": 0x7FF, "extended": False}])
        for i in (0x010, 0x020):
            other.send(can.Message(arbitration_id=i, data=b"\x00", is_extended_id=False))
        assert nb.recv(1.0).arbitration_id == 0x020 and nb.recv(0.05) is None    # 0x010 filtered out
        other.send(can.Message(arbitration_id=0x020, data=b"\x02", is_extended_id=False))
        assert next(iter(nb)).data == bytearray(b"\x02")
    assert nb._is_shutdown
    other.shutdown()
