"""Stability margins of the flight law, loop broken at the elevator command (`hmw margins`).

The closed loop is linearised about a trimmed flight condition by finite differences of
the very functions that fly: ``plant_sim.dynamics.derivatives`` (truth model with the
elevator servo and the wing drives; disturbances off) and ``flightsw.laws.control_step``
(observers, backstepping, command filters, servo model and lead: the whole law as a
discrete system). The plant is sampled with a zero-order hold at the control period and
the command reaches it one period later (the one-sample delay of the realistic loop and of
the two-process flight). python-control then gives the margins of
L(z) = -C(z) P(z) (from its frequency response on a dense grid up to Nyquist): gain margin,
phase margin and the delay margin (phase margin over the crossover frequency), and the
closed loop's poles.

The law's operating point is its own steady state at the flight condition: the law is
stepped on the (constant) trimmed measurements until its state stops moving, so the
observers hold whatever model error the condition has (the +-40 % cases).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flightsw.laws import LAW_INPUTS_DTYPE, LAW_OUTPUTS_DTYPE, LAW_STATE_DTYPE, control_step
from flightsw.params import LAW_PARAMS_DTYPE, ParameterSet, write_law_record
from link.model.vehicle import VehicleData, load_vehicle, vehicle_record
from link.wire.protocol import DEFAULT_RATE_HZ
from plant_sim import setup
from plant_sim.dynamics import IALPHA, ICHI1, ICHI2, IDELTA, IOMEGA, ITHETA, IV, N_AUX, N_STATE, derivatives
from plant_sim.trim import trim_point

# The law's inputs that come from the plant, in the order of the plant's output matrix.
MEASURED = ("alpha", "omega", "theta", "v", "delta", "chi1", "chi2")
_PLANT_INDEX = {"alpha": IALPHA, "omega": IOMEGA, "theta": ITHETA, "v": IV, "delta": IDELTA,
                "chi1": ICHI1, "chi2": ICHI2}
CONDITIONS = ((0.0, 0.0), (1.0, 0.0), (0.0, 0.4), (0.0, -0.4), (1.0, 0.4), (1.0, -0.4))


@dataclass
class Margins:
    chi: float
    uncertainty: float
    gain_margin_db: float
    phase_margin_deg: float
    delay_margin_ms: float
    crossover_rad_s: float
    phase_crossover_rad_s: float
    closed_loop_stable: bool
    spectral_radius: float
    theta_hat: float = 1.0      # the effectiveness estimate the loop was linearised at (F9)


# Held at the operating point, not linearised: the effectiveness estimate (a parameter of
# the loop at a given instant; its update is bilinear in the lock-in's signals, which are
# zero at the operating point, so it does not move to first order), the confidence in it
# (F11: 0 at start, 1 learnt; it does not move with FLT_EST_GAIN = 0) and the probe's phase
# (the probe is an exogenous input, switched off for the margins: FLT_PRB_AMP = 0).
HELD_STATES = ("initialized", "theta_hat", "probe_phase", "est_hold", "est_conf")


def _state_fields() -> list[tuple[str, int | None]]:
    """The law's continuous state as (field, index) pairs, without the HELD_STATES."""
    out = []
    for name in LAW_STATE_DTYPE.names:
        if name in HELD_STATES or name.startswith("mpc_"):   # F10's planner: off at the operating point
            continue
        shape = LAW_STATE_DTYPE[name].shape
        if shape:
            out.extend((name, i) for i in range(shape[0]))
        else:
            out.append((name, None))
    return out


_FIELDS = _state_fields()


def _pack(state) -> np.ndarray:
    return np.array([state[f] if i is None else state[f][i] for f, i in _FIELDS])


def _unpack(vec: np.ndarray, state) -> None:
    for (f, i), v in zip(_FIELDS, vec):
        if i is None:
            state[f] = v
        else:
            state[f][i] = v


