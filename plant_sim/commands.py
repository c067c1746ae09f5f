"""Realtime: the freshness gate between the bus and the plant's elevator servo.

A command carries the tick of the sensor sample it was computed from (FSW_ELEVATOR_CMD
``tick``). The plant takes the newest one at the start of each tick, and takes it only if
no more than ``max_age`` has passed from that sample's instant to now: an older command
is refused and counted, never acted on late, and the servo keeps the last command taken
(a real servo controller's command timeout; the plant's FSW watchdog takes over after
``fsw_hold_s``). Sample-to-actuator times of the commands taken are kept in a
preallocated window for the node's report.
"""

from __future__ import annotations

import math
import time

import numpy as np

from link.runtime.executive import percentiles_us
from link.wire import protocol as pr
from link.wire.signals import FSW_ELEVATOR_CMD as ELEV


class CommandGate:
    __slots__ = (
        "period_ns",
        "max_age_ns",
        "epoch_ns",
        "s2a_ns",
        "max_s2a_ns",
        "n",
        "stale",
        "late",
        "last_s2a_us",
        "last_age",
    )

    def __init__(self, rate_hz: float, max_age_periods: float, window: int):
        self.period_ns = round(1e9 / rate_hz)
        self.max_age_ns = round(max_age_periods * self.period_ns)
        self.epoch_ns = 0  # tick 0's sample instant, set when the flight starts
        self.s2a_ns = np.zeros(window, dtype=np.int64)
        self.max_s2a_ns = 0  # over the whole flight (s2a_ns: the last `window` commands)
        self.n = 0
        self.stale = 0  # commands refused: older than max_age
        self.late = 0  # ticks that did not start with the previous tick's command
        self.last_s2a_us = self.last_age = 0.0

    def take(self, k: int, sample_wire_tick: int) -> bool:
        """At the start of tick k, a new command answering ``sample_wire_tick``: True if it
        may act (then ``last_s2a_us``, ``last_age`` describe it), False if refused."""
        age = (pr.wire_tick(k) - sample_wire_tick) % pr.TICK_MOD  # ticks since its sample
        s2a = time.monotonic_ns() - (self.epoch_ns + (k - age) * self.period_ns)
        if k and age != 1:
            self.late += 1
        if s2a > self.max_age_ns:
            self.stale += 1
            return False
        self.s2a_ns[self.n % self.s2a_ns.size] = s2a
        if s2a > self.max_s2a_ns:
            self.max_s2a_ns = s2a
        self.n += 1
        self.last_s2a_us, self.last_age = s2a * 1e-3, float(age)
        return True

    def lockstep(self, elev, k: int, last_rad: float) -> float:
        """Lockstep on CAN's timing, at t_k+1: the newest command that has crossed the bus by
        then flies [t_k+1, t_k+2) (rad); none, or one that does not answer tick k, is late
        (counted), and with none the last one stands."""
        if not elev.fresh:
            self.late += k > 0
            return last_rad
        elev.fresh = False
        self.late += int(elev.values[ELEV.tick]) != pr.wire_tick(k)
        return math.radians(elev.values[ELEV.delta_cmd])

    def report(self) -> dict:
        return {
            "commands_late": self.late,
            "commands_stale": self.stale,
            "command_max_age_us": self.max_age_ns * 1e-3,
            "sensor_to_actuator_us": percentiles_us(self.s2a_ns[: min(self.n, self.s2a_ns.size)]),
            "sensor_to_actuator_max_us": self.max_s2a_ns * 1e-3 if self.n else None,   # whole flight
        }
