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
import re
import time
from pathlib import Path

import numpy as np

from link.errors import HmwError
from link.model.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.model.vehicle import VehicleData, load_vehicle, vehicle_record
from plant_sim import setup
from plant_sim.dynamics import IALPHA, IDELTA, IDELTA_DOT, IOMEGA, ITHETA, IV, N_AUX, N_STATE, derivatives
from plant_sim.trim import trim_point

STEP_S = 0.01
HORIZON_S = 3.0
FROM_S = 1.0          # the campaign's metrics start at t = 1 s
TIME_LIMIT_S = 60.0   # HiGHS' time limit per run: an LP not solved by then is reported unsolved
GAP_TOLERANCE_DEG = 0.3   # issue 22: flown - bound at most this in 95 % of the runs


def _discrete_model(vehicle: VehicleData, spec, h: float, scales: tuple | None = None):
    """(Ad, Bd, x0, u0) of the linearised truth at trim (alpha 5 deg, chi 0); Bd's columns:
    elevator command, d_alpha, d_omega, the constant drift f(x0, u0). ``scales`` (lift, drag,
    moment) replaces the run's aerodynamic factors (the causal bound's twins)."""
    from scipy.linalg import expm

    vt = vehicle_record(vehicle, aero_scale=scales or spec.aero_scales or 1.0 + spec.uncertainty)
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
             from_s: float = FROM_S, time_limit_s: float = TIME_LIMIT_S) -> dict:
    """The least max |alpha - alpha_ref| (deg) over from_s <= t <= horizon_s of one run
    (a ``tools.system.offline.RunSpec``), the LP's status (0: solved; 1: HiGHS' time or iteration
    limit, the bound then None) and the solver's wall time."""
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
    travel = math.radians(
        spec.delta_limit_deg if spec.delta_limit_deg else math.degrees(vehicle.elevator_limit_rad)
    )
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
    t0 = time.perf_counter()
    r = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs-ipm",
                options={"time_limit": float(time_limit_s)})
    return {"bound_deg": max(0.0, math.degrees(r.x[-1])) if r.status == 0 else None, "status": int(r.status),
            "solve_s": round(time.perf_counter() - t0, 3)}


CAUSAL_KEYS = ("causal_deg", "regret_deg", "twin_oracles_deg", "t_detect_s", "t_share_s", "causal_status")


def _bound_row(item) -> dict:
    i, spec, time_limit_s = item
    return {"run": i, **bound_of(spec, time_limit_s=time_limit_s)}


