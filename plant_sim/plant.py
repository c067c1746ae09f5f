"""The plant component: truth state, actuators, sensors; one ``step(dt)`` per RK4 step.

Configured once with the vehicle (true coefficients, i.e. nominal times 1 + uncertainty)
and the plant configuration record; the state vector, commands, forces and measurements
are preallocated arrays that the runner owns.
"""

from __future__ import annotations

import numpy as np

from link.vehicle import VehicleData, vehicle_record
from plant_sim.dynamics import N_AUX, N_STATE, WORK_COLS, WORK_ROWS, rk4_step
from plant_sim.sensors import N_MEAS, measure


class Plant:
    """x: state (plant_sim.dynamics.STATE_NAMES); commands: [delta_cmd, chi_left_cmd,
    chi_right_cmd]; aux: forces and moments at the start of the last step; meas: the
    last measurement (plant_sim.sensors.MEAS_NAMES)."""

    def __init__(self, vehicle: VehicleData, uncertainty: float, config: np.ndarray,
                 sensors: np.ndarray, x0: np.ndarray):
        self._veh = vehicle_record(vehicle, aero_scale=1.0 + uncertainty)
        self._cfg = config
        self._sens = sensors
        self.x = np.array(x0, dtype=float)
        self.t = 0.0
        self.commands = np.zeros(3)
        self.commands[0] = self.x[4]
        self.aux = np.zeros(N_AUX)
        self.dx = np.zeros(N_STATE)
        self.meas = np.zeros(N_MEAS)
        self._work = np.zeros((WORK_ROWS, WORK_COLS))

    def step(self, dt: float) -> None:
        c = self.commands
        rk4_step(self.x, self.t, dt, c[0], c[1], c[2], self._veh[0], self._cfg[0], self._work,
                 self.aux, self.dx)
        self.t += dt

    def measure(self) -> None:
        measure(self.x, self._sens[0], self.meas)
