"""How a node meets the launcher and the other node: the start gate (ready file, start
file, the shared epoch), lockstep's watchdog on the other node, and the node's outputs.
Runtime, not wire: the frames and constants they rely on are link.wire.protocol's."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from link.wire import protocol as pr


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
    names what went wrong: the other node silent for pr.LOCKSTEP_TIMEOUT_S while the bus is
    up, or the bus (a link.wire.transport.NodeBus) down for pr.LOCKSTEP_BUS_TIMEOUT_S. A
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
            if now - bus.down_since > pr.LOCKSTEP_BUS_TIMEOUT_S:
                return "bus-lost", (f"the bus did not come back within {pr.LOCKSTEP_BUS_TIMEOUT_S:g} s "
                                    f"({bus.attempts} attempts; {bus.last_error})")
        elif now - self.last > pr.LOCKSTEP_TIMEOUT_S:
            return f"{peer}-silent", f"nothing from the {peer} for {pr.LOCKSTEP_TIMEOUT_S:g} s (wall clock)"
        return None
