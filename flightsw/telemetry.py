"""The telemetry process: MAVLink 2 to a ground station, the PARAM protocol, and the
telemetry log (`python -m flightsw.telemetry`, started by the flight software).

It reads the FSW's per-tick log from shared memory and its mailboxes
(flightsw.telemetry_link), so that no encoding, socket or file work runs in the control
process. For each tick the FSW publishes, a slot table made at start-up names the
periodic message of that tick (the messages are spread over distinct ticks of each
second, as F Prime's telemetry packetizer does); ticks without one send one queued
message (PARAM_VALUE replies, STATUSTEXT events). Message rates are therefore per tick of
flight time, in lockstep as in realtime.

| message | rate |
|---|---|
| HEARTBEAT (MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, status from the FSW mode) | 1 Hz |
| SYS_STATUS (sensor health from the frame checks; load = loop utilisation) | 1 Hz |
| SYSTEM_TIME | 1 Hz |
| ATTITUDE (pitch = theta, pitch rate) | 50 Hz |
| SERVO_OUTPUT_RAW (elevator, both wings, as 1500 +- 500 us over their travel) | 10 Hz |
| NAMED_VALUE_FLOAT alpha, alpha_cmd, d_alpha, d_omega, chi_left, ... (1) | 10 Hz each |
| NAMED_VALUE_INT rx_cksum, rx_length, rx_range, rx_lost, ... (2) | 1 Hz each |
| DEBUG_VECT named after each rate group (3) | 1 Hz each |
| NAMED_VALUE_FLOAT named after each rate group with a `%` (4) | 1 Hz each |
| STATUSTEXT | one per event; a text longer than 50 characters in chunks (MAVLink 2 `id`, `chunk_seq`) |
| AUTOPILOT_VERSION (capabilities MAVLINK2, PARAM_FLOAT, COMMAND_INT; no FTP) | at start and on request |

(1) alpha, alpha_cmd, d_alpha, d_omega, chi_left, chi_right, elev_cmd, worst_tick, elev_eff,
planner (names, units: docs/link.md).
(2) rx_cksum, rx_length, rx_range, rx_lost, rx_repeat, rx_unknown, rx_2send: frames refused,
by reason; rx_2send: backward counter steps, the sign of two senders.
(3) control, morph, status, output, telemetry, health: x, y, z = the group's mean, p99 and
max compute over the last second of ticks (us).
(4) control%, ...: the group's share of the CPU over the last second of ticks, i.e. its mean
compute over its period (divider / rate), in %.

Rates can be changed by the ground station (MAV_CMD_SET_MESSAGE_INTERVAL); every command
(COMMAND_LONG, COMMAND_INT) addressed to this system is answered with a COMMAND_ACK: ACCEPTED
for MAV_CMD_REQUEST_MESSAGE, SET_MESSAGE_INTERVAL, GET_MESSAGE_INTERVAL and
REQUEST_AUTOPILOT_CAPABILITIES, DENIED for a message this vehicle does not send, UNSUPPORTED
for any other command. MAVLink FTP requests are answered with a NAK at once, so a ground
station that tries FTP first (MAVProxy) falls back to PARAM_REQUEST_LIST without waiting.
Messages whose target_system (or target_component) is another system are ignored and
counted (``foreign``). A HEARTBEAT from another vehicle with this system id, or another
flight on this machine sending as the same system to the same ground station (a lock file
per port and system id), is warned about (``sysid_conflicts``): fly it with ``--sysid``.

Every packet carries the link's next sequence number (one MAVLink instance per link), so
``mavloss.py telemetry.tlog`` reports no loss.

Every message sent and received is also written to ``telemetry.tlog``: an 8-byte
big-endian UNIX time in microseconds, then the packet, the format mavlogdump.py and
MAVExplorer read. The ground station's address is taken from the URL
(``udpout:127.0.0.1:14550`` by default) and must be on the loopback.
"""

from __future__ import annotations

