"""The flight software's input monitoring: what it trusts of what it receives.

- staleness watchdog: an input older than a few of its own frame periods -> DEGRADED
  (last valid values held, the observers coast on them); stale for ``failsafe_s`` ->
  FAILSAFE (elevator to the trim of the present flight condition, wings held, law
  re-initialised); every input fresh for ``recover_ticks`` -> RUN;
- a stuck alpha sensor (flatline), latched FAILSAFE for the rest of the flight;
- the elevator against the flight law's onboard servo model (docs/control.md, F6): a
  measured deflection further from the model's than ``actuator_residual_deg`` plus
  ``actuator_lag_s`` times the model's rate (a real servo's lag differs from the model's)
  in ``actuator_samples`` actuator frames in a row is a jammed or runaway elevator, latched
  FAILSAFE (FSW_STATUS fault bit FAULT_BIT_ELEVATOR); off with the paper law (no model); an
  elevator at or beyond ``actuator_stop_deg`` short of the model, on its side, is at its stop
  (a travel the vehicle file overstates), not jammed;
- a reading at the end of its DBC range (clipped by the sender);
- two senders on one id (many backward counter steps in a second);
- the 1 Hz health figures telemetry reports: loop load, worst cycle, sensor health bits,
  frames refused by reason.
"""

from __future__ import annotations

import math
import time

from flightsw import schema as sc
from flightsw.onboard_model import onboard_trim
from link.wire import protocol as pr
from link.wire.signals import PLANT_ACTUATORS as ACT
from link.wire.signals import PLANT_AIR_DATA as AIR
from link.wire.signals import PLANT_INERTIAL as IMU

RAD = math.pi / 180.0
HEALTH_STALE_S = 0.05  # an input older than this is reported unhealthy by the health group
TWO_SENDERS_PER_S = 10  # backward counter steps per second that mean two senders on one id


