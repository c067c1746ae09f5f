"""MAVLink telemetry and the PARAM protocol, with a pymavlink ground station on loopback."""

import os
import re
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from flightsw.telemetry import CPU_GROUPS, CPU_SHARE_NAMES, NAMED_VALUES, RX_COUNTERS, Telemetry, parse_url  # noqa: E402
from link.errors import HmwError  # noqa: E402
from link.runtime.logstream import read_table  # noqa: E402
from tools.system.flight import Flight, FlightSpec  # noqa: E402

MAVLOSS = str(Path(sys.executable).with_name("mavloss.py"))


def mavloss(tlog: Path) -> tuple[int, int]:
    """(packets, lost) as pymavlink's mavloss.py reports them for a tlog."""
    out = subprocess.run(
        [sys.executable, MAVLOSS, str(tlog)], capture_output=True, text=True, check=True
    ).stdout
    m = re.search(r"Total: (\d+) packets, (\d+) lost", out)
    assert m, out
    return int(m[1]), int(m[2])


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
        self.chi: list[tuple[float, float]] = []   # (time, chi_left) from NAMED_VALUE_FLOAT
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
            elif t == "NAMED_VALUE_FLOAT" and m.name == "chi_left":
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
            self.conn.mav.param_set_send(
                1, 1, b"CTL_TAU", float("nan"), mavutil.mavlink.MAV_PARAM_TYPE_REAL32
            )
            self.conn.mav.param_set_send(1, 1, b"NO_SUCH", 1.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
            self._pump(30)
        finally:
            self.done.set()


def test_ground_station_downloads_sets_and_is_refused(tmp_path):
    port = _free_port()
    gcs = GroundStation(port)
    gcs.start()
    spec = FlightSpec(out=tmp_path, duration_s=12.0, quiet=True, fsw={"mavlink": f"udpout:127.0.0.1:{port}"})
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
    spec = FlightSpec(
        out=tmp_path, duration_s=duration, quiet=True, fsw={"mavlink": f"udpout:127.0.0.1:{_free_port()}"}
    )
    summary = Flight(spec).fly()
    assert summary["completed"] and summary["artifacts"]["tlog"] == "telemetry.tlog"
    log = mavutil.mavlink_connection(str(tmp_path / "telemetry.tlog"))
    counts: dict[str, int] = {}
    names: dict[str, int] = {}
    stamps = []
    budget: dict[str, list] = {}                               # group -> [(t_us, mean, p99, max, share %)]
    share: dict[str, list] = {}
    while (m := log.recv_match()) is not None:
        counts[m.get_type()] = counts.get(m.get_type(), 0) + 1
        stamps.append(m._timestamp)
        if m.get_type() in ("NAMED_VALUE_FLOAT", "NAMED_VALUE_INT"):
            names[m.name] = names.get(m.name, 0) + 1
        if m.get_type() == "DEBUG_VECT":
            budget.setdefault(m.name, []).append((m.time_usec, m.x, m.y, m.z))
        elif m.get_type() == "NAMED_VALUE_FLOAT" and m.name.endswith("%"):
            share.setdefault(m.name[:-1], []).append((m.time_boot_ms, m.value))
    ticks_s = duration + 1e-3                                  # ticks 0..N
    for kind, hz in (("ATTITUDE", 50), ("SERVO_OUTPUT_RAW", 10), ("HEARTBEAT", 1), ("SYS_STATUS", 1),
                     ("SYSTEM_TIME", 1)):
        assert abs(counts.get(kind, 0) - hz * ticks_s) <= 1 + 0.02 * hz * ticks_s, (kind, counts)
    assert set(names) == set(NAMED_VALUES) | set(RX_COUNTERS) | set(CPU_SHARE_NAMES)
    assert all(abs(names[n] - 10 * ticks_s) <= 1 for n in NAMED_VALUES)
    assert all(abs(names[n] - ticks_s) <= 1 for n in RX_COUNTERS + CPU_SHARE_NAMES)
    # the CPU budget: per group and second, what the FSW's log says that group's calls took
    fsw = read_table(tmp_path / "fsw.arrows")
    assert set(budget) == set(CPU_GROUPS) == set(share)
    for g, msgs in budget.items():
        col = fsw.column(f"compute_{g}_us").to_numpy()
        assert col[np.isfinite(col)].size > 0, g
        window = lambda k, col=col: col[max(0, k - 999):k + 1][np.isfinite(col[max(0, k - 999):k + 1])]  # noqa: E731
        for t_us, mean, p99, mx in msgs:
            a = window(round(t_us / 1000))
            assert 0 < mean <= p99 <= mx, (g, mean, p99, mx)
            assert mean == pytest.approx(a.mean(), rel=1e-5) and mx == pytest.approx(a.max(), rel=1e-5)
        for ms, pct in share[g]:  # the sum of its compute over the second's time
            assert pct == pytest.approx(100 * window(ms).sum() / (min(ms + 1, 1000) * 1000.0), rel=1e-4), (
                g,
                ms,
            )
    assert stamps == sorted(stamps) and stamps[0] > 1.6e9     # UNIX seconds, in order
    assert mavloss(tmp_path / "telemetry.tlog") == (len(stamps), 0)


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
            blobs = [b"\xfd\x09garbage", b"\xfe" * 40] + [
                bytes(rng.integers(0, 256, 300, dtype="uint8")) for _ in range(20)
            ]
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
        assert len(used) == 50 + 10 * (1 + len(NAMED_VALUES)) + 3 + len(RX_COUNTERS) + 2 * len(
            CPU_GROUPS
        )  # one message per tick at most
        assert sum(1 for s in tm.slots if s == "attitude") == 50
    finally:
        tm.close()


def test_ground_station_must_be_on_loopback():
    assert parse_url("udpout:127.0.0.1:14550") == ("127.0.0.1", 14550)
    for bad in ("udpout:10.1.1.1:14550", "udp:127.0.0.1:1", "udpout:127.0.0.1:x"):
        with pytest.raises(HmwError, match="--mavlink"):
            parse_url(bad)


class _Node:
    """What Telemetry reads of the FSW (a RingView in flight), for standalone checks."""
    params = {p.name: p.default for p in PARAMS}
    period_s = 1e-3
    delta_limit = 0.35
    theta_rad = omega_rad_s = delta_meas_rad = 0.0
    chi_meas = (0.0, 0.0)
    mode = 0
    loop_load = 0.1

    def __init__(self):
        self.sets = []

    def new_acks(self):
        return ()

    def new_events(self):
        return ()

    def sensor_health_bits(self):
        return 0

    def frames_rejected(self):
        return 0

    def rx_reason(self, i):
        return 0

    def named_value(self, i):
        return 1.0

    def group_budget(self, k, n):
        return [(10.0, 20.0, 30.0, 0.01)] * len(CPU_GROUPS)

    def request_param_set(self, index, name, value):
        self.sets.append((index, name, value))


class _Link:
    """A vehicle-side Telemetry and a pymavlink ground station on loopback, stepped by hand."""

    def __init__(self, tmp_path, sysid=1):
        self.port = _free_port()
        self.gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=255)
        self.node = _Node()
        self.tm = Telemetry(self.node, f"udpout:127.0.0.1:{self.port}", tmp_path / "t.tlog", 1000.0, sysid)
        self.k = 0

    def to_vehicle(self, msg):
        buf = msg.pack(self.gcs.mav)
        self.gcs.mav.seq = (self.gcs.mav.seq + 1) % 256
        self.gcs.port.sendto(buf, self.tm.sock.getsockname())

    def run(self, ticks):
        """Step the vehicle `ticks` ticks; everything the ground station received."""
        got = []
        for _ in range(ticks):
            self.tm.poll()
            self.tm.step(self.k)
            self.k += 1
            while (m := self.gcs.recv_match(blocking=False)) is not None:
                got.append(m)
        time.sleep(0.02)
        while (m := self.gcs.recv_match(blocking=False)) is not None:
            got.append(m)
        return got

    def close(self):
        self.tm.close()
        self.gcs.close()


