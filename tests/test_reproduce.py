"""The offline runner: the paper's scenarios, claims, determinism, outputs, bad arguments."""

import json
import subprocess
import sys

import numpy as np
import pytest

from link.errors import DataFileError
from link.model.scenarios import load_scenarios
from tools.analysis.claims import evaluate_claims
from tools.analysis.reproduce import build_specs, reproduce, run_all
from tools.cli import main
from tools.system.offline import RunSpec, run


@pytest.fixture(scope="module")
def ideal_all():
    """All five scenarios, ideal, full 10 s (about 2 s of simulation on two workers)."""
    scenarios, logs, wall = run_all(build_specs([1, 2, 3, 4, 5], realistic=False), jobs=2, progress=False)
    return scenarios, evaluate_claims(scenarios)


def test_every_case_is_flown(ideal_all):
    scenarios, _ = ideal_all
    assert [len(scenarios[str(s)]) for s in range(1, 6)] == [3, 6, 8, 8, 8]
    assert not any(r["metrics"]["lost"] for runs in scenarios.values() for r in runs)


def test_claims_c1_c3_c4_hold_in_the_ideal_loop(ideal_all):
    _, claims = ideal_all
    assert claims["C1"]["holds"], claims["C1"]["evidence"]
    assert claims["C3"]["holds"], claims["C3"]["evidence"]
    assert claims["C4"]["holds"], claims["C4"]["evidence"]


def test_c2_observer_numbers(ideal_all):
    """The alpha-channel observer is precise at both signs; the pitch-rate channel is what
    decides C2 (docs/results.md: the 10 kHz elevator chatter enters d_omega through the
    uncertain elevator effectiveness)."""
    scenarios, claims = ideal_all
    ft = [r for r in scenarios["2"] if r["controller"] == "fixed-time"]
    assert all(r["metrics"]["dhat_alpha_rel_rms"] < 0.01 for r in ft)
    assert all(r["metrics"]["dhat_omega_rel_rms"] < 0.2 for r in ft)
    holds = all(r["metrics"]["dhat_omega_rel_rms"] <= 0.05 for r in ft)
    assert claims["C2"]["holds"] == holds


def test_backstepping_tracks_worst(ideal_all):
    scenarios, _ = ideal_all
    for u in (0.2, -0.2):
        rms = {r["controller"]: r["metrics"]["rms_err_deg"] for r in scenarios["2"] if r["uncertainty"] == u}
        assert rms["backstepping"] > 3 * rms["fixed-time"]


def test_same_settings_give_identical_results():
    spec = RunSpec(
        scenario=2, case="s", controller="fixed-time", uncertainty=0.2, realistic=True, duration_s=0.5
    )
    a, b = run(spec), run(spec)
    assert np.array_equal(a.log, b.log)
    c = run(RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=0.2, realistic=True,
                    duration_s=0.5, seed=2))
    assert not np.array_equal(a.log, c.log)       # the seed drives the sensor noise


def test_realistic_mode_samples_at_1khz_with_limits():
    r = run(
        RunSpec(
            scenario=2, case="s", controller="backstepping", uncertainty=0.2, realistic=True, duration_s=0.3
        )
    )
    log = r.log
    from tools.system import schema as ls
    cmd = log[:, ls.L_DELTA_CMD]
    assert np.all(np.abs(cmd) <= np.radians(20.0) + 1e-12)
    assert np.all(np.abs(log[:, ls.L_DELTA]) <= np.radians(20.0) + 1e-12)
    rate = np.abs(np.diff(log[:, ls.L_DELTA])) / 1e-3
    assert np.max(rate) <= np.radians(80.0) * 1.001        # servo rate limit


def test_reproduce_writes_results_figures_report(tmp_path):
    res = reproduce([1], realistic=False, out_dir=tmp_path, jobs=1, progress=False, duration_s=2.0)
    doc = json.loads((tmp_path / "results.json").read_text())
    assert doc["schema"] == 1 and doc["realistic"] is False and doc["wall_s"] > 0
    assert [r["controller"] for r in doc["scenarios"]["1"]] == ["fixed-time", "finite-time", "backstepping"]
    assert set(doc["scenarios"]["1"][0]["metrics"]) >= {"rms_err_deg", "max_abs_err_deg", "settle_s",
                                                       "elev_tv_deg_per_s", "max_abs_elev_deg",
                                                       "dhat_alpha_rel_rms", "dhat_omega_rel_rms"}
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["fig03.png", "fig04.png", "fig05.png"]
    report = (tmp_path / "report.md").read_text()
    assert "Claims" in report
    assert (
        "Figures (3): `figures/fig03.png`, `figures/fig04.png`, `figures/fig05.png`." in report
    )  # what it wrote
    assert "fig27" not in report and doc["figures"] == [
        "figures/fig03.png",
        "figures/fig04.png",
        "figures/fig05.png",
    ]
    assert res["claims"] == {}      # C1 needs Scenario 2 as well


