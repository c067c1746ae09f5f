"""Row 3 of `hmw bench`: the paper's Scenario 1 as a Python user would write it instead,
with python-control (`nlsys` + `input_output_response`) and with scipy's `solve_ivp`,
against the project's compiled offline loop.

The reference is the same closed loop in continuous time: the plant's derivatives (the
project's own compiled `derivatives`, which favours the reference), and the law, its
observers and filter as plain Python on floats (Eqs. 32, 38-41, 44-45, the same
parameters). The ideal elevator of the offline loop acts on the command of the previous
1e-4 s step; here it is a first-order lag of 1e-4 s. Both solvers use RK45 with
max_step = 1e-4 s, the offline loop's step, and tolerances rtol 1e-6, atol 1e-9; the
alpha traces are compared to show that it is the same work. The reference is timed on a
short span (an adaptive solver crawls through the sign and fractional-power terms) and
compared per simulated second.
"""

from __future__ import annotations

import math
import time

import numpy as np

from flightsw.guidance import alpha_reference
from flightsw.onboard_model import onboard_terms
from flightsw.params import ParameterSet
from link.model.vehicle import load_vehicle, vehicle_record
from plant_sim.dynamics import IALPHA, ICHI1, ICHI2, IDELTA, IOMEGA, ITHETA, IV, N_AUX, N_STATE, derivatives
from plant_sim.setup import initial_state, plant_config
from tools.system.offline import RunSpec, run

LAG_S = 1e-4


def _sig(x: float, r: float) -> float:
    return math.copysign(abs(x) ** r, x) if x != 0.0 else 0.0


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


class ReferenceLoop:
    """dz/dt of z = [plant state (8), alpha_hat, d_alpha_hat, omega_hat, d_omega_hat, omega_zd]."""

    def __init__(self):
        veh = load_vehicle()
        self.veh_nom = vehicle_record(veh)[0]
        self.veh_true = vehicle_record(veh, aero_scale=1.0)[0]
        self.cfg = plant_config(veh, realistic=False, disturbance=False)[0]
        self.p = ParameterSet.for_variant("fixed-time").as_dict()
        self.dx = np.zeros(N_STATE)
        self.aux = np.zeros(N_AUX)
        x0 = initial_state(veh, vehicle_record(veh), 5.0)
        a_c, _ = alpha_reference(0.0)
        self.z0 = np.concatenate([x0, [x0[IALPHA], 0.0, x0[IOMEGA], 0.0, 0.0]])
        # the filter starts at the virtual control, as the law does
        self.z0[12] = self._law(0.0, self.z0)[1]
        self.calls = 0

    def _law(self, t: float, z: np.ndarray):
        """(delta_cmd, omega_zc, omega_zd_dot, observer rates...)."""
        p = self.p
        v, alpha, theta, omega, delta = z[IV], z[IALPHA], z[ITHETA], z[IOMEGA], z[IDELTA]
        f_a, f_w, g1 = onboard_terms(self.veh_nom, v, alpha, theta, omega, delta, z[ICHI1], z[ICHI2])
        a_hat, da_hat, w_hat, dw_hat, w_zd = z[8], z[9], z[10], z[11], z[12]
        a_c, a_c_dot = alpha_reference(t)
        r1, r2 = p["CTL_R1"], p["CTL_R2"]
        s1 = alpha - a_c
        w_zc = -(f_a - a_c_dot + p["CTL_A1"] * _sig(s1, r1) + p["CTL_C1"] * _sig(s1, r2) + da_hat
                 + p["CTL_B1"] * _sign(s1))
        y1 = w_zd - w_zc
        w_zd_dot = -(_sig(y1, r1) + _sig(y1, r2)) / p["CTL_TAU"]
        s2 = omega - w_zd
        demand = (f_w - w_zd_dot + p["CTL_A2"] * _sig(s2, r1) + p["CTL_C2"] * _sig(s2, r2) + s1 + dw_hat
                  + p["CTL_B2"] * _sign(s2))
        delta_cmd = -demand / g1
        e1 = (alpha - a_hat) / p["DOB_EPS1"]
        e2 = (omega - w_hat) / p["DOB_EPS2"]
        a1o, b1o, a2o, b2o = p["DOB_A1"], p["DOB_B1"], p["DOB_A2"], p["DOB_B2"]
        rates = (p["DOB_K1"] * (_sig(e1, a1o) + _sig(e1, b1o)) + da_hat + f_a + omega,
                 p["DOB_K2"] / p["DOB_EPS1"] * (_sig(e1, 2 * a1o - 1) + _sig(e1, 2 * b1o - 1)),
                 p["DOB_K3"] * (_sig(e2, a2o) + _sig(e2, b2o)) + dw_hat + f_w + g1 * delta,
                 p["DOB_K4"] / p["DOB_EPS2"] * (_sig(e2, 2 * a2o - 1) + _sig(e2, 2 * b2o - 1)),
                 w_zd_dot)
        return delta_cmd, w_zc, rates

    def rhs(self, t: float, z: np.ndarray) -> np.ndarray:
        self.calls += 1
        delta_cmd, _, rates = self._law(t, z)
        derivatives(z[:N_STATE].copy(), t, delta_cmd, 0.0, 0.0, self.veh_true, self.cfg, self.dx, self.aux)
        out = np.empty(13)
        out[:N_STATE] = self.dx
        out[IDELTA] = (delta_cmd - z[IDELTA]) / LAG_S
        out[8:] = rates
        return out