def bound_campaign(n_runs: int, seed: int, table: dict, workers: int = 2, progress: bool = True,
                   time_limit_s: float = TIME_LIMIT_S) -> list[dict]:
    """The bound of every run of `hmw campaign --runs n_runs --seed seed` (same draws), in
    run order. Each LP has HiGHS' time limit; results are taken as they finish, so a slow
    run holds up no other."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tools.analysis.campaign import draw
    from tools.progress import progress_bar

    specs = [(i, draw(table, seed, i, "fixed-time", 10.0), time_limit_s) for i in range(n_runs)]
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_bound_row, s) for s in specs]
        for f in progress_bar(
            as_completed(futures), total=n_runs, unit="run", desc="bound", quiet=not progress
        ):
            rows.append(f.result())
    return sorted(rows, key=lambda r: r["run"])


def gap_summary(rows: list[dict], flown: dict, easy_deg: float = 0.5, easy_flown_deg: float = 0.75,
                gap_tolerance_deg: float = GAP_TOLERANCE_DEG) -> dict:
    """Issue 22's figures of a campaign beside its bounds: per run gap = flown - bound, its
    percentiles, the flown p95 against the bound's, and the share of the runs the bound
    allows below easy_deg flown below easy_flown_deg."""
    pairs = [(r["run"], flown[r["run"]], r["bound_deg"]) for r in rows
             if r["bound_deg"] is not None and flown.get(r["run"]) is not None]
    if not pairs:
        return {}
    gap = np.array([f - b for _, f, b in pairs])
    fl = np.array([f for _, f, _ in pairs])
    bd = np.array([b for _, _, b in pairs])
    easy = [(i, f) for i, f, b in pairs if b < easy_deg]
    return {
        "runs": len(pairs),
        "gap_p50_deg": float(np.percentile(gap, 50)),
        "gap_p95_deg": float(np.percentile(gap, 95)),
        "flown_p95_deg": float(np.percentile(fl, 95)),
        "bound_p95_deg": float(np.percentile(bd, 95)),
        "easy_runs": len(easy),
        "easy_flown_below_share": (sum(f < easy_flown_deg for _, f in easy) / len(easy)) if easy else None,
        "gap_tolerance_deg": gap_tolerance_deg,
        "runs_over_gap": [
            i for i, f, b in sorted(pairs, key=lambda p: p[2] - p[1]) if f - b > gap_tolerance_deg
        ],
    }


def causal_summary(rows: list[dict], flown: dict, easy_deg: float = 0.5, easy_flown_deg: float = 0.75,
                   tolerance_deg: float = GAP_TOLERANCE_DEG) -> dict:
    """The causal bound against the oracle's on the same runs (``tools.analysis.causal_bound``):
    their p95, the regret's, and what follows for issue 22's three targets: whatever a causal
    law flies, its gap p95 is at least the regret's p95 and its flown p95 at least the causal
    bound's; a run the oracle allows below easy_deg whose causal bound is above easy_flown_deg
    is one no causal law flies below it. With a campaign's flown errors, the gap to each."""
    both = [r for r in rows if r.get("causal_deg") is not None and r["bound_deg"] is not None]
    if not both:
        return {}
    oracle = np.array([r["bound_deg"] for r in both])
    causal = np.array([r["causal_deg"] for r in both])
    regret = np.array([r["regret_deg"] for r in both])
    easy = [r for r in both if r["bound_deg"] < easy_deg]
    stuck = [r["run"] for r in easy if r["causal_deg"] >= easy_flown_deg]
    p95 = lambda a: float(np.percentile(a, 95))  # noqa: E731
    out = {
        "runs": len(both),
        "unsolved_runs": [r["run"] for r in rows if r.get("causal_status", 0) != 0],
        "oracle_p95_deg": p95(oracle), "causal_p95_deg": p95(causal),
        "causal_minus_oracle_p95_deg": p95(causal) - p95(oracle),
        "regret_p50_deg": float(np.percentile(regret, 50)), "regret_p95_deg": p95(regret),
        "easy_runs": len(easy), "easy_runs_causal_above": stuck,
        "easy_share_ceiling": (1.0 - len(stuck) / len(easy)) if easy else None,
        "out_of_reach": {"gap_p95": p95(regret) > tolerance_deg,
                         "flown_p95": p95(causal) - p95(oracle) > tolerance_deg,
                         "easy_share": bool(easy) and 1.0 - len(stuck) / len(easy) < 0.95},
    }
    pairs = [(flown[r["run"]], r["causal_deg"]) for r in both if flown.get(r["run"]) is not None]
    if pairs:
        g = np.array([f - c for f, c in pairs])
        out.update(gap_to_causal_p50_deg=float(np.percentile(g, 50)), gap_to_causal_p95_deg=p95(g))
    return out


def _why(run: dict) -> str:
    """What a campaign run meets at engagement: the drivers of the tail (docs/results.md)."""
    from tools.analysis.campaign import d_alpha_at_start

    return (f"d_alpha(0) {d_alpha_at_start(run):.2f} rad/s, moment {run['aero_moment']:+.0%}, "
            f"travel {run['delta_limit_deg']:.1f} deg, rate {run['servo_rate_deg_s']:.0f} deg/s")


def reused_bounds(bound_dir: Path, n_runs: int, seed: int) -> list[dict]:
    """The rows of an earlier ``hmw bound`` (DIR/bound.json), checked to be of the same
    draws: as many runs, the same seed (its "seed", else the --seed of its command)."""
    f = Path(bound_dir) / "bound.json"
    try:
        d = json.loads(f.read_text())
        rows = [{k: r[k] for k in ("run", "bound_deg", "status", "solve_s")} for r in d["rows"]]
        for r, theirs_row in zip(rows, d["rows"]):    # an earlier --causal's columns, when it had them
            r.update({k: theirs_row[k] for k in CAUSAL_KEYS if k in theirs_row})
        m = re.search(r"--seed[ =](-?\d+)", d.get("command", ""))
        theirs = d.get("seed")
        if theirs is None:
            theirs = int(m.group(1)) if m else 1
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise HmwError(f"--bounds: cannot read {f} ({e})") from None
    if len(rows) != n_runs or theirs != seed:
        raise HmwError(f"--bounds: {f} holds {len(rows)} runs of seed {theirs}, not {n_runs} of seed {seed}")
    return rows


