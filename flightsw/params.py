"""The parameter table of the attitude control law (paper Tables 1-2) and the morph settings.

Each parameter is declared once with its default, unit, minimum and maximum; names are at
most 16 characters so that they travel unchanged as MAVLink parameters. ``ParameterSet``
checks every value on load and on every change and refuses NaN, infinities, unknown
names and out-of-range values with the name of the field.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from link.errors import ParameterError


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    unit: str
    minimum: float
    maximum: float
    doc: str


# Variant exponents (paper Section 4): the three controllers differ in r1, r2 only.
VARIANTS = {
    "fixed-time": (5.0 / 9.0, 9.0 / 5.0),
    "finite-time": (5.0 / 9.0, 5.0 / 9.0),
    "backstepping": (1.0, 1.0),
}

PARAMS: tuple[ParamSpec, ...] = (
    # Controller, Table 1 (Eqs. 44-45).
    ParamSpec("CTL_A1", 10.0, "1/s^(1-r1)", 0.0, 1e3, "alpha loop gain a1 on sig(s1)^r1"),
    ParamSpec("CTL_C1", 10.0, "1/s^(1-r2)", 0.0, 1e3, "alpha loop gain c1 on sig(s1)^r2"),
    ParamSpec("CTL_B1", 0.002, "rad/s", 0.0, 10.0, "alpha loop switching gain b1"),
    ParamSpec("CTL_A2", 20.0, "1/s^(1-r1)", 0.0, 1e3, "pitch-rate loop gain a2"),
    ParamSpec("CTL_C2", 20.0, "1/s^(1-r2)", 0.0, 1e3, "pitch-rate loop gain c2"),
    ParamSpec("CTL_B2", 0.002, "rad/s^2", 0.0, 10.0, "pitch-rate loop switching gain b2"),
    ParamSpec("CTL_R1", 5.0 / 9.0, "1", 0.1, 1.0, "exponent r1 (< 1)"),
    ParamSpec("CTL_R2", 9.0 / 5.0, "1", 0.1, 3.0, "exponent r2 (> 1 for fixed time)"),
    ParamSpec("CTL_TAU", 0.08, "s", 1e-3, 10.0, "nonlinear first-order filter constant tau (Eq. 32)"),
    # Observer, Table 2 (Eqs. 38-41).
    ParamSpec("DOB_K1", 4.0, "1", 1e-3, 1e3, "alpha observer kappa1"),
    ParamSpec("DOB_K2", 4.0, "1", 1e-3, 1e3, "alpha observer kappa2"),
    ParamSpec("DOB_EPS1", 0.015, "1", 1e-4, 1.0, "alpha observer error amplification eps1"),
    ParamSpec("DOB_A1", 0.8, "1", 0.5001, 0.9999, "alpha observer exponent a1 in (0.5, 1)"),
    ParamSpec("DOB_B1", 1.4, "1", 1.0001, 1.4999, "alpha observer exponent b1 in (1, 1.5)"),
    ParamSpec("DOB_K3", 4.0, "1", 1e-3, 1e3, "pitch-rate observer kappa3"),
    ParamSpec("DOB_K4", 4.0, "1", 1e-3, 1e3, "pitch-rate observer kappa4"),
    ParamSpec("DOB_EPS2", 0.015, "1", 1e-4, 1.0, "pitch-rate observer eps2"),
    ParamSpec("DOB_A2", 0.8, "1", 0.5001, 0.9999, "pitch-rate observer exponent a2"),
    ParamSpec("DOB_B2", 1.4, "1", 1.0001, 1.4999, "pitch-rate observer exponent b2"),
    # Guards of the law.
    ParamSpec("CTL_G1_MIN", 1.0, "1/s^2", 1e-3, 1e3, "smallest pitch authority g1 the law divides by"),
    # Law selection: the paper's law (Eqs. 32, 38-45 as printed) or the flight law
    # (docs/control.md, "Flight law"): same observers, backstepping and filter, made to fly
    # the vehicle's own actuator.
    ParamSpec("CTL_MODE", 1.0, "enum", 0.0, 1.0, "0: paper law (ideal reproduction); 1: flight law"),
    # Flight law (CTL_MODE = 1). Gains from the bandwidth budget (hmw margins).
    ParamSpec("FLT_K1", 6.0, "rad/s", 0.1, 100.0, "alpha loop: linear gain inside the layer (bandwidth)"),
    ParamSpec("FLT_K2", 12.0, "rad/s", 0.1, 200.0, "pitch-rate loop: linear gain inside the layer"),
    ParamSpec("FLT_L1", 0.01, "rad", 1e-5, 1.0, "alpha loop: layer of the homogeneous terms"),
    ParamSpec("FLT_L2", 0.05, "rad/s", 1e-5, 10.0, "pitch-rate loop: layer of the homogeneous terms"),
    ParamSpec("FLT_WF", 40.0, "rad/s", 1.0, 500.0, "pitch-rate command filter natural frequency"),
    ParamSpec("FLT_Q_MAX", 2.0, "rad/s", 0.05, 10.0, "pitch-rate command magnitude limit"),
    ParamSpec("FLT_QD_MAX", 3.0, "rad/s^2", 0.1, 100.0, "pitch-rate command rate limit"),
    ParamSpec("FLT_WFE", 100.0, "rad/s", 1.0, 1000.0, "elevator command filter natural frequency"),
    ParamSpec("FLT_LEAD", 0.5, "1", 0.0, 2.0, "share of the servo lag and delay the elevator lead cancels"),
    ParamSpec(
        "FLT_OBS_W", 120.0, "rad/s", 1.0, 1000.0, "observers: bandwidth (triple pole inside the layer)"
    ),
    ParamSpec(
        "FLT_OBS_WQ", 0.0, "rad/s", 0.0, 1000.0, "pitch-rate observer: bandwidth (0: FLT_OBS_W)"
    ),
    ParamSpec(
        "FLT_G1_SCALE",
        0.92,
        "1",
        0.2,
        2.0,
        "elevator effectiveness the law designs with, share of the model's",
    ),
    ParamSpec("FLT_LAM1", 4.5, "rad/s", 0.0, 100.0, "alpha loop: decay of what the limits took away"),
    ParamSpec("FLT_LAM2", 6.0, "rad/s", 0.0, 200.0, "pitch-rate loop: decay of what the limits took away"),
    ParamSpec("FLT_EPS_A", 0.002, "rad", 1e-6, 1.0, "alpha observer: layer of the homogeneous terms"),
    ParamSpec("FLT_EPS_W", 0.02, "rad/s", 1e-6, 10.0, "pitch-rate observer: layer of the homogeneous terms"),
    ParamSpec("FLT_RATE_USE", 0.9, "1", 0.1, 1.0, "share of the elevator rate limit the law plans with"),
    # Flight law, F9: online estimate of the elevator effectiveness (docs/control.md).
    ParamSpec(
        "FLT_EST_GAIN",
        1.0,
        "1/s",
        0.0,
        100.0,
        "effectiveness estimator: adaptation gain gamma (0: frozen at FLT_EST_INIT)",
    ),
    ParamSpec(
        "FLT_EST_WH",
        6.0,
        "rad/s",
        1.0,
        200.0,
        "effectiveness estimator: high-pass corner of regressor and target",
    ),
    ParamSpec(
        "FLT_EST_NU",
        2.5e-5,
        "rad^2/s^4",
        1e-8,
        10.0,
        "effectiveness estimator: excitation floor of the normalisation",
    ),
    ParamSpec(
        "FLT_EST_MIN",
        0.5,
        "1",
        0.1,
        1.0,
        "effectiveness estimator: lower projection bound (share of the model's g1)",
    ),
    ParamSpec("FLT_EST_MAX", 1.6, "1", 1.0, 5.0, "effectiveness estimator: upper projection bound"),
    ParamSpec(
        "FLT_EST_HOLD",
        0.5,
        "s",
        0.0,
        10.0,
        "effectiveness estimator: hold after a (re)start (its filters settle)",
    ),
    ParamSpec(
        "FLT_PRB_AMP",
        0.1,
        "deg",
        0.0,
        2.0,
        "effectiveness estimator: probe amplitude on the elevator command",
    ),
    ParamSpec("FLT_PRB_W", 30.0, "rad/s", 1.0, 300.0, "effectiveness estimator: probe frequency"),
    ParamSpec("FLT_EST_INIT", 1.0, "1", 0.1, 5.0, "effectiveness estimate at start (and the frozen value)"),
    # Flight law, F11: the confidence schedule (docs/control.md): before F9 has learnt, the
    # pitch disturbance estimate reaches the command through a low-pass.
    ParamSpec("FLT_CONF_T", 2.0, "s", 0.0, 60.0, "confidence schedule: learning time to full (0: off)"),
    ParamSpec("FLT_CONF_C0", 0.3, "1", 0.0, 1.0, "confidence schedule: share of d_omega_hat passed at start"),
    ParamSpec("FLT_CONF_W", 8.0, "rad/s", 0.5, 1000.0, "confidence schedule: d_omega_hat low-pass at start"),
    # Flight law, F10: the engagement planner (flightsw/engagement_mpc.py, docs/control.md).
    ParamSpec(
        "FLT_MPC", 1.0, "bool", 0.0, 1.0, "engagement planner: 1 on (a QP over the elevator at engagement)"
    ),
    ParamSpec(
        "FLT_MPC_DT", 0.01, "s", 1e-3, 0.1, "engagement planner: period of its solutions (its rate group)"
    ),
    ParamSpec(
        "FLT_MPC_H", 0.02, "s", 2e-3, 0.1, "engagement planner: prediction sample (horizon 25 of them)"
    ),
    ParamSpec("FLT_MPC_Q", 1.0, "1/rad^2", 1e-3, 1e3, "engagement planner: weight on the alpha error"),
    ParamSpec("FLT_MPC_R", 8.0, "1/rad^2", 0.0, 1e3, "engagement planner: weight on command changes"),
    ParamSpec(
        "FLT_MPC_ARHO",
        0.1,
        "1",
        1e-4,
        1e3,
        "engagement planner: first ADMM step of the equilibrated QP (adapted)",
    ),
    ParamSpec(
        "FLT_MPC_ITER", 200.0, "count", 1.0, 500.0, "engagement planner: ADMM iterations per solution (fixed)"
    ),
    ParamSpec(
        "FLT_MPC_LAT", 0.002, "s", 0.0, 0.05,
        "engagement planner: a solution's iterations spread over the ticks of this time (0: one tick)",
    ),
    ParamSpec(
        "FLT_MPC_RLIM", 1.0, "bool", 0.0, 1.0,
        "engagement planner: 1 moves its command at most at the command filter's rate",
    ),
    ParamSpec("FLT_MPC_EON", 0.035, "rad", 1e-3, 1.0, "engagement planner: alpha error that engages it"),
    ParamSpec(
        "FLT_MPC_EOFF", 0.01, "rad", 1e-4, 1.0, "engagement planner: error bound below which it hands over"
    ),
    ParamSpec("FLT_MPC_TMIN", 0.2, "s", 0.0, 10.0, "engagement planner: least time engaged"),
    ParamSpec(
        "FLT_MPC_AUTH", 0.9, "1", 0.1, 1.0, "engagement planner: share of travel and rate it plans with"
    ),
    ParamSpec(
        "FLT_MPC_GATE", 0.04, "rad", 0.0, 1.0,
        "engagement planner: engage only when the law's predicted excursion exceeds it (0: always)",
    ),
    ParamSpec(
        "FLT_MPC_SPRD", 0.5, "1", 0.0, 0.6,
        "engagement planner: +- share of the pitching moment its models span (0: one model)",
    ),
    ParamSpec(
        "FLT_MPC_RWMX", 4.0, "rad/s^3", 0.0, 1e3,
        "engagement planner: bound on the pitch disturbance's rate it extrapolates",
    ),
    ParamSpec(
        "FLT_MPC_NARW", 3.0, "s", 0.1, 100.0,
        "engagement planner: time after a (re)start over which the model spread narrows to 0",
    ),
    ParamSpec(
        "FLT_DELAY_TK", 1.0, "ticks", 0.0, 4.0, "transport delay of the elevator command, in control ticks"
    ),
    # Morph manager.
    ParamSpec("MRPH_TS", 8.0, "s", 0.5, 100.0, "morph duration Ts of chi = t / Ts"),
    ParamSpec("MRPH_ENABLE", 1.0, "bool", 0.0, 1.0, "1: run the morph schedule; 0: hold the wings"),
)
SPECS = {p.name: p for p in PARAMS}
INTEGER_UNITS = ("enum", "bool", "ticks", "count")
assert all(len(p.name) <= 16 for p in PARAMS)


class ParameterSet:
    """Checked values of the parameter table; ``set`` refuses bad values by name."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self._values = {p.name: p.default for p in PARAMS}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def check(self, name: str, value: float) -> float:
        spec = SPECS.get(name)
        if spec is None:
            raise ParameterError(name, "unknown parameter")
        try:
            value = float(value)
        except (TypeError, ValueError):
            raise ParameterError(name, f"expected a number, got {value!r}") from None
        if not math.isfinite(value):
            raise ParameterError(name, f"value {value} is not finite")
        if not spec.minimum <= value <= spec.maximum:
            raise ParameterError(name, f"value {value} {spec.unit} outside [{spec.minimum}, {spec.maximum}]")
        if spec.unit in INTEGER_UNITS and value != int(value):
            raise ParameterError(name, f"value {value} is not a whole number ({spec.unit})")
        return value

    def set(self, name: str, value: float) -> None:
        self._values[name] = self.check(name, value)

    def __getitem__(self, name: str) -> float:
        return self._values[name]

    def as_dict(self) -> dict[str, float]:
        return dict(self._values)

    @classmethod
    def for_variant(cls, variant: str, overrides: dict[str, float] | None = None) -> "ParameterSet":
        if variant not in VARIANTS:
            raise ParameterError(
                "controller", f"unknown variant {variant!r}; expected one of {sorted(VARIANTS)}"
            )
        r1, r2 = VARIANTS[variant]
        merged = {"CTL_R1": r1, "CTL_R2": r2}
        merged.update(overrides or {})
        return cls(merged)


