"""tools.analysis.causal_bound (`hmw bound --causal`): the information-constrained bound of issue 22."""

from dataclasses import replace

import pytest

from tools.analysis.campaign import DISPERSIONS, draw


def _spec(i, seed=7):
    return draw({k: dict(v) for k, v in DISPERSIONS.items()}, seed, i, "fixed-time", 10.0)


def test_the_causal_bound_sits_on_the_oracle_and_grows_with_what_the_law_cannot_yet_know():
    """Run 23 of seed 7 (oracle 0.123 deg): the sparse LP's oracle is the dense LP's; the
    causal bound is never below it, and the longer the twins must share one command the
    higher it is; a run whose travel binds pays for the first tens of milliseconds."""
    from tools.analysis.causal_bound import causal_bound_of
    from tools.analysis.engagement_bound import bound_of

    spec = _spec(23)
    dense = bound_of(spec)["bound_deg"]
    short, derived, long = (causal_bound_of(spec, learn_s=s) for s in (0.0, None, 0.3))
    for c in (short, derived, long):
        assert c["status"] == 0
        assert c["oracle_deg"] == pytest.approx(dense, abs=2e-3)
        assert c["causal_deg"] >= c["oracle_deg"] - 1e-6
    assert short["regret_deg"] <= derived["regret_deg"] + 1e-4 <= long["regret_deg"] + 2e-4
    assert 0.02 <= derived["t_share_s"][0] <= 0.2 and derived["t_detect_s"] < 0.05


def test_noisier_sensors_take_longer_to_see_the_disturbance_and_to_tell_the_twins_apart():
    """detection_times: t_d ~ sigma^(2/3) and t_id ~ sigma^(2/5) (module docstring)."""
    from tools.analysis.causal_bound import causal_bound_of

    spec = _spec(23)
    quiet = causal_bound_of(replace(spec, noise_scale=0.5), learn_s=None)
    loud = causal_bound_of(replace(spec, noise_scale=2.0), learn_s=None)
    assert loud["t_detect_s"] > quiet["t_detect_s"]
    assert all(a >= b for a, b in zip(loud["t_share_s"], quiet["t_share_s"]))
    assert sum(loud["t_share_s"]) > sum(quiet["t_share_s"])


def test_the_causal_summary_says_which_targets_no_causal_law_reaches(tmp_path):
    """causal_summary and report.md: regret p95 above 0.3 deg rules the gap target out, the
    easy runs whose causal bound is above 0.75 deg lower the share's ceiling, and every run
    is listed with its oracle, causal bound, flown error and both gaps; the columns survive
    a --bounds reuse."""
    import json

    from tools.analysis.engagement_bound import causal_summary, reused_bounds, write_report

    rows = [{"run": i, "bound_deg": b, "status": 0, "solve_s": 1.0, "causal_deg": c,
             "regret_deg": c - b, "twin_oracles_deg": [0.0, 0.0], "t_detect_s": 0.002,
             "t_share_s": [0.04, 0.05], "causal_status": 0}
            for i, (b, c) in enumerate([(0.0, 0.1), (0.0, 0.8), (0.2, 0.3), (1.0, 1.5)] + [(0.0, 0.0)] * 20)]
    c = causal_summary(rows, {})
    assert c["easy_runs"] == 23 and c["easy_runs_causal_above"] == [1]
    assert c["easy_share_ceiling"] == pytest.approx(22 / 23)
    assert c["out_of_reach"] == {"gap_p95": True, "flown_p95": True, "easy_share": False}
    calm = causal_summary([{**r, "causal_deg": r["bound_deg"], "regret_deg": 0.0} for r in rows], {})
    assert not any(calm["out_of_reach"].values())
    s = write_report(rows, tmp_path / "b", "hmw bound --runs 24 --seed 7 --causal", 0.5, seed=7)
    assert s["causal"]["regret_p95_deg"] == pytest.approx(c["regret_p95_deg"])
    report = (tmp_path / "b" / "report.md").read_text()
    assert "| 1 | 0 | 0.8 | 0.002 / 0.04/0.05 | - | - | - |" in report
    assert "gap p95 <= 0.3: **out of reach for any causal law**" in report
    again = reused_bounds(tmp_path / "b", 24, 7)
    assert again[1]["causal_deg"] == 0.8 and again[1]["t_share_s"] == [0.04, 0.05]
    assert json.loads((tmp_path / "b" / "bound.json").read_text())["causal"]["easy_runs_causal_above"] == [1]


def test_a_causal_campaign_solves_its_own_oracle_or_keeps_the_one_it_is_given():
    """causal_campaign: without an earlier bound.json the sparse LP's oracle is the row's
    bound; with one, that bound is kept and the causal columns join it."""
    from tools.analysis.causal_bound import causal_campaign

    table = {k: dict(v) for k, v in DISPERSIONS.items()}
    (own,) = causal_campaign(None, 1, 7, table, workers=1, progress=False)
    assert own["run"] == 0 and own["status"] == 0 and own["bound_deg"] == own["causal_deg"] == 0.0
    given = {"run": 0, "bound_deg": 0.5, "status": 0, "solve_s": 1.0}
    (kept,) = causal_campaign([given], 1, 7, table, workers=1, progress=False)
    assert kept["bound_deg"] == 0.5 and kept["causal_status"] == 0 and kept["regret_deg"] == 0.0
