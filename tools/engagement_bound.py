"""`hmw bound`: what the physics allows a campaign run, whatever the law (a lower bound).

For each run of a dispersion campaign (the same draws as `hmw campaign`, run i from
(seed, i) alone) this solves one linear programme: the smallest max |alpha - alpha_ref| over
t >= 1 s that ANY elevator command history could reach, given
- the truth model (``plant_sim.dynamics.derivatives``) linearised about trim at alpha 5 deg,
  chi 0, V0, with the run's aerodynamic scales and the run's servo (second order, its wn);
- the elevator's travel (the run's delta_limit) and rate limit (the run's servo rate) as
  constraints on the servo's deflection and rate at every sample;
- the run's disturbances d_alpha = a sin(t + phase), d_omega = b cos(t + phase) as known
  inputs (an oracle that knows them from t = 0, which no law does), the reference
  alpha_ref = 5 + 5 sin t deg, and the run's initial state (trimmed at alpha0 with the
  nominal model's deflection, omega = 0).
Samples of h = 10 ms (zero-order hold on the command), horizon 3 s. A run whose bound is
above a tolerance cannot meet it, by any law, in this model.

What the model leaves out: morphing (chi held at 0), sensor noise, the transport delay,
the wing drives and the nonlinearity of the aerodynamics away from alpha = 5 deg (the trim
deflection is concave in alpha: 6.60 deg at 5, 13.04 at 10, docs/model.md). The last can
go either way; a flown run below its bound shows it (docs/results.md lists them).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from link.model.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.model.vehicle import VehicleData, load_vehicle, vehicle_record
from plant_sim import setup
from plant_sim.dynamics import IALPHA, IDELTA, IDELTA_DOT, IOMEGA, ITHETA, IV, N_AUX, N_STATE, derivatives
from plant_sim.trim import trim_point

STEP_S = 0.01
HORIZON_S = 3.0
FROM_S = 1.0          # the campaign's metrics start at t = 1 s


def _discrete_model(vehicle: VehicleData, spec, h: float):
    """(Ad, Bd, x0, u0) of the linearised truth at trim (alpha 5 deg, chi 0); Bd's columns:
    elevator command, d_alpha, d_omega, the constant drift f(x0, u0)."""
    from scipy.linalg import expm

    vt = vehicle_record(vehicle, aero_scale=spec.aero_scales or 1.0 + spec.uncertainty)
    cfg = setup.plant_config(vehicle, realistic=True, disturbance=False, chi1=1.0,
                             servo_wn_rad_s=spec.servo_wn_rad_s, servo_rate_deg_s=spec.servo_rate_deg_s)
    a5 = math.radians(5.0)
    x0 = np.zeros(N_STATE)
    x0[IV], x0[IALPHA], x0[ITHETA] = vehicle.velocity0_m_s, a5, a5
    x0[IDELTA] = trim_point(vt, vehicle.velocity0_m_s, a5, 0.0)["delta_rad"]
    u0 = float(x0[IDELTA])
    dx, aux = np.zeros(N_STATE), np.zeros(N_AUX)

    def f(x, u):
        derivatives(x, 0.0, u, 0.0, 0.0, vt[0], cfg[0], dx, aux)
        return dx.copy()

    A = np.zeros((N_STATE, N_STATE))
    for k in range(N_STATE):
        e = 1e-6 * max(abs(x0[k]), 1.0)
        xp, xm = x0.copy(), x0.copy()
        xp[k] += e
        xm[k] -= e
        A[:, k] = (f(xp, u0) - f(xm, u0)) / (2 * e)
    B = np.zeros((N_STATE, 4))
    B[:, 0] = (f(x0, u0 + 1e-6) - f(x0, u0 - 1e-6)) / 2e-6
    B[IALPHA, 1] = 1.0
    B[IOMEGA, 2] = 1.0
    B[:, 3] = f(x0, u0)
    M = np.zeros((N_STATE + 4, N_STATE + 4))
    M[:N_STATE, :N_STATE] = A
    M[:N_STATE, N_STATE:] = B
    E = expm(M * h)
    return E[:N_STATE, :N_STATE], E[:N_STATE, N_STATE:], x0, u0


def bound_of(spec, vehicle: VehicleData | None = None, h: float = STEP_S, horizon_s: float = HORIZON_S,
             from_s: float = FROM_S) -> dict:
    """The least max |alpha - alpha_ref| (deg) over from_s <= t <= horizon_s of one run
    (a ``tools.offline.RunSpec``), and the LP's status (0: solved)."""
    from scipy.linalg import toeplitz
    from scipy.optimize import linprog

    vehicle = vehicle or load_vehicle()
    Ad, Bd, x0, u0 = _discrete_model(vehicle, spec, h)
    n = int(round(horizon_s / h))
    t = np.arange(n + 1) * h
    rows = (IALPHA, IDELTA, IDELTA_DOT)
    z = setup.initial_state(vehicle, vehicle_record(vehicle), spec.alpha0_deg) - x0
    d_alpha = spec.d_alpha_scale * D_ALPHA_AMP_RAD_S * np.sin(t + spec.d_phase_rad)
    d_omega = spec.d_omega_scale * D_OMEGA_AMP_RAD_S2 * np.cos(t + spec.d_phase_rad)
    free = np.zeros((n + 1, 3))          # response without command changes
    free[0] = z[list(rows)]
    for k in range(n):
        z = Ad @ z + Bd[:, 1] * d_alpha[k] + Bd[:, 2] * d_omega[k] + Bd[:, 3]
        free[k + 1] = z[list(rows)]
    pulse = np.zeros((n, 3))             # response at k + 1 to a unit command held over sample 0
    y = Bd[:, 0].copy()
    for k in range(n):
        pulse[k] = y[list(rows)]
        y = Ad @ y
    G = [toeplitz(pulse[:, c], np.zeros(n)) for c in range(3)]     # rows: samples 1..n
    ref = np.radians(5.0 + 5.0 * np.sin(t)) - math.radians(5.0)
    travel = math.radians(spec.delta_limit_deg if spec.delta_limit_deg else math.degrees(vehicle.elevator_limit_rad))
    rate = math.radians(spec.servo_rate_deg_s) if spec.servo_rate_deg_s else vehicle.elevator_rate_limit_rad_s
    late = np.where(t[1:] >= from_s - 1e-12)[0]
    ga, ca = G[0][late], free[1:, 0][late] - ref[1:][late]
    one, zero = np.ones((late.size, 1)), np.zeros((n, 1))
    gd, cd = G[1], free[1:, 1] + u0
    gr, cr = G[2], free[1:, 2]
    A_ub = np.vstack([np.hstack([ga, -one]), np.hstack([-ga, -one]), np.hstack([gd, zero]),
                      np.hstack([-gd, zero]), np.hstack([gr, zero]), np.hstack([-gr, zero])])
    b_ub = np.r_[-ca, ca, travel - cd, travel + cd, rate - cr, rate + cr]
    cost = np.zeros(n + 1)
    cost[-1] = 1.0
    bounds = [(-travel - u0, travel - u0)] * n + [(0.0, None)]
    r = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs-ipm")
    return {"bound_deg": max(0.0, math.degrees(r.x[-1])) if r.status == 0 else None, "status": int(r.status)}


