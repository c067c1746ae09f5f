"""F10, the engagement planner (flightsw/engagement_mpc.py): its QP solved as a reference
solver solves the same problem, a refused solution is counted and the 1 kHz law flies on,
nothing is allocated per step, it is off by default (the flight law unchanged), and what
it does to the engagement of a dispersed run."""

import math

import numpy as np
import pytest

from flightsw.control import AttitudeController
from flightsw.engagement_mpc import MPC_N, TERMINAL_WEIGHT, _predict, plan
from flightsw.laws import predicted_excursion
from flightsw.params import LAW_MODES, ParameterSet
from link.model.vehicle import load_vehicle
from tests.retained import retained_bytes

VEH = load_vehicle()
LAW_ALONE = {"FLT_MPC": 0}
# The planner as first built (issue 22): engaged at every (re)start, one model, the pitch
# disturbance's rate unbounded, a solution in one tick, its command unlimited in rate, on
# the law without F11. Each option below adds one part.
PLANNER_ALONE = {"FLT_MPC": 1, "FLT_MPC_GATE": 0.0, "FLT_MPC_SPRD": 0.0, "FLT_MPC_RWMX": 1e3,
                 "FLT_MPC_LAT": 0.0, "FLT_MPC_RLIM": 0, "FLT_CONF_T": 0.0}
GATED = {**PLANNER_ALONE, "FLT_MPC_GATE": 0.03, "FLT_MPC_SPRD": 0.4}


def _controller(alpha_deg=9.0, **overrides):
    params = {"CTL_MODE": LAW_MODES["flight"], **PLANNER_ALONE, **overrides}
    c = AttitudeController(VEH, ParameterSet.for_variant("fixed-time", params))
    i = c.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"] = math.radians(alpha_deg), 0.0, math.radians(alpha_deg), 2400.0
    i["delta"], i["chi1"], i["chi2"] = math.radians(8), 0.0, 0.0
    i["alpha_c"], i["alpha_c_dot"], i["dt"] = math.radians(5), 0.0, 1e-3
    return c


def _reference_qp(st, p, delta0, u_prev, models=None):
    """The planner's QP built again in numpy from its prediction (free and pulse
    responses), solved by scipy's SLSQP: objective and constraints as the docstring says.
    ``models``: (alpha pulse response, free alpha error) of each model whose tracking cost
    is averaged (default: the one the state holds)."""
    from scipy.optimize import minimize

    n = MPC_N
    G = lambda pulse: np.array([[pulse[k - j] if j <= k else 0.0 for j in range(n)] for k in range(n)])  # noqa: E731
    Gd, Gr = G(st["mpc_pd"]), G(st["mpc_pr"])
    models = [(st["mpc_pa"].copy(), st["mpc_t"].copy())] if models is None else models
    Gas = [(G(pa), f) for pa, f in models]       # f: alpha error of the free response at the samples
    w = np.full(n, p["mpc_q"])
    w[-1] *= TERMINAL_WEIGHT
    rho, lim, rate = p["mpc_rho"], p["mpc_auth"] * p["srv_limit"], p["mpc_auth"] * p["srv_rate"]

    def cost(v):
        track = np.mean([np.sum(w * (f + Ga @ v) ** 2) for Ga, f in Gas])
        dv = np.diff(np.r_[u_prev - delta0, v])
        return float(track + rho * np.sum(dv * dv))

    big = np.r_[1e3, np.zeros(n - 1)]  # the first sample's deflection and rate are free
    cons = [
        {"type": "ineq", "fun": lambda v: lim - delta0 - v},
        {"type": "ineq", "fun": lambda v: v + lim + delta0},
        {"type": "ineq", "fun": lambda v: lim - delta0 - st["mpc_fd"][1:] + big - Gd @ v},
        {"type": "ineq", "fun": lambda v: Gd @ v + lim + delta0 + st["mpc_fd"][1:] + big},
        {"type": "ineq", "fun": lambda v: rate - st["mpc_fr"][1:] + big - Gr @ v},
        {"type": "ineq", "fun": lambda v: Gr @ v + rate + st["mpc_fr"][1:] + big},
    ]
    r = minimize(cost, np.zeros(n), constraints=cons, method="SLSQP", options={"maxiter": 500, "ftol": 1e-12})
    return r, cost


@pytest.mark.parametrize("alpha_deg", [9.0, 1.0, -10.0])   # 4 deg either side; -10: the travel binds
def test_the_planner_solves_its_qp_as_a_reference_solver_does(alpha_deg):
    c = _controller(alpha_deg)                    # the iterations that fly (FLT_MPC_ITER)
    c.step()                                      # the engagement: the first solution
    st, p = c.state[0], c._p[0]
    assert st["mpc_on"] == 1 and st["mpc_valid"] == 1 and st["mpc_solves"] == 1
    delta0 = float(c.inputs[0]["delta"])
    ref, cost = _reference_qp(st, p, delta0, u_prev=delta0)
    assert ref.success, ref.message
    ours = st["mpc_u"] - delta0
    assert cost(ours) <= ref.fun * (1 + 1e-3) + 1e-9         # as good as SLSQP's optimum
    assert np.max(np.abs(ours - ref.x)) < math.radians(0.2)  # and the same commands
    assert abs(st["mpc_u"]).max() <= p["mpc_auth"] * p["srv_limit"] + 1e-3
    # the plan brings alpha towards the reference, not away
    assert st["mpc_e"][0] == pytest.approx(math.radians(alpha_deg - 5.0))
    assert abs(st["mpc_e"][-1]) < 0.5 * abs(st["mpc_e"][0])