def write_report(rows: list[dict], out: Path, command: str, tolerance_deg: float,
                 campaign_dir: Path | None = None, seed: int | None = None) -> dict:
    """DIR/bound.json and DIR/report.md; with a campaign's folder, each bound beside the
    max |error| (t >= 1 s) that run flew, the gap between them and the runs that miss."""
    out.mkdir(parents=True, exist_ok=True)
    flown, runs = {}, {}
    if campaign_dir is not None:
        import pyarrow.parquet as pq

        runs = {r["run"]: r for r in pq.read_table(Path(campaign_dir) / "runs.parquet").to_pylist()}
        flown = {i: r["max_abs_err_deg"] for i, r in runs.items()}
    solved = np.array([r["bound_deg"] for r in rows if r["bound_deg"] is not None], dtype=float)
    above = [r for r in rows if r["bound_deg"] is not None and r["bound_deg"] > tolerance_deg]
    gaps = gap_summary(rows, flown)

    def gap_of(r):
        if r["bound_deg"] is None or flown.get(r["run"]) is None:
            return None
        return flown[r["run"]] - r["bound_deg"]

    summary = {
        "schema": 2,
        "command": command,
        "seed": seed,
        "runs": len(rows),
        "unsolved": sum(r["status"] != 0 for r in rows),
        "unsolved_runs": [r["run"] for r in rows if r["status"] != 0],
        "tolerance_deg": tolerance_deg,
        "above_tolerance": len(above),
        "percentiles_deg": {
            q: float(np.percentile(solved, float(q[1:]))) for q in ("p50", "p90", "p95", "p99")
        }
        if solved.size
        else {},
        "gap": gaps,
        "causal": causal_summary(rows, flown),
        "rows": [{**r, "flown_max_abs_err_deg": flown.get(r["run"]), "gap_deg": gap_of(r)} for r in rows],
    }
    (out / "bound.json").write_text(json.dumps(summary, indent=1))
    lines = _report_lines(rows, summary, command, tolerance_deg, above, gaps, flown, runs, gap_of)
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return summary


def _report_lines(rows, summary, command, tolerance_deg, above, gaps, flown, runs, gap_of) -> list[str]:
    """report.md of write_report: the bound's percentiles, the law against it, the runs."""
    easy_share = gaps.get("easy_flown_below_share")
    fmt = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    lines = [
        f"# What the physics allows: {len(rows)} campaign runs",
        "",
        f"Command: `{command}`",
        "",
        f"- runs whose bound is above {tolerance_deg:g} deg: **{len(above)}** of {len(rows)} "
        f"(a p95 <= {tolerance_deg:g} deg needs at most {int(0.05 * len(rows))})",
        f"- LPs not solved (HiGHS' time limit or status): {summary['unsolved']}"
        + (f" (runs {', '.join(map(str, summary['unsolved_runs']))})" if summary["unsolved_runs"] else ""),
        "",
        "| bound (deg) | p50 | p90 | p95 | p99 |",
        "|---|---|---|---|---|",
        "| least max abs(error), t >= 1 s | "
        + " | ".join(fmt(summary["percentiles_deg"].get(q)) for q in ("p50", "p90", "p95", "p99"))
        + " |",
        "",
    ]
    if gaps:
        lines += [
            "## The law against the bound (gap = flown - bound, per run)",
            "",
            "| figure | value | target (issue 22) |",
            "|---|---|---|",
            f"| gap p50 (deg) | {gaps['gap_p50_deg']:.3g} | |",
            f"| gap p95 (deg) | {gaps['gap_p95_deg']:.3g} | <= {GAP_TOLERANCE_DEG:g} |",
            f"| flown p95 / bound p95 (deg) | {gaps['flown_p95_deg']:.3g} / {gaps['bound_p95_deg']:.3g} | "
            f"flown <= bound + {GAP_TOLERANCE_DEG:g} |",
            f"| runs the bound allows below 0.5 deg flown below 0.75 deg | "
            f"{fmt(None if easy_share is None else 100 * easy_share)} % "
            f"of {gaps['easy_runs']} | >= 95 % |",
            "",
            f"Runs whose gap is above {GAP_TOLERANCE_DEG:g} deg ({len(gaps['runs_over_gap'])}), worst first, "
            "with what they meet at engagement:",
            "",
            "| run | bound (deg) | flown (deg) | gap (deg) | at engagement |",
            "|---|---|---|---|---|",
        ]
        by_run = {r["run"]: r for r in rows}
        lines += [f"| {i} | {fmt(by_run[i]['bound_deg'])} | {fmt(flown[i])} | {fmt(gap_of(by_run[i]))} | "
                  f"{_why(runs[i])} |" for i in gaps["runs_over_gap"]]
        lines += [""]
    lines += _causal_lines(rows, summary["causal"], flown)
    lines += ["Runs above the tolerance (and what the flight law flew, if a campaign was given):", "",
              "| run | bound (deg) | flown (deg) |", "|---|---|---|"]
    lines += [f"| {r['run']} | {fmt(r['bound_deg'])} | {fmt(flown.get(r['run']))} |"
              for r in sorted(above, key=lambda r: -r["bound_deg"])]
    if flown:
        below = [r for r in rows if r["bound_deg"] is not None and flown.get(r["run"]) is not None
                 and flown[r["run"]] < r["bound_deg"] - 1e-9]
        lines += ["", f"Runs flown below their bound (the linearisation's error): {len(below)}", ""]
        lines += [
            f"- run {r['run']}: bound {fmt(r['bound_deg'])}, flown {fmt(flown[r['run']])} deg" for r in below
        ]
    return lines


