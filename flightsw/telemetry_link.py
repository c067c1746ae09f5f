"""The flight software's side of telemetry: mailboxes in shared memory to the telemetry
process, which encodes and sends the MAVLink (flightsw.telemetry).

The control process only writes numbers: its per-tick log (the ring the recorder reads
too), the current parameter values, its events, and the answers to parameter requests.
The telemetry process owns the socket, pymavlink and the tlog. Per tick, ``service``
costs two integer reads when nothing is asked (a parameter set or an event is rare).

Mailboxes (link.runtime.ring blocks, used modulo their capacity; ``published`` counts entries):
  params  one row per parameter (flightsw.params.PARAMS order): the current value
  cmd     written by the telemetry process: [index (-1: unknown name), value, name bytes]
  ack     written by the FSW: [index, accepted (0/1), value now]
  events  written by the FSW: [t_s, then EVENT_TEXT (248) bytes of UTF-8 "kind: text"]
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from flightsw.params import PARAMS
from flightsw.settings import TelemetrySettings
from link.errors import ParameterError
from link.runtime.ring import Ring, ring_name
from link.runtime.rt import die_with_parent

EVENT_TEXT = 248                 # bytes of an event's text (STATUSTEXT sends it in chunks of 50)
CMD_COLS, ACK_COLS, EVENT_COLS = 4, 3, 1 + EVENT_TEXT // 8
MAILBOX = 256


def name_to_row(name: str, row: np.ndarray) -> None:
    raw = name.encode(errors="replace")[:16].ljust(16, b"\0")
    row[2:4] = np.frombuffer(raw, dtype=np.float64)


def name_of_row(row: np.ndarray) -> str:
    return np.ascontiguousarray(row[2:4]).tobytes().rstrip(b"\0").decode(errors="replace")


def text_to_row(t_s: float, text: str, row: np.ndarray) -> None:
    row[0] = t_s
    row.view(np.uint8)[8 : 8 + EVENT_TEXT] = np.frombuffer(
        text.encode(errors="replace")[:EVENT_TEXT].ljust(EVENT_TEXT, b"\0"), dtype=np.uint8
    )


def text_of_row(row: np.ndarray) -> tuple[float, str]:
    return float(row[0]), row.view(np.uint8)[8 : 8 + EVENT_TEXT].tobytes().rstrip(b"\0").decode(
        errors="replace"
    )


def mailbox_names(out: Path) -> dict[str, str]:
    return {k: ring_name(out, f"tm_{k}") for k in ("params", "cmd", "ack", "events")}


class TelemetryLink:
    """Owned by the FswNode; starts and stops the telemetry process."""

    def __init__(self, node, url: str, out: Path, rate_hz: float, sysid: int = 1):
        self.node = node
        self.sysid = sysid
        self.url = url
        self.out = out
        self.rate_hz = rate_hz
        names = mailbox_names(out)
        self.params = Ring.create(names["params"], len(PARAMS), 1)
        self.cmd = Ring.create(names["cmd"], MAILBOX, CMD_COLS)
        self.ack = Ring.create(names["ack"], MAILBOX, ACK_COLS)
        self.events = Ring.create(names["events"], MAILBOX, EVENT_COLS)
        self._names = [p.name for p in PARAMS]
        self.write_params()
        self._cmd_seen = 0
        self._events_written = 0
        self.proc: subprocess.Popen | None = None
        self.requests = 0

    def write_params(self) -> None:
        for i, n in enumerate(self._names):
            self.params.rows[i, 0] = self.node.params[n]
        self.params.publish(self.params.published + 1)     # a version number

    def start(self, node_cpus=None) -> None:
        """Start the process (its imports overlap the FSW's own start-up; see wait_ready);
        ``node_cpus``: where the FSW will run, which the process keeps off."""
        log = open(self.out / "telemetry.log", "w")
        self._ready = self.out / "telemetry.ready"
        self._down_reported = False
        self._ready.unlink(missing_ok=True)
        settings = TelemetrySettings.of(self.node.s, self._ready, node_cpus)
        path = settings.save(self.out / "telemetry.settings.json")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "flightsw.telemetry", "--settings", str(path)],
            stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, preexec_fn=die_with_parent)
        log.close()

    def wait_ready(self, timeout_s: float = 1.0) -> bool:
        """Until the process has its socket, mailboxes and SIGTERM handler (its ready file):
        before the FSW's start gate (its imports overlap the FSW's warm-up, so this costs
        nothing unless the machine is busy), and again, briefly, before its SIGTERM. False
        (and an event, once) if it died or did not come up in time; the flight goes on."""
        t_end = time.monotonic() + timeout_s
        while not self._ready.exists():
            if self.node.stop_requested and time.monotonic() + 1.0 < t_end:
                t_end = time.monotonic() + 1.0          # a stop asked for: do not hold it up
            if self.proc.poll() is not None or time.monotonic() > t_end:
                if self._down_reported:
                    return False
                self._down_reported = True
                self.node.event("telemetry-down", f"the telemetry process did not start (exit "
                                                  f"{self.proc.poll()}); see {self.out / 'telemetry.log'}")
                return False
            time.sleep(0.01)
        return True

    def service(self, k: int) -> None:
        """The telemetry rate group: parameter requests in, events out."""
        if self.cmd.published != self._cmd_seen:
            self._serve_requests()
        if len(self.node.events) != self._events_written:
            self._write_events()

    def _serve_requests(self) -> None:
        n = self.cmd.published
        while self._cmd_seen < n:
            row = self.cmd.rows[self._cmd_seen % MAILBOX]
            self._cmd_seen += 1
            self.requests += 1
            index, value, name = int(row[0]), float(row[1]), name_of_row(row)
            accepted = 0
            try:
                if index < 0 or index >= len(self._names):
                    raise ParameterError(name, "unknown parameter")
                self.node.set_param(self._names[index], value)
                accepted = 1
                self.node.event("param-set", f"{self._names[index]} = {value:g}")
            except ParameterError as exc:
                self.node.event("param-refused", f"{name} = {value!r}: {exc}")
            if accepted:
                self.write_params()
            a = self.ack.rows[self.ack.published % MAILBOX]
            a[0] = index
            a[1] = accepted
            a[2] = self.node.params[self._names[index]] if 0 <= index < len(self._names) else np.nan
            self.ack.publish(self.ack.published + 1)

    def _write_events(self) -> None:
        events = self.node.events  # link.runtime.events.EventLog
        self._events_written = max(
            self._events_written, events.seq - events.capacity
        )  # what the ring still has
        while self._events_written < events.seq:
            t_s, kind, text = events.get(self._events_written)
            self._events_written += 1
            text_to_row(t_s or 0.0, f"{kind}: {text}", self.events.rows[self.events.published % MAILBOX])
            self.events.publish(self.events.published + 1)

    def stop(self, timeout_s: float = 5.0) -> dict | None:
        """After the last tick: let the process send what is left, then free the mailboxes."""
        self._write_events()
        if self.proc is not None and self.proc.poll() is None:
            # bounded: the launcher's patience with a node that outlives the other is short
            self.wait_ready(1.0)
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for r in (self.params, self.cmd, self.ack, self.events):
            r.close()
        path = self.out / "telemetry.json"
        if path.exists():
            import json
            try:
                return json.loads(path.read_text())
            except ValueError:
                return None
        return None
