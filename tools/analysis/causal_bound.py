"""`hmw bound --causal`: what a causal law can guarantee a campaign run (issue 22).

`hmw bound` (``engagement_bound``) is an ORACLE bound: its LP knows the run's disturbance
and its pitching moment from t = 0. A causal law knows only what its sensors have told it.
This module solves, per run, an information-constrained LP beside the oracle's:

- **Twins.** Run i and two twins that differ from it only in the pitching moment's scale
  (the campaign's range ends, 1 +- 0.4, ``TWIN_MOMENTS``) and in a constant pitch- and
  alpha-rate offset that makes their rates at engagement equal run i's: at the held
  command all three start from the same measured state with the same measured rates, so
  no sensor tells them apart until the elevator or alpha has moved.
- **Held until detection** (t < t_d): the command is the law's engagement command (the
  held deflection). t_d is when the run's alpha-rate (or pitch-acceleration) imbalance at
  engagement, D, shows above the sensor noise: the least-squares slope of N = f T samples
  of noise sigma has standard deviation sigma sqrt(12 / (f T^3)); detection at ``D_PRIME``
  standard deviations gives T = (d' sigma sqrt(12 / f) / |D|)^(2/3) (alpha and gyro
  channels, the earlier of the two; sigma the run's noise with the CAN quantisation,
  sqrt(noise^2 + lsb^2 / 12); f the channel's sample rate, min(control rate, 1 kHz)). A t_d
  inside a sample of h is split exactly: its held part a known input, B(h) - B(h - tau).
- **Shared until identification** (t_d <= t < t_d + lag + t_id,j): the three commands
  are one. Twin j's pitch acceleration differs from run i's by dg1 (delta - delta0) once
  the elevator moves (dg1 = the difference of d omega'/d delta); with the elevator
  ramping at its rate limit r after the servo's lag 2 zeta / wn (the fastest any law can
  make the difference grow), the pitch-rate difference is dg1 r t^2 / 2 and the two
  hypotheses separate (a likelihood ratio of d'^2 over the gyro's white noise) at
  t_id = (20 d'^2 sigma_w^2 / (f dg1^2 r^2))^(1/5). A partly shared sample is left free.
  ``--learn-s S`` replaces lag + t_id by a fixed S for every twin (a sensitivity study:
  how long may identification take before the target is out of reach).
- **Free after it**, each its own command (the oracle from there on).

The LP minimises the worst regret R = max_j (max error_j - oracle_j) over the three, each
oracle_j the least max error of that twin alone (same LP, no hold, no sharing). Whatever a
causal law does, on run i or on a twin its sensors could not tell from it before t_id,
it leaves at least R above that run's oracle: the **causal bound** of run i is
oracle_i + R. Every choice above favours the law (two twins, not a continuum; the fastest
elevator motion for identification; free oracle commands after it), except the hold,
which assumes a law does not act on a disturbance it cannot yet see.

Formulation: sparse, the states as variables (x_{k+1} = Ad x_k + b u_k + w_k, the same
discretised linearised truth as ``engagement_bound``), HiGHS with a time limit; a run not
solved in time is reported unsolved (None), and the campaign's other runs go on.
"""

from __future__ import annotations

import math
import time

import numpy as np

from link.model.scenarios import D_ALPHA_AMP_RAD_S, D_OMEGA_AMP_RAD_S2
from link.model.vehicle import VehicleData, load_vehicle, vehicle_record
from plant_sim import setup
from plant_sim.dynamics import IALPHA, IDELTA, IDELTA_DOT, IOMEGA, N_AUX, N_STATE, derivatives
from plant_sim.sensors import DEFAULT_NOISE, can_resolutions
from tools.analysis.engagement_bound import (
    CAUSAL_KEYS,
    FROM_S,
    HORIZON_S,
    STEP_S,
    TIME_LIMIT_S,
    _discrete_model,
)

TWIN_MOMENTS = (0.6, 1.4)  # the campaign's aero_moment range ends (DISPERSIONS), as scales
D_PRIME = 3.0  # detection / separation at 3 standard deviations
SENSOR_RATE_MAX_HZ = 1000.0  # the air-data and inertial frames' cycle (1 ms, link/data/hmw.dbc)


