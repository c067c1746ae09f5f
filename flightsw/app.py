"""The flight software process (`hmw fsw`): its rate groups on the node runtime.

Wiring (``FswNode.wire``), in call order within a tick:
  control   every tick  newest valid frames -> observers + controller + filter -> command
  morph     100 Hz      the morph manager's schedule; FSW_MORPH_CMD (both wings)
  status    10 Hz       FSW_STATUS heartbeat
  output    every tick  FSW_ELEVATOR_CMD, last, stamped with the control tick it answers
  telemetry every tick  the telemetry process's mailboxes (flightsw.telemetry_link)
  health    1 Hz        loop load, worst cycle, input freshness (flightsw.monitor)

The run, bus, log ring, events and lockstep wait are the runtime's (link.runtime.node); log
channels: flightsw.schema. The onboard model sees the wings' measured chi, never the command.
The law's step is the time between the samples it flies on, not an assumed period.
"""

from __future__ import annotations

import math
import time

import numpy as np

from flightsw import schema as sc
from flightsw.control import AttitudeController, warm_up_loop
from flightsw.guidance import alpha_reference, morph_command
from flightsw.laws import FAULT_LOW_G1, FAULT_NON_FINITE, FAULT_NONE, INPUT_INDEX
from flightsw.monitor import Monitor
from flightsw.params import LAW_MODES, ParameterSet
from flightsw.settings import FswSettings
from flightsw.telemetry_link import TelemetryLink
from link.model.scenarios import resolve_case
from link.model.vehicle import load_vehicle
from link.runtime import node as rn
from link.runtime.executive import RateGroup, percentiles_us
from link.wire import protocol as pr
from link.wire.transport import RxTable, TxFrame, poll

RAD = math.pi / 180.0
LAW_FAULTS = {FAULT_LOW_G1: "g1 below CTL_G1_MIN", FAULT_NON_FINITE: "non-finite intermediate"}
MAX_DT_PERIODS = 4          # a longer gap between samples is flown as this many periods (counted)

(_I_ALPHA, _I_V, _I_OMEGA, _I_THETA, _I_DELTA, _I_CHI1, _I_CHI2, _I_ALPHA_C, _I_ALPHA_C_DOT, _I_DT) = (
    INPUT_INDEX[n]
    for n in ("alpha", "v", "omega", "theta", "delta", "chi1", "chi2", "alpha_c", "alpha_c_dot", "dt")
)


