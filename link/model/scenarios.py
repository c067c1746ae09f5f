"""The scenario table (link/data/scenarios.toml): what each of the paper's runs is.

Shared by both sides: the plant takes the initial state, uncertainty, disturbances and
the right wing's travel limit; the flight software takes the controller and the morph
duration. ``load_scenarios`` checks every field and names it in its error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from link.errors import DataFileError
from link.model.toml_file import load_toml

DEFAULT_SCENARIO_FILE = Path(str(resources.files("link") / "data" / "scenarios.toml"))
CONTROLLERS = ("fixed-time", "finite-time", "backstepping")
D_ALPHA_AMP_RAD_S = 1.0    # Eq. 64: d_alpha = sin(t) rad/s
D_OMEGA_AMP_RAD_S2 = 0.8   # Eq. 65: d_omega = 0.8 cos(t) rad/s^2
DURATION_S = 10.0
STEP_S = 1e-4


@dataclass(frozen=True)
class Case:
    name: str
    alpha0_deg: float
    ts_s: float
    chi1: float  # asymmetry: right-wing extension over left-wing extension (Scenario 5)


@dataclass(frozen=True)
class Scenario:
    id: int
    title: str
    controllers: tuple[str, ...]
    uncertainty: float
    disturbance: bool
    cases: tuple[Case, ...]

    @property
    def uncertainty_signs(self) -> tuple[float, ...]:
        """The uncertainties flown: both signs of a non-zero value."""
        return (self.uncertainty, -self.uncertainty) if self.uncertainty else (0.0,)


def _number(src: str, field: str, value, lo: float, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise DataFileError(src, field, f"expected a finite number, got {value!r}")
    if not lo <= value <= hi:
        raise DataFileError(src, field, f"value {value} outside [{lo}, {hi}]")
    return float(value)


def load_scenarios(path: str | Path | None = None) -> dict[int, Scenario]:
    path = Path(path) if path is not None else DEFAULT_SCENARIO_FILE
    src = path.name
    doc = load_toml(path)
    out: dict[int, Scenario] = {}
    scenarios = doc.get("scenario", [])
    if not isinstance(scenarios, list):
        raise DataFileError(src, "scenario", "expected an array of tables [[scenario]]")
    for i, sc in enumerate(scenarios):
        where = f"scenario[{i}]"
        if not isinstance(sc, dict):
            raise DataFileError(src, where, f"expected a table, got {sc!r}")
        for key in ("id", "title", "controllers", "uncertainty", "disturbance", "cases"):
            if key not in sc:
                raise DataFileError(src, f"{where}.{key}", "field is missing")
        sid = sc["id"]
        if not isinstance(sid, int) or isinstance(sid, bool) or sid in out:
            raise DataFileError(src, f"{where}.id", f"expected a unique integer, got {sid!r}")
        ctrls = sc["controllers"]
        if not isinstance(ctrls, list) or not ctrls or any(c not in CONTROLLERS for c in ctrls):
            raise DataFileError(
                src, f"{where}.controllers", f"expected a list drawn from {list(CONTROLLERS)}"
            )
        if not isinstance(sc["disturbance"], bool):
            raise DataFileError(src, f"{where}.disturbance", "expected true or false")
        cases = []
        if not isinstance(sc["cases"], list):
            raise DataFileError(src, f"{where}.cases", "expected an array of tables")
        for j, c in enumerate(sc["cases"]):
            cw = f"{where}.cases[{j}]"
            if not isinstance(c, dict):
                raise DataFileError(src, cw, f"expected a table, got {c!r}")
            for key in ("name", "alpha0_deg", "ts_s", "chi1"):
                if key not in c:
                    raise DataFileError(src, f"{cw}.{key}", "field is missing")
            cases.append(Case(
                name=str(c["name"]),
                alpha0_deg=_number(src, f"{cw}.alpha0_deg", c["alpha0_deg"], -20.0, 30.0),
                ts_s=_number(src, f"{cw}.ts_s", c["ts_s"], 0.5, 100.0),
                chi1=_number(src, f"{cw}.chi1", c["chi1"], 0.0, 1.0)))
        if not cases:
            raise DataFileError(src, f"{where}.cases", "needs at least one case")
        out[sid] = Scenario(
            id=sid, title=str(sc["title"]), controllers=tuple(ctrls),
            uncertainty=_number(src, f"{where}.uncertainty", sc["uncertainty"], 0.0, 0.9),
            disturbance=sc["disturbance"], cases=tuple(cases))
    if not out:
        raise DataFileError(src, "scenario", "no scenario defined")
    return out


def resolve_case(scenario_id: int, case: str | None) -> tuple[Scenario, Case]:
    """The scenario and one of its cases: by 1-based index or name (default: the first).
    Raises HmwError naming --scenario or --case."""
    from link.errors import HmwError

    scenarios = load_scenarios()
    if scenario_id not in scenarios:
        raise HmwError(f"--scenario: no scenario {scenario_id} (the paper has {sorted(scenarios)})")
    sc = scenarios[scenario_id]
    if case is None:
        return sc, sc.cases[0]
    names = [c.name for c in sc.cases]
    if case.isdigit() and 1 <= int(case) <= len(sc.cases):
        return sc, sc.cases[int(case) - 1]
    if case in names:
        return sc, sc.cases[names.index(case)]
    raise HmwError(
        f"--case: scenario {scenario_id} has cases 1-{len(names)} ({', '.join(names)}), got {case!r}"
    )