def _sigma(spec, channel: str, index: int) -> float:
    """A channel's white noise with its CAN quantisation (SI units)."""
    noise = DEFAULT_NOISE[channel] * spec.noise_scale
    return math.sqrt(noise**2 + can_resolutions()[index] ** 2 / 12.0)


def _model(vehicle: VehicleData, spec, scales: tuple, h: float):
    """(Ad, Bd, x0, u0, f) of the truth with these aero scales, linearised at trim
    (``engagement_bound._discrete_model``), and f(x, u) its nonlinear derivative."""
    Ad, Bd, x0, u0 = _discrete_model(vehicle, spec, h, scales=scales)
    vt = vehicle_record(vehicle, aero_scale=scales)
    cfg = setup.plant_config(
        vehicle,
        realistic=True,
        disturbance=False,
        chi1=1.0,
        servo_wn_rad_s=spec.servo_wn_rad_s,
        servo_rate_deg_s=spec.servo_rate_deg_s,
    )
    dx, aux = np.zeros(N_STATE), np.zeros(N_AUX)

    def f(x, u):
        derivatives(x, 0.0, u, 0.0, 0.0, vt[0], cfg[0], dx, aux)
        return dx.copy()

    return Ad, Bd, x0, u0, f


def _discrete_b(vehicle: VehicleData, spec, scales: tuple, tau: float) -> np.ndarray:
    """B(tau): the state a unit command held over tau seconds adds (the split sample)."""
    return _discrete_model(vehicle, spec, tau, scales=scales)[1][:, 0]


def _scales(spec) -> tuple:
    s = spec.aero_scales or (1.0 + spec.uncertainty,) * 3
    return tuple(float(v) for v in s)


def _effectiveness(f, x, u) -> float:
    """d omega' / d delta (rad/s^2 per rad) at x."""
    e = 1e-6
    xp, xm = x.copy(), x.copy()
    xp[IDELTA] += e
    xm[IDELTA] -= e
    return float((f(xp, u)[IOMEGA] - f(xm, u)[IOMEGA]) / (2 * e))


def detection_times(
    spec, vehicle: VehicleData, f_run, x_init, u_init, g1_run: float, g1_twins, d_prime: float = D_PRIME
) -> dict:
    """t_d (the engagement imbalance seen above the noise) and, per twin, lag + t_id (its
    moment told from run i's by the gyro), in seconds (module docstring)."""
    rate_hz = min(float(spec.control_rate_hz), SENSOR_RATE_MAX_HZ)
    d_alpha0 = spec.d_alpha_scale * D_ALPHA_AMP_RAD_S * math.sin(spec.d_phase_rad)
    d_omega0 = spec.d_omega_scale * D_OMEGA_AMP_RAD_S2 * math.cos(spec.d_phase_rad)
    dx = f_run(x_init, u_init)
    imbalance = (abs(dx[IALPHA] + d_alpha0), abs(dx[IOMEGA] + d_omega0))
    sig_a, sig_w = _sigma(spec, "alpha_rad", 0), _sigma(spec, "omega_z_rad_s", 2)
    # omega' imbalance shows in the gyro as a slope of the pitch rate (the same estimator)
    t_d = min(
        (d_prime * s * math.sqrt(12.0 / rate_hz) / max(d, 1e-12)) ** (2.0 / 3.0)
        for s, d in zip((sig_a, sig_w), imbalance)
    )
    rate = math.radians(spec.servo_rate_deg_s) if spec.servo_rate_deg_s else vehicle.elevator_rate_limit_rad_s
    wn = spec.servo_wn_rad_s or vehicle.elevator_wn_rad_s
    lag = 2.0 * vehicle.elevator_zeta / wn
    t_id = [
        (20.0 * d_prime**2 * sig_w**2 / (rate_hz * max(abs(g1_run - g), 1e-9) ** 2 * rate**2)) ** 0.2
        for g in g1_twins
    ]
    return {"t_detect_s": float(t_d), "t_identify_s": [float(lag + x) for x in t_id]}