class Monitor:
    def __init__(self, node):
        self.node = node
        s = node.s
        self._stale_limits = [
            (f, s.stale_periods * max(1, round(f.codec.cycle_time_s * s.rate_hz)))
            for f in (node.air, node.imu, node.act)
        ]
        self._failsafe_ticks = max(1, round(s.failsafe_s * s.rate_hz))
        self._stale_since = 0
        self._fresh_ticks = 0
        self._alpha_last = math.nan
        self._alpha_repeats = 0
        self.alpha_stuck = False  # latched for the flight
        self.latched = ""  # why FAILSAFE is latched for the flight ("" while not)
        # the actuator monitor: the flight law's servo model against the measured deflection
        self._act_limit = s.actuator_residual_deg * RAD if int(node.params["CTL_MODE"]) == 1 else 0.0
        self._act_seen = 0  # actuator frames already compared
        self._model_last = math.nan  # the model's deflection at the last one, and its tick
        self._model_tick = 0
        self._act_over = 0  # in a row beyond the limit
        self._act_armed_from = 0  # the tick from which residuals count (re-armed after a law reset)
        self._rearm_ticks = round(s.actuator_rearm_s * s.rate_hz)
        self.elevator_failed = False  # latched for the flight
        self.residual_max_rad = 0.0  # the largest |measured - model| compared (fsw.json)
        self.residual_over = 0  # comparisons beyond the limit (fsw.json)
        self.at_stop = 0  # comparisons with the elevator at its stop short of the model (fsw.json)
        self._backward_seen: dict[str, int] = {}
        self._two_senders: set[str] = set()
        self._health_from = 0
        self.health_bits = 0
        self.rejected = 0
        self.reasons = [0] * len(sc.RX_REASONS)  # frames refused, by reason (health group, 1 Hz)
        self.loop_load = 0.0  # mean tick compute over the last second / period
        self.worst_cycle_us = 0.0  # worst tick compute over the last second

    # --- per frame --------------------------------------------------------------------------
    def saturated(self, f) -> None:
        """A signal of a received frame at the end of its DBC range (link.wire.codec): what
        the FSW read is not what the sensor saw. An event the first time per signal; every
        such frame is counted (fsw.json frames.saturated_signals) and flagged in the log."""
        new = f.saturated_mask & ~f.reported_mask
        f.reported_mask |= new
        for i, name in enumerate(f.codec.signals):
            if new >> i & 1:
                self.node.event(
                    "input-saturated",
                    f"{f.codec.name}.{name} = {f.values[i]:g} is at the end of its "
                    f"DBC range: the measurement was clipped by the sender",
                )

    def flatline(self, alpha_deg: float) -> None:
        """A live alpha sensor never repeats itself for long: its noise (0.005 deg, 1 sigma)
        is five bus LSBs (0.001 deg), so two samples in a row agree with a probability of
        about 0.06, and 25 in a row practically never (1e-30; 2e-23 at half the noise). A
        stuck one repeats every time: latched for the flight (see watchdog)."""
        if alpha_deg == self._alpha_last:
            self._alpha_repeats += 1
            n = self.node.s.stuck_samples
            if not self.alpha_stuck and 0 < n <= self._alpha_repeats + 1:
                self.alpha_stuck = True
                self.latched = self.latched or "alpha sensor stuck (latched)"
                self.node.event(
                    "sensor-stuck",
                    f"alpha {alpha_deg:.3f} deg in {self._alpha_repeats + 1} air-data frames in a row",
                )
        else:
            self._alpha_repeats = 0
        self._alpha_last = alpha_deg

    # --- per tick ----------------------------------------------------------------------------
    def actuator(self, delta_model_rad: float) -> float:
        """The elevator against the onboard servo model, once per actuator frame (after the
        law's step: ``delta_model_rad`` is the model's deflection at this sample; returned,
        for the log). The servo's own spread (natural frequency, rate limit) and the frame's
        age stay inside the limit in clean flights (docs/reliability.md has the figures)."""
        act = self.node.act
        if self._act_limit <= 0.0 or act.received == self._act_seen:
            return delta_model_rad
        self._act_seen = act.received
        k, s = self.node.exec.tick, self.node.s
        rate = (
            abs(delta_model_rad - self._model_last) / ((k - self._model_tick) * self.node.period_s)
            if k > self._model_tick and self._model_last == self._model_last
            else 0.0
        )
        self._model_last, self._model_tick = delta_model_rad, k
        if k < self._act_armed_from:  # the model restarted at rest, the servo still moving
            self._act_over = 0
            return delta_model_rad
        measured = act.values[ACT.delta] * RAD
        r = abs(measured - delta_model_rad)
        if abs(measured) >= s.actuator_stop_deg * RAD and measured * delta_model_rad > 0 and (
            abs(delta_model_rad) > abs(measured)
        ):
            r = 0.0  # at its stop short of the model's travel: the vehicle's, not a jam
            self.at_stop += 1
        if r > self.residual_max_rad:
            self.residual_max_rad = r
        if not r > self._act_limit + s.actuator_lag_s * rate:
            self._act_over = 0
            return delta_model_rad
        self.residual_over += 1
        self._act_over += 1
        if self._act_over >= s.actuator_samples and not self.elevator_failed:
            self.elevator_failed = True
            self.latched = self.latched or "elevator mismatch (latched)"
            self.node.faults |= sc.FAULT_BIT_ELEVATOR
            self.node.event(
                "actuator-mismatch",
                f"elevator at {act.values[ACT.delta]:.2f} deg, the servo model at "
                f"{delta_model_rad / RAD:.2f} deg: {self._act_over} actuator frames "
                f"beyond the limit (jammed or running away)",
            )
        return delta_model_rad

    def actuator_report(self) -> dict:
        """fsw.json's ``actuator_monitor``."""
        s = self.node.s
        return {
            "on": self._act_limit > 0.0,
            "limit_deg": s.actuator_residual_deg,
            "lag_s": s.actuator_lag_s,
            "samples": s.actuator_samples,
            "residual_max_deg": round(self.residual_max_rad / RAD, 4),
            "frames_beyond": self.residual_over,
            "frames_at_stop": self.at_stop,
            "stop_deg": s.actuator_stop_deg,
            "tripped": self.elevator_failed,
        }

    def watchdog(self, k: int) -> float | None:
        """The mode logic of the module docstring; while in FAILSAFE, the elevator command
        it asks for, rad: the trim of the present flight condition (the control path, its
        one owner, clamps, sends and logs it); None otherwise."""
        node = self.node
        any_stale = False
        for f, limit in self._stale_limits:  # no list per tick: names only when stale
            if k - f.rx_tick > limit:
                any_stale = True
        stale = (
            [f.codec.name for f, limit in self._stale_limits if k - f.rx_tick > limit] if any_stale else ()
        )
        if self.latched:  # no alpha to fly on, no elevator to trust: latched
            if node.mode != pr.NODE_FAILSAFE:
                node.mode = pr.NODE_FAILSAFE
                node.event("failsafe", self.latched)
        elif stale:
            self._fresh_ticks = 0
            # a late or missing frame means the plant did not fly the commands on time (a
            # starved plant applies them late): its elevator leaves the model, which assumes
            # it did; the actuator monitor judges again once the inputs are fresh for a while
            self._act_armed_from = k + self._rearm_ticks
            if node.mode == pr.NODE_RUN:
                self._stale_since = k
                node.mode = pr.NODE_DEGRADED
                node.event("stale-input", ", ".join(stale))
            elif node.mode == pr.NODE_DEGRADED and k - self._stale_since >= self._failsafe_ticks:
                node.mode = pr.NODE_FAILSAFE
                node.event(
                    "failsafe",
                    f"{', '.join(stale)} stale for {(k - self._stale_since) * node.period_s * 1e3:.0f} ms",
                )
        else:
            self._fresh_ticks += 1
            if node.mode == pr.NODE_DEGRADED:
                node.mode = pr.NODE_RUN
                node.event("recovered", "inputs fresh again before failsafe")
            elif node.mode == pr.NODE_FAILSAFE and self._fresh_ticks >= node.s.recover_ticks:
                node.ctl.reset()
                self._act_armed_from = k + self._rearm_ticks
                node.mode = pr.NODE_RUN
                node.event("recovered", f"inputs fresh for {self._fresh_ticks} ticks: law re-initialised")
        if node.mode != pr.NODE_FAILSAFE:
            return None
        air, imu, act = node.air.values, node.imu.values, node.act.values
        return onboard_trim(
            node.ctl._veh[0],
            air[AIR.airspeed],
            air[AIR.alpha] * RAD,
            imu[IMU.theta] * RAD,
            act[ACT.chi_left],
            act[ACT.chi_right],
            act[ACT.delta] * RAD,
        )

    # --- 1 Hz --------------------------------------------------------------------------------
    def health(self, k: int) -> None:
        """The health rate group."""
        self._check_senders()
        x = self.node.exec
        n = x.ticks
        lo = max(self._health_from, n - x.capacity)
        if n > lo:  # the ticks since the last call, around the wrap
            c = x.compute_ns
            a, b = lo % c.size, (n - 1) % c.size + 1
            parts = (c[a:b],) if a < b else (c[a:], c[:b])
            self.worst_cycle_us = max(float(p.max()) for p in parts if p.size) * 1e-3
            self.loop_load = sum(float(p.sum()) for p in parts) / (n - lo) / x.period_ns
        self._health_from = n
        self.health_bits = self.sensor_health_bits()
        self.rejected = self.frames_rejected()
        r, rx = self.reasons, self.node.rx
        r[0], r[1], r[2] = rx.invalid["checksum"], rx.invalid["length"], rx.invalid["range"]
        r[3], r[4], r[5] = rx.lost(), rx.repeats(), rx.unknown
        r[6] = sum(f.monitor.backward for f in rx.frames.values())

    def log_row(self, row) -> None:
        """The monitor's channels of the tick's log row (flightsw.schema): frames received and
        refused (by reason, as of the last health call), sensor health, loop load, worst cycle,
        ticks flown on an older sample."""
        node = self.node
        row[sc.F_RX], row[sc.F_REJECTED], row[sc.F_HEALTH] = node.rx.rx, self.rejected, self.health_bits
        row[sc.F_WORST], row[sc.F_LOAD] = self.worst_cycle_us, self.loop_load
        r = self.reasons  # element by element: a slice from a list builds an array
        row[sc.F_RX_CHECKSUM], row[sc.F_RX_LENGTH], row[sc.F_RX_RANGE], row[sc.F_RX_LOST] = (
            r[0],
            r[1],
            r[2],
            r[3],
        )
        row[sc.F_RX_REPEATS], row[sc.F_RX_UNKNOWN], row[sc.F_RX_BACKWARD] = r[4], r[5], r[6]
        row[sc.F_RX_STALE] = node.sensor_misses

    def _check_senders(self) -> None:
        """Two senders on one id: many backward counter steps within the last second."""
        for f in self.node.rx.frames.values():
            new = f.monitor.backward - self._backward_seen.get(f.codec.name, 0)
            self._backward_seen[f.codec.name] = f.monitor.backward
            if new >= TWO_SENDERS_PER_S and f.codec.name not in self._two_senders:
                self._two_senders.add(f.codec.name)
                self.node.event("two-senders", f"{f.codec.name}: {new} backward counter steps in 1 s")

    def sensor_health_bits(self) -> int:
        node, now = self.node, time.monotonic()
        ok = lambda f: f.received and now - f.t_rx < HEALTH_STALE_S  # noqa: E731
        bits = 0
        if ok(node.imu) and not node.imu.saturated_mask:  # a clipped reading is not a healthy one
            bits |= sc.SENSOR_3D_GYRO
        if ok(node.air) and not self.alpha_stuck and not node.air.saturated_mask:
            bits |= sc.SENSOR_DIFFERENTIAL_PRESSURE
        if ok(node.act):
            bits |= sc.SENSOR_MOTOR_OUTPUTS
        return bits

    def frames_rejected(self) -> int:
        rx = self.node.rx
        return sum(rx.invalid.values()) + rx.lost() + rx.repeats()
