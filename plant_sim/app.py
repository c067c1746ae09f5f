"""The plant simulator process (`hmw plant`): the truth model on the bus.

Flies the truth model at 10 kHz (RK4) one control period at a time, with the elevator
servo, the wing actuators and the sensors of the realistic model (plant_sim.setup,
plant_sim.sensors), and speaks the bench protocol of ``link.wire.protocol``. Writes, in its
output folder, ``plant.arrows`` (the truth at every control tick, streamed as it flies by a
helper process: link.runtime.logstream) and ``plant.json``. ``--duration 0`` flies until stopped.
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from link.wire import protocol as pr
from link.runtime.faults import for_node
from link.runtime.logstream import LogWriter, ring_capacity
from link.runtime.ring import Ring, ring_name
from link.runtime.rt import apply_and_report, freeze_gc, wait_until
from link.model.scenarios import resolve_case
from link.wire.transport import Burst, BusDown, NodeBus, RxTable, TxFrame, poll
from link.model.vehicle import load_vehicle, vehicle_record
from plant_sim.dynamics import (ICHI1, ICHI2, IDELTA, IDELTA_DOT,
                                N_AUX, N_STATE)
from plant_sim.plant import Plant
from plant_sim.sensors import (M_ALPHA, M_CHI1, M_CHI2, M_DELTA, M_OMEGA, M_THETA, M_V, MEAS_NAMES,
                               N_MEAS, sampled, seed_noise, sensor_record)
from plant_sim.setup import aero_scales, disperse_plant, disperse_sensors, initial_state, plant_config

DEG = 180.0 / math.pi
PLANT_SPIN_NS = 100_000    # realtime: spin the last 100 us before a tick (the FSW spins 300)

# plant.arrows "truth": one row per control tick, at the sample instant t_k
TRUTH_CHANNELS = (("t_s",) + tuple(f"x_{i}" for i in range(N_STATE)) + tuple(f"dx_{i}" for i in range(N_STATE))
                  + tuple(f"aux_{i}" for i in range(N_AUX)) + ("elev_tv_cum_rad", "delta_applied_rad",
                                                               "chi_left_cmd", "chi_right_cmd")
                  + tuple(f"raw_{n}" for n in MEAS_NAMES) + tuple(f"sent_{n}" for n in MEAS_NAMES))
TR_T = 0
TR_X = 1
TR_DX = TR_X + N_STATE
TR_AUX = TR_DX + N_STATE
TR_TV = TR_AUX + N_AUX
TR_DELTA_APPLIED = TR_TV + 1
TR_CHI_CMD = TR_TV + 2
TR_RAW = TR_CHI_CMD + 2            # each sensor's sample before quantization (SI units)
TR_SENT = TR_RAW + N_MEAS          # ... and as put on the bus: quantized, injected faults in
N_TRUTH = len(TRUTH_CHANNELS)


@dataclass
class PlantSettings:
    scenario: int = 2
    case: str | None = None
    uncertainty: float | None = None     # None: the scenario's positive value
    mode: str = "lockstep"
    rate_hz: float = pr.DEFAULT_RATE_HZ
    duration_s: float = 10.0
    seed: int = 1
    servo_wn_rad_s: float | None = None
    servo_rate_deg_s: float | None = None
    out: Path = Path(".")
    can_interface: str | None = None
    can_channel: str | None = None
    hub_port: int = 54701
    realtime_priority: int | None = None
    cpus: list[int] | None = None
    ready_file: Path | None = None
    start_file: Path | None = None
    dispersion: dict | None = None       # a campaign run's dispersions (plant_sim.setup)
    inject: list[str] = field(default_factory=list)   # link.runtime.faults specs
    fsw_hold_s: float = 0.1              # realtime: FSW silent this long -> hold, then safe state
    fsw_safe_s: float = 0.3


class PlantFaults:
    """The plant's share of `--inject` (link.runtime.faults), applied tick by tick."""

    def __init__(self, node: "PlantNode", specs: list[str], seed: int):
        self.node = node
        self.faults = for_node(specs, "plant")
        self.rng = np.random.default_rng([seed, 0xFA17])
        self.active: set[str] = set()
        self.held: dict[str, float] = {}
        self.drop = self.corrupt = 0.0
        self.dropped = self.corrupted = 0

    def tick(self, t_s: float) -> None:
        for f in self.faults:
            key = f"{f.target}:{f.kind}"
            if key in self.active or t_s + 1e-9 < f.t_s:
                continue
            self.active.add(key)
            self.node.event("fault", f"injected {f.spec}")
            p = self.node.plant
            if f.kind == "kill":
                self.node.write_outputs()          # the records so far, then the death
                os.kill(os.getpid(), signal.SIGKILL)
            elif key == "bus:drop":
                self.drop = f.value
            elif key == "bus:corrupt":
                self.corrupt = f.value
            elif key == "elevator:jam":
                p._cfg[0]["delta_rate_limit"] = 0.0
                p.x[IDELTA_DOT] = 0.0
            elif f.kind == "stuck" and f.target.startswith("sensor."):
                self.held[f.target] = p.meas[M_ALPHA if f.target == "sensor.alpha" else M_OMEGA]
            elif f.kind == "noise":
                self.held[f"{f.target}:noise"] = f.value
        if "wing.left:stuck" in self.active:
            self.node.plant.commands[1] = self.node.plant.x[ICHI1]
        if "wing.right:stuck" in self.active:
            self.node.plant.commands[2] = self.node.plant.x[ICHI2]

    def sensors(self, m: np.ndarray) -> None:
        """Stuck or noisy channels, after the sensor model."""
        for target, channel in (("sensor.alpha", M_ALPHA), ("sensor.omega_z", M_OMEGA)):
            if target in self.held:
                m[channel] = self.held[target]
            sigma = self.held.get(f"{target}:noise")
            if sigma:
                m[channel] += sigma * self.rng.standard_normal()

    def send(self, frame: TxFrame, bus) -> None:
        """A sensor frame through the bus faults: dropped, corrupted, or sent."""
        if self.drop and self.rng.random() < self.drop:
            frame.counter = (frame.counter + 1) & 15      # the sender counted it: a gap
            frame.last_saturated = False                  # nothing went out
            self.dropped += 1
            return
        bad = bool(self.corrupt) and self.rng.random() < self.corrupt
        self.corrupted += bad
        frame.send(bus, corrupt=bad)


