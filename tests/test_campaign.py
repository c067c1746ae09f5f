"""Dispersion campaigns on Dask: reproducible across worker counts, failures captured,
outputs written, bad configuration refused."""

import json
import subprocess
import sys

import numpy as np
import pyarrow.parquet as pq
import pytest

from link.errors import DataFileError, HmwError
from tools.analysis.campaign import DISPERSIONS, campaign, draw, load_config, write_outputs, write_report


def test_run_depends_only_on_seed_and_index():
    table = load_config(None)
    a, b, c = (
        draw(table, 3, 5, "fixed-time", 10.0),
        draw(table, 3, 5, "fixed-time", 10.0),
        draw(table, 3, 6, "fixed-time", 10.0),
    )
    assert a == b and a != c
    assert (
        0.0 <= a.alpha0_deg <= 10.0 and 3.0 <= a.ts_s <= 10.0 and a.control_rate_hz in (500.0, 1000.0, 2000.0)
    )
    assert all(0.6 <= s <= 1.4 for s in a.aero_scales)


def test_same_results_on_one_and_two_workers(tmp_path):
    table = load_config(None)
    one = campaign(8, 11, 1, None, "fixed-time", table, 1.0, progress=False)
    two = campaign(8, 11, 2, None, "fixed-time", table, 1.0, progress=False)
    assert one["timing"]["workers"] == 1 and two["timing"]["workers"] == 2
    assert one["rows"] == two["rows"]
    assert [r["run"] for r in two["rows"]] == list(range(8))
    s = write_outputs(two, tmp_path, 11, "test")
    write_report(two, s, tmp_path)
    assert pq.read_table(tmp_path / "runs.parquet").to_pylist() == two["rows"]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["runs"] == 8 and set(summary["rank_correlation"]) <= set(DISPERSIONS)
    assert (tmp_path / "report.md").exists() and (tmp_path / "figures" / "scatter.png").exists()
    assert_tables_render((tmp_path / "report.md").read_text())


def assert_tables_render(markdown: str) -> None:
    """Every markdown table has as many cells in each row as in its header (a bare | in a
    cell splits it: GitHub then drops the table's shape)."""
    import re

    cells = lambda line: len(re.split(r"(?<!\\)\|", line.strip().strip("|")))  # noqa: E731
    tables, current = [], []
    for line in markdown.splitlines() + [""]:
        if line.startswith("|"):
            current.append(line)
        elif current:
            tables.append(current)
            current = []
    assert tables
    for t in tables:
        assert len({cells(row) for row in t}) == 1, t


def test_a_failing_run_is_captured_and_the_campaign_goes_on(tmp_path):
    cfg = tmp_path / "bad-ts.toml"
    cfg.write_text("[dispersion.ts_s]\nlow = 0.1\nhigh = 0.2\n")   # below the morph law's 0.5 s
    res = campaign(4, 1, 2, None, "fixed-time", load_config(cfg), 1.0, progress=False)
    assert len(res["rows"]) == 4
    assert all("MRPH_TS" in r["error"] for r in res["rows"])
    assert all(0.1 <= r["ts_s"] <= 0.2 for r in res["rows"])      # the inputs are kept


