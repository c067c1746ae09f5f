"""F10, the engagement planner (flightsw/engagement_mpc.py): its QP solved as a reference
solver solves the same problem, a refused solution is counted and the 1 kHz law flies on,
nothing is allocated per step, it is off by default (the flight law unchanged), and what
it does to the engagement of a dispersed run."""

import math

import numpy as np
import pytest

from flightsw.control import AttitudeController
from flightsw.engagement_mpc import MPC_N, TERMINAL_WEIGHT
from flightsw.params import LAW_MODES, ParameterSet
from link.model.vehicle import load_vehicle
from tests.retained import retained_bytes

VEH = load_vehicle()


def _controller(alpha_deg=9.0, **overrides):
    params = {"CTL_MODE": LAW_MODES["flight"], "FLT_MPC": 1, **overrides}
    c = AttitudeController(VEH, ParameterSet.for_variant("fixed-time", params))
    i = c.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"] = math.radians(alpha_deg), 0.0, math.radians(alpha_deg), 2400.0
    i["delta"], i["chi1"], i["chi2"] = math.radians(8), 0.0, 0.0
    i["alpha_c"], i["alpha_c_dot"], i["dt"] = math.radians(5), 0.0, 1e-3
    return c


def _reference_qp(st, p, delta0, u_prev):
    """The planner's QP built again in numpy from its prediction (free and pulse
    responses), solved by scipy's SLSQP: objective and constraints as the docstring says."""
    from scipy.optimize import minimize

    n = MPC_N
    G = lambda pulse: np.array([[pulse[k - j] if j <= k else 0.0 for j in range(n)] for k in range(n)])  # noqa: E731
    Ga, Gd, Gr = G(st["mpc_pa"]), G(st["mpc_pd"]), G(st["mpc_pr"])
    f = st["mpc_t"].copy()                       # alpha error of the free response at the samples
    w = np.full(n, p["mpc_q"])
    w[-1] *= TERMINAL_WEIGHT
    rho, lim, rate = p["mpc_rho"], p["mpc_auth"] * p["srv_limit"], p["mpc_auth"] * p["srv_rate"]

    def cost(v):
        e = f + Ga @ v
        dv = np.diff(np.r_[u_prev - delta0, v])
        return float(np.sum(w * e * e) + rho * np.sum(dv * dv))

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


def test_the_planner_allocates_nothing():
    c = _controller(FLT_MPC_ITER=20, FLT_MPC_EOFF=1e-4)      # never hands over: solves every 10 steps
    grown = retained_bytes(c.step, warm=500, n=5000)
    assert c.state[0]["mpc_solves"] >= 500
    assert grown < 64 * 1024, f"{grown} bytes retained over 5000 steps"


def test_the_planner_is_off_by_default_and_then_changes_nothing():
    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import run

    assert ParameterSet()["FLT_MPC"] == 0
    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 7, 162, "fixed-time", 3.0)
    default, off = run(spec), run(spec.__class__(**{**spec.__dict__, "params": {"FLT_MPC": 0}}))
    assert np.array_equal(default.log, off.log, equal_nan=True)
    assert default.law_state["mpc_solves"] == 0


def test_the_planner_recovers_an_engagement_the_backstepping_rings_through():
    """Run 162 of seed 7: the physics' bound is 0 (hmw bound), the flight law alone flies
    9.3 deg of max error after t = 1 s; with the planner (measured: 0.14 deg) it is under 1 deg."""
    from dataclasses import replace

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.system.offline import run

    spec = draw({k: dict(v) for k, v in DISPERSIONS.items()}, 7, 162, "fixed-time", 3.0)
    alone = run(spec).metrics["max_abs_err_deg"]
    planned = run(replace(spec, params={"FLT_MPC": 1}))
    assert alone > 5.0
    assert planned.metrics["max_abs_err_deg"] < 1.0
    assert planned.law_state["mpc_handovers"] >= 1 and not planned.metrics["lost"]
