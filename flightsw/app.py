"""The flight software process (`hmw fsw`): executive, rate groups, bus I/O, the law.

Wiring (the one place it is done, ``FswNode._wire``), in call order within a tick:
  control  every tick   take the newest valid frames, run observers + controller + filter,
                        limit the elevator command to the vehicle's travel
  morph    100 Hz       the morph manager's schedule; FSW_MORPH_CMD (both wings)
  status   10 Hz        FSW_STATUS heartbeat
  output   every tick   FSW_ELEVATOR_CMD, last, stamped with the control tick it answers
  telemetry every tick  mailboxes of the telemetry process: parameter requests, events
                        (flightsw.telemetry_link; MAVLink itself runs in that process)
  health   1 Hz         loop load and worst cycle of the last second, input freshness

The onboard model sees the wings' measured chi (PLANT_ACTUATORS), never the command.
Streams ``fsw.arrows`` (per tick: what the software knew and did; link.runtime.logstream, from a
helper process) and writes ``fsw.json`` (loop and frame accounting, events) in its output
folder. ``--duration 0`` flies until stopped.
"""

from __future__ import annotations

import math
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flightsw.control import AttitudeController
from link.runtime.executive import Executive, RateGroup
from flightsw.guidance import alpha_reference, morph_command
from flightsw.onboard_model import onboard_trim
from flightsw.laws import FAULT_LOW_G1, FAULT_NON_FINITE, FAULT_NONE, INPUT_INDEX
from flightsw.params import LAW_MODES, ParameterSet
from flightsw.telemetry import mavlink
from flightsw.telemetry_link import TelemetryLink
from link.wire import protocol as pr
from link.runtime.faults import for_node
from link.runtime.logstream import LogWriter, ring_capacity
from link.runtime.ring import Ring, ring_name
from link.runtime.rt import apply_and_report, default_cpu, freeze_gc, process_start_monotonic
from link.model.scenarios import resolve_case
from link.wire.transport import BusDown, NodeBus, RxTable, TxFrame, poll
from link.model.vehicle import load_vehicle

RAD = math.pi / 180.0

FSW_CHANNELS = ("tick", "t_s", "sensor_tick", "alpha_meas_rad", "omega_meas_rad_s", "alpha_ref_rad",
                "delta_cmd_rad", "d_alpha_hat_rad_s", "d_omega_hat_rad_s2", "omega_zc_rad_s",
                "omega_zd_rad_s", "fault", "chi_cmd", "s2a_us", "wake_lateness_us", "tick_compute_us",
                "wall_s", "mode", "frames_rx", "frames_rejected", "theta_meas_rad", "delta_meas_rad",
                "chi_left_meas", "chi_right_meas", "sensor_health", "worst_cycle_us", "loop_load",
                "rx_checksum", "rx_length", "rx_range", "rx_lost", "rx_repeats", "rx_unknown", "rx_backward")
(F_TICK, F_T, F_STICK, F_ALPHA, F_OMEGA, F_ALPHA_REF, F_DELTA_CMD, F_DA_HAT, F_DW_HAT, F_WZC,
 F_WZD, F_FAULT, F_CHI_CMD, F_S2A, F_LATE, F_COMPUTE, F_WALL, F_MODE, F_RX, F_REJECTED, F_THETA,
 F_DELTA_MEAS, F_CHI_L, F_CHI_R, F_HEALTH, F_WORST, F_LOAD, F_RX_CHECKSUM, F_RX_LENGTH, F_RX_RANGE,
 F_RX_LOST, F_RX_REPEATS, F_RX_UNKNOWN, F_RX_BACKWARD) = range(len(FSW_CHANNELS))
RX_REASONS = ("checksum", "length", "range", "lost", "repeats", "unknown", "backward")   # F_RX_CHECKSUM...
N_FSW = len(FSW_CHANNELS)

(_I_ALPHA, _I_V, _I_OMEGA, _I_THETA, _I_DELTA, _I_CHI1, _I_CHI2, _I_ALPHA_C, _I_ALPHA_C_DOT) = (
    INPUT_INDEX[n] for n in ("alpha", "v", "omega", "theta", "delta", "chi1", "chi2", "alpha_c", "alpha_c_dot"))