def test_sequence_numbers_count_up_per_packet(tmp_path):
    link = _Link(tmp_path)
    try:
        got = link.run(2000)                                     # 150 messages a second
        seqs = [m.get_seq() for m in got]
        assert len(seqs) > 256                                   # wraps once at least
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:])), seqs[:20]
    finally:
        link.close()
    assert mavloss(tmp_path / "t.tlog") == (len(seqs), 0)


def test_messages_for_another_system_are_ignored_and_counted(tmp_path):
    link = _Link(tmp_path)
    try:
        mav = link.gcs.mav
        link.run(5)
        link.to_vehicle(mav.param_set_encode(42, 1, b"CTL_A1", 3.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32))
        link.to_vehicle(mav.param_set_encode(1, 77, b"CTL_A1", 3.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32))
        link.to_vehicle(
            mav.command_long_encode(42, 1, mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        )
        time.sleep(0.02)
        got = link.run(50)
        assert link.node.sets == [] and link.tm.foreign == 3
        assert not [m for m in got if m.get_type() == "COMMAND_ACK"]
        link.to_vehicle(mav.param_set_encode(1, 1, b"CTL_A1", 3.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32))
        link.to_vehicle(
            mav.param_set_encode(0, 0, b"CTL_C1", 4.0, mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        )  # broadcast
        time.sleep(0.02)
        link.run(5)
        assert [s[1:] for s in link.node.sets] == [("CTL_A1", 3.0), ("CTL_C1", 4.0)]
        assert link.tm.counts()["foreign"] == 3
    finally:
        link.close()


def test_commands_are_acknowledged(tmp_path):
    link = _Link(tmp_path)
    M = mavutil.mavlink
    try:
        mav = link.gcs.mav
        link.run(5)
        cmds = [
            (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0), M.MAV_RESULT_ACCEPTED),
            (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_ATTITUDE, 0), M.MAV_RESULT_ACCEPTED),
            (M.MAV_CMD_REQUEST_MESSAGE, (M.MAVLINK_MSG_ID_GPS_RAW_INT, 0), M.MAV_RESULT_DENIED),
            (M.MAV_CMD_SET_MESSAGE_INTERVAL, (M.MAVLINK_MSG_ID_ATTITUDE, 10_000), M.MAV_RESULT_ACCEPTED),
            (
                M.MAV_CMD_SET_MESSAGE_INTERVAL,
                (M.MAVLINK_MSG_ID_ATTITUDE, 100),
                M.MAV_RESULT_DENIED,
            ),  # 10 kHz: no room
            (M.MAV_CMD_GET_HOME_POSITION, (0, 0), M.MAV_RESULT_UNSUPPORTED),
            (M.MAV_CMD_COMPONENT_ARM_DISARM, (1, 0), M.MAV_RESULT_UNSUPPORTED),
        ]
        for cmd, (p1, p2), _ in cmds:
            link.to_vehicle(mav.command_long_encode(1, 1, cmd, 0, p1, p2, 0, 0, 0, 0, 0))
        link.to_vehicle(mav.command_int_encode(1, 1, 0, M.MAV_CMD_REQUEST_MESSAGE, 0, 0,
                                               M.MAVLINK_MSG_ID_HEARTBEAT, 0, 0, 0, 0, 0, 0))
        time.sleep(0.02)
        got = link.run(1000)
        acks = [(m.command, m.result, m.target_system) for m in got if m.get_type() == "COMMAND_ACK"]
        assert acks == [(c, r, 255) for c, _, r in cmds] + [
            (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_RESULT_ACCEPTED, 255)
        ]
        versions = [m for m in got if m.get_type() == "AUTOPILOT_VERSION"]
        assert versions and versions[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert versions[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
        assert not versions[0].capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP
        # ATTITUDE now at 100 Hz, over the 1000 ticks after the command (1 requested copy too)
        assert 100 <= sum(1 for m in got if m.get_type() == "ATTITUDE") <= 102
        assert link.tm.commands == {"accepted": 4, "denied": 2, "unsupported": 2}
    finally:
        link.close()


def test_ftp_is_refused_at_once(tmp_path):
    link = _Link(tmp_path)
    try:
        link.run(5)
        req = struct.pack("<HBBBBBBI", 7, 0, 4, 10, 0, 0, 0, 0) + b"@PARAM/param.pck"   # OpenFileRO
        link.to_vehicle(link.gcs.mav.file_transfer_protocol_encode(0, 1, 1, req.ljust(251, b"\0")))
        time.sleep(0.02)
        got = [m for m in link.run(20) if m.get_type() == "FILE_TRANSFER_PROTOCOL"]   # 20 ms
        assert len(got) == 1 and got[0].target_system == 255
        seq, _, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(got[0].payload))
        assert (seq, opcode, size, req_opcode, got[0].payload[12]) == (8, 129, 1, 4, 7)  # Nak, UnknownCommand
    finally:
        link.close()


def test_long_statustext_goes_in_chunks(tmp_path):
    link = _Link(tmp_path)
    try:
        text = "param-refused: CTL_TAU = nan: " + "x" * 90          # 120 characters
        link.tm.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, text)
        link.tm.statustext(mavutil.mavlink.MAV_SEVERITY_INFO, "y" * 100)  # two full chunks and an empty one
        link.tm.statustext(mavutil.mavlink.MAV_SEVERITY_INFO, "short")
        got = [m for m in link.run(100) if m.get_type() == "STATUSTEXT"]
        assert [(m.id, m.chunk_seq) for m in got] == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2), (0, 0)]
        assert "".join(m.text for m in got[:3]) == text
        assert "".join(m.text for m in got[3:6]) == "y" * 100 and got[5].text == ""
        assert got[6].text == "short"
    finally:
        link.close()


