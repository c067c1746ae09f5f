"""The plant simulator process (`hmw plant`): the truth model on the bus, on the node runtime.

Flies the truth model at 10 kHz (RK4) one control period at a time, with the elevator
servo, the wing actuators and the sensors of the realistic model (plant_sim.setup,
plant_sim.sensors), and speaks the bench protocol of ``link.wire.protocol``. Its rate
groups, in call order within a tick (``PlantNode.wire``):
  commands  realtime: the newest commands, no waiting (lockstep: they come in dynamics)
  faults    the plant's share of --inject (plant_sim.faults), its own death included
  sensors   the truth row of t_k, then the sensor frames of tick k (lockstep: SIM_TICK last)
  dynamics  lockstep: wait for the command answering tick k; then fly [t_k, t_k+1)

The plant is the lockstep clock; in realtime the executive ticks it on the monotonic
clock and, because its physics cannot skip a period, runs a late tick at once and counts
the deadline it missed (link.runtime.executive, ``catch_up``). Writes ``plant.arrows`` (the
truth per tick, plant_sim.schema) and ``plant.json``. ``--duration 0`` flies until stopped.
"""

from __future__ import annotations

import math
import time

import numpy as np

from link.model.scenarios import resolve_case
from link.model.vehicle import load_vehicle, vehicle_record
from link.runtime import node as rn
from link.runtime.executive import RateGroup
from link.runtime.frames import TableTxFrame, tx_frames
from link.runtime.frames import warm_up as warm_up_frames
from link.wire import protocol as pr
from link.wire.frames import RxTable
from link.wire.packed import Packer
from link.wire.signals import FSW_ELEVATOR_CMD as ELEV
from link.wire.signals import FSW_MORPH_CMD as MORPH
from link.wire.signals import PLANT_ACTUATORS as ACT
from link.wire.signals import PLANT_AIR_DATA as AIR
from link.wire.signals import PLANT_INERTIAL as IMU
from link.wire.signals import PLANT_STATUS as STATUS
from link.wire.signals import SIM_TICK
from link.wire.transport import Burst, poll
from plant_sim import schema as sc
from plant_sim.commands import CommandGate
from plant_sim.dynamics import ICHI1, ICHI2, IDELTA, IDELTA_DOT
from plant_sim.faults import PlantFaults
from plant_sim.plant import Plant
from plant_sim.sensors import (
    M_ALPHA,
    M_CHI1,
    M_CHI2,
    M_DELTA,
    M_OMEGA,
    M_THETA,
    M_V,
    N_MEAS,
    sampled,
    seed_noise,
    sensor_record,
)
from plant_sim.settings import PlantSettings
from plant_sim.setup import aero_scales, disperse_plant, disperse_sensors, initial_state, plant_config

DEG = 180.0 / math.pi