class PlantNode:
    def __init__(self, s: PlantSettings):
        self.s = s
        sc, case = resolve_case(s.scenario, s.case)
        self.uncertainty = sc.uncertainty if s.uncertainty is None else s.uncertainty
        veh = load_vehicle()
        self.period_steps = pr.period_steps(s.rate_hz)
        self.dt = pr.PLANT_STEP_S
        self.n_ticks = pr.flight_ticks(s.duration_s, s.rate_hz)
        d = s.dispersion or {}
        alpha0, chi1 = d.get("alpha0_deg", case.alpha0_deg), d.get("chi1", case.chi1)
        x0 = initial_state(veh, vehicle_record(veh), alpha0)
        cfg = plant_config(veh, True, sc.disturbance, chi1, s.servo_wn_rad_s, s.servo_rate_deg_s)
        disperse_plant(cfg, d)
        self._delta_limit = float(cfg[0]["delta_limit"])
        self._rate_limit = float(cfg[0]["delta_rate_limit"])
        self._chi_max = (1.0, chi1)
        self._rho = veh.density_kg_m3
        sens = sensor_record(True, control_rate_hz=s.rate_hz)
        disperse_sensors(sens, d)
        self.plant = Plant(veh, aero_scales(d, self.uncertainty), cfg, sens, x0)
        self._sens = self.plant._sens[0]
        self.pending_delta = x0[IDELTA]     # lockstep: the command that acts from the next tick
        self._trim_delta = x0[IDELTA]
        self._last_command_tick = 0
        self._fsw_silent = 0
        # The truth per tick lives in a shared-memory ring that wraps: the log writer and
        # the recorder read it (link.runtime.ring, link.runtime.logstream).
        s.out.mkdir(parents=True, exist_ok=True)
        self.ring = Ring.create(ring_name(s.out, "plant"), ring_capacity(s.rate_hz, self.n_ticks), N_TRUTH,
                                TRUTH_CHANNELS)
        self.truth = self.ring.rows
        self.log_writer: LogWriter | None = None
        self.log_counts = None
        self.tx = {n: TxFrame(n) for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS",
                                           "SIM_TICK", "PLANT_STATUS")}
        self.rx = RxTable(["FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS"])
        self._elev = self.rx.by_name["FSW_ELEVATOR_CMD"]
        self._morph = self.rx.by_name["FSW_MORPH_CMD"]
        self._fsw_status = self.rx.by_name["FSW_STATUS"]
        self._status_div = max(1, round(self.tx["PLANT_STATUS"].codec.cycle_time_s * s.rate_hz))
        self.tick = 0
        self.mode = pr.NODE_INIT
        self.faults = PlantFaults(self, s.inject, s.seed)
        self.events: list[dict] = []
        self.stop_requested = False
        self.commands_late = 0     # realtime: ticks that started without this tick's command
        self.bus = None
        self.sched: dict = {}
        self.wall_s = 0.0
        self.loop_wall_s = 0.0
        self.completed = False

    def event(self, kind: str, text: str) -> None:
        self.events.append({"t_s": round(self.tick / self.s.rate_hz, 6), "kind": kind, "text": text})

    def _bus_change(self, kind: str, text: str) -> None:
        self.event("bus-down" if kind == "down" else "bus-up", text)

    # --- frames ---------------------------------------------------------------------
    def send_sensors(self) -> None:
        p, k, cfg = self.plant, self.tick, self._sens
        p.measure(k)
        m = p.meas
        faults = self.faults
        faults.sensors(m)
        row = self.ring.slot(k)
        row[TR_RAW:TR_RAW + N_MEAS] = p.meas_raw
        row[TR_SENT:TR_SENT + N_MEAS] = m
        sent = row[TR_SENT:TR_SENT + N_MEAS]
        if sampled(cfg, M_ALPHA, k):
            f = self.tx["PLANT_AIR_DATA"]
            f.values[0] = m[M_ALPHA] * DEG
            f.values[1] = m[M_V]
            f.values[2] = 0.5 * self._rho * m[M_V] ** 2
            faults.send(f, self.bus)
            if f.last_saturated:                      # log what went out: the range end (link.wire.codec)
                sent[M_ALPHA], sent[M_V] = f.values[0] / DEG, f.values[1]
                self._saturated(f)
        if sampled(cfg, M_OMEGA, k):
            f = self.tx["PLANT_INERTIAL"]
            f.values[0] = m[M_OMEGA] * DEG
            f.values[1] = m[M_THETA] * DEG
            f.values[2] = pr.wire_tick(k)
            faults.send(f, self.bus)
            if f.last_saturated:
                sent[M_OMEGA], sent[M_THETA] = f.values[0] / DEG, f.values[1] / DEG
                self._saturated(f)
        if sampled(cfg, M_DELTA, k):
            f = self.tx["PLANT_ACTUATORS"]
            f.values[0] = m[M_DELTA] * DEG
            f.values[1] = m[M_CHI1]
            f.values[2] = m[M_CHI2]
            f.values[3] = self._actuator_status()
            faults.send(f, self.bus)
            if f.last_saturated:
                sent[M_DELTA], sent[M_CHI1], sent[M_CHI2] = f.values[0] / DEG, f.values[1], f.values[2]
                self._saturated(f)
        if k % self._status_div == 0:
            f = self.tx["PLANT_STATUS"]
            f.values[0] = self.mode
            f.values[1] = 0
            f.values[2] = k / self.s.rate_hz
            f.send(self.bus)

    def _saturated(self, f: TxFrame) -> None:
        """A measurement beyond its DBC range went out as the range end: counted per frame
        (plant.json saturated), an event the first time per frame."""
        if f.saturated == 1:
            self.event("output-saturated", f"{f.codec.name}: a value beyond its DBC range was sent as the range end "
                                           f"({', '.join(f'{n} {v:g}' for n, v in zip(f.codec.signals, f.values))})")

    def _actuator_status(self) -> int:
        x = self.plant.x
        bits = 0
        if abs(x[IDELTA]) >= self._delta_limit - 1e-9:
            bits |= pr.ACT_ELEVATOR_AT_LIMIT
        if abs(x[IDELTA_DOT]) >= self._rate_limit - 1e-9:
            bits |= pr.ACT_ELEVATOR_RATE_LIMITED
        if x[ICHI1] >= self._chi_max[0] - 1e-9:
            bits |= pr.ACT_LEFT_AT_LIMIT
        if x[ICHI2] >= self._chi_max[1] - 1e-9:
            bits |= pr.ACT_RIGHT_AT_LIMIT
        return bits

    def _take(self, msg) -> None:
        f = self.rx.feed(msg)
        if f is self._morph:
            self.plant.commands[1] = f.values[0]
            self.plant.commands[2] = f.values[1]

    def record(self) -> None:
        p, row = self.plant, self.ring.slot(self.tick)
        row.fill(np.nan)                    # the slot's row of the last lap goes (the last tick flies no period)
        row[TR_T] = self.tick / self.s.rate_hz
        row[TR_X:TR_X + N_STATE] = p.x
        row[TR_TV] = p.tv[0]
        row[TR_CHI_CMD] = p.commands[1]
        row[TR_CHI_CMD + 1] = p.commands[2]

    def fly_period(self) -> bool:
        ok = self.plant.advance(self.dt, self.period_steps)
        row = self.ring.slot(self.tick)
        row[TR_DX:TR_DX + N_STATE] = self.plant.dx0
        row[TR_AUX:TR_AUX + N_AUX] = self.plant.aux0
        row[TR_DELTA_APPLIED] = self.plant.commands[0]
        self.ring.publish(self.tick + 1)
        if not ok:
            self.mode = pr.NODE_LOST
            self.event("vehicle-lost", f"|alpha| left the envelope at t = {self.plant.t:.3f} s")
        return ok

    # --- the two modes ----------------------------------------------------------------
    def wait_for_fsw(self) -> bool:
        """Standalone lockstep (no start file): wait for the FSW's heartbeat."""
        t_end = time.monotonic() + 60.0
        while not self.stop_requested and time.monotonic() < t_end:
            msg = poll(self.bus, 0.05)
            if msg is not None:
                self._take(msg)
                if self._fsw_status.received:
                    return True
        return False

    def run_lockstep(self) -> None:
        self.mode = pr.NODE_RUN
        while True:
            self.faults.tick(self.tick / self.s.rate_hz)
            self.record()
            self.bus.mark()                  # the frames a reconnection resends
            with self._burst:
                self.send_sensors()
                f = self.tx["SIM_TICK"]
                f.values[0] = pr.wire_tick(self.tick)
                f.send(self.bus)
            if self.tick >= self.n_ticks:
                self.ring.publish(self.tick + 1)
                self.completed = True
                return
            if not self._await_command():
                return
            self.plant.commands[0] = self.pending_delta
            self.pending_delta = math.radians(self._elev.values[0])
            if not self.fly_period():
                return
            self.tick += 1

    def _await_command(self) -> bool:
        want = pr.wire_tick(self.tick)
        watch = pr.LockstepWatch(self.bus)
        while not self.stop_requested:
            msg = watch.recv(0.05)
            if msg is None:
                lapse = watch.expired("fsw")
                if lapse is not None:
                    self.event(lapse[0], f"tick {self.tick}: {lapse[1]}")
                    return False
                continue
            self._take(msg)
            if self._elev.fresh:
                self._elev.fresh = False
                if int(self._elev.values[1]) == want:
                    return True
        return False

    def run_realtime(self, epoch_ns: int) -> None:
        self.mode = pr.NODE_RUN
        period_ns = round(1e9 / self.s.rate_hz)
        while not self.stop_requested:
            wait_until(epoch_ns + self.tick * period_ns, PLANT_SPIN_NS)
            while True:                      # newest commands, no waiting
                msg = poll(self.bus, 0.0)
                if msg is None:
                    break
                self._take(msg)
            if self._elev.fresh:
                self._elev.fresh = False
                self.plant.commands[0] = math.radians(self._elev.values[0])
                self._last_command_tick = self.tick
                if self._fsw_silent:
                    self._fsw_silent = 0
                    self.event("fsw-back", "commands again")
                if self.tick and int(self._elev.values[1]) != pr.wire_tick(self.tick - 1):
                    self.commands_late += 1
            elif self.tick:
                self.commands_late += 1
                self._watch_fsw()
            self.faults.tick(self.tick / self.s.rate_hz)
            self.record()
            with self._burst:
                self.send_sensors()
            if self.tick >= self.n_ticks:
                self.ring.publish(self.tick + 1)
                self.completed = True
                return
            if not self.fly_period():
                return
            self.tick += 1

    def _watch_fsw(self) -> None:
        """Realtime: the FSW silent for fsw_hold_s -> hold the last command (event); for
        fsw_safe_s -> the elevator goes to its own safe state, the trim it started at."""
        silent_s = (self.tick - self._last_command_tick) / self.s.rate_hz
        if self._fsw_silent == 0 and silent_s >= self.s.fsw_hold_s:
            self._fsw_silent = 1
            self.event("fsw-silent", f"no command for {silent_s * 1e3:.0f} ms: holding the last one")
        elif self._fsw_silent == 1 and silent_s >= self.s.fsw_safe_s:
            self._fsw_silent = 2
            self.plant.commands[0] = self._trim_delta
            self.event("actuator-safe", f"no command for {silent_s * 1e3:.0f} ms: elevator to trim "
                                        f"{math.degrees(self._trim_delta):.2f} deg, wings held")
        if self._fsw_silent == 2:
            self.plant.commands[1] = self.plant.x[ICHI1]
            self.plant.commands[2] = self.plant.x[ICHI2]

    # --- process ----------------------------------------------------------------------
    def run(self) -> int:
        s = self.s
        s.out.mkdir(parents=True, exist_ok=True)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)
        self.warm_up()
        self.sched = apply_and_report("plant", s.realtime_priority, s.cpus)
        t0 = time.monotonic()
        try:
            self.bus = NodeBus.open(s.can_interface, s.can_channel, s.hub_port, on_change=self._bus_change)
            self._burst = Burst(self.bus)
            self.log_writer = LogWriter(s.out, "plant", ring_name(s.out, "plant"))
            epoch = pr.start_gate(s.ready_file, s.start_file, lambda: self.stop_requested)
            freeze_gc()
            t_loop = time.monotonic()
            if epoch is None:
                self.event("stopped", "stopped before the start")
            elif s.mode == "lockstep":
                if s.start_file is None and not self.wait_for_fsw():
                    self.event("fsw-silent", "no FSW heartbeat")
                else:
                    self.run_lockstep()
            else:
                t_loop = time.monotonic() + max(0, epoch - time.monotonic_ns()) * 1e-9   # the loop starts at the epoch
                self.run_realtime(epoch)
        except BusDown as exc:
            self.event("bus-lost", str(exc))
        finally:
            self.wall_s = time.monotonic() - t0
            self.loop_wall_s = time.monotonic() - t_loop if "t_loop" in locals() else 0.0
            if self.stop_requested:
                self.event("stopped", "stop requested")
            if self.completed:
                self.mode = pr.NODE_DONE
            if self.log_writer is not None:
                self.log_counts = self.log_writer.stop(self.ring)
            self.write_outputs()
            if self.bus is not None:
                self.bus.shutdown()
            self.truth = np.array(self.truth)
            self.ring.close()
        return 0 if self.completed or (s.duration_s == 0 and self.stop_requested) else 1

    def warm_up(self) -> None:
        """Compile (or load) every compiled function a tick calls, before the loop: a first
        call in the loop loads it from numba's cache, milliseconds. The noise is seeded after."""
        self.plant.advance(self.dt, 0)
        self.plant.measure(0)
        sampled(self._sens, M_ALPHA, 0)
        seed_noise(self.s.seed)

    def _on_signal(self, signum, _frame) -> None:
        self.stop_requested = True

    def write_outputs(self) -> None:
        summary = {
            "completed": self.completed, "ticks": self.tick, "uncertainty": self.uncertainty,
            "mode": self.s.mode, "wall_s": self.wall_s, "loop_wall_s": self.loop_wall_s, "sched": self.sched,
            "frames": {"tx": sum(f.sent for f in self.tx.values()), **self.rx.counts()},
            "bus": self.bus.counts() if self.bus is not None else None,
            "saturated": sum(f.saturated for f in self.tx.values()),
            "commands_late": self.commands_late, "events": self.events,
            "faults": {"dropped": self.faults.dropped, "corrupted": self.faults.corrupted},
            "log": self.log_counts,
        }
        pr.write_node_outputs(self.s.out, "plant", summary, self.s)


def main(settings: PlantSettings) -> int:
    node = PlantNode(settings)
    code = node.run()
    print(f"hmw plant: {'completed' if node.completed else 'stopped'} at tick {node.tick}; "
          f"{len(node.events)} events", flush=True)
    return code