def test_scenario_table_checks_fields(tmp_path):
    assert sorted(load_scenarios()) == [1, 2, 3, 4, 5]
    bad = tmp_path / "s.toml"
    bad.write_text('schema = 1\n[[scenario]]\nid = 1\ntitle = "x"\ncontrollers = ["pid"]\n'
                   'uncertainty = 0.2\ndisturbance = true\ncases = []\n')
    with pytest.raises(DataFileError, match=r"scenario\[0\]\.controllers"):
        load_scenarios(bad)
    for text, field in (
        ('scenario = 3\n', r"scenario: expected an array"),  # found by hmw fuzz
        (
            '[[scenario]]\nid = 1\ntitle = "x"\ncontrollers = ["fixed-time"]\nuncertainty = 0.2\n'
            'disturbance = true\ncases = [1]\n',
            r"scenario\[0\]\.cases\[0\]: expected a table",
        ),
    ):
        bad.write_text("schema = 1\n" + text)
        with pytest.raises(DataFileError, match=field):
            load_scenarios(bad)


@pytest.mark.parametrize("argv, words", [
    (["reproduce", "--scenario", "7"], "no scenario 7"),
    (["reproduce", "--jobs", "0"], "positive integer"),
    (["reproduce", "--duration", "nan"], "positive number"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_arguments_exit_2(argv, words, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert words in capsys.readouterr().err


def test_bad_vehicle_file_exit_2_naming_field(tmp_path):
    bad = tmp_path / "v.toml"
    bad.write_text("schema = 1\n")
    proc = subprocess.run([sys.executable, "-m", "tools.cli", "trim", "--vehicle", str(bad)],
                          capture_output=True, text=True)
    assert proc.returncode == 2
    assert "v.toml: flight: section is missing" in proc.stderr


def test_help_explains_itself():
    proc = subprocess.run(
        [sys.executable, "-m", "tools.cli", "reproduce", "--help"], capture_output=True, text=True
    )
    assert proc.returncode == 0
    assert "--realistic" in proc.stdout and "Figures" in proc.stdout


def test_servo_override_needs_realistic(capsys):
    assert main(["reproduce", "--scenario", "2", "--servo-wn", "300"]) == 2
    assert "--servo-wn" in capsys.readouterr().err


def test_faster_servo_is_applied():
    """The override reaches the plant: the paper's law is lost on the vehicle's servo and
    flies on a faster one."""
    slow = run(RunSpec(scenario=2, case="s", controller="backstepping", uncertainty=0.2, realistic=True,
                       law="paper"))
    fast = run(RunSpec(scenario=2, case="s", controller="backstepping", uncertainty=0.2, realistic=True,
                       law="paper", servo_wn_rad_s=300.0, servo_rate_deg_s=400.0))
    assert slow.metrics["lost"] and not fast.metrics["lost"]
    assert fast.metrics["rms_err_deg"] < 0.2


def test_param_override_is_checked_and_applied(capsys, tmp_path):
    for bad, name in (("FLT_LAM1=nan", "FLT_LAM1"), ("NO_SUCH=1", "NO_SUCH"), ("FLT_K1", "NAME=VALUE")):
        with pytest.raises(SystemExit) as exc:
            main(["reproduce", "--scenario", "1", "--realistic", "--param", bad])
        assert exc.value.code == 2 and name in capsys.readouterr().err
    out = tmp_path / "r"
    assert main(["reproduce", "--scenario", "1", "--realistic", "--duration", "2", "--no-figures", "--quiet",
                 "--param", "FLT_K1=3", "--out", str(out)]) == 0
    runs = json.loads((out / "results.json").read_text())["scenarios"]["1"]
    assert all(r["params"]["FLT_K1"] == 3.0 and r["law"] == "flight" for r in runs)


def test_the_rate_study_flies_every_run_at_its_rate():
    from tools.studies.rate_study import RATES, specs_at

    for rate in RATES:
        specs = specs_at(rate, None, 40.0)
        assert specs and all(sp.control_rate_hz == rate and sp.realistic for sp in specs)
        assert {sp.scenario for sp in specs} == {1, 2}