HEALTH_STALE_S = 0.05      # an input older than this is reported unhealthy by the health group
LAW_FAULTS = {FAULT_LOW_G1: "g1 below CTL_G1_MIN", FAULT_NON_FINITE: "non-finite intermediate"}
TWO_SENDERS_PER_S = 10     # backward counter steps per second that mean two senders on one id
STATS_WINDOW_S = 300.0     # timing percentiles over the last 5 min of a longer flight (max and counts: all of it)


@dataclass
class FswSettings:
    scenario: int = 2
    case: str | None = None
    controller: str = "fixed-time"
    mode: str = "lockstep"
    rate_hz: float = pr.DEFAULT_RATE_HZ
    duration_s: float = 10.0
    out: Path = Path(".")
    can_interface: str | None = None
    can_channel: str | None = None
    hub_port: int = 54701
    realtime_priority: int | None = 80
    cpus: list[int] | None = None
    phase_us: float = 250.0
    sensor_wait_us: float = 500.0
    ready_file: Path | None = None
    start_file: Path | None = None
    params: dict | None = None
    mavlink: str = "udpout:127.0.0.1:14550"     # or "off"
    sysid: int = 1                              # MAVLink system id
    dispersion: dict | None = None              # a campaign run's (ts_s: the morph duration)
    inject: list[str] = field(default_factory=list)   # link.runtime.faults specs (the FSW's share)
    stale_periods: int = 3          # an input older than this many of its frame's periods is stale
    failsafe_s: float = 0.010       # stale this long -> FAILSAFE
    recover_ticks: int = 20         # every input fresh for this many ticks -> back to RUN
    stuck_samples: int = 25         # alpha bit-identical in this many air-data frames in a row -> stuck
    law: str = "flight"             # flight | paper (CTL_MODE)


