"""`hmw reproduce`: every case of the paper's scenarios, in parallel worker processes,
with results.json, the figures and a report."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from link.model.scenarios import load_scenarios
from tools.analysis.claims import evaluate_claims
from tools.analysis.figures import make_figures
from tools.progress import progress_bar
from tools.system.flight_case import FlightCase
from tools.system.offline import RunSpec, law_of, run, warm_up

METRIC_COLUMNS = ("rms_err_deg", "max_abs_err_deg", "settle_s", "elev_tv_deg_per_s",
                  "max_abs_elev_deg", "dhat_alpha_rel_rms", "dhat_omega_rel_rms")


def build_specs(scenario_ids: list[int], realistic: bool, duration_s: float | None = None,
                scenario_file: str | None = None, servo: dict | None = None) -> list[RunSpec]:
    table = load_scenarios(scenario_file)
    specs = []
    for sid in scenario_ids:
        sc = table[sid]
        for case in sc.cases:
            for controller in sc.controllers:
                for u in sc.uncertainty_signs:
                    fc = FlightCase(scenario=sid, case=case.name, controller=controller, uncertainty=u,
                                    **(servo or {}))
                    if duration_s:
                        fc.duration_s = duration_s
                    specs.append(fc.run_spec(realistic, scenarios=table))
    return specs


def _run_one(spec: RunSpec):
    result = run(spec)
    return spec, result.to_json(), result.log.astype(np.float32), result.wall_s


def run_all(specs: list[RunSpec], jobs: int, progress: bool = True):
    """Fly every spec; returns (scenarios dict for results.json, logs by key, wall seconds)."""
    warm_up()   # compile once in the parent; forked workers inherit the machine code
    scenarios: dict[str, list[dict]] = {}
    logs: dict[str, np.ndarray] = {}
    t0 = time.perf_counter()
    bar = progress_bar(total=len(specs), desc="runs", unit="run", quiet=not progress)
    done: list = [None] * len(specs)
    if jobs <= 1:
        for i, spec in enumerate(specs):
            done[i] = _run_one(spec)
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("fork")) as pool:
            futures = {pool.submit(_run_one, s): i for i, s in enumerate(specs)}
            for fut in as_completed(futures):
                done[futures[fut]] = fut.result()
                bar.update()
    bar.close()
    wall = time.perf_counter() - t0
    for spec, entry, log, run_wall in done:
        key = f"S{spec.scenario}/{spec.case}/{spec.controller}/{spec.uncertainty:+g}"
        entry["key"] = key
        entry["wall_s"] = round(run_wall, 4)
        scenarios.setdefault(str(spec.scenario), []).append(entry)
        logs[key] = log
    return scenarios, logs, wall


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return str(v)
    return f"{v:.4g}"


def write_report(path: Path, results: dict, figures: list[Path] = ()) -> None:
    """report.md: the claims, every run's metrics, and the figures written (none: said so)."""
    lines = [
        f"# Reproduction of Fang et al. 2024 ({'realistic' if results['realistic'] else 'ideal'}, "
        f"{results['law']} law)",
        "",
        f"Simulation wall time {results['wall_s']:.2f} s for {results['runs']} runs "
        f"({results['jobs']} worker processes).",
        "",
        "## Claims",
        "",
    ]
    for name, c in results["claims"].items():
        lines.append(f"- **{name}: {'holds' if c['holds'] else 'does not hold'}.** {c['evidence']}")
    lines += ["", "## Runs", "",
              "| scenario | case | controller | u | lost | " + " | ".join(METRIC_COLUMNS) + " |",
              "|---" * (5 + len(METRIC_COLUMNS)) + "|"]
    for sid, runs in results["scenarios"].items():
        for r in runs:
            m = r["metrics"]
            lines.append(f"| {sid} | {r['case']} | {r['controller']} | {r['uncertainty']:+g} | {m['lost']} | "
                         + " | ".join(_cell(m.get(k)) for k in METRIC_COLUMNS) + " |")
    names = [f"`figures/{p.name}`" for p in figures]
    lines += [
        "",
        f"Figures ({len(names)}): " + ", ".join(names) + "." if names else "No figures written.",
        "",
    ]
    path.write_text("\n".join(lines))


def reproduce(scenario_ids: list[int], realistic: bool, out_dir: Path, jobs: int,
              progress: bool = True, duration_s: float | None = None, figures: bool = True,
              servo: dict | None = None) -> dict:
    t_start = time.perf_counter()
    specs = build_specs(scenario_ids, realistic, duration_s, servo=servo)
    scenarios, logs, wall = run_all(specs, jobs, progress)
    laws = sorted({law_of(s) for s in specs})
    results = {"schema": 1, "realistic": realistic, "law": laws[0] if len(laws) == 1 else laws,
               "wall_s": round(wall, 3), "runs": len(specs),
               "jobs": jobs, "scenarios": scenarios, "claims": evaluate_claims(scenarios)}
    out_dir.mkdir(parents=True, exist_ok=True)
    written = make_figures(out_dir / "figures", scenarios, logs) if figures else []
    results["figures"] = [f"figures/{p.name}" for p in written]
    results["total_wall_s"] = round(time.perf_counter() - t_start, 3)
    (out_dir / "results.json").write_text(json.dumps(results, indent=1))
    write_report(out_dir / "report.md", results, written)
    return results


def default_jobs() -> int:
    return max(1, len(os.sched_getaffinity(0)))
