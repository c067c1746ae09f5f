"""The bench protocol both nodes follow (docs/link.md): modes, ticks, status codes, and
the start gate a launcher uses to start both nodes on one epoch.

lockstep: the plant sends the sensor frames of tick k, then SIM_TICK(k); the FSW runs its
  tick k and sends its commands, FSW_ELEVATOR_CMD(k) last; only then does the plant fly
  the period [t_k, t_k+1) and move to tick k + 1. The clock of both is the tick.
realtime: the plant ticks on the monotonic clock from the epoch and sends its sensors;
  the FSW ticks at the same rate, offset by a phase, and uses the newest data.
In both, a command computed from the sample of tick k acts on the plant from t_k+1.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

MODES = ("lockstep", "realtime")
DEFAULT_RATE_HZ = 1000.0
DEFAULT_HUB_PORT = 54701       # the hub's TCP port on 127.0.0.1 when none is given
PLANT_STEP_S = 1e-4            # the truth model's RK4 step (10 kHz)
TICK_MOD = 4096                # ticks are 12-bit on the wire
LOCKSTEP_TIMEOUT_S = 2.0       # lockstep, wall clock: the other node silent this long (bus up) -> stop
LOCKSTEP_BUS_TIMEOUT_S = 5.0   # lockstep, wall clock: the bus down this long -> stop

# Status frame `mode` values
NODE_INIT, NODE_STANDBY, NODE_RUN, NODE_DONE, NODE_FAILSAFE, NODE_LOST, NODE_DEGRADED = 0, 1, 2, 3, 4, 5, 6
NODE_MODE_NAMES = {NODE_INIT: "init", NODE_STANDBY: "standby", NODE_RUN: "run",
                   NODE_DONE: "done", NODE_FAILSAFE: "failsafe", NODE_LOST: "vehicle-lost",
                   NODE_DEGRADED: "degraded"}

# PLANT_ACTUATORS `status` bits
ACT_ELEVATOR_AT_LIMIT, ACT_ELEVATOR_RATE_LIMITED, ACT_LEFT_AT_LIMIT, ACT_RIGHT_AT_LIMIT = 1, 2, 4, 8


UNLIMITED_TICKS = 1 << 62      # --duration 0: fly until stopped


def flight_ticks(duration_s: float, rate_hz: float) -> int:
    """Ticks of a flight of ``duration_s`` (0: unlimited, until a stop is requested)."""
    return UNLIMITED_TICKS if duration_s == 0 else int(round(duration_s * rate_hz))


def wire_tick(tick: int) -> int:
    return tick % TICK_MOD


def period_steps(rate_hz: float, step_s: float = PLANT_STEP_S) -> int:
    """Plant steps per control period (the control rate must divide 10 kHz)."""
    n = round(1.0 / (rate_hz * step_s))
    if n < 1 or abs(n * rate_hz * step_s - 1.0) > 1e-9:
        raise ValueError(f"--rate: {rate_hz:g} Hz does not divide the plant's {1 / step_s:g} Hz")
    return n


def start_gate(ready_file: Path | None, start_file: Path | None, should_stop,
               timeout_s: float = 120.0) -> int | None:
    """Announce readiness, then wait for the launcher's start file and return its epoch
    (time.monotonic_ns). Without a start file: the epoch is now. None if told to stop."""
    if ready_file is not None:
        tmp = ready_file.with_suffix(".tmp")
        tmp.write_text(json.dumps({"pid": os.getpid()}))
        tmp.replace(ready_file)
    if start_file is None:
        return time.monotonic_ns()
    deadline = time.monotonic() + timeout_s
    while not should_stop():
        if start_file.exists():
            try:
                return int(json.loads(start_file.read_text())["epoch_ns"])
            except (ValueError, KeyError):
                pass     # written but not complete yet: retry
        if time.monotonic() > deadline:
            return None
        time.sleep(0.005)
    return None


def write_node_outputs(out: Path, node: str, summary: dict, settings) -> None:
    """A node's summary: ``<node>.json`` (its counts plus the settings it ran with). Its
    per-tick log is streamed to ``<node>.arrows`` as it flies (link.runtime.logstream)."""
    from dataclasses import asdict

    summary = {**summary, "settings": {k: (str(v) if isinstance(v, Path) else v)
                                       for k, v in asdict(settings).items()}}
    (out / f"{node}.json").write_text(json.dumps(summary, indent=1))


class LockstepWatch:
    """Lockstep's watchdog on the other node, on the monotonic wall clock: the simulated
    clock stops with the other node, so a watchdog on it would never fire. ``expired``
    names what went wrong: the other node silent for LOCKSTEP_TIMEOUT_S while the bus is
    up, or the bus (a link.wire.transport.NodeBus) down for LOCKSTEP_BUS_TIMEOUT_S. A
    reconnection starts the silence over (the other node resends its last frames).
    Frames are taken through ``recv``."""

    __slots__ = ("bus", "last", "gen")

    def __init__(self, bus):
        self.bus = bus
        self.last = time.monotonic()
        self.gen = bus.generation

    def recv(self, timeout: float):
        """The next frame from the other node, or None: the last burst again first if the
        bus was reopened (NodeBus.resend_if_reconnected); a frame counts as heard."""
        bus = self.bus
        bus.resend_if_reconnected()
        msg = bus.recv(timeout)
        if msg is not None:
            self.last = time.monotonic()
        return msg

    def expired(self, peer: str) -> tuple[str, str] | None:
        """None, or (event kind, text)."""
        bus, now = self.bus, time.monotonic()
        if bus.generation != self.gen:
            self.gen, self.last = bus.generation, now
        if not bus.up:
            if now - bus.down_since > LOCKSTEP_BUS_TIMEOUT_S:
                return "bus-lost", (f"the bus did not come back within {LOCKSTEP_BUS_TIMEOUT_S:g} s "
                                    f"({bus.attempts} attempts; {bus.last_error})")
        elif now - self.last > LOCKSTEP_TIMEOUT_S:
            return f"{peer}-silent", f"nothing from the {peer} for {LOCKSTEP_TIMEOUT_S:g} s (wall clock)"
        return None
