"""The node skeleton both processes stand on (flightsw.app, plant_sim.app).

A node is its settings record (link.runtime.settings), its rate groups, and what it does
with frames. Everything else is here, once:
- the run: signals, warm-up, real-time set-up, the bus (link.wire.transport.NodeBus),
  the per-tick log ring and its writer (link.runtime.logstream), the start gate, the
  flight on the executive (link.runtime.executive: the same deadline accounting for both
  nodes), and the outputs written whatever happened (``<name>.json``);
- the one lockstep wait (``wait_lockstep``), with the watchdog on the other node;
- events: bounded and rate-limited (link.runtime.events), with a mode that reports its
  changes;
- the node's own death when a fault asks for it (``--inject fsw:kill@2s``).

A node subclass sets ``name`` and the executive's timing (``PHASE_NS``, ``SPIN_NS``,
``CATCH_UP``), and provides ``wire()`` (its rate groups), ``take(msg)`` (a frame in) and
``report()`` (its own part of the summary); it may extend the hooks ``warm_up``,
``start_helpers``, ``bus_opened``, ``fly`` and ``stop_helpers``. A node built with
``group_columns`` gets each rate group's compute written into its log row after every
tick, then its ``tick_done`` hook (the FSW completes and publishes the row there).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np

from link.errors import BusDown
from link.runtime.events import EventLog
from link.runtime.executive import Executive, RateGroup
from link.runtime.faults import for_node
from link.runtime.logstream import LogWriter, ring_capacity
from link.runtime.peers import LockstepWatch, start_gate, write_node_outputs
from link.runtime.ring import Ring, ring_name
from link.runtime.rt import (
    DEFAULT_SPIN_NS,
    apply_and_report,
    become_background,
    freeze_gc,
    process_start_monotonic,
)
from link.runtime.settings import NodeSettings
from link.wire import protocol as pr
from link.wire.transport import NodeBus, poll

STATS_WINDOW_S = (
    300.0  # timing percentiles over the last 5 min of a longer flight (max and counts: all of it)
)


class Node:
    name = "node"
    PHASE_NS = 0
    SPIN_NS = DEFAULT_SPIN_NS
    CATCH_UP = False  # True: every tick runs, late ones back to back (the plant)

    def __init__(
        self,
        s: NodeSettings,
        channels: tuple[str, ...],
        tick_column: int = -1,
        bus=None,
        group_columns: tuple[int, tuple[str, ...]] | None = None,
    ):
        self.s = s
        self.period_s = 1.0 / s.rate_hz
        self.period_ns = round(1e9 / s.rate_hz)
        self.n_ticks = pr.flight_ticks(s.duration_s, s.rate_hz)
        self.window = min(self.n_ticks + 1, round(STATS_WINDOW_S * s.rate_hz))  # percentile window, ticks
        s.out.mkdir(parents=True, exist_ok=True)
        # The per-tick log lives in a shared-memory ring that wraps: the log writer, the
        # recorder and telemetry read it (link.runtime.ring, link.runtime.logstream).
        self.ring = Ring.create(
            ring_name(s.out, self.name),
            ring_capacity(s.rate_hz, self.n_ticks),
            len(channels),
            channels,
            tick_column=tick_column,
        )
        self.log = self.ring.rows
        self.log_writer: LogWriter | None = None
        self.log_counts = None
        self.events = EventLog()
        self._mode = pr.NODE_INIT
        self.bus: NodeBus | None = (
            NodeBus(bus, on_change=self._bus_change, helper_setup=become_background)
            if bus is not None
            else None
        )
        self.stop_requested = False
        self.completed = False
        self.sched: dict = {}
        self.wall_s = 0.0
        self.loop_wall_s = 0.0
        self.startup: dict = {}
        self.exec = Executive(
            s.rate_hz,
            self.wire(),
            capacity=self.window,
            phase_ns=self.PHASE_NS,
            spin_ns=self.SPIN_NS,
            catch_up=self.CATCH_UP,
        )
        self.exec.on_slip = self._slipped
        if group_columns is not None:  # (first column, group names): each group's compute per tick in the log
            first, names = group_columns
            self._group_columns = [(g, first + names.index(g.name)) for g in self.exec.groups]
            self.exec.on_tick_done = self._tick_accounted
        self.exec.on_error = lambda g, exc: self.event(
            "group-error", f"{g.name}: {type(exc).__name__}: {exc}"
        )
        self.kill_tick: int | None = None
        self._bus_errors_seen: list = [None, 0]  # the bus's errors model, state changes reported
        self._slow_tick_spec = ""
        self._lapse_tick: int | None = None  # lockstep: the tick awaited when the other node went
        for f in for_node(s.inject, self.name):
            if f.kind == "kill":
                self.kill_tick, self._kill_spec = round(f.t_s * s.rate_hz), f.spec
            elif f.kind == "slow_tick":
                self.exec.slow_tick_at, self.exec.slow_tick_ns = (
                    round(f.t_s * s.rate_hz),
                    round(f.value * 1e9),
                )
                self._slow_tick_spec = f.spec

    # --- what a node provides -------------------------------------------------------------
    reports_bus_errors = False  # bus-state events (_bus_states): one node says them for all
    def wire(self) -> list[RateGroup]:
        raise NotImplementedError

    def take(self, msg) -> None:
        raise NotImplementedError

    def report(self) -> dict:
        return {}

    def tick_done(self, row: np.ndarray, k: int, late_ns: int, compute_ns: int) -> None:
        """Tick k is accounted (a node built with ``group_columns``): the rest of its log row."""

    def _tick_accounted(self, k: int, late_ns: int, compute_ns: int) -> None:
        """The executive's accounting of tick k: each rate group's compute in the tick's log
        row (us; a group that did not run leaves its column as the tick left it), then the
        node's own part (``tick_done``)."""
        row = self.ring.slot(k)
        for g, c in self._group_columns:
            if g.last_tick == k:
                row[c] = g.last_ns * 1e-3
        self.tick_done(row, k, late_ns, compute_ns)
        if self.reports_bus_errors:
            self._bus_states()

    def _bus_states(self) -> None:
        """The bus's error states that changed (link.wire.bus_errors, this node's copy of the
        bus), as ``bus-state`` events: the ground station's STATUSTEXT, summary.json's events."""
        errors = getattr(getattr(self.bus, "bus", None), "bus_errors", None)
        if errors is None:
            return
        changes = errors.changes
        if errors is not self._bus_errors_seen[0]:  # a bus (re)opened: a model of its own
            self._bus_errors_seen = [errors, 0]
        while self._bus_errors_seen[1] < len(changes):
            c = changes[self._bus_errors_seen[1]]
            self._bus_errors_seen[1] += 1
            self.event("bus-state", f"{c['node']} {c['state']} (TEC {c['tec']}, REC {c['rec']})", c["t_s"])

    # --- events and mode ------------------------------------------------------------------
    @property
    def mode(self) -> int:
        return self._mode

    @mode.setter
    def mode(self, value: int) -> None:
        """Every change of mode is an event."""
        if value != self._mode:
            self._mode = value
            self.event("mode", pr.NODE_MODE_NAMES.get(value, str(value)))

    @property
    def t_s(self) -> float:
        """The node's time: its tick's; after a lockstep lapse, the tick it waited for (the
        other node went before that tick, so what follows is stamped after the cause)."""
        return (self.exec.tick if self._lapse_tick is None else self._lapse_tick) * self.period_s

    def event(self, kind: str, text: str, t_s: float | None = None) -> None:
        t = round(self.t_s if t_s is None else t_s, 6)
        if self.events.admit(kind, t):
            self.events.record(t, kind, text)

    def _slipped(self, k: int, skipped: int) -> None:
        t = k * self.period_s
        if self.events.admit("slip", t):  # a storm of slips builds no strings
            self.events.record(
                round(t, 6),
                "slip",
                f"tick {k}: {skipped} deadline(s) missed"
                if skipped
                else f"tick {k}: started after the next deadline (caught up)",
            )

    def _bus_change(self, kind: str, text: str) -> None:
        """The bus went away or came back (NodeBus): an event either way."""
        self.event("bus-down" if kind == "down" else "bus-up", text)

    def check_injected(self, k: int) -> None:
        """The node's share of --inject: its own death at the tick asked for; the slow tick
        (the executive's, at the end of this tick's groups) recorded as the fault it is."""
        if k == self.exec.slow_tick_at:
            self.event("fault", f"injected {self._slow_tick_spec}")
        if self.kill_tick is not None and k >= self.kill_tick:
            self.event("fault", f"injected {self._kill_spec}")
            self.write_outputs()  # the records so far, then the death
            os.kill(os.getpid(), signal.SIGKILL)

    # --- frames -----------------------------------------------------------------------------
    def drain(self) -> None:
        """Take every frame waiting, without waiting."""
        while True:
            msg = poll(self.bus, 0.0)
            if msg is None:
                return
            self.take(msg)

    def wait_lockstep(self, peer: str, ready, on_idle=None) -> bool:
        """Lockstep: take frames until ``ready()``; True then. False when stopped, or when
        the other node (or the bus) is gone (``on_lapse``). ``on_idle()`` runs when no frame
        came for 50 ms; returning True skips the watchdog (a node still waiting to start)."""
        watch = LockstepWatch(self.bus)
        while not self.stop_requested:
            msg = watch.recv(0.05)
            if msg is None:
                if on_idle is not None and on_idle():
                    continue
                if self._lapsed(watch, peer):
                    return False
                continue
            self.take(msg)
            if ready():
                return True
        return False

    def _lapsed(self, watch: LockstepWatch, peer: str) -> bool:
        """The other node (or the bus) gone for the watchdog: on_lapse, True."""
        lapse = watch.expired(peer)
        if lapse is None:
            return False
        self._lapse_tick = self.exec.ticks
        self.on_lapse(lapse)
        return True

    def wait_bus_time(self, t_ns: int, peer: str) -> bool:
        """Lockstep on CAN's timing (link.wire.bus_model): the bus's simulated time to
        ``t_ns`` (promised to the other node, unless it has promised past it already:
        nothing is sent here before it), then frames taken until the other node has
        promised that far, so every frame whose last bit has
        crossed by ``t_ns`` is taken. False as ``wait_lockstep``: stopped, or the other node
        (or the bus) gone."""
        bus = self.bus
        if bus.reached(t_ns):  # within the other's promise already: nothing to say
            bus.set_time_ns(t_ns)
            self.drain()
            return True
        bus.advance(t_ns)
        watch = LockstepWatch(bus)
        known = bus.bus.known_ns() if bus.up else 0
        while not self.stop_requested:
            if bus.reached(t_ns):
                self.drain()
                return True
            msg = watch.recv(0.05)
            if msg is not None:
                self.take(msg)
                continue
            if bus.up and bus.bus.known_ns() != known:  # a promise came: the other node is there
                known, watch.last = bus.bus.known_ns(), time.monotonic()
                continue
            if self._lapsed(watch, peer):
                return False
            bus.advance(t_ns)  # again: a reopened bus has not heard it
        return False

    def wait_input(self, done, wait_ns: int, peer: str) -> bool:
        """Frames taken until ``done()`` (True), for at most ``wait_ns`` (False): realtime on
        the monotonic clock, lockstep on CAN's timing in bus time (``wait_bus_for``)."""
        if self.s.mode == "lockstep":
            return self.wait_bus_for(done, self.bus.time_ns + wait_ns, peer)
        t_end = time.monotonic_ns() + wait_ns
        while not done():
            left = t_end - time.monotonic_ns()
            if left <= 0:
                return False
            msg = poll(self.bus, left * 1e-9)
            if msg is not None:
                self.take(msg)
        return True

    def wait_bus_for(self, done, t_end_ns: int, peer: str) -> bool:
        """Lockstep on CAN's timing: the bus's time forward, one crossing at a time, until
        ``done()`` (True) or ``t_end_ns`` (False, the bus's time then at ``t_end_ns``)."""
        bus = self.bus
        while not done():
            nxt = bus.next_crossing_ns()
            if nxt is None or nxt > t_end_ns:
                self.wait_bus_time(t_end_ns, peer)
                return done()
            if not self.wait_bus_time(max(nxt, bus.time_ns), peer):
                return False
        return True

    def on_lapse(self, lapse: tuple[str, str]) -> None:
        self.event(lapse[0], f"tick {self.exec.tick}: {lapse[1]}")

    # --- the run ----------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Compile (or load) every compiled function a tick calls, before the loop."""

    def start_helpers(self, cpus: list[int] | None) -> None:
        """Helper processes whose start-up overlaps the warm-up (the FSW's telemetry)."""

    def bus_opened(self) -> None:
        """The bus is up, the start gate not yet passed."""

    def stop_helpers(self) -> None:
        """The flight is over: stop what start_helpers started."""

    def run(self) -> int:
        s = self.s
        t_run = time.monotonic()
        self.startup = {"imports_init": round(t_run - process_start_monotonic(), 3)}  # start-up, seconds
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)
        cpus = s.cpus  # placement: the launcher's (link/data/topology.toml)
        self.start_helpers(cpus)
        self.warm_up()
        self.startup["warm_up"] = round(time.monotonic() - t_run, 3)
        self.sched = apply_and_report(self.name, s.realtime_priority, cpus)
        t0 = time.monotonic()
        t_loop = None
        try:
            if self.bus is None:
                timing = (
                    {"bitrate": s.bus_bitrate, "bus_clock": "sim" if s.mode == "lockstep" else "monotonic"}
                    if s.bus_bitrate
                    else None
                )
                self.bus = NodeBus.open(
                    s.can_interface,
                    s.can_channel,
                    s.hub_port,
                    on_change=self._bus_change,
                    require_log=s.bus_log_required,
                    helper_setup=become_background,
                    timing=timing,
                )
            self.startup["bus"] = round(time.monotonic() - t0, 3)
            self.bus_opened()
            self.log_writer = LogWriter(s.out, self.name, ring_name(s.out, self.name))
            self.mode = pr.NODE_STANDBY
            epoch = start_gate(s.ready_file, s.start_file, lambda: self.stop_requested)
            freeze_gc()
            if epoch is None:
                self.event("stopped", "stopped before the start")
            else:
                t_loop = (
                    time.monotonic() + max(0, epoch - time.monotonic_ns()) * 1e-9
                )  # the loop starts at the epoch
                self.fly(epoch)
        except BusDown as exc:
            self.event("bus-lost", str(exc))
        finally:
            self.wall_s = time.monotonic() - t0
            self.loop_wall_s = time.monotonic() - t_loop if t_loop is not None else 0.0
            if self.stop_requested:
                self.event("stopped", "stop requested")
            if self.completed:
                self.mode = pr.NODE_DONE
            self.stop_helpers()
            if self.log_writer is not None:
                self.log_counts = self.log_writer.stop(self.ring)
            self.write_outputs()
            if self.bus is not None:
                self.bus.shutdown()
            self.release()
        return 0 if self.completed or self.stopped_unlimited else 1

    def release(self) -> None:
        """Keep the ring's rows as a private array (for tests and callers: the whole flight
        when it fits in the ring), then free the shared block."""
        self.log = np.array(self.log)
        self.ring.close()

    @property
    def stopped_unlimited(self) -> bool:
        """A flight of unlimited duration ends when it is stopped: its normal end."""
        return self.s.duration_s == 0 and self.stop_requested and self.mode != pr.NODE_FAILSAFE

    def fly(self, epoch_ns: int) -> None:
        n = self.n_ticks + 1  # ticks 0..N: the plant's last sample included
        self.mode = pr.NODE_RUN
        if self.s.mode == "lockstep":
            self.exec.run_lockstep(self.next_lockstep_tick, n)
        else:
            self.exec.run_realtime(epoch_ns, n)

    def next_lockstep_tick(self) -> int | None:
        raise NotImplementedError

    def _on_signal(self, signum, _frame) -> None:
        self.stop_requested = True
        self.exec.stop()

    # --- outputs ----------------------------------------------------------------------------
    def write_outputs(self) -> None:
        summary = {
            "completed": self.completed,
            "mode": self.s.mode,
            "wall_s": self.wall_s,
            "loop_wall_s": self.loop_wall_s,
            "sched": self.sched,
            "startup_s": self.startup,
            **self.exec.stats(),
            "events": self.events.kept(),
            "event_counts": self.events.report(),
            "log": self.log_counts,
            "bus": self.bus.counts() if self.bus is not None else None,
            **self.report(),
        }
        write_node_outputs(self.s.out, self.name, summary, self.s)


def main(node: Node) -> int:
    """`hmw fsw` / `hmw plant`: fly the node, print one line, exit 0 if it completed."""
    code = node.run()
    x = node.exec
    print(
        f"hmw {node.name}: {'completed' if node.completed else 'stopped'} after {x.ticks} ticks; "
        f"{x.deadline_misses} deadline misses; {len(node.events)} events",
        flush=True,
    )
    return code