class PlantNode(rn.Node):
    name = "plant"
    SPIN_NS = 100_000  # realtime: spin the last 100 us before a tick (the FSW spins 300)
    CATCH_UP = True

    def __init__(self, s: PlantSettings, bus=None):
        sc_, case = resolve_case(s.scenario, s.case)
        self.uncertainty = sc_.uncertainty if s.uncertainty is None else s.uncertainty
        veh = load_vehicle()
        self.period_steps = pr.period_steps(s.rate_hz)
        d = s.dispersion or {}
        alpha0, chi1 = d.get("alpha0_deg", case.alpha0_deg), d.get("chi1", case.chi1)
        x0 = initial_state(veh, vehicle_record(veh), alpha0)
        cfg = plant_config(veh, True, sc_.disturbance, chi1, s.servo_wn_rad_s, s.servo_rate_deg_s)
        disperse_plant(cfg, d)
        self._limits = (float(cfg[0]["delta_limit"]), float(cfg[0]["delta_rate_limit"]), 1.0, chi1)
        self._rho = veh.density_kg_m3
        sens = sensor_record(True, control_rate_hz=s.rate_hz)
        disperse_sensors(sens, d)
        self.plant = Plant(veh, aero_scales(d, self.uncertainty), cfg, sens, x0)
        self._sens = self.plant._sens[0]
        self.pending_delta = self._trim_delta = x0[
            IDELTA
        ]  # lockstep: the command that acts from the next tick
        self._last_command_tick = 0
        self._fsw_silent = 0
        names = ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS")
        self.tx = dict(zip(names, tx_frames(names)))  # encoded in place, compiled (link.runtime.frames)
        self._pack = Packer() if s.can_dbc == "fd" else None  # FD DBC: packed (link.wire.packed)
        self.rx = RxTable(["FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS"], s.rate_hz)
        self._elev, self._morph, self._fsw_status = (
            self.rx.by_name[n] for n in ("FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS")
        )
        self._status_div = max(1, round(self.tx["PLANT_STATUS"].codec.cycle_time_s * s.rate_hz))
        self.tick = 0  # the tick being flown; periods flown when the flight ends
        super().__init__(s, sc.TRUTH_CHANNELS, bus=bus)
        self.truth = self.ring.rows
        self.faults = PlantFaults(self, s.inject, s.seed)
        self.gate = CommandGate(s.rate_hz, s.command_max_age_periods, self.window)  # realtime
        self._burst = None
        self._want = 0
        self._command_ready = lambda: self._elev_for(self._want)  # the lockstep wait's condition, built once

    def wire(self) -> list[RateGroup]:
        groups = [
            RateGroup("faults", 1, self.inject),
            RateGroup("sensors", 1, self.sense),
            RateGroup("dynamics", 1, self.dynamics),
        ]
        if self.s.mode == "realtime":
            groups.insert(0, RateGroup("commands", 1, self.commands))
        return groups

    # --- frames -------------------------------------------------------------------------------
    def take(self, msg) -> None:
        f = self.rx.feed(msg, self.tick)
        if f is self._morph:
            self.plant.commands[1] = f.values[MORPH.chi_left_cmd]
            self.plant.commands[2] = f.values[MORPH.chi_right_cmd]

    def _elev_for(self, want: int) -> bool:
        if self._elev.fresh:
            self._elev.fresh = False
            return int(self._elev.values[ELEV.tick]) == want
        return False

    def next_lockstep_tick(self) -> int | None:
        return self.exec.ticks  # the plant is the clock: the next tick, always

    def send_sensors(self) -> None:
        p, k, cfg, faults = self.plant, self.tick, self._sens, self.faults
        out = self.bus if self._pack is None else self._pack  # the sensor frames' way out
        p.measure(k)
        m = p.meas
        faults.sensors(m)
        row = self.ring.slot(k)
        row[sc.TR_RAW : sc.TR_RAW + N_MEAS] = p.meas_raw
        row[sc.TR_SENT : sc.TR_SENT + N_MEAS] = m
        sent = row[sc.TR_SENT : sc.TR_SENT + N_MEAS]
        if sampled(cfg, M_ALPHA, k):
            f = self.tx["PLANT_AIR_DATA"]
            v = f.values
            v[AIR.alpha], v[AIR.airspeed], v[AIR.qbar] = (
                m[M_ALPHA] * DEG,
                m[M_V],
                0.5 * self._rho * m[M_V] ** 2,
            )
            faults.send(f, out)
            if f.last_saturated:  # log what went out: the range end (link.wire.codec)
                sent[M_ALPHA], sent[M_V] = v[AIR.alpha] / DEG, v[AIR.airspeed]
                self._saturated(f)
        if sampled(cfg, M_OMEGA, k):
            f = self.tx["PLANT_INERTIAL"]
            v = f.values
            v[IMU.omega_z], v[IMU.theta], v[IMU.tick] = m[M_OMEGA] * DEG, m[M_THETA] * DEG, pr.wire_tick(k)
            faults.send(f, out)
            if f.last_saturated:
                sent[M_OMEGA], sent[M_THETA] = v[IMU.omega_z] / DEG, v[IMU.theta] / DEG
                self._saturated(f)
        if sampled(cfg, M_DELTA, k):
            f = self.tx["PLANT_ACTUATORS"]
            v = f.values
            v[ACT.delta], v[ACT.chi_left], v[ACT.chi_right] = m[M_DELTA] * DEG, m[M_CHI1], m[M_CHI2]
            v[ACT.status] = self._actuator_status()
            faults.send(f, out)
            if f.last_saturated:
                sent[M_DELTA], sent[M_CHI1], sent[M_CHI2] = (
                    v[ACT.delta] / DEG,
                    v[ACT.chi_left],
                    v[ACT.chi_right],
                )
                self._saturated(f)
        if k % self._status_div == 0:
            f = self.tx["PLANT_STATUS"]
            v = f.values
            v[STATUS.mode], v[STATUS.faults], v[STATUS.uptime] = self.mode, 0, k / self.s.rate_hz
            f.send(self.bus)

    def _saturated(self, f: TableTxFrame) -> None:
        """A measurement beyond its DBC range went out as the range end: counted per frame
        (plant.json saturated), an event the first time per frame."""
        if f.saturated == 1:
            self.event(
                "output-saturated",
                f"{f.codec.name}: a value beyond its DBC range was sent as the range end "
                f"({', '.join(f'{n} {v:g}' for n, v in zip(f.codec.signals, f.values))})",
            )

    def _actuator_status(self) -> int:
        x = self.plant.x
        d_lim, rate_lim, chi1_max, chi2_max = self._limits
        return (
            (pr.ACT_ELEVATOR_AT_LIMIT if abs(x[IDELTA]) >= d_lim - 1e-9 else 0)
            | (pr.ACT_ELEVATOR_RATE_LIMITED if abs(x[IDELTA_DOT]) >= rate_lim - 1e-9 else 0)
            | (pr.ACT_LEFT_AT_LIMIT if x[ICHI1] >= chi1_max - 1e-9 else 0)
            | (pr.ACT_RIGHT_AT_LIMIT if x[ICHI2] >= chi2_max - 1e-9 else 0)
        )

    # --- rate groups ------------------------------------------------------------------------------
    def commands(self, k: int) -> None:
        """Realtime: the newest commands, no waiting; a tick without its command is late. A
        command is never acted on late: older than command_max_age_periods from the instant of
        the sample it answers to now, it is refused and counted, and the last one stands."""
        self.tick = k
        self.drain()
        gate = self.gate
        if self._elev.fresh:
            self._elev.fresh = False
            if gate.take(k, int(self._elev.values[ELEV.tick])):
                self.plant.commands[0] = math.radians(self._elev.values[ELEV.delta_cmd])
                self._last_command_tick = k
                if self._fsw_silent:
                    self._fsw_silent = 0
                    self.event("fsw-back", "commands again")
        elif k:
            gate.late += 1
        if k and self._last_command_tick != k:
            self._watch_fsw()

    def inject(self, k: int) -> None:
        self.tick = k
        self.check_injected(k)
        self.faults.tick(k / self.s.rate_hz)

    def sense(self, k: int) -> None:
        self.record()
        lockstep = self.s.mode == "lockstep"
        if lockstep:
            self.bus.mark()  # the frames a reconnection resends
            if self.bus.timed:  # CAN's timing: the burst queued at t_k in bus time
                self.bus.set_time_ns(k * self.period_ns)
        with self._burst:
            self.send_sensors()
            if lockstep:
                f = self.tx["SIM_TICK"]
                f.values[SIM_TICK.tick] = pr.wire_tick(k)
                if self.bus.timed:  # the burst's last: nothing more before t_k+1
                    self.bus.promise_next((k + 1) * self.period_ns)
                f.send(self.bus if self._pack is None else self._pack)
            if self._pack is not None:
                self._pack.flush(self.bus)

    def dynamics(self, k: int) -> None:
        if k >= self.n_ticks:  # the last sample is out: the flight is flown
            self.ring.publish(k + 1)
            self.completed = True
            return
        if self.s.mode == "lockstep":
            self._want = pr.wire_tick(k)
            t_wait = time.monotonic_ns()
            ok = (
                self.wait_bus_time((k + 1) * self.period_ns, "fsw")
                if self.bus.timed  # CAN's timing: what crossed by t_k+1
                else self.wait_lockstep("fsw", self._command_ready)
            )
            self.exec.io_wait_ns += time.monotonic_ns() - t_wait
            if not ok:
                self.exec.stop()
                return
            self.plant.commands[0] = self.pending_delta
            self.pending_delta = (
                self.gate.lockstep(self._elev, k, self.pending_delta)
                if self.bus.timed
                else math.radians(self._elev.values[ELEV.delta_cmd])
            )
        self.faults.before_period()
        if not self.fly_period():
            self.exec.stop()
            return
        self.tick = k + 1

    def record(self) -> None:
        p, row = self.plant, self.ring.slot(self.tick)
        row.fill(np.nan)  # the slot's row of the last lap goes (the last tick flies no period)
        if self._last_command_tick == self.tick and self.s.mode == "realtime":  # taken at this tick
            row[sc.TR_CMD_S2A], row[sc.TR_CMD_AGE] = self.gate.last_s2a_us, self.gate.last_age
        row[sc.TR_T] = self.tick / self.s.rate_hz
        row[sc.TR_X : sc.TR_X + len(p.x)] = p.x
        row[sc.TR_TV] = p.tv[0]
        row[sc.TR_CHI_CMD], row[sc.TR_CHI_CMD + 1] = p.commands[1], p.commands[2]

    def fly_period(self) -> bool:
        ok = self.plant.advance(pr.PLANT_STEP_S, self.period_steps)
        row = self.ring.slot(self.tick)
        row[sc.TR_DX : sc.TR_DX + len(self.plant.dx0)] = self.plant.dx0
        row[sc.TR_AUX : sc.TR_AUX + len(self.plant.aux0)] = self.plant.aux0
        row[sc.TR_DELTA_APPLIED] = self.plant.commands[0]
        self.ring.publish(self.tick + 1)
        if not ok:
            self.mode = pr.NODE_LOST
            self.event("vehicle-lost", f"|alpha| left the envelope at t = {self.plant.t:.3f} s")
        return ok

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
            self.event(
                "actuator-safe",
                f"no command for {silent_s * 1e3:.0f} ms: elevator to trim "
                f"{math.degrees(self._trim_delta):.2f} deg, wings held",
            )
        if self._fsw_silent == 2:
            self.plant.commands[1] = self.plant.x[ICHI1]
            self.plant.commands[2] = self.plant.x[ICHI2]

    # --- the run (link.runtime.node's hooks) -----------------------------------------------------
    def bus_opened(self) -> None:
        self._burst = Burst(self.bus)

    def warm_up(self) -> None:
        """Compile (or load) every compiled function a tick calls, before the loop: a first
        call in the loop loads it from numba's cache, milliseconds. The noise is seeded after."""
        self.plant.advance(pr.PLANT_STEP_S, 0)
        self.plant.measure(0)
        sampled(self._sens, M_ALPHA, 0)
        warm_up_frames()
        seed_noise(self.s.seed)

    def fly(self, epoch_ns: int) -> None:
        if self.s.mode == "lockstep" and self.s.start_file is None and not self._wait_for_fsw():
            self.event("fsw-silent", "no FSW heartbeat")
            return
        self.gate.epoch_ns = epoch_ns
        super().fly(epoch_ns)

    def _wait_for_fsw(self) -> bool:
        """Standalone lockstep (no start file): wait for the FSW's heartbeat."""
        t_end = time.monotonic() + 60.0
        while not self.stop_requested and time.monotonic() < t_end:
            msg = poll(self.bus, 0.05)
            if msg is not None:
                self.take(msg)
                if self._fsw_status.received:
                    return True
        return False

    def report(self) -> dict:
        return {
            "periods": self.tick,
            "uncertainty": self.uncertainty,
            "frames": {"tx": sum(f.sent for f in self.tx.values()), **self.rx.counts()},
            "saturated": sum(f.saturated for f in self.tx.values()),
            **self.gate.report(),
            "faults": {"dropped": self.faults.dropped, "corrupted": self.faults.corrupted},
        }


def main(settings: PlantSettings) -> int:
    return rn.main(PlantNode(settings))