@pytest.mark.parametrize("text, field", [
    ("[dispersion.no_such]\nvalue = 1.0\n", "dispersion.no_such"),
    ("[dispersion.chi1]\nlow = 1.0\nhigh = 0.5\n", "dispersion.chi1.low"),
    ("[dispersion.alpha0_deg]\nlow = 'a'\nhigh = 2\n", "dispersion.alpha0_deg"),
])
def test_bad_configuration_is_refused(tmp_path, text, field):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    with pytest.raises(DataFileError, match=field.replace(".", r"\.")):
        load_config(cfg)
    r = subprocess.run([sys.executable, "-m", "tools.cli", "campaign", "--runs", "2", "--config", str(cfg),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True)
    assert r.returncode == 2 and field in r.stderr


def test_a_run_is_reflown_as_a_two_process_flight(tmp_path):
    res = campaign(2, 5, 1, None, "fixed-time", load_config(None), 2.0, progress=False)
    write_outputs(res, tmp_path / "c", 5, "test")
    out = tmp_path / "flight"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "--campaign",
            str(tmp_path / "c"),
            "--run",
            "1",
            "--out",
            str(out),
            "--quiet",
            "--rerun",
            "off",
            "--mavlink",
            "off",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    s = json.loads((out / "summary.json").read_text())
    offline = res["rows"][1]
    assert s["rate_hz"] == offline["control_rate_hz"] and s["duration_s"] == offline["duration_s"]
    assert s["metrics"]["rms_err_deg"] == pytest.approx(offline["rms_err_deg"], rel=0.10)
    assert s["campaign_run"] == {"campaign": str(tmp_path / "c"), "run": 1}
    (line,) = [x for x in r.stdout.splitlines() if x.strip().startswith("flight ")]
    assert f"campaign run 1 of {tmp_path / 'c'}" in line and "scenario" not in line


def test_engagement_bound_separates_what_no_law_can_do_from_what_the_law_did():
    """tools.analysis.engagement_bound: a run that meets the disturbance at its zero has a bound near 0;
    run 139 of seed 7 (1.28 rad/s of alpha-rate disturbance at engagement, 15.5 deg of
    travel, -31 % pitching moment) cannot get below 2 deg by any elevator history, and the
    flight law flies above its bound; less travel never lowers the bound."""
    from dataclasses import replace

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.analysis.engagement_bound import bound_of
    from tools.system.offline import run

    table = {k: dict(v) for k, v in DISPERSIONS.items()}
    calm = draw(table, 7, 0, "fixed-time", 10.0)
    hard = draw(table, 7, 139, "fixed-time", 10.0)
    b_calm, b_hard = bound_of(calm), bound_of(hard)
    assert b_calm["status"] == 0 and b_hard["status"] == 0
    assert b_calm["bound_deg"] < 0.01
    assert b_hard["bound_deg"] > 2.0
    assert run(hard).metrics["max_abs_err_deg"] >= b_hard["bound_deg"]
    tighter = bound_of(replace(hard, delta_limit_deg=hard.delta_limit_deg - 2.0))
    assert tighter["bound_deg"] >= b_hard["bound_deg"] - 1e-6


def test_bound_gap_report_names_the_runs_that_miss_and_a_time_limit_is_an_unsolved_run(tmp_path):
    """tools.analysis.engagement_bound: gap = flown - bound per run with issue 22's figures (written
    into bound.json and report.md, each missing run with what it met at engagement); an LP
    that HiGHS' time limit stops is reported unsolved, its bound None, and holds up nothing."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tools.analysis.campaign import DISPERSIONS, draw
    from tools.analysis.engagement_bound import bound_of, gap_summary, write_report

    flown = {0: 0.10, 1: 0.40, 2: 2.0, 3: 1.2}
    rows = [{"run": 0, "bound_deg": 0.0, "status": 0}, {"run": 1, "bound_deg": 0.0, "status": 0},
            {"run": 2, "bound_deg": 1.9, "status": 0}, {"run": 3, "bound_deg": 0.2, "status": 0},
            {"run": 4, "bound_deg": None, "status": 1}]
    g = gap_summary(rows, flown)
    assert g["runs"] == 4 and g["runs_over_gap"] == [3, 1]          # gaps 1.0 and 0.4, worst first
    assert g["easy_runs"] == 3 and g["easy_flown_below_share"] == pytest.approx(2 / 3)
    assert g["gap_p50_deg"] == pytest.approx(np.percentile([0.1, 0.4, 0.1, 1.0], 50))
    table = {k: dict(v) for k, v in DISPERSIONS.items()}
    runs = [{"run": i, **{k: v for k, v in vars(draw(table, 7, i, "fixed-time", 10.0)).items()
                          if k in ("d_alpha_scale", "d_phase_rad", "delta_limit_deg", "servo_rate_deg_s")},
             "aero_moment": -0.2, "max_abs_err_deg": flown.get(i)} for i in range(5)]
    camp = tmp_path / "camp"
    camp.mkdir()
    pq.write_table(pa.Table.from_pylist(runs), camp / "runs.parquet")
    s = write_report(rows, tmp_path / "bound", "hmw bound --test", 0.5, camp)
    assert s["unsolved"] == 1 and s["unsolved_runs"] == [4] and s["gap"]["runs_over_gap"] == [3, 1]
    report = (tmp_path / "bound" / "report.md").read_text()
    assert "| 3 | 0.2 | 1.2 | 1 | d_alpha(0)" in report and "moment -20%" in report
    assert json.loads((tmp_path / "bound" / "bound.json").read_text())["rows"][3]["gap_deg"] == pytest.approx(
        1.0
    )
    stopped = bound_of(draw(table, 7, 0, "fixed-time", 10.0), time_limit_s=1e-6)
    assert stopped["status"] == 1 and stopped["bound_deg"] is None


def test_a_bound_is_reused_only_for_the_draws_it_was_solved_for(tmp_path):
    """hmw bound --bounds DIR: the rows of an earlier bound.json, beside another campaign,
    refused (one line naming --bounds) when its seed or number of runs differ; a bound
    written without a campaign has no gap figures."""
    from link.errors import HmwError
    from tools.analysis.engagement_bound import reused_bounds, write_report

    rows = [{"run": 0, "bound_deg": 0.0, "status": 0, "solve_s": 0.5},
            {"run": 1, "bound_deg": 1.2, "status": 0, "solve_s": 0.7}]
    assert write_report(rows, tmp_path / "b", "hmw bound --runs 2 --seed 7", 0.5, seed=7)["gap"] == {}
    assert reused_bounds(tmp_path / "b", 2, 7) == rows
    for n, seed in ((2, 8), (3, 7)):
        with pytest.raises(HmwError, match="--bounds"):
            reused_bounds(tmp_path / "b", n, seed)
    with pytest.raises(HmwError, match="--bounds: cannot read"):
        reused_bounds(tmp_path / "nothing", 2, 7)


def test_a_campaign_run_read_back_is_the_case_that_was_drawn(tmp_path):
    """One description of a flight (tools.system.flight_case.FlightCase): run N read back from
    a campaign's runs.parquet is the very case the campaign drew, so the offline loop, `hmw
    bound` and a re-flown process flight all start from the same record."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tools.analysis.campaign import draw, flight_case, inputs_of
    from tools.system.flight import FlightSpec
    from tools.system.flight_case import FlightCase

    table = load_config(None)
    rows = [
        {"run": i, **inputs_of(draw(table, 7, i, "fixed-time", 10.0, {"FLT_LAM1": 5.0}))} for i in range(6)
    ]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "runs.parquet")
    for i in range(6):
        back = FlightCase.campaign_run(tmp_path, i)
        drawn = flight_case(table, 7, i, "fixed-time", 10.0, {"FLT_LAM1": 5.0})
        assert back.run_spec() == drawn.run_spec() == draw(table, 7, i, "fixed-time", 10.0, {"FLT_LAM1": 5.0})
        # runs.parquet keeps the coefficient factors as (1 + u) - 1: u to the last bit or so
        assert back.dispersion == pytest.approx(drawn.dispersion, rel=1e-12, abs=1e-15)
        assert back.params == {"FLT_LAM1": 5.0}
        spec = FlightSpec.of(back, out=tmp_path / "f", mode="lockstep")
        assert spec.rate_hz == rows[i]["control_rate_hz"] and spec.seed == rows[i]["seed"]
        settings = {n: spec.node_settings(n) for n in ("fsw", "plant")}
        assert settings["plant"].dispersion["run"] == i and settings["fsw"].params == {"FLT_LAM1": 5.0}
    with pytest.raises(HmwError, match="--run: no run 9"):
        FlightCase.campaign_run(tmp_path, 9)
