"""The plant component: truth state, actuators, sensors; one ``step(dt)`` per RK4 step.

Configured once with the vehicle (true coefficients, i.e. nominal times 1 + uncertainty)
and the plant configuration record; the state vector, commands, forces and measurements
are preallocated arrays that the runner owns.
"""

from __future__ import annotations

import numpy as np

from link.model.vehicle import VehicleData, vehicle_record
from link.runtime.jit import njit
from plant_sim.dynamics import IDELTA, N_AUX, N_STATE, WORK_COLS, WORK_ROWS, rk4_step, vehicle_lost
from plant_sim.sensors import N_MEAS, measure


@njit(cache=True)
def advance(x, t, dt, n, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, work, aux, dx, aux0, dx0, tv):
    """``n`` RK4 steps of ``dt`` from time t with the commands held. ``aux0``/``dx0`` get
    the forces and derivative at t; ``tv[0]`` accumulates the elevator's total variation.
    Returns the steps flown: fewer than n when the vehicle was lost."""
    for k in range(n):
        before = x[IDELTA]
        rk4_step(x, t + k * dt, dt, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, work, aux, dx)
        if k == 0:
            for i in range(aux.shape[0]):
                aux0[i] = aux[i]
            for i in range(dx.shape[0]):
                dx0[i] = dx[i]
        tv[0] += abs(x[IDELTA] - before)
        if vehicle_lost(x):
            return k + 1
    return n


class Plant:
    """x: state (plant_sim.dynamics.STATE_NAMES); commands: [delta_cmd, chi_left_cmd,
    chi_right_cmd]; aux: forces and moments at the start of the last step; meas: the
    last measurement (plant_sim.sensors.MEAS_NAMES)."""

    def __init__(self, vehicle: VehicleData, uncertainty: float | tuple, config: np.ndarray,
                 sensors: np.ndarray, x0: np.ndarray):
        # uncertainty u: every coefficient times 1 + u; or the (lift, drag, moment) factors
        scale = 1.0 + uncertainty if isinstance(uncertainty, (int, float)) else uncertainty
        self._veh = vehicle_record(vehicle, aero_scale=scale)
        self._cfg = config
        self._sens = sensors
        self.x = np.array(x0, dtype=float)
        self.t = 0.0
        self.commands = np.zeros(3)
        self.commands[0] = self.x[4]
        self.aux = np.zeros(N_AUX)
        self.dx = np.zeros(N_STATE)
        self.meas = np.zeros(N_MEAS)
        self.meas_raw = np.zeros(N_MEAS)     # the same samples before quantization
        self._work = np.zeros((WORK_ROWS, WORK_COLS))
        self.aux0 = np.zeros(N_AUX)     # at the start of the last period
        self.dx0 = np.zeros(N_STATE)
        self.tv = np.zeros(1)           # elevator total variation so far, rad

    def step(self, dt: float) -> None:
        c = self.commands
        rk4_step(self.x, self.t, dt, c[0], c[1], c[2], self._veh[0], self._cfg[0], self._work,
                 self.aux, self.dx)
        self.t += dt

    def advance(self, dt: float, n: int) -> bool:
        """Fly one control period of n steps; False if the vehicle was lost."""
        c = self.commands
        flown = advance(self.x, self.t, dt, n, c[0], c[1], c[2], self._veh[0], self._cfg[0],
                        self._work, self.aux, self.dx, self.aux0, self.dx0, self.tv)
        self.t += flown * dt
        return flown == n

    def measure(self, tick: int) -> None:
        measure(self.x, self._sens[0], self.meas, self.meas_raw, tick)
