"""`hmw campaign`: Monte Carlo dispersion campaigns of the offline realistic loop on Dask.

Run i's dispersion is drawn from numpy's generator seeded with (seed, i) alone, and its
sensor noise from a seed derived from the same pair, so a campaign gives identical
per-run results on 1 worker, on 2, or on a cluster. Work goes out in batches of runs
(one Dask task each) and results stream back as batches finish; a run that raises is
recorded with its inputs and the reason, never lost.

Dispersions (defaults; a TOML `--config` file may override any `[dispersion.NAME]`
table with `low`/`high` (uniform), `choices` (uniform among them) or `value` (fixed)):

| name | distribution | default |
|---|---|---|
| aero_lift, aero_drag, aero_moment | uniform factor 1 + u per coefficient group | u in [-0.4, 0.4] |
| d_alpha_scale, d_omega_scale | uniform, on the amplitudes of Eqs. 64-65 | [0.5, 1.5] |
| d_phase_rad | uniform | [0, 2 pi) |
| alpha0_deg | uniform | [0, 10] |
| ts_s | uniform (morph duration) | [3, 10] |
| chi1 | uniform (right wing's travel, asymmetry) | [0.6, 1.0] |
| noise_scale | uniform, on the sensors' noise | [0.5, 2.0] |
| alpha_bias_deg, omega_bias_deg_s | uniform | [-0.02, 0.02], [-0.02, 0.02] |
| servo_rate_deg_s | uniform (elevator rate limit) | [70, 90], about the vehicle file's 80 |
| servo_wn_rad_s | uniform (elevator servo natural frequency) | [70, 90], about the vehicle file's 80 |
| delta_limit_deg | uniform (elevator travel) | [15, 20] |
| control_rate_hz | choice | 500, 1000, 2000 |

Runs fly the flight law (docs/control.md), whose onboard servo model stays the vehicle
file's nominal one whatever the dispersed servo does.
"""

from __future__ import annotations

import asyncio
import json
import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from link.errors import DataFileError, HmwError
from link.model.scenarios import D_ALPHA_AMP_RAD_S
from link.model.toml_file import load_toml
from tools.system.flight_case import FlightCase
from tools.system.offline import RunSpec, run

DISPERSIONS: dict[str, dict] = {
    "aero_lift": {"low": -0.4, "high": 0.4},
    "aero_drag": {"low": -0.4, "high": 0.4},
    "aero_moment": {"low": -0.4, "high": 0.4},
    "d_alpha_scale": {"low": 0.5, "high": 1.5},
    "d_omega_scale": {"low": 0.5, "high": 1.5},
    "d_phase_rad": {"low": 0.0, "high": 2 * math.pi},
    "alpha0_deg": {"low": 0.0, "high": 10.0},
    "ts_s": {"low": 3.0, "high": 10.0},
    "chi1": {"low": 0.6, "high": 1.0},
    "noise_scale": {"low": 0.5, "high": 2.0},
    "alpha_bias_deg": {"low": -0.02, "high": 0.02},
    "omega_bias_deg_s": {"low": -0.02, "high": 0.02},
    "servo_rate_deg_s": {"low": 70.0, "high": 90.0},
    "servo_wn_rad_s": {"low": 70.0, "high": 90.0},
    "delta_limit_deg": {"low": 15.0, "high": 20.0},
    "control_rate_hz": {"choices": [500.0, 1000.0, 2000.0]},
}
METRICS = ("rms_err_deg", "max_abs_err_deg", "max_abs_err_late_deg", "settle_s", "elev_tv_deg_per_s",
           "max_abs_elev_deg", "rate_limit_frac", "dhat_alpha_rel_rms", "dhat_omega_rel_rms", "lost")


def d_alpha_at_start(row: dict) -> float:
    """|d_alpha(0)| (rad/s, Eq. 64 with the run's amplitude and phase): the disturbance the
    law meets at engagement, before its observer has seen any of it."""
    return abs(row["d_alpha_scale"] * D_ALPHA_AMP_RAD_S * math.sin(row["d_phase_rad"]))