class LawModel:
    """The law as z+ = F(z, y), u = G(z, y) at fixed reference and dt."""

    def __init__(self, vehicle: VehicleData, params: ParameterSet, dt_s: float, alpha_c: float,
                 confidence: float = 0.0):
        self.p = np.zeros(1, dtype=LAW_PARAMS_DTYPE)
        write_law_record(params, self.p, vehicle)
        self.veh = vehicle_record(vehicle)
        self.s = np.zeros(1, dtype=LAW_STATE_DTYPE)
        self.s[0]["est_conf"] = confidence
        self.i = np.zeros(1, dtype=LAW_INPUTS_DTYPE)
        self.o = np.zeros(1, dtype=LAW_OUTPUTS_DTYPE)
        self.i[0]["alpha_c"], self.i[0]["alpha_c_dot"], self.i[0]["dt"] = alpha_c, 0.0, dt_s

    def _set_inputs(self, y: np.ndarray) -> None:
        for name, value in zip(MEASURED, y):
            self.i[0][name] = value

    def step(self, z: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float]:
        _unpack(z, self.s[0])
        self.s[0]["initialized"] = 1
        self._set_inputs(y)
        control_step(self.p[0], self.veh[0], self.s[0], self.i[0], self.o[0])
        if self.o[0]["fault"] != 0:
            raise RuntimeError(f"the law faulted (code {self.o[0]['fault']}) at the operating point")
        return _pack(self.s[0]), float(self.o[0]["delta_cmd"])

    def settle(self, y: np.ndarray, n: int = 20000) -> np.ndarray:
        """The law's own steady state on constant measurements y."""
        self._set_inputs(y)
        self.s[0]["initialized"] = 0
        for _ in range(n):
            control_step(self.p[0], self.veh[0], self.s[0], self.i[0], self.o[0])
        return _pack(self.s[0])


def _jacobian(fn, x0: np.ndarray, scale: np.ndarray) -> np.ndarray:
    f0 = np.atleast_1d(fn(x0))
    J = np.empty((f0.size, x0.size))
    for k in range(x0.size):
        h = 1e-6 * scale[k]
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h
        xm[k] -= h
        J[:, k] = (np.atleast_1d(fn(xp)) - np.atleast_1d(fn(xm))) / (2 * h)
    return J


