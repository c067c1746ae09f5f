"""`hmw trim`: the trim table over chi and the pitch-authority budget (docs/model.md)."""

from __future__ import annotations

import math

from flightsw.onboard_model import onboard_terms
from link.model.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.model.vehicle import load_vehicle, vehicle_record
from plant_sim.trim import trim_point

CHIS = (0.0, 0.25, 0.5, 0.75, 1.0)
ALPHAS_DEG = (0.0, 5.0, 10.0)
UNCERTAINTY_MAX = 0.4
# Commanded pitch acceleration in steady tracking: alpha_ref'' (5 deg/s^2) plus the rate of
# the virtual control's disturbance compensation (d_alpha' = cos t, 1 rad/s^2).
COMMANDED_PITCH_ACCEL_RAD_S2 = math.radians(5.0) + D_ALPHA_AMP_RAD_S


def trim_table(vehicle_file=None) -> list[dict]:
    veh = load_vehicle(vehicle_file)
    rec = vehicle_record(veh)
    rows = []
    for chi in CHIS:
        for a in ALPHAS_DEG:
            tp = trim_point(rec, veh.velocity0_m_s, math.radians(a), chi)
            _, _, g1 = onboard_terms(rec[0], veh.velocity0_m_s, math.radians(a), math.radians(a), 0.0,
                                     tp["delta_rad"], chi, chi)
            rows.append(
                {
                    "chi": chi,
                    "alpha_deg": a,
                    "delta_trim_deg": math.degrees(tp["delta_rad"]),
                    "alpha_dot_rad_s": tp["alpha_dot_rad_s"],
                    "g1_s2": g1,
                    "m_sg_n_m": tp["m_sg_n_m"],
                    "lift_over_weight": tp["lift_n"] / (veh.mass_kg * veh.gravity_m_s2),
                }
            )
    return rows


def authority_budget(vehicle_file=None) -> dict:
    """g1 * (delta_max - |delta_trim|) at the worst trim point against the worst-case demand:
    (|d_omega| + commanded pitch acceleration) / (1 - 0.4) plus the +-40 % error of the
    trim moment itself."""
    veh = load_vehicle(vehicle_file)
    rows = trim_table(vehicle_file)
    g1_min = min(r["g1_s2"] for r in rows)
    trim_max = max(abs(r["delta_trim_deg"]) for r in rows)
    dmax = math.degrees(veh.elevator_limit_rad)
    demand = (D_OMEGA_AMP_RAD_S2 + COMMANDED_PITCH_ACCEL_RAD_S2) / (1.0 - UNCERTAINTY_MAX)
    available_total = g1_min * veh.elevator_limit_rad
    trim_moment_error = UNCERTAINTY_MAX * g1_min * math.radians(trim_max)
    return {
        "g1_min_s2": g1_min,
        "delta_max_deg": dmax,
        "delta_trim_max_deg": trim_max,
        "g1_delta_max_rad_s2": available_total,
        "demand_disturbance_rad_s2": D_OMEGA_AMP_RAD_S2,
        "demand_commanded_rad_s2": COMMANDED_PITCH_ACCEL_RAD_S2,
        "demand_uncertainty_trim_rad_s2": trim_moment_error,
        "demand_worst_sum_rad_s2": D_OMEGA_AMP_RAD_S2 + COMMANDED_PITCH_ACCEL_RAD_S2 + trim_moment_error,
        "margin_worst_sum": available_total
        / (D_OMEGA_AMP_RAD_S2 + COMMANDED_PITCH_ACCEL_RAD_S2 + trim_moment_error),
        "available_beyond_trim_rad_s2": g1_min * math.radians(dmax - trim_max),
        "demand_beyond_trim_at_minus40_rad_s2": demand,
        "margin_beyond_trim": g1_min * math.radians(dmax - trim_max) / demand,
    }


# the budget's names end with their unit
_UNITS = (("_rad_s2", "rad/s^2"), ("_deg", "deg"), ("_s2", "1/s^2"))


def budget_unit(name: str) -> str:
    """The unit of a budget entry, from its name's suffix; margins are ratios."""
    return next(
        (u for suffix, u in _UNITS if name.endswith(suffix)), "ratio" if name.startswith("margin") else ""
    )


def print_trim_report(vehicle_file=None) -> None:
    rows, b = trim_table(vehicle_file), authority_budget(vehicle_file)   # a bad file fails before any output
    print(f"{'chi':>5} {'alpha':>6} {'delta_trim':>10} {'alpha_dot':>10} {'L/W':>6} {'g1':>7} {'M_SG':>7}")
    print(f"{'':>5} {'deg':>6} {'deg':>10} {'rad/s':>10} {'':>6} {'1/s^2':>7} {'N m':>7}")
    for r in rows:
        print(
            f"{r['chi']:>5.2f} {r['alpha_deg']:>6.1f} {r['delta_trim_deg']:>10.3f} "
            f"{r['alpha_dot_rad_s']:>10.5f} "
            f"{r['lift_over_weight']:>6.3f} {r['g1_s2']:>7.2f} {r['m_sg_n_m']:>7.1f}"
        )
    print("\nPitch-authority budget (g1 = pitch acceleration per rad of elevator; each row's unit after it):")
    for k, v in b.items():
        print(f"  {k:<40} {v:10.3f}  {budget_unit(k)}")
