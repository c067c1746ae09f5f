"""MAVLink 2 telemetry to a ground station, the PARAM protocol, and the telemetry log.

Runs as the FSW's telemetry rate group, every tick, after the elevator command has gone
out, with a bounded amount of work per tick: it reads at most two datagrams from the
ground station and sends at most one message. A slot table made at start-up places the
periodic messages on distinct ticks of each second (F Prime's telemetry packetizer does
the same); ticks without a periodic message send one queued message (PARAM_VALUE replies,
STATUSTEXT events), so that a parameter download never lands in one tick.

| message | rate |
|---|---|
| HEARTBEAT (MAV_TYPE_FIXED_WING, MAV_AUTOPILOT_GENERIC, status from the FSW mode) | 1 Hz |
| SYS_STATUS (sensor health from the frame checks; load = loop utilisation) | 1 Hz |
| SYSTEM_TIME | 1 Hz |
| ATTITUDE (pitch = theta, pitch rate) | 50 Hz |
| SERVO_OUTPUT_RAW (elevator, both wings, as 1500 +- 500 us over their travel) | 10 Hz |
| NAMED_VALUE_FLOAT alpha, alpha_cmd, dA_hat, dW_hat, chi_l, chi_r, delta, cyc_max_us | 10 Hz each |
| STATUSTEXT | one per event |

Every message sent and received is also written to ``telemetry.tlog``: an 8-byte
big-endian UNIX time in microseconds, then the packet, the format mavlogdump.py and
MAVExplorer read. The ground station's address is taken from the URL
(``udpout:127.0.0.1:14550`` by default) and must be on the loopback.
"""

from __future__ import annotations

import os
import socket
import struct
import time
from collections import deque
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from flightsw.params import PARAMS  # noqa: E402
from link import protocol as pr  # noqa: E402
from link.errors import HmwError, ParameterError  # noqa: E402

DEFAULT_URL = "udpout:127.0.0.1:14550"
NAMED_VALUES = ("alpha", "alpha_cmd", "dA_hat", "dW_hat", "chi_l", "chi_r", "delta", "cyc_max_us")
_TLOG_HEADER = struct.Struct(">Q")

# FSW mode -> HEARTBEAT system_status
_SYSTEM_STATUS = {pr.NODE_INIT: mavlink.MAV_STATE_BOOT, pr.NODE_STANDBY: mavlink.MAV_STATE_STANDBY,
                  pr.NODE_RUN: mavlink.MAV_STATE_ACTIVE, pr.NODE_DONE: mavlink.MAV_STATE_STANDBY,
                  pr.NODE_FAILSAFE: mavlink.MAV_STATE_CRITICAL, pr.NODE_LOST: mavlink.MAV_STATE_EMERGENCY}
# event kind -> STATUSTEXT severity
_SEVERITY = {"vehicle-lost": mavlink.MAV_SEVERITY_CRITICAL, "bus-down": mavlink.MAV_SEVERITY_CRITICAL,
             "plant-silent": mavlink.MAV_SEVERITY_CRITICAL, "group-error": mavlink.MAV_SEVERITY_ERROR,
             "param-refused": mavlink.MAV_SEVERITY_WARNING, "stale-input": mavlink.MAV_SEVERITY_WARNING}
_SENSORS = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)


def parse_url(url: str) -> tuple[str, int]:
    """``udpout:HOST:PORT`` (HOST must be the loopback) -> (host, port)."""
    parts = url.split(":")
    if len(parts) != 3 or parts[0] != "udpout":
        raise HmwError(f"--mavlink: expected udpout:127.0.0.1:PORT or 'off', got {url!r}")
    host, port = parts[1], parts[2]
    if host not in ("127.0.0.1", "localhost"):
        raise HmwError(f"--mavlink: the ground station must be on 127.0.0.1, got {host!r}")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise HmwError(f"--mavlink: bad port {port!r}")
    return "127.0.0.1", int(port)