# The record the compiled law reads (flightsw.laws).
LAW_PARAMS_DTYPE = np.dtype([
    ("a1", "f8"), ("c1", "f8"), ("b1", "f8"), ("a2", "f8"), ("c2", "f8"), ("b2", "f8"),
    ("r1", "f8"), ("r2", "f8"), ("tau", "f8"),
    ("k1", "f8"), ("k2", "f8"), ("eps1", "f8"), ("a1o", "f8"), ("b1o", "f8"),
    ("k3", "f8"), ("k4", "f8"), ("eps2", "f8"), ("a2o", "f8"), ("b2o", "f8"),
    ("g1_min", "f8"), ("delta_limit", "f8"),
    ("mode", "i8"), ("k1f", "f8"), ("k2f", "f8"), ("l1f", "f8"), ("l2f", "f8"), ("wf", "f8"),
    ("q_max", "f8"), ("qd_max", "f8"), ("obs_w", "f8"), ("obs_wq", "f8"), ("eps_a", "f8"), ("eps_w", "f8"),
    ("delay_ticks", "i8"),
    # The onboard actuator model (nominal elevator servo of the vehicle file).
    ("srv_wn", "f8"), ("srv_zeta", "f8"), ("srv_rate", "f8"), ("srv_limit", "f8"),
    ("wfe", "f8"), ("lead", "f8"), ("g1_scale", "f8"), ("lam1", "f8"), ("lam2", "f8"),
    ("est_gain", "f8"), ("est_wh", "f8"), ("est_nu", "f8"), ("est_min", "f8"), ("est_max", "f8"),
    ("est_init", "f8"), ("prb_amp", "f8"), ("prb_w", "f8"), ("est_hold", "f8"),
    ("conf_t", "f8"), ("conf_w", "f8"), ("conf_c0", "f8"),
    ("mpc_enable", "i8"), ("mpc_dt", "f8"), ("mpc_h", "f8"), ("mpc_q", "f8"), ("mpc_rho", "f8"),
    ("mpc_admm_rho", "f8"), ("mpc_iter", "i8"), ("mpc_eon", "f8"), ("mpc_eoff", "f8"), ("mpc_tmin", "f8"),
    ("mpc_auth", "f8"), ("mpc_gate", "f8"), ("mpc_spread", "f8"), ("mpc_narrow", "f8"), ("mpc_rwmax", "f8"),
    ("mpc_lat", "f8"), ("mpc_rate_limited", "i8"),
])

