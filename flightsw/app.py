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
from flightsw.engagement_mpc import planner_report
from flightsw.guidance import alpha_reference, morph_command
from flightsw.laws import FAULT_LOW_G1, FAULT_NON_FINITE, FAULT_NONE
from flightsw.monitor import Monitor
from flightsw.params import LAW_MODES, ParameterSet
from flightsw.settings import FswSettings
from flightsw.telemetry_link import TelemetryLink
from link.model.scenarios import resolve_case
from link.model.vehicle import load_vehicle
from link.runtime import node as rn
from link.runtime.executive import RateGroup, percentiles_us
from link.runtime.frames import tx_frames
from link.runtime.frames import warm_up as warm_up_frames
from link.wire import protocol as pr
from link.wire.frames import RxTable
from link.wire.packed import Unpacker
from link.wire.signals import FSW_ELEVATOR_CMD as ELEV
from link.wire.signals import FSW_MORPH_CMD as MORPH
from link.wire.signals import FSW_STATUS as STATUS
from link.wire.signals import PLANT_ACTUATORS as ACT
from link.wire.signals import PLANT_AIR_DATA as AIR
from link.wire.signals import PLANT_INERTIAL as IMU
from link.wire.signals import SIM_TICK
from link.wire.transport import poll

RAD = math.pi / 180.0
LAW_FAULTS = {FAULT_LOW_G1: "g1 below CTL_G1_MIN", FAULT_NON_FINITE: "non-finite intermediate"}
MAX_DT_PERIODS = 4  # a longer gap between samples is flown as this many periods (counted)