def test_a_solve_spread_over_ticks_publishes_the_plan_of_its_snapshot():
    """FLT_MPC_LAT = 3 ms at 1 kHz: the first tick builds the QP on its snapshot, the next
    three run a third of the iterations each (rounded up), and the third publishes exactly
    the plan an inline solve (FLT_MPC_LAT = 0) finds at the same snapshot, its clock at the
    snapshot's age; the 1 kHz law flies until then."""
    inline, spread = _controller(), _controller(FLT_MPC_LAT=0.003)
    inline.step()
    iters, dt = int(inline._p[0]["mpc_iter"]), float(inline.inputs[0]["dt"])
    done = []
    for _ in range(4):
        spread.step()
        st = spread.state[0]
        done.append(int(st["mpc_it"]))
        if len(done) < 4:
            assert st["mpc_valid"] == 0 and spread.outputs[0]["mpc_on"] == 0
    assert done == [0, -(-iters // 3), 2 * -(-iters // 3), iters]
    st = spread.state[0]
    assert st["mpc_valid"] == 1 and st["mpc_solves"] == 1 and spread.outputs[0]["mpc_on"] == 1
    for field in ("mpc_u", "mpc_w", "mpc_e"):
        assert np.array_equal(st[field], inline.state[0][field]), field
    # published at the snapshot's age (3 ticks), then advanced by the tick that flew it
    assert st["mpc_plan_age"] == pytest.approx(4 * dt)
    assert inline.state[0]["mpc_plan_age"] == pytest.approx(dt)


def test_a_refused_solution_is_counted_and_the_law_flies_on():
    """One ADMM iteration cannot reach the residual the planner flies with: every solution
    is refused, counted, and the 1 kHz law alone commands (finite, within the travel)."""
    c = _controller(FLT_MPC_ITER=1)
    for _ in range(300):
        c.step()
    st, out = c.state[0], c.outputs[0]
    assert st["mpc_fallbacks"] >= 1 and st["mpc_valid"] == 0
    assert out["mpc_on"] == 0 and out["fault"] == 0
    assert math.isfinite(out["delta_cmd"]) and abs(out["delta_cmd"]) <= c._p[0]["srv_limit"] + 1e-12


@pytest.mark.parametrize("lat", [0.0, 0.002])    # a solve in one step, and in the default's slices
def test_the_planner_allocates_nothing(lat):
    c = _controller(FLT_MPC_ITER=20, FLT_MPC_EOFF=1e-4, FLT_MPC_LAT=lat)   # never hands over:
    # a solve every 10 steps
    grown = retained_bytes(c.step, warm=500, n=5000)
    assert c.state[0]["mpc_solves"] >= 500
    assert grown < 64 * 1024, f"{grown} bytes retained over 5000 steps"


def test_the_default_is_the_gated_planner_and_it_stays_out_of_a_run_it_is_not_needed_in():
    """The flight law's default F10 is the best candidate of docs/results.md (gated at
    0.04 rad, three models 0.5, the disturbance's rate bounded at 4 rad/s^3, a solution spread over 2 ms,
    its command moved at most at the command filter's rate). A dispersed run whose
    engagement the 1 kHz law flies (run 1 of seed 7) never engages it: the log equals the
    law's without the planner, step for step."""
    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import run

    d = ParameterSet()
    assert (d["FLT_MPC"], d["FLT_MPC_GATE"], d["FLT_MPC_SPRD"], d["FLT_MPC_RWMX"], d["FLT_MPC_LAT"],
            d["FLT_MPC_RLIM"]) == (1, 0.04, 0.5, 4.0, 0.002, 1)
    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 7, 1, "fixed-time", 3.0)
    default, off = run(spec), run(spec.__class__(**{**spec.__dict__, "params": LAW_ALONE}))
    assert default.law_state["mpc_solves"] == 0
    assert np.array_equal(default.log, off.log, equal_nan=True)


def test_the_planner_recovers_an_engagement_the_backstepping_rings_through():
    """Run 162 of seed 7: the physics' bound is 0 (hmw bound), the flight law alone flies
    9.3 deg of max error after t = 1 s; with the planner (measured: 0.14 deg) it is under 1 deg."""
    from dataclasses import replace

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import run

    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 7, 162, "fixed-time", 3.0)
    alone = run(replace(spec, params={**PLANNER_ALONE, **LAW_ALONE})).metrics["max_abs_err_deg"]
    planned = run(replace(spec, params=PLANNER_ALONE))
    assert alone > 5.0
    assert planned.metrics["max_abs_err_deg"] < 1.0
    assert planned.law_state["mpc_handovers"] >= 1 and not planned.metrics["lost"]