class FswNode(rn.Node):
    name = "fsw"

    def __init__(self, s: FswSettings, bus=None):
        _, case = resolve_case(s.scenario, s.case)
        overrides = {"MRPH_TS": (s.dispersion or {}).get("ts_s", case.ts_s), "CTL_MODE": LAW_MODES[s.law],
                     **(s.dispersion or {}).get("params", {}), **(s.params or {})}
        self.params = ParameterSet.for_variant(s.controller, overrides)
        self.vehicle = load_vehicle()
        self.ctl = AttitudeController(self.vehicle, self.params)
        self.delta_limit = self.vehicle.elevator_limit_rad
        self.rx = RxTable(["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS"])
        self.air, self.imu, self.act, self._sim = (
            self.rx.by_name[n] for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")
        )
        self.tx_elev, self.tx_morph, self.tx_status = (
            TxFrame(n) for n in ("FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS")
        )
        self.telemetry_counts = None
        self.telemetry = (
            TelemetryLink(self, s.mavlink, s.out, s.rate_hz, s.sysid) if s.mavlink != "off" else None
        )
        self.PHASE_NS, self.SPIN_NS = round(s.phase_us * 1e3), round(s.spin_us * 1e3)
        super().__init__(
            s,
            sc.FSW_CHANNELS,
            tick_column=sc.F_TICK,
            bus=bus,
            group_columns=(sc.F_GROUP_COMPUTE, sc.FSW_GROUPS),
        )
        self.s2a_ns = np.zeros(self.window, dtype=np.int64)
        self.s2a_ns.fill(0)            # pages touched now, not as the flight goes
        self.n_s2a = self.faults = self.epoch_ns = 0
        self.sensor_tick = -1          # unwrapped tick of the newest inertial sample
        self.t_sensor_ns = 0           # when it arrived
        self.law_tick = -1             # the sample tick the law last flew on
        self.sensor_waits = 0          # realtime: ticks that waited for their sample
        self.sensor_misses = 0         # realtime: ticks that ran on an older sample
        self.law_held_ticks = self.dt_clamped = 0   # ticks with no new sample (command held); gaps clamped
        self.chi_cmd, self.inputs_ready, self._law_fault = 0.0, False, FAULT_NONE
        self.law_fault_ticks = 0        # ticks whose command came from a law guard
        self.monitor = Monitor(self)
        self._sim_fresh = lambda: self._sim.fresh    # the lockstep wait's condition and idle hook, built once
        self._standby_hook, self._next_beat = self._standby, 0.0
        self._in = self.ctl.input_vector
        self._in[_I_DT] = self.period_s
        self.ctl.state[0]["last_good_delta"] = 0.0

    def wire(self) -> list[RateGroup]:
        div = lambda frame_s: max(1, round(frame_s * self.s.rate_hz))  # noqa: E731
        tm = [RateGroup("telemetry", 1, self.telemetry.service)] if self.telemetry is not None else []
        return [RateGroup("control", 1, self.control),
                RateGroup("morph", div(self.tx_morph.codec.cycle_time_s), self.morph),
                RateGroup("status", div(self.tx_status.codec.cycle_time_s), self.status),
                RateGroup("output", 1, self.output), *tm,
                RateGroup("health", div(1.0), lambda k: self.monitor.health(k))]

    # --- frames in ----------------------------------------------------------------------------
    def take(self, msg) -> None:
        f = self.rx.feed(msg)
        if f is None:
            return
        f.rx_tick = self.exec.tick
        if f.saturated_mask & ~f.reported_mask:
            self.monitor.saturated(f)
        if f is self.air:
            self.monitor.flatline(f.values[0])
        elif f is self.imu:
            k = self.exec.tick if self.sensor_tick < 0 else self.sensor_tick
            wire = int(f.values[2])
            self.sensor_tick = k + ((wire - k + pr.TICK_MOD // 2) % pr.TICK_MOD) - pr.TICK_MOD // 2
            self.t_sensor_ns = time.monotonic_ns()

    def next_lockstep_tick(self) -> int | None:
        """Lockstep: the tick SIM_TICK announces (after a reconnection the last tick's
        frames go again: NodeBus.resend_if_reconnected)."""
        if not self.wait_lockstep("plant", self._sim_fresh, self._standby_hook):
            return None
        self._sim.fresh = False
        if self.mode == pr.NODE_STANDBY:
            self.mode = pr.NODE_RUN          # the first tick; later ones leave the mode to the watchdog
        k = self.exec.ticks
        self.bus.mark()                      # this tick's frames are the burst to resend
        return k + ((int(self._sim.values[0]) - k) % pr.TICK_MOD)

    def _standby(self) -> bool:
        """Lockstep, nothing heard: before the first tick a standalone FSW beats 10 Hz."""
        if self.mode != pr.NODE_STANDBY:
            return False
        now = time.monotonic()
        if self.s.start_file is None and now >= self._next_beat:
            self.status(0)
            self._next_beat = now + 0.1
        return True

    def on_lapse(self, lapse) -> None:       # the plant (or the bus) is gone: fail safe and stop
        self.event(*lapse)
        self.mode = pr.NODE_FAILSAFE
        self.event("failsafe", f"lockstep: {lapse[0]}")

    def _wait_sample(self, k: int) -> None:
        """Realtime: this tick's sample, for at most sensor_wait_us (declared as I/O wait)."""
        self.sensor_waits += 1
        t_wait = time.monotonic_ns()
        t_end = t_wait + round(self.s.sensor_wait_us * 1e3)
        while self.sensor_tick < k:
            left = t_end - time.monotonic_ns()
            if left <= 0:
                self.sensor_misses += 1
                break
            msg = poll(self.bus, left * 1e-9)
            if msg is not None:
                self.take(msg)
        self.exec.io_wait_ns += time.monotonic_ns() - t_wait

    # --- rate groups --------------------------------------------------------------------------
    def control(self, k: int) -> None:
        row = self.ring.slot(k)
        row.fill(np.nan)  # the slot's row of the last lap goes; a tick that returns early stays NaN
        self.drain()
        if self.s.mode == "realtime" and self.sensor_tick < k and self.bus.up:
            self._wait_sample(k)
        if not self.inputs_ready:
            if not (self.air.received and self.imu.received and self.act.received):
                return                       # no command before every input has been heard
            self.inputs_ready = True
        self.check_injected(k)
        if self.monitor.watchdog(k):
            self.law_tick = -1               # FAILSAFE: the command is the trim, set there
            return
        gap = self.sensor_tick - self.law_tick if self.law_tick >= 0 else 1
        if gap <= 0:                         # no new sample: the command it gave stands
            self.law_held_ticks += 1
            row[sc.F_TICK], row[sc.F_T], row[sc.F_STICK] = k, k * self.period_s, self.sensor_tick
            row[sc.F_DELTA_CMD], row[sc.F_DT] = self.tx_elev.values[0] * RAD, 0.0
            self.tx_elev.values[1] = pr.wire_tick(
                k if self.s.mode == "lockstep" else self.law_tick
            )  # its sample
            return
        if gap > MAX_DT_PERIODS:
            self.dt_clamped += 1
            gap = MAX_DT_PERIODS
        self.law_tick = self.sensor_tick
        t = k * self.period_s
        a_c, a_c_dot = alpha_reference(t)
        air, imu, act = self.air.values, self.imu.values, self.act.values
        alpha, omega = air[0] * RAD, imu[0] * RAD
        v = self._in
        v[_I_ALPHA], v[_I_V], v[_I_OMEGA], v[_I_THETA] = alpha, air[1], omega, imu[1] * RAD
        v[_I_DELTA], v[_I_CHI1], v[_I_CHI2] = act[0] * RAD, act[1], act[2]
        v[_I_ALPHA_C], v[_I_ALPHA_C_DOT] = a_c, a_c_dot
        v[_I_DT] = gap * self.period_s
        self.ctl.step()
        out = self.ctl.outputs[0]
        d, fault = out["delta_cmd"], out["fault"]
        lim = self.delta_limit
        d = lim if d > lim else (-lim if d < -lim else d)
        self.tx_elev.values[0] = d / RAD
        self.tx_elev.values[1] = pr.wire_tick(
            k if self.s.mode == "lockstep" else self.law_tick
        )  # its sample (DBC)
        if fault != self._law_fault:                 # an event on each change, not each tick
            self._law_fault = fault
            self.faults |= (1 << int(fault)) if fault != FAULT_NONE else 0
            self.event(
                *(
                    (
                        "law-fault",
                        f"{LAW_FAULTS.get(int(fault), fault)}: last good command held, law state "
                        "re-initialised",
                    )
                    if fault != FAULT_NONE
                    else ("law-ok", "the law computes again")
                )
            )
        self.law_fault_ticks += int(fault != FAULT_NONE)
        row[sc.F_TICK], row[sc.F_T], row[sc.F_STICK], row[sc.F_DT] = k, t, self.sensor_tick, v[_I_DT]
        row[sc.F_ALPHA], row[sc.F_OMEGA], row[sc.F_ALPHA_REF], row[sc.F_DELTA_CMD] = alpha, omega, a_c, d
        row[sc.F_DA_HAT], row[sc.F_DW_HAT] = out["d_alpha_hat"], out["d_omega_hat"]
        row[sc.F_WZC], row[sc.F_WZD], row[sc.F_FAULT], row[sc.F_CHI_CMD] = (
            out["omega_zc"],
            out["omega_zd"],
            fault,
            self.chi_cmd,
        )
        row[sc.F_DELTA_MODEL] = self.monitor.actuator(out["delta_model"])
        row[sc.F_THETA_HAT], row[sc.F_PLANNER] = out["theta_hat"], out["mpc_on"]

    def morph(self, k: int) -> None:
        if self.mode == pr.NODE_FAILSAFE:       # wings held where they are
            chi = self.act.values[1], self.act.values[2]
        else:
            self.chi_cmd = morph_command(
                k * self.period_s, self.params["MRPH_TS"], int(self.params["MRPH_ENABLE"])
            )
            chi = self.chi_cmd, self.chi_cmd
        v = self.tx_morph.values
        v[0], v[1], v[2] = chi[0], chi[1], self.params["MRPH_ENABLE"]
        self.tx_morph.send(self.bus)

    def status(self, k: int) -> None:
        v = self.tx_status.values
        v[0], v[1], v[2] = self.mode, self.faults & 0xFFFF, k * self.period_s
        self.tx_status.send(self.bus)

    def output(self, k: int) -> None:
        if not self.inputs_ready:
            return
        self.tx_elev.send(self.bus)
        now = time.monotonic_ns()
        if self.sensor_tick >= 0:
            if self.s.mode == "realtime":   # from the sample instant on the shared clock
                s2a = now - (self.epoch_ns + self.sensor_tick * self.period_ns)
            else:                           # lockstep: from the sample's arrival
                s2a = now - self.t_sensor_ns
            self.s2a_ns[self.n_s2a % self.s2a_ns.size] = s2a
            self.n_s2a += 1
            self.ring.slot(k)[sc.F_S2A] = s2a * 1e-3

    def tick_done(self, row: np.ndarray, k: int, late_ns: int, compute_ns: int) -> None:
        """The executive's accounting of tick k: completes its log row and publishes it."""
        m = self.monitor
        row[sc.F_LATE], row[sc.F_COMPUTE], row[sc.F_WALL], row[sc.F_MODE] = (
            late_ns * 1e-3,
            compute_ns * 1e-3,
            time.time(),
            self.mode,
        )
        row[sc.F_RX], row[sc.F_REJECTED], row[sc.F_HEALTH] = self.rx.rx, m.rejected, m.health_bits
        imu, act = self.imu.values, self.act.values
        row[sc.F_THETA], row[sc.F_DELTA_MEAS], row[sc.F_CHI_L], row[sc.F_CHI_R] = (
            imu[1] * RAD,
            act[0] * RAD,
            act[1],
            act[2],
        )
        row[sc.F_WORST], row[sc.F_LOAD] = m.worst_cycle_us, m.loop_load
        r = m.reasons  # element by element: a slice from a list builds an array
        row[sc.F_RX_CHECKSUM], row[sc.F_RX_LENGTH], row[sc.F_RX_RANGE], row[sc.F_RX_LOST] = (
            r[0],
            r[1],
            r[2],
            r[3],
        )
        row[sc.F_RX_REPEATS], row[sc.F_RX_UNKNOWN], row[sc.F_RX_BACKWARD] = r[4], r[5], r[6]
        row[sc.F_RX_STALE] = self.sensor_misses
        self.ring.publish(k + 1)

    def set_param(self, name: str, value: float) -> None:
        self.ctl.set_param(name, value)      # ParameterError if refused; effective at the next tick

    # --- the run (link.runtime.node's hooks) --------------------------------------------------------

    def start_helpers(self, cpus) -> None:
        if self.telemetry is not None:
            self.telemetry.start(cpus)      # its start-up overlaps the warm-up

    def bus_opened(self) -> None:
        if self.telemetry is not None:      # up before the first tick: every tick is sent and logged
            t1 = time.monotonic()
            self.telemetry.wait_ready(60.0)
            self.startup["telemetry_wait"] = round(time.monotonic() - t1, 3)

    def stop_helpers(self) -> None:
        if self.telemetry is not None:
            self.telemetry_counts = self.telemetry.stop()

    def warm_up(self) -> None:
        warm_up_loop(self.ctl, self.vehicle.velocity0_m_s, self.period_s)

    def fly(self, epoch_ns: int) -> None:
        n = self.n_ticks + 1                 # ticks 0..N: the plant's last sample included
        if self.s.mode == "lockstep":
            self.completed = self.exec.run_lockstep(self.next_lockstep_tick, n)
            return
        if self.s.start_file is None:        # standalone: align on the first inertial sample
            while self.sensor_tick < 0 and not self.stop_requested:
                msg = poll(self.bus, 0.1)
                if msg is not None:
                    self.take(msg)
            epoch_ns = self.t_sensor_ns - self.sensor_tick * self.period_ns
            self.exec.tick = self.sensor_tick
        self.epoch_ns = epoch_ns
        self.mode = pr.NODE_RUN
        self.completed = self.exec.run_realtime(epoch_ns, n)

    def report(self) -> dict:
        n = min(self.n_s2a, self.s2a_ns.size)
        return {
            "sensor_to_actuator_us": percentiles_us(self.s2a_ns[:n]),
            "sensor_waits": self.sensor_waits,
            "sensor_misses": self.sensor_misses,
            "law_held_ticks": self.law_held_ticks,
            "dt_clamped": self.dt_clamped,
            "law_fault_ticks": self.law_fault_ticks,
            "params": self.params.as_dict(),
            "actuator_monitor": self.monitor.actuator_report(),
            "telemetry": self.telemetry_counts,
            "frames": {
                "tx": self.tx_elev.sent + self.tx_morph.sent + self.tx_status.sent,
                **self.rx.counts(),
            },
        }


def main(settings: FswSettings) -> int:
    return rn.main(FswNode(settings))