import fcntl
import math
import os
import socket
import struct
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from flightsw.schema import FSW_GROUPS  # noqa: E402
from flightsw.settings import FswSettings, TelemetrySettings, parse_url  # noqa: E402
from link.wire import protocol as pr  # noqa: E402

DEFAULT_SYSID = FswSettings.sysid
COMPONENT = mavlink.MAV_COMP_ID_AUTOPILOT1
STATUSTEXT_CHUNK = 50            # characters of one STATUSTEXT
# AUTOPILOT_VERSION.capabilities: what this vehicle speaks (no MAVLink FTP, no missions)
CAPABILITIES = (mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT)
FLIGHT_SW_VERSION = (0 << 24) | (1 << 16) | (0 << 8) | mavlink.FIRMWARE_VERSION_TYPE_DEV    # 0.1.0 dev
# periodic message kind (the slot table) -> its MAVLink message id
_MSG_ID_OF_KIND = {
    "attitude": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "servo": mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW,
    "heartbeat": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "sys_status": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "system_time": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "nvf": mavlink.MAVLINK_MSG_ID_NAMED_VALUE_FLOAT,
    "nvi": mavlink.MAVLINK_MSG_ID_NAMED_VALUE_INT,
    "cpu": mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
}
DEFAULT_RATES_HZ = {
    "attitude": 50,
    "servo": 10,
    "nvf": 10,
    "heartbeat": 1,
    "sys_status": 1,
    "system_time": 1,
    "nvi": 1,
    "cpu": 1,
}
FREE_SLOTS = 0.25                # SET_MESSAGE_INTERVAL keeps this share of the ticks for queued messages
_FTP_NAK, _FTP_ERR_UNKNOWN_COMMAND = 129, 7     # MAVLink FTP: opcode Nak, error UnknownCommand
# NAMED_VALUE_FLOAT, 10 Hz each (names of at most 10 characters; units in docs/link.md): alpha
# and its reference (deg), the observers' disturbance estimates (deg/s, deg/s^2), each wing's
# measured chi, the elevator command (deg), the worst tick compute of the last second (us)
NAMED_VALUES = ("alpha", "alpha_cmd", "d_alpha", "d_omega", "chi_left", "chi_right", "elev_cmd", "worst_tick",
                "elev_eff", "planner")
# NAMED_VALUE_INT, 1 Hz each: frames the FSW refused, by reason (flightsw.schema RX_REASONS)
RX_COUNTERS = ("rx_cksum", "rx_length", "rx_range", "rx_lost", "rx_repeat", "rx_unknown", "rx_2send")
# the CPU budget, 1 Hz per rate group (flightsw.schema FSW_GROUPS): a DEBUG_VECT named after the
# group (mean, p99, max compute, us) and a NAMED_VALUE_FLOAT "<group>%" (its share of the CPU, %)
CPU_GROUPS = FSW_GROUPS
CPU_SHARE_NAMES = tuple(f"{g}%" for g in CPU_GROUPS)
assert all(len(n) <= 10 for n in CPU_GROUPS + CPU_SHARE_NAMES)    # MAVLink names: char[10]
_TLOG_HEADER = struct.Struct(">Q")

# FSW mode -> HEARTBEAT system_status
_SYSTEM_STATUS = {pr.NODE_INIT: mavlink.MAV_STATE_BOOT, pr.NODE_STANDBY: mavlink.MAV_STATE_STANDBY,
                  pr.NODE_RUN: mavlink.MAV_STATE_ACTIVE, pr.NODE_DONE: mavlink.MAV_STATE_STANDBY,
                  pr.NODE_FAILSAFE: mavlink.MAV_STATE_CRITICAL, pr.NODE_LOST: mavlink.MAV_STATE_EMERGENCY,
                  pr.NODE_DEGRADED: mavlink.MAV_STATE_ACTIVE}