def test_three_models_give_one_plan_that_minimises_their_mean_cost():
    """FLT_MPC_SPRD: the plan minimises the mean over the onboard model and its pitching
    moment scaled 0.6 and 1.4 (SLSQP on the three predictions as reference), flies the
    onboard model's prediction, and is not the one-model plan."""
    c = _controller(9.0, FLT_MPC_SPRD=0.4)
    c.step()
    st, p, inp, veh = c.state[0], c._p[0], c.inputs[0], c._veh[0]
    g1, delta0 = float(c.outputs[0]["g1"]) / p["g1_scale"], float(inp["delta"])
    args = (g1, 0.01, 0.0, 0.5, 0.0, 0.0)        # d_alpha, its rate, d_omega, its rate, servo rate
    assert plan(p, veh, st, inp, *args, delta0, 0.0)
    single = st["mpc_u"].copy()
    assert plan(p, veh, st, inp, *args, delta0, 0.4)
    ours = st["mpc_u"] - delta0
    t = (np.arange(MPC_N) + 1) * p["mpc_h"]
    ref = inp["alpha_c"] + inp["alpha_c_dot"] * t + 0.5 * st["mpc_acdd"] * t * t
    models = []
    for scale in (0.6, 1.4, 1.0):
        _predict(p, veh, st, inp, *args, scale)
        models.append((st["mpc_pa"].copy(), inp["alpha"] + st["mpc_fa"][1:] - ref))
    r, cost = _reference_qp(st, p, delta0, delta0, models)
    assert r.success, r.message
    assert cost(ours) <= r.fun * (1 + 1e-3) + 1e-9
    assert np.max(np.abs(ours - r.x)) < math.radians(0.2)
    assert np.max(np.abs(st["mpc_u"] - single)) > math.radians(0.05)     # the spread changes the plan
    assert st["mpc_e"][-1] == pytest.approx(models[2][1][-1] + models[2][0][::-1] @ ours, abs=1e-9)


def test_the_gate_predicts_the_excursion_of_a_rate_built_at_the_filters_limit():
    qd = 3.0
    assert predicted_excursion(0.0, 0.6, qd) == pytest.approx(0.06)       # D^2 / (2 qd), either sign
    assert predicted_excursion(0.0, -0.6, qd) == pytest.approx(0.06)
    assert predicted_excursion(-0.05, 0.6, qd) == pytest.approx(0.06)      # the error grows away from 0
    assert predicted_excursion(0.05, 0.6, qd) == pytest.approx(0.01 - 0.05)  # through 0: 0.01 the other side
    assert predicted_excursion(0.1, 0.6, qd) < 0.0                           # the law's own recovery


def test_the_gated_planner_stays_out_of_a_scenario_the_law_flies_and_into_one_it_does_not():
    """FLT_MPC_GATE: Scenario 3 at -40 % from alpha0 = 0 (where the ungated planner misses
    the 0.2 deg target, docs/results.md) is flown by the 1 kHz law alone, step for step;
    run 162 of seed 7 (9.3 deg by the law alone) engages it and ends under 1 deg."""
    from dataclasses import replace

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import RunSpec, run

    gated = GATED
    s3 = RunSpec(scenario=3, case="s", controller="fixed-time", uncertainty=-0.4, alpha0_deg=0.0,
                 realistic=True, duration_s=3.0)
    alone, with_gate = run(replace(s3, params={**gated, **LAW_ALONE})), run(replace(s3, params=gated))
    assert with_gate.law_state["mpc_solves"] == 0
    assert np.array_equal(alone.log, with_gate.log, equal_nan=True)
    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 7, 162, "fixed-time", 3.0)
    planned = run(replace(spec, params=gated))
    assert planned.law_state["mpc_solves"] > 0 and planned.law_state["mpc_handovers"] >= 1
    assert planned.metrics["max_abs_err_deg"] < 1.0 and not planned.metrics["lost"]


def test_a_bounded_disturbance_rate_stops_the_plans_ringing_on_a_weak_moment():
    """Run 106 of seed 11 (pitching moment -40 %, 0.73 rad/s of d_alpha at engagement; the
    physics' bound 0): extrapolating the pitch observer's disturbance rate, which there is
    mostly the moment's alpha-slope error following the plan's own alpha, locks planner and
    vehicle into a 0.75 s cycle at the travel (measured 8.9 deg); bounded by FLT_MPC_RWMX =
    4 rad/s^3 (about three times what Eq. 65's disturbance can do) it ends under 0.5 deg
    (measured 0.10)."""
    from dataclasses import replace

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import run

    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 11, 106, "fixed-time", 3.0)
    gated = GATED
    ringing = run(replace(spec, params=gated)).metrics["max_abs_err_deg"]
    bounded = run(replace(spec, params={**gated, "FLT_MPC_RWMX": 4.0}))
    assert ringing > 5.0
    assert bounded.metrics["max_abs_err_deg"] < 0.5 and bounded.law_state["mpc_handovers"] >= 1
