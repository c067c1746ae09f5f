"""Initial state and plant configuration of a scenario case: shared by the offline runner
and the plant process, so both fly the same truth."""

from __future__ import annotations

import math

import numpy as np

from link.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.vehicle import VehicleData
from plant_sim.dynamics import IALPHA, ICHI1, ICHI2, IDELTA, IOMEGA, ITHETA, IV, N_STATE, PLANT_DTYPE
from plant_sim.trim import trim_point


def initial_state(veh: VehicleData, veh_nom_rec: np.ndarray, alpha0_deg: float) -> np.ndarray:
    """V0, alpha0, theta0 = alpha0 (level flight), omega = 0, elevator at nominal trim."""
    x = np.zeros(N_STATE)
    a0 = math.radians(alpha0_deg)
    x[IV], x[IALPHA], x[ITHETA], x[IOMEGA] = veh.velocity0_m_s, a0, a0, 0.0
    x[IDELTA] = trim_point(veh_nom_rec, veh.velocity0_m_s, a0, 0.0)["delta_rad"]
    x[ICHI1] = x[ICHI2] = 0.0
    return x


def plant_config(veh: VehicleData, realistic: bool, disturbance: bool, chi1: float = 1.0,
                 servo_wn_rad_s: float | None = None,
                 servo_rate_deg_s: float | None = None) -> np.ndarray:
    """The plant record: disturbances on or off; ideal actuators, or the realistic servo
    (optionally overridden) and rate-limited wings; chi1 is the right wing's travel limit
    (Scenario 5's asymmetry)."""
    cfg = np.zeros(1, dtype=PLANT_DTYPE)
    c = cfg[0]
    c["d_alpha_amp"] = D_ALPHA_AMP_RAD_S if disturbance else 0.0
    c["d_omega_amp"] = D_OMEGA_AMP_RAD_S2 if disturbance else 0.0
    c["servo"] = 1 if realistic else 0
    c["servo_wn"] = servo_wn_rad_s or veh.elevator_wn_rad_s
    c["servo_zeta"] = veh.elevator_zeta
    c["delta_limit"] = veh.elevator_limit_rad if realistic else math.pi
    rate = math.radians(servo_rate_deg_s) if servo_rate_deg_s else veh.elevator_rate_limit_rad_s
    c["delta_rate_limit"] = rate if realistic else 1e6
    c["wing_tau"] = veh.wing_tau_s
    c["wing_rate_limit"] = veh.wing_rate_limit_per_s if realistic else 1e6
    c["chi_max_left"] = 1.0
    c["chi_max_right"] = chi1
    return cfg
