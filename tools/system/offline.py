"""One offline run: set up the records of plant and law for a scenario case, fly it in the
compiled closed loop, and compute the metrics of the paper's claims."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from flightsw.laws import LAW_INPUTS_DTYPE, LAW_OUTPUTS_DTYPE, LAW_STATE_DTYPE
from flightsw.params import LAW_MODES, LAW_PARAMS_DTYPE, ParameterSet, write_law_record
from link.model.scenarios import DURATION_S, STEP_S
from link.model.vehicle import VehicleData, load_vehicle, vehicle_record
from link.wire.protocol import DEFAULT_RATE_HZ
from plant_sim import setup
from plant_sim.dynamics import IDELTA
from plant_sim.sensors import seed_noise, sensor_record
from plant_sim.settings import PlantSettings
from tools.system import closed_loop as cl
from tools.system import schema as ls
from tools.system.metrics import compute_metrics

CONTROL_RATE_REALISTIC_HZ = DEFAULT_RATE_HZ
LOG_RATE_HZ = DEFAULT_RATE_HZ
IDEAL_DELTA_LIMIT_DEG = 1e4   # the ideal loop's paper law is not limited, as in the paper


@dataclass(frozen=True)
class RunSpec:
    """Everything that defines one run; the same spec always gives the same result."""

    scenario: int
    case: str
    controller: str
    uncertainty: float
    alpha0_deg: float = 5.0
    ts_s: float = 8.0
    chi1: float = 1.0
    disturbance: bool = True
    realistic: bool = False
    duration_s: float = DURATION_S
    step_s: float = STEP_S
    control_rate_hz: float = CONTROL_RATE_REALISTIC_HZ
    seed: int = PlantSettings.seed
    servo_wn_rad_s: float | None = None       # realistic: override the vehicle's servo
    servo_rate_deg_s: float | None = None
    params: dict = field(default_factory=dict)  # parameter overrides (flightsw.params names)
    # Dispersions (tools.analysis.campaign); the defaults fly the paper's scenario as written.
    aero_scales: tuple | None = None          # (lift, drag, moment) factors, instead of 1 + uncertainty
    d_alpha_scale: float = 1.0                # on the amplitude of Eq. 64
    d_omega_scale: float = 1.0                # on the amplitude of Eq. 65
    d_phase_rad: float = 0.0
    noise_scale: float = 1.0                  # realistic sensor noise
    alpha_bias_deg: float = 0.0
    omega_bias_deg_s: float = 0.0
    delta_limit_deg: float | None = None      # realistic: elevator travel, instead of the vehicle's
    law: str | None = None                    # "paper" or "flight"; default: paper ideal, flight realistic


@dataclass
class RunResult:
    spec: RunSpec
    metrics: dict
    log: np.ndarray          # (rows, N_LOG) at LOG_RATE_HZ
    steps_flown: int
    wall_s: float
    params: dict
    law_state: np.ndarray | None = None   # the law's state record at the end of the run

    def to_json(self) -> dict:
        return {"case": self.spec.case, "controller": self.spec.controller, "law": law_of(self.spec),
                "uncertainty": self.spec.uncertainty, "params": self.params,
                "inputs": {k: v for k, v in asdict(self.spec).items() if k != "params"},
                "metrics": self.metrics}


def plant_config(veh: VehicleData, spec: RunSpec) -> np.ndarray:
    cfg = setup.plant_config(veh, spec.realistic, spec.disturbance, spec.chi1,
                             spec.servo_wn_rad_s, spec.servo_rate_deg_s)
    setup.disperse_plant(cfg, dispersion_of(spec))
    return cfg


def dispersion_of(spec: RunSpec) -> dict:
    """The spec's dispersions as plant_sim.setup.apply_dispersion takes them."""
    d = {k: getattr(spec, k) for k in ("d_alpha_scale", "d_omega_scale", "d_phase_rad", "noise_scale",
                                       "alpha_bias_deg", "omega_bias_deg_s", "delta_limit_deg")}
    if spec.aero_scales is not None:
        d.update(aero_lift=spec.aero_scales[0] - 1, aero_drag=spec.aero_scales[1] - 1,
                 aero_moment=spec.aero_scales[2] - 1)
    return d


def law_of(spec: RunSpec) -> str:
    """The law a run flies: the spec's, else the paper's in the ideal loop (the
    reproduction) and the flight law in the realistic one."""
    return spec.law or ("flight" if spec.realistic else "paper")


def law_parameters(spec: RunSpec) -> ParameterSet:
    overrides = {"MRPH_TS": spec.ts_s, "CTL_MODE": LAW_MODES[law_of(spec)]}
    overrides.update(spec.params)
    return ParameterSet.for_variant(spec.controller, overrides)


def run(spec: RunSpec, veh: VehicleData | None = None) -> RunResult:
    veh = veh or load_vehicle()
    veh_nom = vehicle_record(veh)
    veh_true = vehicle_record(veh, aero_scale=spec.aero_scales or 1.0 + spec.uncertainty)
    params = law_parameters(spec)
    law_p = np.zeros(1, dtype=LAW_PARAMS_DTYPE)
    write_law_record(params, law_p, veh, None if spec.realistic else math.radians(IDEAL_DELTA_LIMIT_DEG))
    law_s = np.zeros(1, dtype=LAW_STATE_DTYPE)
    law_in = np.zeros(1, dtype=LAW_INPUTS_DTYPE)
    law_out = np.zeros(1, dtype=LAW_OUTPUTS_DTYPE)
    x = setup.initial_state(veh, veh_nom, spec.alpha0_deg)
    law_s[0]["last_good_delta"] = x[IDELTA]
    cfg = plant_config(veh, spec)
    sens = sensor_record(spec.realistic, control_rate_hz=spec.control_rate_hz)
    setup.disperse_sensors(sens, dispersion_of(spec))
    n_steps = int(round(spec.duration_s / spec.step_s))
    ctrl_div = max(1, int(round(1.0 / (spec.control_rate_hz * spec.step_s)))) if spec.realistic else 1
    log_div = max(1, int(round(1.0 / (LOG_RATE_HZ * spec.step_s))))
    log = np.full((n_steps // log_div + 1, ls.N_LOG), np.nan)
    seed_noise(spec.seed)
    t0 = time.perf_counter()
    flown = cl.simulate(x, spec.step_s, n_steps, ctrl_div, 1 if spec.realistic else 0,
                        law_p[0], law_s[0], law_in[0], law_out[0], veh_nom[0], veh_true[0],
                        cfg[0], sens[0], params["MRPH_TS"], int(params["MRPH_ENABLE"]),
                        log, log_div)
    wall = time.perf_counter() - t0
    rows = int(np.count_nonzero(np.isfinite(log[:, ls.L_T])))
    log = log[:rows]
    metrics = compute_metrics(log, lost=flown < n_steps, duration_s=spec.duration_s,
                              rate_limit_rad_s=float(cfg[0]["delta_rate_limit"]) if spec.realistic else None)
    return RunResult(spec=spec, metrics=metrics, log=log, steps_flown=flown, wall_s=wall,
                     params=params.as_dict(), law_state=law_s[0].copy())


def warm_up() -> None:
    """Compile (or load from cache) the closed loop before timing or forking workers."""
    run(RunSpec(scenario=0, case="warm-up", controller="fixed-time", uncertainty=0.0,
                duration_s=0.01))
    run(RunSpec(scenario=0, case="warm-up", controller="fixed-time", uncertainty=0.0,
                duration_s=0.01, realistic=True))