def _lp(
    models: list[dict],
    n: int,
    ref: np.ndarray,
    late: np.ndarray,
    travel: float,
    rate: float,
    hold_s: float,
    h: float,
    u_hold: float,
    k_share: list[int],
    time_limit_s: float,
    regret: bool,
):
    """The sparse LP over one or more models (module docstring). Variables per model j:
    u_j (n commands), x_j at samples 1..n (n x N_STATE); then one scalar: the max error
    (one model) or the regret (each model's error bound its oracle + it). Model 0 is run i;
    the command is u_hold over [0, hold_s) (a partial sample k_hold split exactly: its first
    tau = hold_s - k_hold h held, the rest free, through m["b_part"] = B(h - tau)), and model
    j > 0 shares run i's absolute command over samples [k_hold, k_share[j - 1]).
    Returns (value, status)."""
    nx, per = N_STATE, n + n * N_STATE
    nv = per * len(models) + 1
    lo, hi = np.full(nv, -np.inf), np.full(nv, np.inf)
    lo[-1] = 0.0
    ei, ej, ev, eb = [], [], [], []  # equality triplets and right-hand side
    ui, uj, uv, ub = [], [], [], []  # inequality triplets and right-hand side
    k = np.arange(1, n + 1)
    k_hold = int(math.floor(hold_s / h + 1e-9))
    tau = hold_s - k_hold * h
    for m_i, m in enumerate(models):
        ou, ox = m_i * per, m_i * per + n
        row0 = len(eb)
        lo[ou : ou + n], hi[ou : ou + n] = -travel - m["u0"], travel - m["u0"]
        lo[ou : ou + k_hold] = hi[ou : ou + k_hold] = u_hold - m["u0"]
        xs = ox + (k[:, None] - 1) * nx + np.arange(nx)[None, :]  # (n, nx) variable index
        lo[xs[:, IDELTA]], hi[xs[:, IDELTA]] = -travel - m["u0"], travel - m["u0"]
        lo[xs[:, IDELTA_DOT]], hi[xs[:, IDELTA_DOT]] = -rate, rate
        rows = row0 + (k[:, None] - 1) * nx + np.arange(nx)[None, :]  # x_k - Ad x_{k-1} - b u_{k-1} = w
        ei.append(rows.ravel())
        ej.append(xs.ravel())
        ev.append(np.ones(n * nx))
        c, cc = np.nonzero(np.abs(m["Ad"]) > 1e-7)
        ei.append(rows[1:][:, c].ravel())
        ej.append(xs[:-1][:, cc].ravel())
        ev.append(np.tile(-m["Ad"][c, cc], n - 1))
        bc = np.nonzero(m["b"])[0]
        bv = np.tile(-m["b"][bc], (n, 1))
        w = m["w"].copy()
        w[0] += m["Ad"] @ m["z0"]
        if tau > 1e-9 and k_hold < n:  # the held part of the split sample is a known input
            bv[k_hold] = -m["b_part"][bc]
            w[k_hold] += (m["b"] - m["b_part"]) * (u_hold - m["u0"])
        ei.append(rows[:, bc].ravel())
        ej.append((ou + k[:, None] - 1 + 0 * bc[None, :]).ravel())
        ev.append(bv.ravel())
        eb.extend(w.ravel())
        # +-(alpha_k - ref_k) - s <= oracle_j (regret) or 0 (one model, s the max error)
        r0, kl = len(ub), late.size
        off = m.get("oracle", 0.0) if regret else 0.0
        for sign in (1.0, -1.0):
            rr = r0 + np.arange(kl) + (0 if sign > 0 else kl)
            ui += [rr, rr]
            uj += [xs[late - 1, IALPHA], np.full(kl, nv - 1)]
            uv += [np.full(kl, sign), np.full(kl, -1.0)]
            ub.extend(sign * ref[late] + off)
        if m_i > 0:  # the absolute command shared with run i over [k_hold, k_share)
            ks = np.arange(k_hold, min(k_share[m_i - 1], n))
            rr = len(eb) + np.arange(ks.size)
            ei += [rr, rr]
            ej += [ou + ks, ks]
            ev += [np.ones(ks.size), -np.ones(ks.size)]
            eb.extend(np.full(ks.size, models[0]["u0"] - m["u0"]))
    return _solve((ei, ej, ev, eb), (ui, uj, uv, ub), lo, hi, time_limit_s)