def test_same_sysid_twice_is_warned(tmp_path, capsys):
    a, b = _Link(tmp_path), None
    try:
        a.tm.take_sysid_lock()
        assert a.tm.sysid_conflicts == 0
        b = Telemetry(_Node(), f"udpout:127.0.0.1:{a.port}", None, 1000.0, 1)
        b.take_sysid_lock()
        assert b.sysid_conflicts == 1
        assert f"pid {os.getpid()}" in capsys.readouterr().out
        c = Telemetry(_Node(), f"udpout:127.0.0.1:{a.port}", None, 1000.0, 2)   # another id: fine
        c.take_sysid_lock()
        assert c.sysid_conflicts == 0
        c.close()
        # a HEARTBEAT from another vehicle on our id
        other = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        hb = other.heartbeat_encode(
            mavutil.mavlink.MAV_TYPE_FIXED_WING, mavutil.mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0
        )
        a.gcs.port.sendto(hb.pack(other), a.tm.sock.getsockname())
        time.sleep(0.02)
        got = a.run(100)
        assert a.tm.sysid_conflicts == 1
        assert any(m.get_type() == "STATUSTEXT" and "sysid" in m.text for m in got)
    finally:
        a.close()
        if b is not None:
            b.close()


def test_every_named_value_is_in_the_ground_station_table_of_docs_link_with_its_unit():
    doc = (Path(__file__).parents[1] / "docs" / "link.md").read_text()
    rows = {}
    for line in doc.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and cells[1].startswith("NAMED_VALUE_"):
            for name in re.findall(r"`([^`]+)`", cells[0]):
                rows[name] = cells
    assert set(rows) == set(NAMED_VALUES) | set(RX_COUNTERS)
    assert all(len(n) <= 10 for n in rows)                # MAVLink's char[10]
    assert all(rows[n][2] and rows[n][3] for n in rows)   # a unit and a meaning each
    from flightsw.schema import FSW_CHANNELS
    for n, cells in rows.items():                        # the log column it comes from exists
        assert all(c in FSW_CHANNELS for c in re.findall(r"`([^`]+)`", cells[4])), (n, cells[4])
