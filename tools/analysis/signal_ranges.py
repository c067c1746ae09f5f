"""What the paper's scenarios put on the bus: per DBC signal, the extremes of the plant's
truth over every case of Scenarios 1-5 (all controllers, both signs of the uncertainty,
lost runs up to the loss), with 6 sigma of the sensor's noise added, next to the
signal's DBC range. `python -m tools.analysis.signal_ranges` prints the table (docs/link.md);
tests/test_link.py checks every extreme is inside its range.

The elevator (delta, delta_cmd) is in the realistic loop only: the ideal loop has no
servo and no travel limit; the two-process plant's elevator stops at the vehicle's travel.
"""

from __future__ import annotations

import math

import numpy as np

NOISE_SIGMAS = 6.0


def carried(realistic: bool) -> dict:
    """(frame, signal) -> (function of an offline log -> values in the DBC's unit, noise sigma)."""
    from link.model.vehicle import load_vehicle
    from plant_sim.sensors import DEFAULT_NOISE as N
    from tools.system import schema as ls

    rho = load_vehicle().density_kg_m3
    deg = 180.0 / math.pi
    c = {("PLANT_AIR_DATA", "alpha"): (lambda g: g[:, ls.L_ALPHA] * deg, N["alpha_rad"] * deg),
         ("PLANT_AIR_DATA", "airspeed"): (lambda g: g[:, ls.L_V], N["v_m_s"]),
         ("PLANT_AIR_DATA", "qbar"): (lambda g: 0.5 * rho * g[:, ls.L_V] ** 2, 0.0),
         ("PLANT_INERTIAL", "omega_z"): (lambda g: g[:, ls.L_OMEGA] * deg, N["omega_z_rad_s"] * deg),
         ("PLANT_INERTIAL", "theta"): (lambda g: g[:, ls.L_THETA] * deg, N["theta_rad"] * deg),
         ("PLANT_ACTUATORS", "chi_left"): (lambda g: g[:, ls.L_CHI1], N["chi_left"]),
         ("PLANT_ACTUATORS", "chi_right"): (lambda g: g[:, ls.L_CHI2], N["chi_right"])}
    if realistic:
        c[("PLANT_ACTUATORS", "delta")] = (lambda g: g[:, ls.L_DELTA] * deg, N["delta_rad"] * deg)
        c[("FSW_ELEVATOR_CMD", "delta_cmd")] = (lambda g: g[:, ls.L_DELTA_CMD] * deg, 0.0)
    return c


def extremes(realistic: bool, jobs: int = 2) -> tuple[dict, int]:
    """((frame, signal) -> (low, high, where low, where high), number of runs)."""
    from tools.analysis.reproduce import build_specs, run_all
    from tools.system import schema as ls

    _, logs, _ = run_all(build_specs([1, 2, 3, 4, 5], realistic=realistic), jobs=jobs, progress=False)
    worst: dict = {}
    for key, log in logs.items():
        log = log[np.isfinite(log[:, ls.L_T])].astype(np.float64)
        for sig, (of, sigma) in carried(realistic).items():
            v = of(log)
            lo, hi = v.min() - NOISE_SIGMAS * sigma, v.max() + NOISE_SIGMAS * sigma
            w = worst.setdefault(sig, [np.inf, -np.inf, "", ""])
            if lo < w[0]:
                w[0], w[2] = lo, key
            if hi > w[1]:
                w[1], w[3] = hi, key
    return {k: tuple(v) for k, v in worst.items()}, len(logs)


def main() -> int:
    from link.wire.can_db import database

    for realistic in (False, True):
        worst, n = extremes(realistic)
        print(
            f"\n{'realistic' if realistic else 'ideal'} loop, {n} runs (truth +- {NOISE_SIGMAS:g} sigma of "
            "noise)"
        )
        print(f"{'signal':<26} {'low':>10} {'high':>10}   {'DBC range':<22} where (low / high)")
        for (frame, name), (lo, hi, wlo, whi) in worst.items():
            s = database().get_message_by_name(frame).get_signal_by_name(name)
            print(
                f"{frame + '.' + name:<26} {lo:>10.3f} {hi:>10.3f}   [{s.minimum:g}, {s.maximum:g}]".ljust(74)
                + f" {wlo} / {whi}"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