def load_config(path: Path | None) -> dict[str, dict]:
    """The dispersion table, with a TOML file's overrides checked field by field."""
    table = {k: dict(v) for k, v in DISPERSIONS.items()}
    if path is None:
        return table
    doc = load_toml(path, schema=None)
    for name, d in doc.get("dispersion", {}).items():
        where = f"dispersion.{name}"
        if name not in table:
            raise DataFileError(
                Path(path).name, where, f"unknown dispersion; expected one of {sorted(table)}"
            )
        if not isinstance(d, dict) or not ({"low", "high"} == set(d) or set(d) in ({"choices"}, {"value"})):
            raise DataFileError(Path(path).name, where, "expected low and high, or choices, or value")
        nums = (
            [d[k] for k in ("low", "high") if k in d]
            + list(d.get("choices", []))
            + ([d["value"]] if "value" in d else [])
        )
        if not nums or any(
            isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) for x in nums
        ):
            raise DataFileError(Path(path).name, where, "expected finite numbers")
        if "low" in d and d["low"] > d["high"]:
            raise DataFileError(Path(path).name, f"{where}.low", f"{d['low']} is above high {d['high']}")
        table[name] = d
    return table


def _draw(rng: np.random.Generator, d: dict) -> float:
    if "value" in d:
        return float(d["value"])
    if "choices" in d:
        return float(d["choices"][int(rng.integers(len(d["choices"])))])
    return float(rng.uniform(d["low"], d["high"]))


def flight_case(table: dict, seed: int, i: int, controller: str, duration_s: float,
                params: dict | None = None) -> FlightCase:
    """Run i of the campaign: depends only on (seed, i), the table and the law's parameter
    overrides. Scenario 2 (disturbances on) with its case replaced by the draws, the
    aerodynamic uncertainty by the drawn coefficient factors."""
    rng = np.random.default_rng([seed, i])
    x = {name: _draw(rng, table[name]) for name in DISPERSIONS}      # fixed order
    own = ("control_rate_hz", "servo_wn_rad_s", "servo_rate_deg_s")
    return FlightCase(scenario=2, controller=controller, uncertainty=0.0, params=dict(params or {}),
                      servo_wn_rad_s=x["servo_wn_rad_s"], servo_rate_deg_s=x["servo_rate_deg_s"],
                      dispersion={k: v for k, v in x.items() if k not in own},
                      seed=(seed * 1_000_003 + i) % (2**31 - 1), rate_hz=x["control_rate_hz"],
                      duration_s=duration_s, provenance={"run": i})


def draw(table: dict, seed: int, i: int, controller: str, duration_s: float,
         params: dict | None = None) -> RunSpec:
    """The offline loop's record of run i (``flight_case``)."""
    return flight_case(table, seed, i, controller, duration_s, params).run_spec(realistic=True)


def inputs_of(spec: RunSpec) -> dict:
    d = asdict(spec)
    lift, drag, moment = d.pop("aero_scales")
    d["params"] = json.dumps(d.pop("params"), sort_keys=True)     # the law's overrides, as text
    for k in ("scenario", "case", "uncertainty", "realistic", "disturbance", "step_s"):
        d.pop(k)
    return {**d, "aero_lift": lift - 1, "aero_drag": drag - 1, "aero_moment": moment - 1}


def run_batch(batch: list[tuple[int, RunSpec]]) -> list[dict]:
    """One Dask task: the runs of a batch, each caught on its own."""
    rows = []
    for i, spec in batch:
        row = {"run": i, **inputs_of(spec)}
        t0 = time.perf_counter()
        try:
            m = run(spec).metrics
            row.update({k: m.get(k) for k in METRICS})
            row["error"] = None
        except Exception as exc:   # noqa: BLE001 - a failing run is a result, never a lost run
            row.update({k: None for k in METRICS})
            row["error"] = f"{type(exc).__name__}: {exc}"
        row["_wall_s"] = time.perf_counter() - t0
        rows.append(row)
    return rows


def _warm(_=None) -> bool:
    from tools.system.offline import warm_up

    warm_up()
    return True


CLOSE_TIMEOUT_S = 60.0    # a busy machine stops Dask's worker processes slowly (its default: 5 s)


def _close_quietly(client, cluster) -> None:
    """Close the client and our LocalCluster; a close that times out (the workers stop
    slowly on a busy machine) loses nothing: the results are in hand, the nannies end their
    workers themselves. Any other error is raised."""
    try:
        client.close(timeout=CLOSE_TIMEOUT_S)
        if cluster is not None:
            cluster.close(timeout=CLOSE_TIMEOUT_S)
    except (TimeoutError, asyncio.TimeoutError):
        pass