class FswNode(rn.Node):
    name = "fsw"
    reports_bus_errors = True  # every node's bus-off and error-passive, to the ground station

    def __init__(self, s: FswSettings, bus=None):
        _, case = resolve_case(s.scenario, s.case)
        overrides = {
            "MRPH_TS": (s.dispersion or {}).get("ts_s", case.ts_s),
            "CTL_MODE": LAW_MODES[s.law],
            **(s.dispersion or {}).get("params", {}),
            **(s.params or {}),
        }
        self.params = ParameterSet.for_variant(s.controller, overrides)
        self.vehicle = load_vehicle()
        self.ctl = AttitudeController(self.vehicle, self.params)
        self.rx = RxTable(
            ["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS"], s.rate_hz
        )
        self.air, self.imu, self.act, self._sim = (
            self.rx.by_name[n] for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")
        )
        self._unpack = Unpacker() if s.can_dbc == "fd" else None  # FD DBC: the packed frame's sections
        self._packed_id = self._unpack.frame_id if self._unpack is not None else -1
        self.tx_elev, self.tx_morph, self.tx_status = tx_frames(
            ("FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS")
        )  # encoded in place by one compiled call each (link.runtime.frames)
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
        self.s2a_ns.fill(0)  # pages touched now, not as the flight goes
        self.n_s2a = self.faults = self.epoch_ns = 0
        self.sensor_tick = -1  # unwrapped tick of the newest inertial sample
        self.t_sensor_ns = 0  # when it arrived
        self.law_tick = -1  # the sample tick the law last flew on
        self.sensor_waits = 0  # realtime: ticks that waited for their sample
        self.sensor_misses = 0  # realtime: ticks that ran on an older sample
        self.law_held_ticks = self.dt_clamped = 0  # ticks with no new sample (command held); gaps clamped
        self.chi_cmd, self.inputs_ready, self._law_fault = 0.0, False, FAULT_NONE
        self.law_fault_ticks = 0  # ticks whose command came from a law guard
        self.monitor = Monitor(self)
        self._sim_fresh = lambda: self._sim.fresh  # the lockstep waits' conditions and idle hook, built once
        self._sample_in = lambda: self.sensor_tick >= self.exec.tick
        self._standby_hook, self._next_beat = self._standby, 0.0
        self.ctl.inputs[0]["dt"] = self.period_s
        self.ctl.state[0]["last_good_delta"] = 0.0

    def wire(self) -> list[RateGroup]:
        div = lambda frame_s: max(1, round(frame_s * self.s.rate_hz))  # noqa: E731
        tm = [RateGroup("telemetry", 1, self.telemetry.service)] if self.telemetry is not None else []
        return [
            RateGroup("control", 1, self.control),
            RateGroup("morph", div(self.tx_morph.codec.cycle_time_s), self.morph),
            RateGroup("status", div(self.tx_status.codec.cycle_time_s), self.status),
            RateGroup("output", 1, self.output),
            *tm,
            RateGroup("health", div(1.0), lambda k: self.monitor.health(k)),
        ]

    # --- frames in ----------------------------------------------------------------------------
    def take(self, msg) -> None:
        if msg.arbitration_id == self._packed_id:  # FD DBC: each section as its classic frame
            self._unpack.feed(msg, self.take)
            return
        f = self.rx.feed(msg, self.exec.tick)
        if f is None:
            return
        f.rx_tick = self.exec.tick
        if f.saturated_mask & ~f.reported_mask:
            self.monitor.saturated(f)
        if f is self.air:
            self.monitor.flatline(f.values[AIR.alpha])
        elif f is self.imu:
            k = self.exec.tick if self.sensor_tick < 0 else self.sensor_tick
            wire = int(f.values[IMU.tick])
            self.sensor_tick = k + ((wire - k + pr.TICK_MOD // 2) % pr.TICK_MOD) - pr.TICK_MOD // 2
            self.t_sensor_ns = time.monotonic_ns()

    def next_lockstep_tick(self) -> int | None:
        """Lockstep: the tick SIM_TICK announces (after a reconnection the last tick's
        frames go again: NodeBus.resend_if_reconnected); on CAN's timing, the next tick at
        its phase after the plant's in bus time (what crossed by then taken)."""
        if not (
            self.wait_bus_time(self.exec.ticks * self.period_ns + self.PHASE_NS, "plant")
            if self.bus.timed
            else self.wait_lockstep("plant", self._sim_fresh, self._standby_hook)
        ):
            return None
        self._sim.fresh = False
        if self.mode == pr.NODE_STANDBY:
            self.mode = pr.NODE_RUN  # the first tick; later ones leave the mode to the watchdog
        k = self.exec.ticks
        self.bus.mark()  # this tick's frames are the burst to resend
        return k if self.bus.timed else k + ((int(self._sim.values[SIM_TICK.tick]) - k) % pr.TICK_MOD)

    def _standby(self) -> bool:
        """Lockstep, nothing heard: before the first tick a standalone FSW beats 10 Hz."""
        if self.mode != pr.NODE_STANDBY:
            return False
        now = time.monotonic()
        if self.s.start_file is None and now >= self._next_beat:
            self.status(0)
            self._next_beat = now + 0.1
        return True

    def on_lapse(self, lapse) -> None:  # the plant (or the bus) is gone: fail safe and stop
        self.event(*lapse)
        self.mode = pr.NODE_FAILSAFE
        self.event("failsafe", f"lockstep: {lapse[0]}")

    def _wait_sample(self, k: int) -> None:
        """Realtime (and lockstep on CAN's timing, in bus time): this tick's sample, for at
        most sensor_wait_us (declared as I/O wait)."""
        self.sensor_waits += 1
        t_wait = time.monotonic_ns()
        if not self.wait_input(self._sample_in, round(self.s.sensor_wait_us * 1e3), "plant"):
            self.sensor_misses += 1
        self.exec.io_wait_ns += time.monotonic_ns() - t_wait

    # --- rate groups --------------------------------------------------------------------------
    def control(self, k: int) -> None:
        row = self.ring.slot(k)
        row.fill(np.nan)  # the slot's row of the last lap goes; a tick that returns early stays NaN
        self.drain()
        if (self.s.mode == "realtime" or self.bus.timed) and self.sensor_tick < k and self.bus.up:
            self._wait_sample(k)
        if not self.inputs_ready:
            if not (self.air.received and self.imu.received and self.act.received):
                return  # no command before every input has been heard
            self.inputs_ready = True
        self.check_injected(k)
        trim = self.monitor.watchdog(k)
        if trim is not None:  # FAILSAFE: the command is the trim of the flight condition
            self.law_tick = -1
            d = self.command(self.ctl.hold(trim), k)  # the law's clamp, then the frame
            row[sc.F_TICK], row[sc.F_T], row[sc.F_DELTA_CMD] = k, k * self.period_s, d
            row[sc.F_ALPHA] = self.air.values[AIR.alpha] * RAD
            row[sc.F_OMEGA] = self.imu.values[IMU.omega_z] * RAD
            row[sc.F_ALPHA_REF] = alpha_reference(k * self.period_s)[0]
            return
        gap = self.sensor_tick - self.law_tick if self.law_tick >= 0 else 1
        if gap <= 0:  # no new sample: the command it gave stands
            self.law_held_ticks += 1
            row[sc.F_TICK], row[sc.F_T], row[sc.F_STICK] = k, k * self.period_s, self.sensor_tick
            row[sc.F_DELTA_CMD], row[sc.F_DT] = self.tx_elev.values[ELEV.delta_cmd] * RAD, 0.0
            self.tx_elev.values[ELEV.tick] = pr.wire_tick(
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
        alpha, omega = air[AIR.alpha] * RAD, imu[IMU.omega_z] * RAD
        dt = gap * self.period_s
        self.ctl.step_on(
            alpha,
            air[AIR.airspeed],
            omega,
            imu[IMU.theta] * RAD,
            act[ACT.delta] * RAD,
            act[ACT.chi_left],
            act[ACT.chi_right],
            a_c,
            a_c_dot,
            dt,
        )
        out = self.ctl.outputs[0]
        fault = out["fault"]
        d = self.command(out["delta_cmd"], k if self.s.mode == "lockstep" else self.law_tick)
        if fault != self._law_fault:  # an event on each change, not each tick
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
        row[sc.F_TICK], row[sc.F_T], row[sc.F_STICK], row[sc.F_DT] = k, t, self.sensor_tick, dt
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

    def command(self, delta_rad: float, sample_tick: int) -> float:
        """The elevator command's one writer into the frame: the control path's command (the
        law's, or the failsafe's trim through ``ctl.hold``), already clamped by the law's
        one clamp at the vehicle file's limit (docs/control.md, "Guards"), stamped with the
        sample tick it answers (DBC FSW_ELEVATOR_CMD.tick), sent by the output group.
        Returns the command, rad."""
        v = self.tx_elev.values
        v[ELEV.delta_cmd], v[ELEV.tick] = delta_rad / RAD, pr.wire_tick(sample_tick)
        return delta_rad

    def morph(self, k: int) -> None:
        if self.mode == pr.NODE_FAILSAFE:  # wings held where they are
            chi = self.act.values[ACT.chi_left], self.act.values[ACT.chi_right]
        else:
            self.chi_cmd = morph_command(
                k * self.period_s, self.params["MRPH_TS"], int(self.params["MRPH_ENABLE"])
            )
            chi = self.chi_cmd, self.chi_cmd
        v = self.tx_morph.values
        v[MORPH.chi_left_cmd], v[MORPH.chi_right_cmd] = chi[0], chi[1]
        v[MORPH.morph_enable] = self.params["MRPH_ENABLE"]
        self.tx_morph.send(self.bus)

    def status(self, k: int) -> None:
        v = self.tx_status.values
        v[STATUS.mode], v[STATUS.faults], v[STATUS.uptime] = (
            self.mode,
            self.faults & 0xFFFF,
            k * self.period_s,
        )
        self.tx_status.send(self.bus)

    def output(self, k: int) -> None:
        if not self.inputs_ready:
            return
        if self.s.mode == "lockstep" and self.bus.timed:  # the tick's last frame: the plant may fly on
            self.bus.promise_next((k + 1) * self.period_ns + self.PHASE_NS)
        self.tx_elev.send(self.bus)
        now = time.monotonic_ns()
        if self.sensor_tick >= 0:
            if self.s.mode == "realtime":  # from the sample instant on the shared clock
                s2a = now - (self.epoch_ns + self.sensor_tick * self.period_ns)
            else:  # lockstep: from the sample's arrival
                s2a = now - self.t_sensor_ns
            self.s2a_ns[self.n_s2a % self.s2a_ns.size] = s2a
            self.n_s2a += 1
            self.ring.slot(k)[sc.F_S2A] = s2a * 1e-3

    def tick_done(self, row: np.ndarray, k: int, late_ns: int, compute_ns: int) -> None:
        """The executive's accounting of tick k: completes its log row and publishes it."""
        row[sc.F_LATE], row[sc.F_COMPUTE], row[sc.F_WALL], row[sc.F_MODE] = (
            late_ns * 1e-3,
            compute_ns * 1e-3,
            time.time(),
            self.mode,
        )
        imu, act = self.imu.values, self.act.values
        row[sc.F_THETA], row[sc.F_DELTA_MEAS] = imu[IMU.theta] * RAD, act[ACT.delta] * RAD
        row[sc.F_CHI_L], row[sc.F_CHI_R] = act[ACT.chi_left], act[ACT.chi_right]
        self.monitor.log_row(row)
        self.ring.publish(k + 1)

    def set_param(self, name: str, value: float) -> None:
        self.ctl.set_param(name, value)  # ParameterError if refused; effective at the next tick

    # --- the run (link.runtime.node's hooks) --------------------------------------------------------

    def start_helpers(self, cpus) -> None:
        if self.telemetry is not None:
            self.telemetry.start(cpus)  # its start-up overlaps the warm-up

    def bus_opened(self) -> None:
        if self.telemetry is not None:  # up before the first tick: every tick is sent and logged
            t1 = time.monotonic()
            self.telemetry.wait_ready(60.0)
            self.startup["telemetry_wait"] = round(time.monotonic() - t1, 3)

    def stop_helpers(self) -> None:
        if self.telemetry is not None:
            self.telemetry_counts = self.telemetry.stop()

    def warm_up(self) -> None:
        warm_up_loop(self.ctl, self.vehicle.velocity0_m_s, self.period_s)
        warm_up_frames()

    def fly(self, epoch_ns: int) -> None:
        n = self.n_ticks + 1  # ticks 0..N: the plant's last sample included
        if self.s.mode == "lockstep":
            self.completed = self.exec.run_lockstep(self.next_lockstep_tick, n)
            return
        if self.s.start_file is None:  # standalone: align on the first inertial sample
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
            "planner": planner_report(self.ctl.state[0]),
            "params": self.params.as_dict(),
            "actuator_monitor": self.monitor.actuator_report(),
            "telemetry": self.telemetry_counts,
            "frames": {
                "tx": self.tx_elev.sent + self.tx_morph.sent + self.tx_status.sent,
                # frames sent with a value beyond its DBC range (as the range end): a codec event
                "tx_saturated": self.tx_elev.saturated + self.tx_morph.saturated + self.tx_status.saturated,
                **self.rx.counts(),
                **(
                    {"packed": {"frames": self._unpack.frames, "refused": self._unpack.bad}}
                    if self._unpack is not None
                    else {}
                ),
            },
        }


def main(settings: FswSettings) -> int:
    return rn.main(FswNode(settings))
