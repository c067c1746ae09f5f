"""The flight law on the vehicle's own servo: margins from the linearised loop, and the
realistic closed loop against the issue's targets."""

import warnings

import pytest

from tools.margins import margins_table
from tools.offline import RunSpec, run


def test_margins_at_nominal_conditions_meet_the_budget():
    """Loop broken at the elevator command, chi = 0 and 1, nominal aerodynamics: gain
    >= 6 dB, phase >= 45 deg, delay >= 20 ms; at +-40 % the closed loop stays stable
    (its margins there are reported by hmw margins, docs/control.md)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, _ = margins_table("fixed-time")
    for m in rows:
        assert m.closed_loop_stable, m
        if m.uncertainty == 0.0:
            assert m.gain_margin_db >= 6.0 and m.phase_margin_deg >= 45.0 and m.delay_margin_ms >= 20.0, m
            assert 5.0 < m.crossover_rad_s < 40.0, m       # well below the 80 rad/s servo


def test_paper_law_loop_has_no_margin_on_the_vehicle_servo():
    """The reason for the flight law: the paper's law on the same servo is lost."""
    r = run(RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=0.2, realistic=True,
                    law="paper", duration_s=4.0))
    assert r.metrics["lost"]


@pytest.mark.parametrize("u", [0.2, -0.2, 0.4, -0.4])
def test_flight_law_tracks_on_the_vehicle_servo(u):
    r = run(RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=u, realistic=True))
    m = r.metrics
    assert not m["lost"]
    assert m["rms_err_deg"] <= 0.06 and m["max_abs_err_deg"] <= 0.2, m
    assert m["rate_limit_frac"] < 0.05, m
    assert r.to_json()["law"] == "flight"


@pytest.mark.parametrize("alpha0", [0.0, 3.0, 8.0, 10.0])
def test_flight_law_recovers_from_initial_errors_at_minus_40_percent(alpha0):
    """Scenario 3 at -40 %: up to 5 deg of initial error with the weakest elevator. With the
    compensation of Farrell et al. as printed (the saturated part decaying at the loop
    gains) the loop locks into a rate-limited cycle here (docs/control.md)."""
    m = run(RunSpec(scenario=3, case="a", controller="fixed-time", uncertainty=-0.4, alpha0_deg=alpha0,
                    realistic=True)).metrics
    assert not m["lost"] and m["rms_err_deg"] <= 0.06 and m["max_abs_err_deg"] <= 0.2, m
    if alpha0 == 0.0:
        farrell = run(RunSpec(scenario=3, case="a", controller="fixed-time", uncertainty=-0.4, alpha0_deg=0.0,
                              realistic=True, params={"FLT_LAM1": 6.0, "FLT_LAM2": 12.0, "FLT_QD_MAX": 8.0})).metrics
        assert farrell["rms_err_deg"] > 5.0, farrell
