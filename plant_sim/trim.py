"""Trim of the truth model: the elevator that zeroes omega_z' at a flight condition."""

import math

import numpy as np

from plant_sim import dynamics as dyn


def _ideal_cfg(chi: float) -> np.ndarray:
    cfg = np.zeros(1, dtype=dyn.PLANT_DTYPE)
    c = cfg[0]
    c["servo"] = 0
    c["wing_tau"], c["wing_rate_limit"] = 1.0, 1.0
    c["chi_max_left"] = c["chi_max_right"] = 1.0
    c["delta_limit"], c["delta_rate_limit"] = math.pi, 100.0
    return cfg


def trim_point(veh_rec: np.ndarray, v_m_s: float, alpha_rad: float, chi: float,
               gamma_rad: float = 0.0) -> dict:
    """Elevator for omega_z' = 0 at (V, alpha, chi), wings at rest, flight-path angle gamma.

    Returns the deflection and the residual accelerations (alpha' shows how far lift is
    from balancing weight at this chi). Raises ValueError if no trim within +-45 deg.
    """
    cfg = _ideal_cfg(chi)
    x = np.zeros(dyn.N_STATE)
    x[dyn.IV], x[dyn.IALPHA], x[dyn.ITHETA], x[dyn.IOMEGA] = v_m_s, alpha_rad, alpha_rad + gamma_rad, 0.0
    x[dyn.ICHI1] = x[dyn.ICHI2] = chi
    dx = np.zeros(dyn.N_STATE)
    aux = np.zeros(dyn.N_AUX)

    def omega_dot(delta: float) -> float:
        x[dyn.IDELTA] = delta
        dyn.derivatives(x, 0.0, delta, chi, chi, veh_rec[0], cfg[0], dx, aux)
        return dx[dyn.IOMEGA]

    lo, hi = -math.radians(45.0), math.radians(45.0)
    f_lo, f_hi = omega_dot(lo), omega_dot(hi)
    if f_lo * f_hi > 0.0:
        raise ValueError(
            f"no elevator trim within +-45 deg at alpha={math.degrees(alpha_rad):.2f} deg, chi={chi}"
        )
    for _ in range(80):  # bisection: the moment is monotonic in delta over +-45 deg
        mid = 0.5 * (lo + hi)
        f_mid = omega_dot(mid)
        if (f_mid > 0.0) == (f_lo > 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
    delta = 0.5 * (lo + hi)
    omega_dot(delta)
    out = {"delta_rad": delta, "alpha_dot_rad_s": float(dx[dyn.IALPHA]), "v_dot_m_s2": float(dx[dyn.IV]),
           "omega_dot_rad_s2": float(dx[dyn.IOMEGA])}
    out.update({name: float(aux[i]) for i, name in enumerate(dyn.AUX_NAMES)})
    return out
