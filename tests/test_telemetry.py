"""MAVLink telemetry and the PARAM protocol, with a pymavlink ground station on loopback."""

import os
import socket
import threading
import time

import numpy as np

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from flightsw.telemetry import NAMED_VALUES, RX_COUNTERS, Telemetry, parse_url  # noqa: E402
from link.errors import HmwError  # noqa: E402
from tools.flight import Flight, FlightSpec  # noqa: E402



def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GroundStation(threading.Thread):
    """Waits for the vehicle, downloads the parameters, waits for the wings to pass
    chi = 0.1, sets MRPH_ENABLE = 0 (the wings then retract), then sends two bad
    PARAM_SETs."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
        self.params: dict[str, float] = {}
        self.heartbeat = None
        self.acks: list = []
        self.texts: list[str] = []
        self.chi: list[tuple[float, float]] = []   # (time, chi_l) from NAMED_VALUE_FLOAT
        self.set_at = None
        self.done = threading.Event()
        self.stop = threading.Event()       # set when the flight is over

    def _pump(self, seconds: float, until=None):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end and not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is None:
                continue
            t = m.get_type()
            if t == "HEARTBEAT" and self.heartbeat is None:
                self.heartbeat = m
            elif t == "PARAM_VALUE":
                self.params[m.param_id] = m.param_value
                self.acks.append((m.param_id, m.param_value))
            elif t == "STATUSTEXT":
                self.texts.append(m.text)
            elif t == "NAMED_VALUE_FLOAT" and m.name == "chi_l":
                self.chi.append((time.monotonic(), m.value))
            if until is not None and until():
                return True
        return False

    def run(self):
        try:
            assert self._pump(60, lambda: self.heartbeat is not None)
            self.conn.mav.param_request_list_send(1, 1)
            self._pump(10, lambda: len(self.params) == len(PARAMS))
            self._pump(30, lambda: self.chi and self.chi[-1][1] > 0.1)   # the wings are moving out
            self.acks.clear()
            self.set_at = time.monotonic()
            self.conn.mav.param_set_send(1, 1, b"MRPH_ENABLE", 0.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            self._pump(5, lambda: any(a[0] == "MRPH_ENABLE" for a in self.acks))
            self.conn.mav.param_set_send(1, 1, b"CTL_TAU", float("nan"), mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            self.conn.mav.param_set_send(1, 1, b"NO_SUCH", 1.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            self._pump(30)
        finally:
            self.done.set()


def test_ground_station_downloads_sets_and_is_refused(tmp_path):
    port = _free_port()
    gcs = GroundStation(port)
    gcs.start()
    spec = FlightSpec(out=tmp_path, duration_s=12.0, quiet=True, extra_fsw=["--mavlink", f"udpout:127.0.0.1:{port}"])
    summary = Flight(spec).fly()
    gcs.stop.set()
    gcs.done.wait(10)
    assert summary["completed"], summary["events"]             # the bad sets did not stop the flight
    assert gcs.heartbeat.type == mavutil.mavlink.MAV_TYPE_FIXED_WING
    assert gcs.heartbeat.autopilot == mavutil.mavlink.MAV_AUTOPILOT_GENERIC
    assert set(gcs.params) == {p.name for p in PARAMS}
    assert ("MRPH_ENABLE", 0.0) in gcs.acks
    tau = [v for n, v in gcs.acks if n == "CTL_TAU"]
    assert tau and tau[-1] == pytest.approx(0.08)              # refused: the old value comes back
    assert any("param-refused" in t and "CTL_TAU" in t for t in gcs.texts)
    assert any("param-refused" in t and "NO_SUCH" in t for t in gcs.texts)
    kinds = [e["kind"] for e in summary["events"]]
    assert kinds.count("param-set") == 1 and kinds.count("param-refused") == 2
    # the flight's behaviour changed: with the schedule off the wings retract
    after = [v for t, v in gcs.chi if t > gcs.set_at + 0.5]
    before = [v for t, v in gcs.chi if t <= gcs.set_at]
    assert before and after and after[-1] < max(before) - 0.01


def test_tlog_has_the_rates_of_the_table(tmp_path):
    duration = 4.0
    spec = FlightSpec(out=tmp_path, duration_s=duration, quiet=True, extra_fsw=["--mavlink", f"udpout:127.0.0.1:{_free_port()}"])
    summary = Flight(spec).fly()
    assert summary["completed"] and summary["artifacts"]["tlog"] == "telemetry.tlog"
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    counts: dict[str, int] = {}
    names: dict[str, int] = {}
    stamps = []
    while (m := log.recv_match()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        stamps.append(m._timestamp)
        if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
            names[m.name] = names.get(m.name, 0) + 1
    ticks_s = duration + 1e-3                                  # ticks 0..N
    for kind, hz in (("ATTITUDE", 50), ("SERVO_OUTPUT_RAW", 10), ("HEARTBEAT", 1), ("SYS_STATUS", 1),
                     ("SYSTEM_TIME", 1)):
        assert abs(counts.get(kind, 0) - hz * ticks_s) <= 1 + 0.02 * hz * ticks_s, (kind, counts)
    assert set(names) == set(NAMED_VALUES) | set(RX_COUNTERS)
    assert all(abs(names[n] - 10 * ticks_s) <= 1 for n in NAMED_VALUES)
    assert all(abs(names[n] - ticks_s) <= 1 for n in RX_COUNTERS)
    assert stamps == sorted(stamps) and stamps[0] > 1.6e9     # UNIX seconds, in order


def test_malformed_bytes_are_counted_not_fatal(tmp_path):
    class Node:     # what Telemetry reads of the FSW (a RingView in flight), for a standalone check
        params = {p.name: p.default for p in PARAMS}

        def new_acks(self):
            return ()

        def new_events(self):
            return ()
    port = _free_port()
    tm = Telemetry(Node(), f"udpout:127.0.0.1:{port}", tmp_path / "t.tlog", 1000.0)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            rng = np.random.default_rng(3)
            blobs = [b"\xfd\x09garbage", b"\xfe" * 40] + [bytes(rng.integers(0, 256, 300, dtype="uint8")) for _ in range(20)]
            for blob in blobs:
                s.sendto(blob, tm.sock.getsockname())
        time.sleep(0.05)
        tm.poll()
        assert tm.received == 0 and tm.bad_bytes > 0
    finally:
        tm.close()


def test_slot_table_spreads_the_messages():
    tm = Telemetry(object(), f"udpout:127.0.0.1:{_free_port()}", None, 1000.0)
    try:
        used = [s for s in tm.slots if s is not None]
        assert len(used) == 50 + 10 * (1 + len(NAMED_VALUES)) + 3 + len(RX_COUNTERS)   # one message per tick at most
        assert sum(1 for s in tm.slots if s == "attitude") == 50
    finally:
        tm.close()


def test_ground_station_must_be_on_loopback():
    assert parse_url("udpout:127.0.0.1:14550") == ("127.0.0.1", 14550)
    for bad in ("udpout:10.1.1.1:14550", "udp:127.0.0.1:1", "udpout:127.0.0.1:x"):
        with pytest.raises(HmwError, match="--mavlink"):
            parse_url(bad)