def _solve(eq, ub_rows, lo, hi, time_limit_s: float):
    """min the last variable subject to the equality and inequality triplets (rows, columns,
    values, right-hand side) and the bounds: HiGHS' interior point with its time limit.
    Returns (value, status)."""
    import scipy.sparse as sp
    from scipy.optimize import linprog

    nv = lo.size
    (ei, ej, ev, eb), (ui, uj, uv, ub) = eq, ub_rows
    A_eq = sp.csc_matrix((np.concatenate(ev), (np.concatenate(ei), np.concatenate(ej))), shape=(len(eb), nv))
    A_ub = sp.csc_matrix((np.concatenate(uv), (np.concatenate(ui), np.concatenate(uj))), shape=(len(ub), nv))
    cost = np.zeros(nv)
    cost[-1] = 1.0
    r = linprog(
        cost,
        A_ub=A_ub,
        b_ub=np.array(ub),
        A_eq=A_eq,
        b_eq=np.array(eb),
        bounds=np.c_[lo, hi],
        method="highs-ipm",
        options={"time_limit": float(time_limit_s)},
    )
    return (float(r.x[-1]) if r.status == 0 else None), int(r.status)


def _run_and_twins(vehicle, spec, h, n, d_alpha, d_omega, x_init, u_init):
    """Run i's discrete model and its twins' (pitching moment TWIN_MOMENTS), each with its
    disturbance input over the horizon and the rates at engagement made run i's (no sensor
    can tell them apart at first). Returns (models, run i's rate function)."""
    lift, drag, moment = _scales(spec)
    models, f_run = [], None
    for scales in ((lift, drag, moment), *((lift, drag, m) for m in TWIN_MOMENTS)):
        Ad, Bd, x0, u0, f = _model(vehicle, spec, scales, h)
        f_run = f_run or f
        off = f_run(x_init, u_init) - f(x_init, u_init)  # twin's rates at engagement = run i's
        w = (
            np.outer(d_alpha[:n] + off[IALPHA], Bd[:, 1])
            + np.outer(d_omega[:n] + off[IOMEGA], Bd[:, 2])
            + Bd[:, 3][None, :]
        )
        models.append(
            {
                "Ad": Ad,
                "b": Bd[:, 0],
                "w": w,
                "z0": x_init - x0,
                "u0": u0,
                "g1": _effectiveness(f, x_init, u_init),
                "scales": scales,
            }
        )
    return models, f_run