def campaign(n_runs: int, seed: int, workers: int | None, scheduler: str | None, controller: str,
             table: dict, duration_s: float, batch_size: int | None = None, progress: bool = True,
             params: dict | None = None) -> dict:
    """Fly the campaign on Dask; returns {"rows": [...], "timing": {...}}."""
    from dask.distributed import Client, LocalCluster, as_completed

    from tools.progress import progress_bar

    if scheduler is not None:
        from urllib.parse import urlparse

        if urlparse(scheduler).hostname not in ("127.0.0.1", "localhost"):
            raise HmwError(f"--scheduler: this machine's network stays on 127.0.0.1, got {scheduler!r}")
    specs = [(i, draw(table, seed, i, controller, duration_s, params)) for i in range(n_runs)]
    cluster = None
    t0 = time.perf_counter()
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, silence_logs=40)
        client = Client(cluster)
    else:
        client = Client(scheduler)
    try:
        n_workers = len(client.scheduler_info()["workers"])
        client.run(_warm)                          # compile (or load the cache) on every worker
        t_start = time.perf_counter()
        size = batch_size or max(1, min(25, math.ceil(n_runs / (4 * max(n_workers, 1)))))
        batches = [specs[k:k + size] for k in range(0, n_runs, size)]
        futures = client.map(run_batch, batches, pure=False)
        rows: list[dict] = []
        failed = 0
        with progress_bar(total=n_runs, unit="run", quiet=not progress, desc="campaign") as bar:
            for fut in as_completed(futures):
                for row in fut.result():
                    rows.append(row)
                    failed += bool(row["error"]) or bool(row["lost"])
                    bar.update(1)
                    bar.set_postfix(failed=failed)
        wall = time.perf_counter() - t_start
    finally:
        _close_quietly(client, cluster)
    rows.sort(key=lambda r: r["run"])
    run_wall = sum(r.pop("_wall_s") for r in rows)
    return {"rows": rows, "timing": {"workers": n_workers, "batch_size": size, "wall_s": wall,
                                     "setup_s": t_start - t0, "runs_per_s": n_runs / wall if wall else None,
                                     "sum_of_run_walls_s": run_wall}}