def _causal_lines(rows, c: dict, flown: dict) -> list[str]:
    """report.md's causal section: the figures against the oracle's, then every run."""
    if not c:
        return []
    fmt = lambda v: "-" if v is None else f"{v:.3g}"  # noqa: E731
    reach = lambda k: "**out of reach for any causal law**" if c["out_of_reach"][k] else "not excluded"  # noqa: E731
    share = c["easy_share_ceiling"]
    lines = [
        "## Causal bound (what the sensors allow; tools/analysis/causal_bound.py)",
        "",
        "| figure | oracle | causal | issue 22's target |",
        "|---|---|---|---|",
        f"| p95 of the bound (deg) | {c['oracle_p95_deg']:.3g} | {c['causal_p95_deg']:.3g} | "
        f"flown p95 <= oracle p95 + {GAP_TOLERANCE_DEG:g}: {reach('flown_p95')} |",
        f"| regret = causal - oracle, p50 / p95 (deg) | | {c['regret_p50_deg']:.3g} / "
        f"{c['regret_p95_deg']:.3g} | "
        f"gap p95 <= {GAP_TOLERANCE_DEG:g}: {reach('gap_p95')} |",
        f"| runs the oracle allows below 0.5 deg whose causal bound is >= 0.75 deg | | "
        f"{len(c['easy_runs_causal_above'])} of {c['easy_runs']} (share ceiling "
        f"{fmt(None if share is None else 100 * share)} %) | >= 95 %: {reach('easy_share')} |",
    ]
    if "gap_to_causal_p95_deg" in c:
        lines.append(f"| flown - causal, p50 / p95 (deg) | | {c['gap_to_causal_p50_deg']:.3g} / "
                     f"{c['gap_to_causal_p95_deg']:.3g} | |")
    lines += ["", f"Causal LPs not solved: {len(c['unsolved_runs'])}"
              + (f" (runs {', '.join(map(str, c['unsolved_runs']))})" if c["unsolved_runs"] else ""), "",
              "| run | oracle (deg) | causal (deg) | held / shared to (s) | flown (deg) | gap to oracle "
              "| gap to causal |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        f = flown.get(r["run"])
        go = None if f is None or r["bound_deg"] is None else f - r["bound_deg"]
        gc = None if f is None or r.get("causal_deg") is None else f - r["causal_deg"]
        share_s = "/".join(f"{x:g}" for x in r.get("t_share_s") or [])
        lines.append(f"| {r['run']} | {fmt(r['bound_deg'])} | {fmt(r.get('causal_deg'))} | "
                     f"{fmt(r.get('t_detect_s'))} / {share_s} | {fmt(f)} | {fmt(go)} | {fmt(gc)} |")
    return lines + [""]