def causal_bound_of(
    spec,
    vehicle: VehicleData | None = None,
    h: float | None = None,
    horizon_s: float | None = None,
    from_s: float | None = None,
    time_limit_s: float | None = None,
    learn_s: float | None = None,
) -> dict:
    """Run i's oracle bound, causal bound (oracle + the least worst regret over it and its
    twins) and the detection times, in deg and s; status 0 when every LP was solved
    (else the first failing HiGHS status, and the bounds None)."""
    vehicle = vehicle or load_vehicle()
    h, horizon_s = h or STEP_S, horizon_s or HORIZON_S
    from_s, time_limit_s = FROM_S if from_s is None else from_s, time_limit_s or TIME_LIMIT_S
    n = int(round(horizon_s / h))
    t = np.arange(n + 1) * h
    ref = np.radians(5.0 + 5.0 * np.sin(t)) - math.radians(5.0)
    late = np.where(t >= from_s - 1e-12)[0]
    late = late[late >= 1]
    d_alpha = spec.d_alpha_scale * D_ALPHA_AMP_RAD_S * np.sin(t + spec.d_phase_rad)
    d_omega = spec.d_omega_scale * D_OMEGA_AMP_RAD_S2 * np.cos(t + spec.d_phase_rad)
    x_init = setup.initial_state(vehicle, vehicle_record(vehicle), spec.alpha0_deg)
    u_init = float(x_init[IDELTA])
    models, f_run = _run_and_twins(vehicle, spec, h, n, d_alpha, d_omega, x_init, u_init)
    travel = math.radians(
        spec.delta_limit_deg if spec.delta_limit_deg else math.degrees(vehicle.elevator_limit_rad)
    )
    rate = math.radians(spec.servo_rate_deg_s) if spec.servo_rate_deg_s else vehicle.elevator_rate_limit_rad_s
    times = detection_times(
        spec, vehicle, f_run, x_init, u_init, models[0]["g1"], [m["g1"] for m in models[1:]]
    )
    hold_s = min(times["t_detect_s"], horizon_s)
    learn = [learn_s if learn_s is not None else x for x in times["t_identify_s"]]
    k_share = [int(math.floor((hold_s + x) / h + 1e-9)) for x in learn]  # a partly shared sample is free
    tau = hold_s - math.floor(hold_s / h + 1e-9) * h
    for m in models:
        m["b_part"] = _discrete_b(vehicle, spec, m["scales"], h - tau) if tau > 1e-9 else m["b"]
    t0 = time.perf_counter()
    out = {
        "oracle_deg": None,
        "causal_deg": None,
        "regret_deg": None,
        "twin_oracles_deg": None,
        "t_detect_s": round(times["t_detect_s"], 4),
        "t_share_s": [round(k * h, 3) for k in k_share],
    }
    for m in models:
        m["oracle"], status = _lp(
            [m], n, ref, late, travel, rate, 0.0, h, u_init, [], time_limit_s, regret=False
        )
        if status != 0:
            return {**out, "status": status, "solve_s": round(time.perf_counter() - t0, 3)}
    regret, status = _lp(
        models, n, ref, late, travel, rate, hold_s, h, u_init, k_share, time_limit_s, regret=True
    )
    if status == 0:
        deg = lambda x: max(0.0, math.degrees(x))  # noqa: E731 - an LP's -0 or -1e-12 is 0
        out.update(
            oracle_deg=deg(models[0]["oracle"]),
            regret_deg=deg(regret),
            causal_deg=deg(models[0]["oracle"] + regret),
            twin_oracles_deg=[deg(m["oracle"]) for m in models[1:]],
        )
    return {**out, "status": status, "solve_s": round(time.perf_counter() - t0, 3)}


def _causal_row(item) -> dict:
    i, oracle_row, spec, time_limit_s, learn_s = item
    c = causal_bound_of(spec, time_limit_s=time_limit_s, learn_s=learn_s)
    if oracle_row is None:  # the sparse LP's oracle (the dense one's to 1e-5 deg, tests)
        oracle_row = {"run": i, "bound_deg": c["oracle_deg"], "status": c["status"], "solve_s": c["solve_s"]}
    return {**oracle_row, **{k: c[k] for k in CAUSAL_KEYS[:-1]}, "causal_status": c["status"]}


def causal_campaign(
    oracle_rows: list[dict] | None,
    n_runs: int,
    seed: int,
    table: dict,
    workers: int = 2,
    progress: bool = True,
    time_limit_s: float | None = None,
    learn_s: float | None = None,
) -> list[dict]:
    """Each run's causal bound beside its oracle, in run order: the oracle's rows of an
    earlier `hmw bound` (a reused bound.json) or, without them, the sparse LP's own oracle
    (one LP fewer per run than ``engagement_bound.bound_campaign``). Each LP has HiGHS' time
    limit and results are taken as they finish (a slow run holds up no other)."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tools.analysis.campaign import draw
    from tools.progress import progress_bar

    items = [
        (
            i,
            oracle_rows[i] if oracle_rows else None,
            draw(table, seed, i, "fixed-time", 10.0),
            time_limit_s,
            learn_s,
        )
        for i in range(n_runs)
    ]
    rows = []
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_causal_row, it) for it in items]
        for f in progress_bar(
            as_completed(futures), total=len(items), unit="run", desc="causal", quiet=not progress
        ):
            rows.append(f.result())
    return sorted(rows, key=lambda r: r["run"])
