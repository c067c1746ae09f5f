"""Initial state and plant configuration of a scenario case: shared by the offline runner
and the plant process, so both fly the same truth."""

from __future__ import annotations

import math

import numpy as np

from link.model.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.model.vehicle import VehicleData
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


# The dispersions a campaign draws (tools.analysis.campaign), as the plant applies them.
DISPERSION_FIELDS = ("aero_lift", "aero_drag", "aero_moment", "d_alpha_scale", "d_omega_scale", "d_phase_rad",
                     "noise_scale", "alpha_bias_deg", "omega_bias_deg_s", "delta_limit_deg")


def disperse_plant(cfg: np.ndarray, d: dict) -> None:
    """Disturbance amplitudes and phase, and (realistic) elevator travel, from a dispersion
    dict; absent keys change nothing."""
    c = cfg[0]
    c["d_alpha_amp"] *= d.get("d_alpha_scale", 1.0)
    c["d_omega_amp"] *= d.get("d_omega_scale", 1.0)
    c["d_phase"] = d.get("d_phase_rad", 0.0)
    if d.get("delta_limit_deg") is not None and c["servo"] == 1:
        c["delta_limit"] = math.radians(d["delta_limit_deg"])


def disperse_sensors(sens: np.ndarray, d: dict) -> None:
    """Noise scale and the alpha and pitch-rate biases, from a dispersion dict."""
    from plant_sim.sensors import M_ALPHA, M_OMEGA

    sens[0]["noise"] *= d.get("noise_scale", 1.0)
    sens[0]["bias"][M_ALPHA] = math.radians(d.get("alpha_bias_deg", 0.0))
    sens[0]["bias"][M_OMEGA] = math.radians(d.get("omega_bias_deg_s", 0.0))


def aero_scales(d: dict, uncertainty: float) -> tuple[float, float, float]:
    """(lift, drag, moment) factors: the dispersion's, else 1 + uncertainty for all."""
    if "aero_lift" in d:
        return (1.0 + d["aero_lift"], 1.0 + d["aero_drag"], 1.0 + d["aero_moment"])
    return (1.0 + uncertainty,) * 3