SOLVER = {"method": "RK45", "max_step": 1e-4, "rtol": 1e-6, "atol": 1e-9}


def solve_with_scipy(span_s: float):
    from scipy.integrate import solve_ivp

    loop = ReferenceLoop()
    t_eval = np.arange(0.0, span_s + 1e-12, 1e-3)
    t0 = time.perf_counter()
    sol = solve_ivp(loop.rhs, (0.0, span_s), loop.z0, t_eval=t_eval, **SOLVER)
    return time.perf_counter() - t0, sol.t, sol.y[IALPHA]


def solve_with_python_control(span_s: float):
    import control as ct

    loop = ReferenceLoop()
    sys = ct.nlsys(lambda t, x, u, params: loop.rhs(t, x), None, states=13, inputs=0, outputs=13, name="hmw")
    t_eval = np.arange(0.0, span_s + 1e-12, 1e-3)
    t0 = time.perf_counter()
    resp = ct.input_output_response(sys, t_eval, 0, X0=loop.z0, solve_ivp_method=SOLVER["method"],
                                    solve_ivp_kwargs={k: v for k, v in SOLVER.items() if k != "method"})
    return time.perf_counter() - t0, resp.time, resp.states[IALPHA]


def compare(quick: bool) -> list[dict]:
    from tools.studies.bench_rows import row as _row

    span = 0.05 if quick else 0.25
    spec = RunSpec(scenario=1, case="symmetric", controller="fixed-time", uncertainty=0.0, disturbance=False)
    ours = min((run(spec) for _ in range(3)), key=lambda r: r.wall_s)
    ours_per_s = ours.wall_s / spec.duration_s
    t_ours = ours.log[:, 0]
    a_ours = ours.log[:, 1]
    rows = []
    for name, solver in (("offline_vs_python_control", solve_with_python_control),
                         ("offline_vs_solve_ivp", solve_with_scipy)):
        wall, t, alpha = solver(span)
        diff = float(np.degrees(np.max(np.abs(np.interp(t, t_ours, a_ours) - alpha))))
        ref_per_s = wall / span
        rows.append(
            _row(
                name,
                "wall s / sim s",
                ours_per_s,
                name.split("_vs_")[1].replace("_", "-") + f" (RK45, max_step 1e-4, on {span:g} s)",
                ref_per_s,
                f"speed-up {ref_per_s / ours_per_s:.0f}x; max |alpha difference| {diff:.2e} deg over "
                f"{span:g} s",
            )
        )
    return rows