_RECORD_MAP = {
    "a1": "CTL_A1",
    "c1": "CTL_C1",
    "b1": "CTL_B1",
    "a2": "CTL_A2",
    "c2": "CTL_C2",
    "b2": "CTL_B2",
    "r1": "CTL_R1",
    "r2": "CTL_R2",
    "tau": "CTL_TAU",
    "k1": "DOB_K1",
    "k2": "DOB_K2",
    "eps1": "DOB_EPS1",
    "a1o": "DOB_A1",
    "b1o": "DOB_B1",
    "k3": "DOB_K3",
    "k4": "DOB_K4",
    "eps2": "DOB_EPS2",
    "a2o": "DOB_A2",
    "b2o": "DOB_B2",
    "g1_min": "CTL_G1_MIN",
    "k1f": "FLT_K1",
    "k2f": "FLT_K2",
    "l1f": "FLT_L1",
    "l2f": "FLT_L2",
    "wf": "FLT_WF",
    "q_max": "FLT_Q_MAX",
    "qd_max": "FLT_QD_MAX",
    "obs_w": "FLT_OBS_W",
    "eps_a": "FLT_EPS_A",
    "eps_w": "FLT_EPS_W",
    "wfe": "FLT_WFE",
    "lead": "FLT_LEAD",
    "g1_scale": "FLT_G1_SCALE",
    "lam1": "FLT_LAM1",
    "lam2": "FLT_LAM2",
    "est_gain": "FLT_EST_GAIN",
    "est_wh": "FLT_EST_WH",
    "est_nu": "FLT_EST_NU",
    "est_min": "FLT_EST_MIN",
    "est_max": "FLT_EST_MAX",
    "est_init": "FLT_EST_INIT",
    "prb_w": "FLT_PRB_W",
    "est_hold": "FLT_EST_HOLD",
    "conf_t": "FLT_CONF_T",
    "conf_w": "FLT_CONF_W",
    "conf_c0": "FLT_CONF_C0",
    "mpc_dt": "FLT_MPC_DT",
    "mpc_h": "FLT_MPC_H",
    "mpc_q": "FLT_MPC_Q",
    "mpc_rho": "FLT_MPC_R",
    "mpc_admm_rho": "FLT_MPC_ARHO",
    "mpc_eon": "FLT_MPC_EON",
    "mpc_eoff": "FLT_MPC_EOFF",
    "mpc_tmin": "FLT_MPC_TMIN",
    "mpc_auth": "FLT_MPC_AUTH",
    "mpc_gate": "FLT_MPC_GATE",
    "mpc_spread": "FLT_MPC_SPRD",
    "mpc_narrow": "FLT_MPC_NARW",
    "mpc_rwmax": "FLT_MPC_RWMX",
    "mpc_lat": "FLT_MPC_LAT",
}
LAW_MODES = {"paper": 0, "flight": 1}