def linear_loop(vehicle: VehicleData, params: ParameterSet, chi: float, uncertainty: float,
                rate_hz: float = DEFAULT_RATE_HZ, alpha_deg: float = 5.0, servo_wn_rad_s: float | None = None,
                servo_rate_deg_s: float | None = None, delay_ticks: int = 1, confidence: float = 0.0):
    """(L, closed-loop A) of the sampled loop at one flight condition: L is a python-control
    discrete state-space system from the applied elevator to the law's command, with the
    sign of negative feedback (L = -C P)."""
    import control

    dt = 1.0 / rate_hz
    veh_true = vehicle_record(vehicle, aero_scale=1.0 + uncertainty)
    cfg = setup.plant_config(vehicle, realistic=True, disturbance=False, chi1=1.0,
                             servo_wn_rad_s=servo_wn_rad_s, servo_rate_deg_s=servo_rate_deg_s)
    alpha = math.radians(alpha_deg)
    x0 = np.zeros(N_STATE)
    x0[IV], x0[IALPHA], x0[ITHETA] = vehicle.velocity0_m_s, alpha, alpha
    x0[IDELTA] = trim_point(veh_true, vehicle.velocity0_m_s, alpha, chi)["delta_rad"]
    x0[ICHI1] = x0[ICHI2] = chi
    u0 = x0[IDELTA]
    dx, aux = np.zeros(N_STATE), np.zeros(N_AUX)

    def f(xu: np.ndarray) -> np.ndarray:
        derivatives(xu[:N_STATE], 0.0, xu[N_STATE], chi, chi, veh_true[0], cfg[0], dx, aux)
        return dx.copy()

    scale = np.maximum(np.abs(np.r_[x0, u0]), 1.0)
    J = _jacobian(f, np.r_[x0, u0], scale)
    Ac, Bc = J[:, :N_STATE], J[:, N_STATE:]
    Cp = np.zeros((len(MEASURED), N_STATE))
    for r, name in enumerate(MEASURED):
        Cp[r, _PLANT_INDEX[name]] = 1.0
    plant = control.c2d(control.ss(Ac, Bc, Cp, 0.0), dt, method="zoh")
    # The command computed at tick k acts from tick k + 1 on (delay_ticks of transport).
    delay = control.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0, dt)
    for _ in range(delay_ticks):
        delay = control.series(control.ss([[0.0]], [[1.0]], [[1.0]], [[0.0]], dt), delay)

    law = LawModel(vehicle, params, dt, alpha, confidence)
    y0 = Cp @ x0
    z0 = law.settle(y0)
    zs = np.maximum(np.abs(z0), 1e-3)
    ys = np.maximum(np.abs(y0), 1e-3)
    F_z = _jacobian(lambda z: law.step(z, y0)[0], z0, zs)
    F_y = _jacobian(lambda y: law.step(z0, y)[0], y0, ys)
    G_z = _jacobian(lambda z: law.step(z, y0)[1], z0, zs)
    G_y = _jacobian(lambda y: law.step(z0, y)[1], y0, ys)
    # States the loop never moves (a filter of a switched-off part, e.g. F11's low-pass with
    # FLT_CONF_T = 0): z+ = z and nothing drives them, an eigenvalue at exactly 1 that no input
    # excites. Not part of the loop as it flies; left out.
    still = (np.abs(F_z - np.eye(len(z0))).max(axis=1) < 1e-12) & (np.abs(F_y).max(axis=1) < 1e-12)
    keep = ~still
    F_z, F_y, G_z = F_z[np.ix_(keep, keep)], F_y[keep], G_z[:, keep]
    ctrl = control.ss(F_z, F_y, G_z, G_y, dt)
    open_loop = control.series(delay, plant, ctrl)          # applied -> ... -> command
    L = -open_loop
    closed = control.feedback(open_loop, 1, sign=1)          # the loop as it flies
    return L, closed


def converged_estimate(vehicle: VehicleData, params: ParameterSet, chi: float, uncertainty: float,
                       duration_s: float = 20.0, **kw) -> float:
    """The flight law's effectiveness estimate theta_hat (F9) at the end of a realistic
    flight of ``duration_s`` at this condition: Scenario 2's reference and disturbances,
    uncertainty u, the wings held at chi = 0 (morph off) or driven to chi = 1 at once
    (Ts = 0.5 s; the wing drive's rate limit gets there in 2 s)."""
    from tools.system.offline import RunSpec, run

    over = dict(params.as_dict())
    if chi == 0.0:
        over["MRPH_ENABLE"] = 0.0
    elif chi == 1.0:
        over["MRPH_TS"] = 0.5
    else:
        raise ValueError(f"chi: the converged estimate is flown at chi 0 or 1, got {chi}")
    r = run(RunSpec(scenario=2, case=f"margins chi={chi:g}", controller="fixed-time", uncertainty=uncertainty,
                    realistic=True, duration_s=duration_s, params=over,
                    servo_wn_rad_s=kw.get("servo_wn_rad_s"), servo_rate_deg_s=kw.get("servo_rate_deg_s"),
                    control_rate_hz=kw.get("rate_hz", DEFAULT_RATE_HZ)))
    if r.metrics["lost"]:
        raise RuntimeError(f"the flight for the converged estimate was lost at chi={chi}, u={uncertainty}")
    return float(r.law_state["theta_hat"])