class FswNode:
    def __init__(self, s: FswSettings, bus=None):
        self.s = s
        _, case = resolve_case(s.scenario, s.case)
        overrides = {"MRPH_TS": (s.dispersion or {}).get("ts_s", case.ts_s), "CTL_MODE": LAW_MODES[s.law],
                     **(s.dispersion or {}).get("params", {}), **(s.params or {})}
        self.params = ParameterSet.for_variant(s.controller, overrides)
        self.vehicle = load_vehicle()
        self.ctl = AttitudeController(self.vehicle, self.params)
        self.delta_limit = self.vehicle.elevator_limit_rad
        self.period_s = 1.0 / s.rate_hz
        self.period_ns = round(1e9 / s.rate_hz)
        self.n_ticks = pr.flight_ticks(s.duration_s, s.rate_hz)
        self.rx = RxTable(["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS"])
        self._air = self.rx.by_name["PLANT_AIR_DATA"]
        self._imu = self.rx.by_name["PLANT_INERTIAL"]
        self._act = self.rx.by_name["PLANT_ACTUATORS"]
        self._sim = self.rx.by_name["SIM_TICK"]
        self.tx_elev = TxFrame("FSW_ELEVATOR_CMD")
        self.tx_morph = TxFrame("FSW_MORPH_CMD")
        self.tx_status = TxFrame("FSW_STATUS")
        # The per-tick log lives in a shared-memory ring that wraps: the log writer, the
        # recorder and telemetry read it (link.runtime.ring, link.runtime.logstream).
        self.ring = Ring.create(ring_name(s.out, "fsw"), ring_capacity(s.rate_hz, self.n_ticks), N_FSW,
                                FSW_CHANNELS, tick_column=F_TICK)
        self.log = self.ring.rows
        self.log_writer: LogWriter | None = None
        self.log_counts = None
        window = min(self.n_ticks + 1, round(STATS_WINDOW_S * s.rate_hz))   # percentiles of the last window
        self.s2a_ns = np.zeros(window, dtype=np.int64)
        self.s2a_ns.fill(0)            # pages touched now, not as the flight goes
        self.n_s2a = 0
        self._mode = pr.NODE_INIT
        self.faults = 0
        self.events: list[dict] = []
        self.bus = NodeBus(bus, on_change=self._bus_change) if bus is not None else None
        self.epoch_ns = 0
        self.sensor_tick = -1          # unwrapped tick of the newest inertial sample
        self.t_sensor_ns = 0           # when it arrived
        self.sensor_waits = 0          # realtime: ticks that waited for their sample
        self.sensor_misses = 0         # realtime: ticks that ran on an older sample
        self.chi_cmd = 0.0
        self.wall_s = 0.0
        self.inputs_ready = False
        self.stop_requested = False
        self.completed = False
        self.sched: dict = {}
        self._worst_compute_ns = 0
        self.telemetry = (TelemetryLink(self, s.mavlink, s.out, s.rate_hz, s.sysid)
                          if s.mavlink != "off" else None)
        self.loop_load = 0.0            # mean tick compute over the last second / period
        self.worst_cycle_us = 0.0       # worst tick compute over the last second
        self._health_from = 0
        self._health_bits = 0
        self._rejected = 0
        self._reasons = [0] * len(RX_REASONS)     # frames refused, by reason (health group, 1 Hz)
        self._backward_seen: dict[str, int] = {}
        self._two_senders: set[str] = set()
        self.telemetry_counts = None
        self.exec = Executive(s.rate_hz, self._wire(), capacity=window,
                              phase_ns=round(s.phase_us * 1e3))
        self.exec.on_tick_done = self._tick_done
        # watchdog limits, in ticks: a few of each input frame's own periods
        self._stale_limits = [(f, s.stale_periods * max(1, round(f.codec.cycle_time_s * s.rate_hz)))
                              for f in (self._air, self._imu, self._act)]
        self._failsafe_ticks = max(1, round(s.failsafe_s * s.rate_hz))
        self._stale_since = 0
        self._fresh_ticks = 0
        self._kill_tick = None
        self._law_fault = FAULT_NONE
        self.law_fault_ticks = 0        # ticks whose command came from a law guard
        self._alpha_last = math.nan     # the flatline monitor of the alpha sensor
        self._alpha_repeats = 0
        self.alpha_stuck = False        # latched for the flight
        for f in for_node(s.inject, "fsw"):
            if f.kind == "kill":
                self._kill_tick = round(f.t_s * s.rate_hz)
            elif f.kind == "slow_tick":
                self.exec.slow_tick_at, self.exec.slow_tick_ns = round(f.t_s * s.rate_hz), round(f.value * 1e9)
        self.exec.on_slip = self._slipped
        self.exec.on_error = lambda g, exc: self.event("group-error", f"{g.name}: {type(exc).__name__}: {exc}")
        self._in = self.ctl.input_vector
        self._in[INPUT_INDEX["dt"]] = self.period_s
        self.ctl.state[0]["last_good_delta"] = 0.0

    def _wire(self) -> list[RateGroup]:
        div = lambda frame_s: max(1, round(frame_s * self.s.rate_hz))  # noqa: E731
        groups = [
            RateGroup("control", 1, self.control),
            RateGroup("morph", div(self.tx_morph.codec.cycle_time_s), self.morph),
            RateGroup("status", div(self.tx_status.codec.cycle_time_s), self.status),
            RateGroup("output", 1, self.output),
        ]
        if self.telemetry is not None:
            groups.append(RateGroup("telemetry", 1, self.telemetry.service))
        groups.append(RateGroup("health", div(1.0), self.health))
        return groups

    @property
    def mode(self) -> int:
        return self._mode

    @mode.setter
    def mode(self, value: int) -> None:
        """Every change of mode is an event (and a STATUSTEXT)."""
        if value != self._mode:
            self._mode = value
            self.event("mode", pr.NODE_MODE_NAMES.get(value, str(value)))

    def _slipped(self, k: int, skipped: int) -> None:
        self.event("slip", f"tick {k}: {skipped} deadline(s) missed")

    def event(self, kind: str, text: str, t_s: float | None = None) -> None:
        self.events.append({"t_s": round(self.exec.tick * self.period_s if t_s is None else t_s, 6),
                            "kind": kind, "text": text})

    def _bus_change(self, kind: str, text: str) -> None:
        """The bus went away or came back (link.wire.transport.NodeBus): an event either way; in
        realtime the staleness watchdog does the rest (degraded, failsafe, recovered)."""
        self.event("bus-down" if kind == "down" else "bus-up", text)

    # --- bus input ----------------------------------------------------------------------
    def _take(self, msg) -> None:
        f = self.rx.feed(msg)
        if f is not None:
            f.rx_tick = self.exec.tick
            if f.saturated_mask & ~f.reported_mask:
                self._input_saturated(f)
        if f is self._air:
            self._flatline(f.values[0])
        elif f is self._imu:
            k = self.exec.tick if self.sensor_tick < 0 else self.sensor_tick
            wire = int(f.values[2])
            self.sensor_tick = k + ((wire - k + pr.TICK_MOD // 2) % pr.TICK_MOD) - pr.TICK_MOD // 2
            self.t_sensor_ns = time.monotonic_ns()

    def _input_saturated(self, f) -> None:
        """A signal of a received frame at the end of its DBC range (link.wire.codec): what the
        FSW read is not what the sensor saw. An event the first time per signal; every such
        frame is counted (fsw.json frames.saturated_signals) and flagged in the log."""
        new = f.saturated_mask & ~f.reported_mask
        f.reported_mask |= new
        for i, name in enumerate(f.codec.signals):
            if new >> i & 1:
                self.event("input-saturated", f"{f.codec.name}.{name} = {f.values[i]:g} is at the end of its "
                                              f"DBC range: the measurement was clipped by the sender")

    def _flatline(self, alpha_deg: float) -> None:
        """A live alpha sensor never repeats itself for long: its noise (0.005 deg, 1 sigma)
        is five bus LSBs (0.001 deg), so two samples in a row agree with a probability of
        about 0.06, and 25 in a row practically never (1e-30; 2e-23 at half the noise). A
        stuck one repeats every time: latched for the flight (see _watchdog)."""
        if alpha_deg == self._alpha_last:
            self._alpha_repeats += 1
            if not self.alpha_stuck and 0 < self.s.stuck_samples <= self._alpha_repeats + 1:
                self.alpha_stuck = True
                self.event("sensor-stuck", f"alpha {alpha_deg:.3f} deg in {self._alpha_repeats + 1} "
                                           f"air-data frames in a row")
        else:
            self._alpha_repeats = 0
        self._alpha_last = alpha_deg

    def drain(self) -> None:
        while True:
            msg = poll(self.bus, 0.0)
            if msg is None:
                return
            self._take(msg)

    def wait_sim_tick(self) -> int | None:
        """Lockstep: block until SIM_TICK; return the tick it announces. After a
        reconnection the last tick's frames go again (NodeBus.resend_if_reconnected)."""
        watch = pr.LockstepWatch(self.bus)
        next_beat = 0.0
        while not self.stop_requested:
            msg = watch.recv(0.05)
            if msg is None:
                if self.mode == pr.NODE_STANDBY:
                    now = time.monotonic()
                    if self.s.start_file is None and now >= next_beat:
                        self.status(0)
                        next_beat = now + 0.1
                    continue
                lapse = watch.expired("plant")
                if lapse is not None:        # the plant (or the bus) is gone: fail safe and stop
                    self.event(*lapse)
                    self.mode = pr.NODE_FAILSAFE
                    self.event("failsafe", f"lockstep: {lapse[0]}")
                    return None
                continue
            self._take(msg)
            if self._sim.fresh:
                self._sim.fresh = False
                if self.mode == pr.NODE_STANDBY:
                    self.mode = pr.NODE_RUN      # the first tick; later ones leave the mode to the watchdog
                wire = int(self._sim.values[0])
                k = self.exec.ticks
                self.bus.mark()                # this tick's frames are the burst to resend
                return k + ((wire - k) % pr.TICK_MOD)
        return None

    # --- rate groups --------------------------------------------------------------------
    def control(self, k: int) -> None:
        self.ring.slot(k).fill(np.nan)       # the slot's row of the last lap goes; a tick that returns early stays NaN
        self.drain()
        if self.s.mode == "realtime" and self.sensor_tick < k and self.bus.up:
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
                    self._take(msg)
            self.exec.io_wait_ns += time.monotonic_ns() - t_wait
        if not self.inputs_ready:
            if not (self._air.received and self._imu.received and self._act.received):
                return                       # no command before every input has been heard
            self.inputs_ready = True
        self._fault_tick(k)
        if self._watchdog(k):
            return                           # FAILSAFE: the command is the trim, set there
        t = k * self.period_s
        a_c, a_c_dot = alpha_reference(t)
        air, imu, act = self._air.values, self._imu.values, self._act.values
        alpha, omega = air[0] * RAD, imu[0] * RAD
        v = self._in
        v[_I_ALPHA] = alpha
        v[_I_V] = air[1]
        v[_I_OMEGA] = omega
        v[_I_THETA] = imu[1] * RAD
        v[_I_DELTA] = act[0] * RAD
        v[_I_CHI1] = act[1]
        v[_I_CHI2] = act[2]
        v[_I_ALPHA_C] = a_c
        v[_I_ALPHA_C_DOT] = a_c_dot
        self.ctl.step()
        out = self.ctl.outputs[0]
        d, fault = out["delta_cmd"], out["fault"]
        lim = self.delta_limit
        d = lim if d > lim else (-lim if d < -lim else d)
        self.tx_elev.values[0] = d / RAD
        self.tx_elev.values[1] = pr.wire_tick(k)      # the tick it answers (lockstep: the SIM_TICK)
        if fault != self._law_fault:                 # an event on each change, not each tick
            self._law_fault = fault
            if fault != FAULT_NONE:
                self.faults |= 1 << int(fault)
                self.event("law-fault", f"{LAW_FAULTS.get(int(fault), fault)}: last good command held, "
                                        f"law state re-initialised")
            else:
                self.event("law-ok", "the law computes again")
        if fault != FAULT_NONE:
            self.law_fault_ticks += 1
        row = self.ring.slot(k)
        row[F_TICK] = k
        row[F_T] = t
        row[F_STICK] = self.sensor_tick
        row[F_ALPHA] = alpha
        row[F_OMEGA] = omega
        row[F_ALPHA_REF] = a_c
        row[F_DELTA_CMD] = d
        row[F_DA_HAT] = out["d_alpha_hat"]
        row[F_DW_HAT] = out["d_omega_hat"]
        row[F_WZC] = out["omega_zc"]
        row[F_WZD] = out["omega_zd"]
        row[F_FAULT] = fault
        row[F_CHI_CMD] = self.chi_cmd

    def _watchdog(self, k: int) -> bool:
        """Input staleness: stale -> DEGRADED (last valid values held, the observers coast
        on them); stale for failsafe_s -> FAILSAFE (elevator to the trim of the present
        flight condition, wings held, law re-initialised); every input fresh for
        recover_ticks -> RUN. A stuck alpha sensor (_flatline) is FAILSAFE for the rest of
        the flight. Returns True while in FAILSAFE."""
        any_stale = False
        for f, limit in self._stale_limits:          # no list per tick: names only when stale
            if k - f.rx_tick > limit:
                any_stale = True
        stale = [f.codec.name for f, limit in self._stale_limits if k - f.rx_tick > limit] if any_stale else ()
        if self.alpha_stuck:                         # no alpha to fly on: fail safe, latched
            if self.mode != pr.NODE_FAILSAFE:
                self.mode = pr.NODE_FAILSAFE
                self.event("failsafe", "alpha sensor stuck (latched)")
        elif stale:
            self._fresh_ticks = 0
            if self.mode == pr.NODE_RUN:
                self._stale_since = k
                self.mode = pr.NODE_DEGRADED
                self.event("stale-input", ", ".join(stale))
            elif self.mode == pr.NODE_DEGRADED and k - self._stale_since >= self._failsafe_ticks:
                self.mode = pr.NODE_FAILSAFE
                self.event("failsafe", f"{', '.join(stale)} stale for {(k - self._stale_since) * self.period_s * 1e3:.0f} ms")
        else:
            self._fresh_ticks += 1
            if self.mode == pr.NODE_DEGRADED:
                self.mode = pr.NODE_RUN
                self.event("recovered", "inputs fresh again before failsafe")
            elif self.mode == pr.NODE_FAILSAFE and self._fresh_ticks >= self.s.recover_ticks:
                self.ctl.reset()
                self.mode = pr.NODE_RUN
                self.event("recovered", f"inputs fresh for {self._fresh_ticks} ticks: law re-initialised")
        if self.mode != pr.NODE_FAILSAFE:
            return False
        air, imu, act = self._air.values, self._imu.values, self._act.values
        trim = onboard_trim(self.ctl._veh[0], air[1], air[0] * RAD, imu[1] * RAD, act[1], act[2], act[0] * RAD)
        lim = self.delta_limit
        trim = lim if trim > lim else (-lim if trim < -lim else trim)
        self.tx_elev.values[0] = trim / RAD
        self.tx_elev.values[1] = pr.wire_tick(k)
        row = self.ring.slot(k)
        row[F_TICK], row[F_T], row[F_DELTA_CMD] = k, k * self.period_s, trim
        row[F_ALPHA], row[F_OMEGA], row[F_ALPHA_REF] = air[0] * RAD, imu[0] * RAD, alpha_reference(k * self.period_s)[0]
        return True

    def _fault_tick(self, k: int) -> None:
        """The FSW's share of --inject: its own death."""
        if self._kill_tick is not None and k >= self._kill_tick:
            self.event("fault", "injected fsw:kill")
            self.write_outputs()
            os.kill(os.getpid(), signal.SIGKILL)

    def morph(self, k: int) -> None:
        if self.mode == pr.NODE_FAILSAFE:       # wings held where they are
            chi = self._act.values[1], self._act.values[2]
        else:
            self.chi_cmd = morph_command(k * self.period_s, self.params["MRPH_TS"], int(self.params["MRPH_ENABLE"]))
            chi = self.chi_cmd, self.chi_cmd
        v = self.tx_morph.values
        v[0], v[1] = chi
        v[2] = self.params["MRPH_ENABLE"]
        self.tx_morph.send(self.bus)

    def status(self, k: int) -> None:
        v = self.tx_status.values
        v[0] = self.mode
        v[1] = self.faults & 0xFFFF
        v[2] = k * self.period_s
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
            self.ring.slot(k)[F_S2A] = s2a * 1e-3

    def _check_senders(self) -> None:
        """Two senders on one id: many backward counter steps within the last second."""
        for f in self.rx.frames.values():
            new = f.monitor.backward - self._backward_seen.get(f.codec.name, 0)
            self._backward_seen[f.codec.name] = f.monitor.backward
            if new >= TWO_SENDERS_PER_S and f.codec.name not in self._two_senders:
                self._two_senders.add(f.codec.name)
                self.event("two-senders", f"{f.codec.name}: {new} backward counter steps in 1 s")

    def health(self, k: int) -> None:
        self._check_senders()
        n = self.exec.ticks
        lo = max(self._health_from, n - self.exec.capacity)
        if n > lo:                              # the ticks since the last call, around the wrap
            c = self.exec.compute_ns
            a, b = lo % c.size, (n - 1) % c.size + 1
            parts = (c[a:b],) if a < b else (c[a:], c[:b])
            self.worst_cycle_us = max(float(x.max()) for x in parts if x.size) * 1e-3
            self.loop_load = sum(float(x.sum()) for x in parts) / (n - lo) / self.period_ns
        self._health_from = n
        self._health_bits = self.sensor_health_bits()
        self._rejected = self.frames_rejected()
        r, rx = self._reasons, self.rx
        r[0], r[1], r[2] = rx.invalid["checksum"], rx.invalid["length"], rx.invalid["range"]
        r[3], r[4], r[5] = rx.lost(), rx.repeats(), rx.unknown
        r[6] = sum(f.monitor.backward for f in rx.frames.values())


    def _tick_done(self, k: int, late_ns: int, compute_ns: int) -> None:
        """The executive's accounting of tick k: completes its log row and publishes it."""
        row = self.ring.slot(k)
        row[F_LATE] = late_ns * 1e-3
        row[F_COMPUTE] = compute_ns * 1e-3
        row[F_WALL] = time.time()
        row[F_MODE] = self.mode
        row[F_RX] = self.rx.rx
        row[F_REJECTED] = self._rejected          # counted once a second by the health group
        imu, act = self._imu.values, self._act.values
        row[F_THETA] = imu[1] * RAD
        row[F_DELTA_MEAS] = act[0] * RAD
        row[F_CHI_L] = act[1]
        row[F_CHI_R] = act[2]
        row[F_HEALTH] = self._health_bits
        row[F_WORST] = self.worst_cycle_us
        row[F_LOAD] = self.loop_load
        r = self._reasons
        row[F_RX_CHECKSUM], row[F_RX_LENGTH], row[F_RX_RANGE] = r[0], r[1], r[2]
        row[F_RX_LOST], row[F_RX_REPEATS], row[F_RX_UNKNOWN], row[F_RX_BACKWARD] = r[3], r[4], r[5], r[6]
        self.ring.publish(k + 1)

    # --- what telemetry reports (through the log ring and flightsw.telemetry_link) -----
    def sensor_health_bits(self) -> int:
        now = time.monotonic()
        ok = lambda f: f.received and now - f.t_rx < HEALTH_STALE_S  # noqa: E731
        bits = 0
        if ok(self._imu) and not self._imu.saturated_mask:        # a clipped reading is not a healthy one
            bits |= mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
        if ok(self._air) and not self.alpha_stuck and not self._air.saturated_mask:
            bits |= mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
        if ok(self._act):
            bits |= mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        return bits

    def frames_rejected(self) -> int:
        return sum(self.rx.invalid.values()) + self.rx.lost() + self.rx.repeats()

    def set_param(self, name: str, value: float) -> None:  # noqa: D401
        """Checked (ParameterError if refused); called between ticks, effective at the next."""
        self.ctl.set_param(name, value)

    # --- process ------------------------------------------------------------------------
    def run(self) -> int:
        s = self.s
        t_run = time.monotonic()
        self.startup = {"imports_init": round(t_run - process_start_monotonic(), 3)}   # start-up, seconds
        s.out.mkdir(parents=True, exist_ok=True)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)
        cpus = s.cpus if s.cpus is not None else (default_cpu("fsw") if s.realtime_priority else None)
        if self.telemetry is not None:
            self.telemetry.start(cpus)      # its start-up overlaps the warm-up
        self._warm_up()
        self.startup["warm_up"] = round(time.monotonic() - t_run, 3)
        self.sched = apply_and_report("fsw", s.realtime_priority, cpus)
        t0 = time.monotonic()
        try:
            if self.bus is None:
                self.bus = NodeBus.open(s.can_interface, s.can_channel, s.hub_port, on_change=self._bus_change)
            self.startup["bus"] = round(time.monotonic() - t0, 3)
            if self.telemetry is not None:      # up before the first tick: every tick is sent and logged
                t1 = time.monotonic()
                self.telemetry.wait_ready(60.0)
                self.startup["telemetry_wait"] = round(time.monotonic() - t1, 3)
            self.log_writer = LogWriter(s.out, "fsw", ring_name(s.out, "fsw"))
            self.mode = pr.NODE_STANDBY
            epoch = pr.start_gate(s.ready_file, s.start_file, lambda: self.stop_requested)
            freeze_gc()
            if epoch is not None:
                self.fly(epoch)
        except BusDown as exc:
            self.event("bus-lost", str(exc))
        finally:
            self.wall_s = time.monotonic() - t0
            if self.stop_requested:
                self.event("stopped", "stop requested")
            if self.telemetry is not None:
                self.telemetry_counts = self.telemetry.stop()
            if self.log_writer is not None:
                self.log_counts = self.log_writer.stop(self.ring)
            self.write_outputs()
            if self.bus is not None:
                self.bus.shutdown()
            self._release_ring()
        return 0 if self.completed or self.stopped_unlimited else 1

    @property
    def stopped_unlimited(self) -> bool:
        """A flight of unlimited duration ends when it is stopped: its normal end."""
        return self.s.duration_s == 0 and self.stop_requested and self.mode != pr.NODE_FAILSAFE

    def _release_ring(self) -> None:
        """Keep the ring's rows as a private array (for tests and callers: the whole flight
        when it fits in the ring), then free the block."""
        self.log = np.array(self.log)
        self.ring.close()

    def _warm_up(self) -> None:
        """Compile (or load) every compiled function the loop calls before the loop: the law
        on a nominal flight condition, the failsafe's trim, guidance."""
        inp = self.ctl.inputs[0]
        inp["v"] = self.vehicle.velocity0_m_s
        inp["alpha"] = inp["theta"] = inp["alpha_c"] = math.radians(5.0)
        self.ctl.step()
        self.ctl.reset()
        onboard_trim(self.ctl._veh[0], inp["v"], inp["alpha"], inp["theta"], 0.0, 0.0, 0.0)   # the failsafe's
        alpha_reference(0.0)          # and guidance's: a first call in the loop loads it from the
        morph_command(0.0, 1.0, 1)    # cache, 2-4 ms, and missed deadlines at every start
        for name in ("alpha", "theta", "alpha_c", "v"):
            inp[name] = 0.0
        inp["dt"] = self.period_s

    def fly(self, epoch_ns: int) -> None:
        n = self.n_ticks + 1                 # ticks 0..N: the plant's last sample included
        if self.s.mode == "lockstep":
            done = self.exec.run_lockstep(self.wait_sim_tick, n)
        else:
            if self.s.start_file is None:    # standalone: align on the first inertial sample
                while self.sensor_tick < 0 and not self.stop_requested:
                    msg = poll(self.bus, 0.1)
                    if msg is not None:
                        self._take(msg)
                epoch_ns = self.t_sensor_ns - self.sensor_tick * self.period_ns
                self.exec.tick = self.sensor_tick
            self.epoch_ns = epoch_ns
            self.mode = pr.NODE_RUN
            done = self.exec.run_realtime(epoch_ns, n)
        self.completed = done
        self.mode = pr.NODE_DONE if self.completed else self.mode

    def _on_signal(self, signum, _frame) -> None:
        self.stop_requested = True
        self.exec.stop()

    def stats(self) -> dict:
        n = min(self.n_s2a, self.s2a_ns.size)
        s2a = self.s2a_ns[:n] * 1e-3
        pct = (lambda q: round(float(np.percentile(s2a, q)), 2) if n else None)
        return {
            **self.exec.stats(),
            "sensor_to_actuator_us": {"p50": pct(50), "p99": pct(99),
                                      "max": round(float(s2a.max()), 2) if n else None},
            "sensor_waits": self.sensor_waits, "sensor_misses": self.sensor_misses,
            "law_fault_ticks": self.law_fault_ticks,
            "telemetry": self.telemetry_counts,
            "log": self.log_counts,
            "frames": {"tx": self.tx_elev.sent + self.tx_morph.sent + self.tx_status.sent,
                       **self.rx.counts()},
            "bus": self.bus.counts() if self.bus is not None else None,
        }

    def write_outputs(self) -> None:
        pr.write_node_outputs(self.s.out, "fsw",
                              {"completed": self.completed, "mode": self.s.mode, "wall_s": self.wall_s,
                               "sched": self.sched, "params": self.params.as_dict(), "events": self.events,
                               "startup_s": getattr(self, "startup", {}),
                               **self.stats()}, self.s)


def main(settings: FswSettings) -> int:
    node = FswNode(settings)
    code = node.run()
    print(f"hmw fsw: {'completed' if node.completed else 'stopped'} after {node.exec.ticks} ticks; "
          f"{node.exec.deadline_misses} deadline misses", flush=True)
    return code