def write_outputs(result: dict, out: Path, seed: int, command: str) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    rows = result["rows"]
    pq.write_table(pa.Table.from_pylist(rows), out / "runs.parquet")
    ok = [r for r in rows if not r["error"]]
    pct = {}
    for k in ("rms_err_deg", "max_abs_err_deg", "max_abs_err_late_deg", "elev_tv_deg_per_s"):
        v = np.array([r[k] for r in ok if r[k] is not None and not r["lost"]], dtype=float)
        v = v[np.isfinite(v)]
        pct[k] = {
            q: (float(np.percentile(v, float(q[1:]))) if v.size else None)
            for q in ("p50", "p90", "p95", "p99")
        }
    worst = sorted((r for r in ok), key=lambda r: (not r["lost"], -(r["max_abs_err_deg"] or 0.0)))[:5]
    summary = {
        "schema": 1,
        "command": command,
        "runs": len(rows),
        "seed": seed,
        "errors": sum(1 for r in rows if r["error"]),
        "lost": sum(1 for r in ok if r["lost"]),
        "percentiles": pct,
        "worst": [
            {
                "run": r["run"],
                "seed": r["seed"],
                "max_abs_err_deg": r["max_abs_err_deg"],
                "lost": r["lost"],
                "refly": f"hmw run --campaign {out} --run {r['run']}",
            }
            for r in worst
        ],
        "timing": result["timing"],
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


def write_report(result: dict, summary: dict, out: Path) -> None:
    """DIR/report.md with a histogram of the tracking error and max error against each
    dispersion (DIR/figures/); the rank correlations join DIR/summary.json."""
    rows = [r for r in result["rows"] if not r["error"]]
    err = np.array([r["max_abs_err_deg"] if r["max_abs_err_deg"] is not None else np.nan for r in rows])
    lost = np.array([bool(r["lost"]) for r in rows])
    _report_figures(rows, err, lost, out / "figures")
    start = np.array([d_alpha_at_start(r) for r in rows])
    ok = np.isfinite(err) & ~lost
    ranks = _rank_correlations(rows, err, ok, start)
    lines = _report_lines(result, summary, err, ok, start, ranks)
    (out / "report.md").write_text("\n".join(lines))
    summary["rank_correlation"] = ranks
    (out / "summary.json").write_text(json.dumps(summary, indent=1))


def _report_figures(rows: list[dict], err: np.ndarray, lost: np.ndarray, figs: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs.mkdir(exist_ok=True)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    for a, key, label in (
        (ax[0], "rms_err_deg", "rms tracking error (deg)"),
        (ax[1], "max_abs_err_deg", "max |error| (deg)"),
    ):
        v = np.array([r[key] for r in rows if r[key] is not None and not r["lost"]], dtype=float)
        a.hist(v[np.isfinite(v)], bins=30)
        a.set_xlabel(label)
        a.set_ylabel("runs")
    fig.tight_layout()
    fig.savefig(figs / "histograms.png", dpi=100)
    plt.close(fig)
    names = list(DISPERSIONS)
    fig, axes = plt.subplots(4, 4, figsize=(14, 12))
    good = np.isfinite(err) & (err > 0)
    top = float(err[good].max()) if good.any() else 1.0
    for a, name in zip(axes.flat, names):
        x = np.array([r[name] for r in rows], dtype=float)
        a.scatter(x[good & ~lost], err[good & ~lost], s=6)
        a.scatter(x[lost], np.full(int(lost.sum()), top), s=10, c="r", marker="x")   # lost: drawn at the top
        a.set_xlabel(name)
        a.set_ylabel("max |error| (deg)")
        if good.any():
            a.set_yscale("log")
    fig.tight_layout()
    fig.savefig(figs / "scatter.png", dpi=90)
    plt.close(fig)


def _rank_correlations(rows: list[dict], err: np.ndarray, ok: np.ndarray, start: np.ndarray) -> dict:
    """Which dispersion moves the error most: Spearman rank correlation with max |error|."""
    ranks = {}
    derived = {"d_alpha_at_start_rad_s (derived)": start}
    for name in [*DISPERSIONS, *derived]:
        x = (derived[name] if name in derived else np.array([r[name] for r in rows], dtype=float))[ok]
        if x.size > 2 and np.ptp(x) > 0:
            rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(err[ok]))
            ranks[name] = float(np.corrcoef(rx, ry)[0, 1])
    return ranks


def _report_lines(result: dict, summary: dict, err: np.ndarray, ok: np.ndarray, start: np.ndarray,
                  ranks: dict) -> list[str]:
    lines = [f"# Campaign: {summary['runs']} runs, seed {summary['seed']}", "",
             f"Command: `{summary['command']}`", "",
             f"- lost: {summary['lost']}, raised: {summary['errors']}",
             f"- {result['timing']['workers']} workers, {result['timing']['runs_per_s']:.2f} runs/s", ""]
    lines += ["| metric | p50 | p90 | p95 | p99 |", "|---|---|---|---|---|"]
    fmt = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
    for k, p in summary["percentiles"].items():
        lines.append(f"| {k} | {fmt(p['p50'])} | {fmt(p['p90'])} | {fmt(p.get('p95'))} | {fmt(p['p99'])} |")
    lines += [
        "",
        "(max_abs_err_deg over t >= 1 s, as the paper's metrics; max_abs_err_late_deg over t >= 3 s,"
        " once an engagement transient is over.)",
        "",
    ]
    lines += ["Max |error| (t >= 1 s) by the disturbance met at engagement, |d_alpha(0)|:", "",
              "| abs d_alpha(0) (rad/s) | runs | p50 (deg) | p95 (deg) |", "|---|---|---|---|"]
    for lo, hi in ((0.0, 0.3), (0.3, 0.7), (0.7, 2.0)):
        k = ok & (start >= lo) & (start < hi)
        if k.any():
            lines.append(
                f"| [{lo}, {hi}) | {int(k.sum())} | {np.median(err[k]):.3f} | "
                f"{np.quantile(err[k], 0.95):.3f} |"
            )
    lines += [
        "",
        "Spearman rank correlation of max |error| with each dispersion (the ones that drive it):",
        "",
        "| dispersion | rank correlation |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:+.2f} |" for k, v in sorted(ranks.items(), key=lambda kv: -abs(kv[1]))]
    lines += ["", "Worst runs (re-fly one as a two-process flight: `hmw run --campaign DIR --run N`):", "",
              "| run | max \\|error\\| (deg) | lost |", "|---|---|---|"]   # a | inside a cell is escaped
    lines += [f"| {w['run']} | {fmt(w['max_abs_err_deg'])} | {w['lost']} |" for w in summary["worst"]]
    lines += [
        "",
        "![histograms](figures/histograms.png)",
        "",
        "![max error against each dispersion](figures/scatter.png)",
        "",
    ]
    return lines