# event kind -> STATUSTEXT severity
_SEVERITY = {
    "vehicle-lost": mavlink.MAV_SEVERITY_CRITICAL,
    "bus-down": mavlink.MAV_SEVERITY_WARNING,
    "bus-lost": mavlink.MAV_SEVERITY_CRITICAL,
    "plant-silent": mavlink.MAV_SEVERITY_CRITICAL,
    "group-error": mavlink.MAV_SEVERITY_ERROR,
    "param-refused": mavlink.MAV_SEVERITY_WARNING,
    "stale-input": mavlink.MAV_SEVERITY_WARNING,
    "failsafe": mavlink.MAV_SEVERITY_CRITICAL,
    "sensor-stuck": mavlink.MAV_SEVERITY_CRITICAL,
    "law-fault": mavlink.MAV_SEVERITY_ERROR,
    "bus-state": mavlink.MAV_SEVERITY_WARNING,
}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


class Telemetry:
    """The MAVLink endpoint. ``node`` is what it reports on: a RingView of the FSW."""

    def __init__(self, node, url: str, tlog_path: Path | None, rate_hz: float, sysid: int = DEFAULT_SYSID):
        self.node = node
        self.addr = parse_url(url)
        self.sysid = sysid
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=COMPONENT)   # owns the link's seq
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.gcs = self.addr            # replies go where the last request came from
        self.tlog = open(tlog_path, "wb") if tlog_path else None
        self.queue: deque = deque()     # one-off messages, sent on free slots
        self.replies: deque = deque()   # COMMAND_ACK and FTP answers: before the queue (a GCS waits on them)
        self.events_sent = 0
        self.sent = 0
        self.received = 0
        self.bad_bytes = 0
        self.params_set = 0
        self.params_refused = 0
        self.errors = 0
        self.foreign = 0                # messages for another system or component, ignored
        self.commands = {"accepted": 0, "denied": 0, "unsupported": 0}
        self.ftp_refused = 0
        self.sysid_conflicts = 0
        self._text_id = 0               # STATUSTEXT.id of the last chunked text
        self.rows_skipped = 0           # FSW log rows the ring overwrote before they were sent
        self._t0 = time.monotonic()
        self._names = [n.encode() for n in NAMED_VALUES]
        self._counter_names = [n.encode() for n in RX_COUNTERS]
        self._cpu_names = [n.encode() for n in CPU_GROUPS] + [n.encode() for n in CPU_SHARE_NAMES]
        self._param_names = [p.name for p in PARAMS]
        self.ticks_per_s = int(round(rate_hz))
        self._per_kind = {"nvf": len(NAMED_VALUES), "nvi": len(RX_COUNTERS), "cpu": len(self._cpu_names)}
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        self.slots = self._slot_table(self.ticks_per_s)
        self._lock = None
        self._last_k = 0

    # --- schedule -----------------------------------------------------------------------
    def _slot_table(self, n: int) -> list:
        """For each tick of a second, the periodic message it sends (or None)."""
        slots: list = [None] * n
        r = self.rates_hz
        want = (
            [("attitude", r["attitude"]), ("servo", r["servo"])]
            + [(("nvf", i), r["nvf"]) for i in range(len(NAMED_VALUES))]
            + [
                ("heartbeat", r["heartbeat"]),
                ("sys_status", r["sys_status"]),
                ("system_time", r["system_time"]),
            ]
            + [(("nvi", i), r["nvi"]) for i in range(len(RX_COUNTERS))]
            + [(("cpu", i), r["cpu"]) for i in range(len(self._cpu_names))]
        )
        for kind, hz in want:
            if hz <= 0:
                continue
            hz = min(hz, n)
            step = n // hz
            start = (
                n // 2 if kind[0] == "cpu" else 0
            )  # half a second after the other 1 Hz ones: free ticks stay
            for j in range(hz):
                k = start + j * step
                while slots[k % n] is not None:   # next free tick
                    k += 1
                slots[k % n] = kind
        return slots

    # --- per tick of the FSW -------------------------------------------------------------
    def poll(self) -> None:
        """Datagrams from the ground, answers from the FSW, new events."""
        for _ in range(16):
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self._receive(data, addr)
        for index, accepted, value in self.node.new_acks():
            if accepted:
                self.params_set += 1
            else:
                self.params_refused += 1
            if 0 <= index < len(self._param_names):
                self.queue.append(self._param_value(index, value))
        for kind, text in self.node.new_events():
            self.statustext(_SEVERITY.get(kind, mavlink.MAV_SEVERITY_INFO), text)
            self.events_sent += 1

    def statustext(self, severity: int, text: str) -> None:
        """Queue one text: one STATUSTEXT (id 0) up to 50 bytes, else chunks of 50 with a
        common nonzero id and chunk_seq 0, 1, ...; a text of a whole number of chunks gets an
        empty last chunk, since a NUL in a chunk is what ends the text."""
        raw = text.encode(errors="replace")
        if len(raw) <= STATUSTEXT_CHUNK:
            self.queue.append(self.mav.statustext_encode(severity, raw))
            return
        self._text_id = self._text_id % 0xFFFF + 1
        chunks = [raw[i:i + STATUSTEXT_CHUNK] for i in range(0, len(raw), STATUSTEXT_CHUNK)]
        if len(chunks[-1]) == STATUSTEXT_CHUNK:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self.queue.append(self.mav.statustext_encode(severity, chunk, self._text_id, seq))

    def step(self, k: int) -> None:
        """Tick k of the FSW: its periodic message, or one queued message."""
        self._last_k = k
        kind = self.slots[k % len(self.slots)]
        if kind is not None:
            self._send(self._periodic(kind, k))
        elif self.replies or self.queue:
            self.send_queued()

    def send_queued(self) -> None:
        """The oldest answer, else the oldest queued message."""
        self._send(self.replies.popleft() if self.replies else self.queue.popleft())

    def _periodic(self, kind, k: int):
        n = self.node
        ms = int(k * n.period_s * 1000) & 0xFFFFFFFF
        if kind == "attitude":
            return self.mav.attitude_encode(ms, 0.0, n.theta_rad, 0.0, 0.0, n.omega_rad_s, 0.0)
        if kind == "servo":
            lim = n.delta_limit
            us = lambda x, span: int(1500 + 500 * max(-1.0, min(1.0, x / span)))  # noqa: E731
            return self.mav.servo_output_raw_encode(int(k * n.period_s * 1e6) & 0xFFFFFFFF, 0,
                                                    us(n.delta_meas_rad, lim), us(2 * n.chi_meas[0] - 1, 1.0),
                                                    us(2 * n.chi_meas[1] - 1, 1.0), 0, 0, 0, 0, 0)
        if kind == "heartbeat":
            return self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_FIXED_WING,
                mavlink.MAV_AUTOPILOT_GENERIC,
                mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED,
                n.mode,
                _SYSTEM_STATUS.get(n.mode, mavlink.MAV_STATE_UNINIT),
            )
        if kind == "sys_status":
            health = n.sensor_health_bits()
            return self.mav.sys_status_encode(_SENSORS, _SENSORS, health, min(1000, int(n.loop_load * 1000)),
                                              0, -1, -1, 0, n.frames_rejected() & 0xFFFF, 0, 0, 0, 0)
        if kind == "system_time":
            return self.mav.system_time_encode(
                int(time.time() * 1e6), int((time.monotonic() - self._t0) * 1e3)
            )
        i = kind[1]
        if kind[0] == "cpu":             # the group's budget over the last second of ticks
            g = i % len(CPU_GROUPS)
            mean, p99, mx, share = n.group_budget(k, self.ticks_per_s)[g]
            if i < len(CPU_GROUPS):
                return self.mav.debug_vect_encode(
                    self._cpu_names[i], int(k * n.period_s * 1e6), mean, p99, mx
                )
            return self.mav.named_value_float_encode(ms, self._cpu_names[i], share * 100.0)
        if kind[0] == "nvi":
            return self.mav.named_value_int_encode(ms, self._counter_names[i], n.rx_reason(i) & 0x7FFFFFFF)
        return self.mav.named_value_float_encode(ms, self._names[i], float(n.named_value(i)))

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) & 0xFF      # what MAVLink.send does after pack
        try:
            self.sock.sendto(buf, self.gcs)
        except OSError:
            pass                          # nobody listening: the tlog still has it
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write(_TLOG_HEADER.pack(int(time.time() * 1e6)) + buf)

    # --- from the ground ----------------------------------------------------------------
    def _receive(self, data: bytes, addr) -> None:
        # A datagram is parsed on its own: a fresh parser each time, so garbage in one
        # datagram (a stray start byte with a long length) cannot swallow the next.
        parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser.robust_parsing = True
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:   # noqa: BLE001 - pymavlink raises MAVError and others on bad bytes
            self.bad_bytes += len(data)
            return
        if addr[0] == "127.0.0.1":
            self.gcs = addr
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA" or t.startswith("UNKNOWN"):   # bad CRC, or an id we do not know
                self.bad_bytes += len(getattr(m, "data", b"")) or 1
                continue
            self.received += 1
            if self.tlog is not None:
                self.tlog.write(_TLOG_HEADER.pack(int(time.time() * 1e6)) + m.get_msgbuf())
            if t == "HEARTBEAT":
                self._heartbeat_in(m)
                continue
            if not self._for_us(m):
                self.foreign += 1
                continue
            if t in ("COMMAND_LONG", "COMMAND_INT"):
                self._command(m)
            elif t == "FILE_TRANSFER_PROTOCOL":
                self._ftp_nak(m)
            elif t == "PARAM_REQUEST_LIST":
                for i in range(len(self._param_names)):
                    self.queue.append(self._param_value(i))
            elif t == "PARAM_REQUEST_READ":
                i = self._index_of(m.param_id, m.param_index)
                if i is not None:
                    self.queue.append(self._param_value(i))
            elif t == "PARAM_SET":
                self._param_set(m.param_id, m.param_value)

    def _for_us(self, m) -> bool:
        """A message with a target is ours when it names this system (or 0, broadcast) and
        our component (or 0)."""
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        return ts in (0, self.sysid) and tc in (0, COMPONENT)

    def _heartbeat_in(self, m) -> None:
        """A HEARTBEAT from another vehicle with our system id: two vehicles on one id."""
        if m.get_srcSystem() != self.sysid or m.type == mavlink.MAV_TYPE_GCS \
                or m.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return
        self.sysid_conflicts += 1
        if self.sysid_conflicts == 1:
            self.warn(f"another vehicle sends HEARTBEATs as system {self.sysid}: fly one with --sysid")

    def warn(self, text: str) -> None:
        print(f"telemetry: warning: {text}", flush=True)
        self.statustext(mavlink.MAV_SEVERITY_WARNING, f"sysid: {text}")

    def take_sysid_lock(self) -> None:
        """One flight per (ground-station port, system id) on this machine: a lock file held
        while the telemetry runs; a second flight warns (the lock goes with the process)."""
        path = Path(tempfile.gettempdir()) / f"hmw-mavlink-{self.addr[1]}-sys{self.sysid}.lock"
        try:
            f = open(path, "a+")
        except OSError:
            return
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            other = f.read().strip() or "?"
            f.close()
            self.sysid_conflicts += 1
            self.warn(f"another flight (pid {other}) already sends as system {self.sysid} to "
                      f"127.0.0.1:{self.addr[1]}: use --sysid or another --mavlink port")
            return
        f.truncate(0)
        f.write(str(os.getpid()))
        f.flush()
        self._lock = f

    # --- commands -----------------------------------------------------------------------
    def _command(self, m) -> None:
        """COMMAND_LONG / COMMAND_INT: do it and answer with a COMMAND_ACK."""
        cmd = m.command
        result = mavlink.MAV_RESULT_UNSUPPORTED
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
            result = self._request_message(int(m.param1), m.param2)
        elif cmd == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            result = self._request_message(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0)
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(m.param1), m.param2)
        elif cmd == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            result = self._request_message(mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL, m.param1)
        key = {mavlink.MAV_RESULT_ACCEPTED: "accepted", mavlink.MAV_RESULT_DENIED: "denied"}.get(
            result, "unsupported"
        )
        self.commands[key] += 1
        self.replies.append(
            self.mav.command_ack_encode(cmd, result, 0, 0, m.get_srcSystem(), m.get_srcComponent())
        )

    def _kind_of(self, msg_id: int) -> str | None:
        return next((k for k, i in _MSG_ID_OF_KIND.items() if i == msg_id), None)

    def _request_message(self, msg_id: int, param2: float) -> int:
        """MAV_CMD_REQUEST_MESSAGE: one copy of a message this vehicle sends."""
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self.queue.append(self.autopilot_version())
        elif msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            kind = self._kind_of(int(param2))
            if kind is None:
                return mavlink.MAV_RESULT_DENIED
            hz = self.rates_hz[kind]
            self.queue.append(self.mav.message_interval_encode(int(param2), int(1e6 / hz) if hz > 0 else -1))
        else:
            kind = self._kind_of(msg_id)
            if kind is None:
                return mavlink.MAV_RESULT_DENIED
            kinds = [(kind, i) for i in range(self._per_kind[kind])] if kind in self._per_kind else [kind]
            for kd in kinds:            # the newest tick the telemetry has stepped
                self.queue.append(self._periodic(kd, self._last_k))
        return mavlink.MAV_RESULT_ACCEPTED

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL: -1 off, 0 the default rate, else 1e6 / interval_us
        in whole Hz (1 Hz up to the tick rate), if the slot table still leaves FREE_SLOTS."""
        kind = self._kind_of(msg_id)
        if kind is None or not interval_us == interval_us or interval_us < -1:
            return mavlink.MAV_RESULT_DENIED
        if interval_us == -1:
            hz = 0
        elif interval_us == 0:
            hz = DEFAULT_RATES_HZ[kind]
        else:
            hz = max(1, min(self.ticks_per_s, int(round(1e6 / interval_us))))
        rates = dict(self.rates_hz, **{kind: hz})
        if (
            sum(v * self._per_kind.get(k, 1) for k, v in rates.items())
            > (1.0 - FREE_SLOTS) * self.ticks_per_s
        ):
            return mavlink.MAV_RESULT_DENIED
        self.rates_hz = rates
        self.slots = self._slot_table(self.ticks_per_s)
        return mavlink.MAV_RESULT_ACCEPTED

    def autopilot_version(self):
        return self.mav.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, bytes(8), bytes(8), bytes(8), 0, 0, 0
        )

    def _ftp_nak(self, m) -> None:
        """No MAVLink FTP here: NAK (UnknownCommand) whatever the request, at once."""
        req = bytes(m.payload[:12]).ljust(12, b"\0")
        seq, session, opcode = struct.unpack_from("<HBB", req)
        payload = struct.pack("<HBBBBBBIB", (seq + 1) & 0xFFFF, session, _FTP_NAK, 1, opcode, 0, 0, 0,
                              _FTP_ERR_UNKNOWN_COMMAND).ljust(251, b"\0")
        self.ftp_refused += 1
        self.replies.append(self.mav.file_transfer_protocol_encode(0, m.get_srcSystem(), m.get_srcComponent(),
                                                                     payload))

    def _index_of(self, name, index: int):
        name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\x00")
        if name in self._param_names:
            return self._param_names.index(name)
        if 0 <= index < len(self._param_names):
            return index
        return None

    def _param_value(self, i: int, value: float | None = None):
        name = self._param_names[i]
        v = float(self.node.params[name]) if value is None else float(value)
        return self.mav.param_value_encode(
            name.encode(), v, mavlink.MAV_PARAM_TYPE_REAL32, len(self._param_names), i
        )

    def _param_set(self, raw_name, value: float) -> None:
        """Ask the FSW; it checks and applies between ticks and answers (poll -> PARAM_VALUE)."""
        name = (raw_name.decode(errors="replace") if isinstance(raw_name, bytes) else str(raw_name)).rstrip(
            "\x00"
        )
        index = self._param_names.index(name) if name in self._param_names else -1
        self.node.request_param_set(index, name, float(value))

    # --- end ----------------------------------------------------------------------------
    def flush(self) -> None:
        if self.tlog is not None:
            self.tlog.flush()

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        self.sock.close()
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def counts(self) -> dict:
        return {
            "sent": self.sent,
            "received": self.received,
            "bad_bytes": self.bad_bytes,
            "errors": self.errors,
            "params_set": self.params_set,
            "params_refused": self.params_refused,
            "foreign": self.foreign,
            "commands": dict(self.commands),
            "ftp_refused": self.ftp_refused,
            "sysid": self.sysid,
            "sysid_conflicts": self.sysid_conflicts,
            "rows_skipped": self.rows_skipped,
        }


class RingView:
    """What Telemetry reads of the flight software, from its shared memory."""

    def __init__(self, out: Path, rate_hz: float):
        from flightsw import schema as fa
        from flightsw import telemetry_link as tl
        from link.model.vehicle import load_vehicle
        from link.runtime.ring import Ring, ring_name

        self._fa, self._tl = fa, tl
        names = tl.mailbox_names(out)
        self.log = Ring.attach(ring_name(out, "fsw"))
        self._params = Ring.attach(names["params"])
        self._cmd = Ring.attach(names["cmd"])
        self._ack = Ring.attach(names["ack"])
        self._events = Ring.attach(names["events"])
        self._acks_seen = 0
        self._events_seen = 0
        self._budget_k, self._budget = -1, []
        self.period_s = 1.0 / rate_hz
        self.delta_limit = load_vehicle().elevator_limit_rad
        self.row = self.log.rows[0]
        self._names = [p.name for p in PARAMS]

    def at(self, k: int) -> bool:
        """Point at tick k's row; False if it did not run (a missed tick) or the ring has
        moved past it (link.runtime.ring: the slot holds another lap's row)."""
        self.row = self.log.slot(k)
        return self.row[self._fa.F_TICK] == k

    @property
    def params(self) -> dict[str, float]:
        return {n: float(self._params.rows[i, 0]) for i, n in enumerate(self._names)}

    # the quantities of Telemetry._periodic
    def _c(self, name: str) -> float:
        return float(self.row[getattr(self._fa, name)])

    theta_rad = property(lambda self: self._c("F_THETA"))
    omega_rad_s = property(lambda self: self._c("F_OMEGA"))
    delta_meas_rad = property(lambda self: self._c("F_DELTA_MEAS"))
    chi_meas = property(lambda self: (self._c("F_CHI_L"), self._c("F_CHI_R")))
    mode = property(lambda self: int(self._c("F_MODE")))
    loop_load = property(lambda self: self._c("F_LOAD"))

    def sensor_health_bits(self) -> int:
        return int(self._c("F_HEALTH"))

    def frames_rejected(self) -> int:
        return int(self._c("F_REJECTED"))

    def rx_reason(self, i: int) -> int:
        return int(self.row[self._fa.F_RX_CHECKSUM + i])

    def named_value(self, i: int) -> float:
        deg = 180.0 / 3.141592653589793
        return (
            self._c("F_ALPHA") * deg,
            self._c("F_ALPHA_REF") * deg,
            self._c("F_DA_HAT") * deg,
            self._c("F_DW_HAT") * deg,
            self._c("F_CHI_L"),
            self._c("F_CHI_R"),
            self._c("F_DELTA_CMD") * deg,
            self._c("F_WORST"),
            self._c("F_THETA_HAT"),
            self._c("F_PLANNER"),
        )[i]

    def group_budget(self, k: int, n: int) -> list[tuple[float, float, float, float]]:
        """Per rate group (FSW_GROUPS), over ticks k - n + 1 .. k: mean, p99, max compute (us)
        and its share of the CPU (the sum of its compute over those ticks' time: its mean
        compute over its period, divider / rate); NaN for a group that did not run. Computed
        once per k, in this process (the FSW only writes each group's compute in its row)."""
        if self._budget_k != k:
            first, rows = self.log.read(max(0, k - n + 1), k + 1)
            span_us = max(1, k + 1 - first) * self.period_s * 1e6     # a shorter window in the first second
            c = self._fa.F_GROUP_COMPUTE
            budget = []
            for i in range(len(FSW_GROUPS)):
                a = rows[:, c + i]
                a = a[np.isfinite(a)]
                budget.append((float(a.mean()), float(np.percentile(a, 99)), float(a.max()),
                               float(a.sum()) / span_us) if a.size else (math.nan,) * 4)
            self._budget_k, self._budget = k, budget
        return self._budget

    def request_param_set(self, index: int, name: str, value: float) -> None:
        row = self._cmd.rows[self._cmd.published % self._tl.MAILBOX]
        row[0] = index
        row[1] = value
        self._tl.name_to_row(name, row)
        self._cmd.publish(self._cmd.published + 1)

    def new_acks(self):
        while self._acks_seen < self._ack.published:
            a = self._ack.rows[self._acks_seen % self._tl.MAILBOX]
            self._acks_seen += 1
            yield int(a[0]), bool(a[1]), float(a[2])

    def new_events(self):
        while self._events_seen < self._events.published:
            _, text = self._tl.text_of_row(self._events.rows[self._events_seen % self._tl.MAILBOX])
            self._events_seen += 1
            yield text.split(":", 1)[0], text


def main(argv=None) -> int:
    import json
    import select
    import signal

    a = TelemetrySettings.from_command_line(argv, "flightsw.telemetry", __doc__)
    from link.runtime.rt import become_background

    view = RingView(a.out, a.rate_hz)
    tm = Telemetry(view, a.url, a.out / "telemetry.tlog", a.rate_hz, a.sysid)
    tm.take_sysid_lock()
    tm.queue.append(tm.autopilot_version())
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    if a.ready_file is not None:                     # the FSW waits for this before its SIGTERM
        a.ready_file.write_text(str(os.getpid()))
    # set up at the FSW's priority (the FSW's start gate waits for it), then in the background
    become_background(set(a.node_cpus) or None)
    done = 0
    while True:
        finishing = bool(stop)
        n = view.log.published
        tm.poll()
        if done < view.log.oldest(n):        # more than a lap behind: skip what the ring no longer holds
            tm.rows_skipped += view.log.oldest(n) - done
            done = view.log.oldest(n)
        while done < n:
            if view.at(done):                # a tick that ran (a missed one is NaN)
                try:
                    tm.step(done)
                except Exception as exc:   # noqa: BLE001 - one bad row never ends the telemetry
                    tm.errors += 1
                    if tm.errors == 1:
                        print(f"telemetry: tick {done}: {type(exc).__name__}: {exc}", flush=True)
            done += 1
        if finishing:
            tm.poll()
            while tm.replies or tm.queue:    # the last events and answers
                tm.send_queued()
            break
        try:
            select.select([tm.sock], [], [], 0.002)
        except (OSError, ValueError):
            pass
        if done and done % 1000 < 3:
            tm.flush()
    tm.close()
    (a.out / "telemetry.json").write_text(json.dumps(tm.counts()))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