def _bound_row(item) -> dict:
    i, spec = item
    return {"run": i, **bound_of(spec)}


def bound_campaign(n_runs: int, seed: int, table: dict, workers: int = 2, progress: bool = True) -> list[dict]:
    """The bound of every run of `hmw campaign --runs n_runs --seed seed` (same draws)."""
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from tools.campaign import draw

    specs = [(i, draw(table, seed, i, "fixed-time", 10.0)) for i in range(n_runs)]
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        for row in tqdm(pool.map(_bound_row, specs), total=n_runs, unit="run", desc="bound", disable=not progress):
            rows.append(row)
    return rows


def write_report(rows: list[dict], out: Path, command: str, tolerance_deg: float,
                 campaign_dir: Path | None = None) -> dict:
    """DIR/bound.json and DIR/report.md; with a campaign's folder, each bound beside the
    max |error| (t >= 1 s) that run flew."""
    out.mkdir(parents=True, exist_ok=True)
    flown = {}
    if campaign_dir is not None:
        import pyarrow.parquet as pq

        flown = {r["run"]: r["max_abs_err_deg"] for r in pq.read_table(Path(campaign_dir) / "runs.parquet").to_pylist()}
    solved = np.array([r["bound_deg"] for r in rows if r["bound_deg"] is not None], dtype=float)
    above = [r for r in rows if r["bound_deg"] is not None and r["bound_deg"] > tolerance_deg]
    summary = {"schema": 1, "command": command, "runs": len(rows), "unsolved": sum(r["status"] != 0 for r in rows),
               "tolerance_deg": tolerance_deg, "above_tolerance": len(above),
               "percentiles_deg": {q: float(np.percentile(solved, float(q[1:]))) for q in ("p50", "p90", "p95", "p99")}
               if solved.size else {},
               "rows": [{**r, "flown_max_abs_err_deg": flown.get(r["run"])} for r in rows]}
    (out / "bound.json").write_text(json.dumps(summary, indent=1))
    fmt = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    lines = [f"# What the physics allows: {len(rows)} campaign runs", "", f"Command: `{command}`", "",
             f"- runs whose bound is above {tolerance_deg:g} deg: **{len(above)}** of {len(rows)} "
             f"(a p95 <= {tolerance_deg:g} deg needs at most {int(0.05 * len(rows))})",
             f"- LPs not solved: {summary['unsolved']}", "",
             "| bound (deg) | p50 | p90 | p95 | p99 |", "|---|---|---|---|---|",
             "| least max abs(error), t >= 1 s | " + " | ".join(fmt(summary["percentiles_deg"].get(q))
                                                       for q in ("p50", "p90", "p95", "p99")) + " |", "",
             "Runs above the tolerance (and what the flight law flew, if a campaign was given):", "",
             "| run | bound (deg) | flown (deg) |", "|---|---|---|"]
    lines += [f"| {r['run']} | {fmt(r['bound_deg'])} | {fmt(flown.get(r['run']))} |"
              for r in sorted(above, key=lambda r: -r["bound_deg"])]
    if flown:
        below = [r for r in rows if r["bound_deg"] is not None and flown.get(r["run"]) is not None
                 and flown[r["run"]] < r["bound_deg"] - 1e-9]
        lines += ["", f"Runs flown below their bound (the linearisation's error): {len(below)}", ""]
        lines += [f"- run {r['run']}: bound {fmt(r['bound_deg'])}, flown {fmt(flown[r['run']])} deg" for r in below]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return summary
