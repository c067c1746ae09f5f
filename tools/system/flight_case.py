"""What is flown: one record for every way a flight is flown.

A ``FlightCase`` says which scenario and case, which controller and law with which
parameter overrides, which servo, which dispersions, which seed, at which control rate and
for how long. The offline loop (``run_spec``: a ``tools.system.offline.RunSpec``), a
campaign's draw, `hmw bound`, `hmw run` (``tools.system.flight.FlightSpec.of``: the case and how it
is flown, from which each node's settings record is derived) and a re-flown campaign run
(``campaign_run``: the case of run N, read back from the campaign's runs.parquet) all start
from it, so re-flying run 139 as three processes is a lookup, not a translation.

Defaults are the node records' (link.runtime.settings, flightsw.settings,
plant_sim.settings), written there once. ``dispersion`` holds a campaign run's draws with
the names of tools.analysis.campaign.DISPERSIONS (each one absent flies the scenario as
written); ``provenance`` the campaign and run it came from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from flightsw.settings import FswSettings
from link.errors import HmwError
from link.runtime.settings import NodeSettings
from plant_sim.settings import PlantSettings
from plant_sim.setup import DISPERSION_FIELDS

# The draws the plant applies, by name (plant_sim.setup.DISPERSION_FIELDS), and those that
# take the place of the scenario case's own initial alpha, morph duration and right-wing travel.
CASE_DRAWS = ("alpha0_deg", "ts_s", "chi1")


@dataclass
class FlightCase:
    scenario: int = NodeSettings.scenario
    case: str | None = NodeSettings.case           # 1-based index or name; None: the first
    controller: str = FswSettings.controller
    uncertainty: float | None = None               # None: the scenario's positive value
    law: str | None = None                         # None: paper ideal, flight realistic and in flight
    params: dict = field(default_factory=dict)     # law parameter overrides (flightsw.params names)
    servo_wn_rad_s: float | None = None            # None: the vehicle file's servo
    servo_rate_deg_s: float | None = None
    dispersion: dict = field(default_factory=dict)
    seed: int = PlantSettings.seed
    rate_hz: float = NodeSettings.rate_hz
    duration_s: float = NodeSettings.duration_s
    provenance: dict | None = None                 # {"campaign": DIR, "run": N}

    # --- the offline loop -----------------------------------------------------------------
    def run_spec(self, realistic: bool = True, scenarios: dict | None = None, **extra):
        """The offline loop's record (tools.system.offline.RunSpec) of this case; ``scenarios``
        a table of link.model.scenarios.load_scenarios (default: the project's file)."""
        from link.model.scenarios import resolve_case
        from tools.system.offline import RunSpec

        if scenarios is None:
            sc, case = resolve_case(self.scenario, self.case)
        else:
            sc = scenarios[self.scenario]
            case = next(c for c in sc.cases if c.name == self.case) if self.case else sc.cases[0]
        d = self.dispersion
        aero = (1 + d["aero_lift"], 1 + d["aero_drag"], 1 + d["aero_moment"]) if "aero_lift" in d else None
        plant = {k: d[k] for k in ("d_alpha_scale", "d_omega_scale", "d_phase_rad", "noise_scale",
                                   "alpha_bias_deg", "omega_bias_deg_s", "delta_limit_deg") if k in d}
        return RunSpec(scenario=self.scenario, case=case.name if self.provenance is None else
                       f"run {self.provenance['run']}", controller=self.controller,
                       uncertainty=sc.uncertainty if self.uncertainty is None else self.uncertainty,
                       alpha0_deg=d.get("alpha0_deg", case.alpha0_deg), ts_s=d.get("ts_s", case.ts_s),
                       chi1=d.get("chi1", case.chi1), disturbance=sc.disturbance, realistic=realistic,
                       duration_s=self.duration_s, control_rate_hz=self.rate_hz, seed=self.seed,
                       servo_wn_rad_s=self.servo_wn_rad_s, servo_rate_deg_s=self.servo_rate_deg_s,
                       params=dict(self.params), aero_scales=aero, law=self.law, **plant, **extra)

    # --- a campaign's runs ----------------------------------------------------------------
    @classmethod
    def campaign_run(cls, campaign: str | Path, run: int | None) -> FlightCase:
        """Run ``run`` of the campaign in folder ``campaign``, from its runs.parquet; HmwError
        naming --campaign or --run when there is no such campaign or run."""
        import pyarrow.parquet as pq

        if run is None:
            raise HmwError("--run: give the run's index with --campaign")
        path = Path(campaign) / "runs.parquet"
        if not path.exists():
            raise HmwError(f"--campaign: no runs.parquet in {campaign}")
        rows = [r for r in pq.read_table(path).to_pylist() if r["run"] == run]
        if not rows:
            raise HmwError(f"--run: no run {run} in {path}")
        r = rows[0]
        return cls(controller=r["controller"], uncertainty=0.0, law=r.get("law"),
                   params=json.loads(r.get("params") or "{}"), servo_wn_rad_s=r["servo_wn_rad_s"],
                   servo_rate_deg_s=r["servo_rate_deg_s"],
                   dispersion={k: r[k] for k in (*DISPERSION_FIELDS, *CASE_DRAWS)},
                   seed=r["seed"], rate_hz=r["control_rate_hz"], duration_s=r["duration_s"],
                   provenance={"campaign": str(campaign), "run": run})