def margins_at(vehicle: VehicleData, params: ParameterSet, chi: float, uncertainty: float,
               **kw) -> tuple[Margins, object]:
    import control

    L, closed = linear_loop(vehicle, params, chi, uncertainty, **kw)
    # On the frequency response (a dense grid up to Nyquist): the state-space route suffers
    # from the loop's near-integrators (speed, pitch attitude) at z = 1.
    nyquist = math.pi / L.dt
    gm, pm, _sm, wg, wp, _ws = control.stability_margins(
        control.frd(L, np.logspace(-1, math.log10(nyquist * 0.999), 4000))
    )
    poles = np.linalg.eigvals(closed.A)
    radius = float(np.max(np.abs(poles)))
    gm_db = 20 * math.log10(gm) if gm and math.isfinite(gm) and gm > 0 else math.inf
    dm_ms = math.radians(pm) / wp * 1e3 if wp and math.isfinite(wp) and wp > 0 else math.inf
    return Margins(chi=chi, uncertainty=uncertainty, gain_margin_db=gm_db, phase_margin_deg=float(pm),
                   delay_margin_ms=dm_ms, crossover_rad_s=float(wp), phase_crossover_rad_s=float(wg),
                   closed_loop_stable=radius < 1.0, spectral_radius=radius), L


def margins_table(controller: str = "fixed-time", overrides: dict | None = None,
                  vehicle: VehicleData | None = None, conditions=CONDITIONS, estimate: str = "nominal", **kw):
    """Margins at every flight condition (chi, u); returns (rows, loops).

    ``estimate``: where the effectiveness estimate theta_hat (F9) is held for the
    linearisation: "nominal", frozen at FLT_EST_INIT (1: the onboard model's g1, what the
    law has before it has learnt anything); "converged", the value a 20 s realistic flight
    at that condition ends with (``converged_estimate``). The probe is an exogenous input and
    is off for the margins (FLT_EST_GAIN = 0 holds theta_hat and switches it off)."""
    vehicle = vehicle or load_vehicle()
    params = ParameterSet.for_variant(controller, {"CTL_MODE": 1.0, **(overrides or {})})
    if estimate not in ("nominal", "converged"):
        raise ValueError(f"estimate: expected 'nominal' or 'converged', got {estimate!r}")
    rows, loops = [], []
    for chi, u in conditions:
        theta = params["FLT_EST_INIT"]
        if estimate == "converged":
            theta = converged_estimate(vehicle, params, chi, u, **kw)
        conf = 1.0 if estimate == "converged" else 0.0      # F11's confidence with it
        held = ParameterSet.for_variant(controller, {**params.as_dict(), "FLT_EST_GAIN": 0.0,
                                                     "FLT_EST_INIT": theta})
        m, L = margins_at(vehicle, held, chi, u, confidence=conf, **kw)
        m.theta_hat = theta
        rows.append(m)
        loops.append(L)
    return rows, loops


def plot(rows: list[Margins], loops: list, path, title: str | None = None) -> None:
    """Bode (magnitude, phase) and Nichols chart of every loop, to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_m, ax_p, ax_n) = plt.subplots(1, 3, figsize=(15, 4.6))
    w = np.logspace(-1, math.log10(math.pi * 1000.0 * 0.999), 600)
    for m, L in zip(rows, loops):
        resp = L(np.exp(1j * w * L.dt))
        mag_db = 20 * np.log10(np.abs(resp).ravel())
        phase = np.degrees(np.unwrap(np.angle(resp).ravel()))
        label = f"chi={m.chi:g}, u={m.uncertainty:+g}, theta_hat={m.theta_hat:.2f}"
        ax_m.semilogx(w, mag_db, label=label)
        ax_p.semilogx(w, phase)
        ax_n.plot(phase, mag_db)
    ax_m.axhline(0, color="k", lw=0.6)
    ax_p.axhline(-180, color="k", lw=0.6)
    ax_m.set(xlabel="rad/s", ylabel="|L| (dB)", title="Loop broken at the elevator command")
    ax_p.set(xlabel="rad/s", ylabel="phase of L (deg)")
    ax_n.plot([-180], [0], "k+", ms=12)
    ax_n.set(xlabel="phase (deg)", ylabel="gain (dB)", title="Nichols", ylim=(-40, 40), xlim=(-540, 0))
    ax_m.legend(fontsize=7)
    for a in (ax_m, ax_p, ax_n):
        a.grid(True, which="both", lw=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