def write_law_record(
    params: ParameterSet, rec: np.ndarray, vehicle, command_limit_rad: float | None = None
) -> None:
    """Copy the law's parameters and the onboard actuator model (``vehicle``: the nominal
    ``link.model.vehicle.VehicleData``) into the law's (preallocated) record, in SI units.
    The elevator's travel has one source, the vehicle file (``elevator.limit_deg``): the
    servo model's travel (``srv_limit``) and the limit every command is clamped at
    (``delta_limit``, ``flightsw.laws.limit_command``). ``command_limit_rad`` lifts the
    paper law's clamp for the ideal reproduction only (no actuator there, as in the paper)."""
    r = rec[0]
    for field, name in _RECORD_MAP.items():
        r[field] = params[name]
    r["mode"] = int(params["CTL_MODE"])
    r["delay_ticks"] = int(round(params["FLT_DELAY_TK"]))
    r["mpc_enable"] = int(params["FLT_MPC"])
    r["obs_wq"] = params["FLT_OBS_WQ"] if params["FLT_OBS_WQ"] > 0.0 else params["FLT_OBS_W"]
    r["mpc_iter"] = int(params["FLT_MPC_ITER"])
    r["mpc_rate_limited"] = int(params["FLT_MPC_RLIM"])
    r["prb_amp"] = math.radians(params["FLT_PRB_AMP"])
    r["srv_wn"] = vehicle.elevator_wn_rad_s
    r["srv_zeta"] = vehicle.elevator_zeta
    r["srv_rate"] = params["FLT_RATE_USE"] * vehicle.elevator_rate_limit_rad_s
    r["srv_limit"] = vehicle.elevator_limit_rad
    r["delta_limit"] = vehicle.elevator_limit_rad if command_limit_rad is None else command_limit_rad