class Telemetry:
    """The FSW's MAVLink endpoint. ``node`` is the FswNode whose state it reports."""

    def __init__(self, node, url: str, tlog_path: Path | None, rate_hz: float):
        self.node = node
        self.addr = parse_url(url)
        self.mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.gcs = self.addr            # replies go where the last request came from
        self.tlog = open(tlog_path, "wb") if tlog_path else None
        self.queue: deque = deque()     # one-off messages, sent on free slots
        self.events_sent = 0
        self.sent = 0
        self.received = 0
        self.bad_bytes = 0
        self.params_set = 0
        self.params_refused = 0
        self._t0 = time.monotonic()
        self._names = [n.encode() for n in NAMED_VALUES]
        self._param_names = [p.name for p in PARAMS]
        self.slots = self._slot_table(int(round(rate_hz)))

    # --- schedule -----------------------------------------------------------------------
    def _slot_table(self, n: int) -> list:
        """For each tick of a second, the periodic message it sends (or None)."""
        slots: list = [None] * n
        want = [("attitude", 50)] + [("servo", 10)] + [(("nvf", i), 10) for i in range(len(NAMED_VALUES))] + \
               [("heartbeat", 1), ("sys_status", 1), ("system_time", 1)]
        for kind, hz in want:
            hz = min(hz, n)
            step = n // hz
            for j in range(hz):
                k = j * step
                while slots[k % n] is not None:   # next free tick
                    k += 1
                slots[k % n] = kind
        return slots

    # --- the rate group -----------------------------------------------------------------
    def step(self, k: int) -> None:
        for _ in range(2):
            try:
                data, addr = self.sock.recvfrom(2048)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            self._receive(data, addr)
        kind = self.slots[k % len(self.slots)]
        if kind is not None:
            self._send(self._periodic(kind, k))
        elif self.queue:
            self._send(self.queue.popleft())
        else:
            self._queue_events()

    def _queue_events(self) -> None:
        events = self.node.events
        while self.events_sent < len(events):
            e = events[self.events_sent]
            self.events_sent += 1
            sev = _SEVERITY.get(e["kind"], mavlink.MAV_SEVERITY_INFO)
            text = f"{e['kind']}: {e['text']}"[:50].encode()
            self.queue.append(self.mav.statustext_encode(sev, text))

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
            return self.mav.heartbeat_encode(mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_GENERIC,
                                             mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED,
                                             n.mode, _SYSTEM_STATUS.get(n.mode, mavlink.MAV_STATE_UNINIT))
        if kind == "sys_status":
            health = n.sensor_health_bits()
            return self.mav.sys_status_encode(_SENSORS, _SENSORS, health, min(1000, int(n.loop_load * 1000)),
                                              0, -1, -1, 0, n.frames_rejected() & 0xFFFF, 0, 0, 0, 0)
        if kind == "system_time":
            return self.mav.system_time_encode(int(time.time() * 1e6), int((time.monotonic() - self._t0) * 1e3))
        i = kind[1]
        return self.mav.named_value_float_encode(ms, self._names[i], float(n.named_value(i)))

    def _send(self, msg) -> None:
        buf = msg.pack(self.mav)
        try:
            self.sock.sendto(buf, self.gcs)
        except OSError:
            pass                          # nobody listening: the tlog still has it
        self.sent += 1
        if self.tlog is not None:
            self.tlog.write(_TLOG_HEADER.pack(int(time.time() * 1e6)) + buf)

    # --- from the ground ----------------------------------------------------------------
    def _receive(self, data: bytes, addr) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:   # noqa: BLE001 - pymavlink raises MAVError and others on bad bytes
            self.bad_bytes += len(data)
            return
        if addr[0] == "127.0.0.1":
            self.gcs = addr
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                self.bad_bytes += len(getattr(m, "data", b"")) or 1
                continue
            self.received += 1
            if self.tlog is not None:
                self.tlog.write(_TLOG_HEADER.pack(int(time.time() * 1e6)) + m.get_msgbuf())
            if t == "PARAM_REQUEST_LIST":
                for i in range(len(self._param_names)):
                    self.queue.append(self._param_value(i))
            elif t == "PARAM_REQUEST_READ":
                i = self._index_of(m.param_id, m.param_index)
                if i is not None:
                    self.queue.append(self._param_value(i))
            elif t == "PARAM_SET":
                self._param_set(m.param_id, m.param_value)

    def _index_of(self, name, index: int):
        name = name.decode(errors="replace") if isinstance(name, bytes) else str(name)
        name = name.rstrip("\x00")
        if name in self._param_names:
            return self._param_names.index(name)
        if 0 <= index < len(self._param_names):
            return index
        return None

    def _param_value(self, i: int):
        name = self._param_names[i]
        return self.mav.param_value_encode(name.encode(), float(self.node.params[name]),
                                           mavlink.MAV_PARAM_TYPE_REAL32, len(self._param_names), i)

    def _param_set(self, raw_name, value: float) -> None:
        name = (raw_name.decode(errors="replace") if isinstance(raw_name, bytes) else str(raw_name)).rstrip("\x00")
        try:
            self.node.set_param(name, float(value))
        except ParameterError as exc:
            self.params_refused += 1
            self.node.event("param-refused", f"{name} = {value!r}: {exc}")
            if name in self._param_names:
                self.queue.append(self._param_value(self._param_names.index(name)))
            return
        self.params_set += 1
        self.node.event("param-set", f"{name} = {float(value):g}")
        self.queue.append(self._param_value(self._param_names.index(name)))

    # --- end ----------------------------------------------------------------------------
    def flush(self) -> None:
        if self.tlog is not None:
            self.tlog.flush()

    def close(self) -> None:
        if self.tlog is not None:
            self.tlog.close()
            self.tlog = None
        self.sock.close()

    def counts(self) -> dict:
        return {"sent": self.sent, "received": self.received, "bad_bytes": self.bad_bytes,
                "params_set": self.params_set, "params_refused": self.params_refused}
