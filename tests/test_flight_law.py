"""The flight law on the vehicle's own servo: margins from the linearised loop, and the
realistic closed loop against the issue's targets."""

import warnings

import numpy as np
import pytest

from tools.analysis.margins import margins_table
from tools.system.offline import RunSpec, run


def _meets_targets(m):
    return m.gain_margin_db >= 6.0 and m.phase_margin_deg >= 45.0 and m.delay_margin_ms >= 20.0


def test_margins_at_nominal_conditions_meet_the_budget():
    """Loop broken at the elevator command, chi = 0 and 1, nominal aerodynamics: gain
    >= 6 dB, phase >= 45 deg, delay >= 20 ms; at +-40 % the closed loop stays stable.
    Without F11 (FLT_CONF_T = 0), the effectiveness estimate frozen at the nominal model
    (what the law holds before it has learnt anything), the +-40 % conditions miss the
    gain-margin target: the estimate (F9) or F11 is what meets it (tests below)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, _ = margins_table("fixed-time", F11_OFF, estimate="nominal")
    for m in rows:
        assert m.closed_loop_stable, m
        assert m.theta_hat == 1.0
        if m.uncertainty == 0.0:
            assert _meets_targets(m), m
            assert 5.0 < m.crossover_rad_s < 40.0, m       # well below the 80 rad/s servo
        else:
            assert m.gain_margin_db < 6.0, m


# The frozen table reached (hmw margins --estimate nominal, docs/control.md "Bandwidth budget
# and margins"), floors a little under the measured minima: (GM dB, PM deg, DM ms) at u = 0
# and at +-40 %. A margin that drops below them fails.
FROZEN_FLOOR = {0.0: (18.5, 57.0, 50.0), 0.4: (3.3, 52.0, 12.5), -0.4: (2.8, 31.5, 33.0)}
# F11, the confidence schedule (the default: FLT_CONF_T = 2 s, FLT_CONF_W = 8 rad/s,
# FLT_CONF_C0 = 0.3), frozen at its start (theta_hat = 1, confidence 0): every target at all
# six conditions (measured minima 8.2 dB, 46.4 deg, 41.6 ms). F11_OFF: the law without it.
F11 = {"FLT_CONF_T": 2.0, "FLT_CONF_W": 8.0, "FLT_CONF_C0": 0.3}
F11_OFF = {"FLT_CONF_T": 0.0}


def test_frozen_margins_table_holds_what_was_reached():
    """The law without F11, every estimate at its start value: no margin below the floor of
    the table reached (the gain margin at +-40 % is short of 6 dB: docs/control.md)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, _ = margins_table("fixed-time", F11_OFF, estimate="nominal")
    assert len(rows) == 6
    for m in rows:
        gm, pm, dm = FROZEN_FLOOR[m.uncertainty]
        assert m.gain_margin_db >= gm and m.phase_margin_deg >= pm and m.delay_margin_ms >= dm, m


def test_confidence_schedule_meets_the_margin_targets_before_it_has_learnt():
    """The default law (F11 on) frozen at its start (theta_hat = FLT_EST_INIT, confidence
    0): GM >= 6 dB, PM >= 45 deg, DM >= 20 ms at chi = 0 and 1, u = 0 and +-40 %."""
    from flightsw.params import ParameterSet

    assert all(ParameterSet()[k] == v for k, v in F11.items())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, _ = margins_table("fixed-time", estimate="nominal")
    for m in rows:
        assert m.closed_loop_stable and _meets_targets(m), m


def test_confidence_schedule_off_and_on():
    """FLT_CONF_T = 0 and FLT_OBS_WQ = 0 leave the law as it was before F11, to the bit
    (whatever FLT_CONF_W and FLT_CONF_C0 say); with F11 on (the default), the confidence
    reaches 1 after the estimator's hold and FLT_CONF_T, and stays at 0 with the estimator off."""
    spec = dict(scenario=2, case="s", controller="fixed-time", uncertainty=-0.4, realistic=True,
                duration_s=3.0)
    base = run(RunSpec(**spec, params=F11_OFF))
    same = run(RunSpec(**spec, params={**F11_OFF, "FLT_OBS_WQ": 120.0, "FLT_CONF_W": 3.0,
                                       "FLT_CONF_C0": 0.5}))
    assert (base.log == same.log)[~np.isnan(base.log)].all() and base.metrics == same.metrics
    on = run(RunSpec(**spec))
    assert on.law_state["est_conf"] == 1.0 and on.log[-1, 3] != base.log[-1, 3]
    part = run(RunSpec(**{**spec, "duration_s": 1.5}, params=F11))
    assert 0.4 < part.law_state["est_conf"] < 0.6          # (1.5 - 0.5 hold) / 2
    frozen = run(RunSpec(**spec, params={**F11, "FLT_EST_GAIN": 0.0}))
    assert frozen.law_state["est_conf"] == 0.0


def test_margins_at_the_converged_effectiveness_estimate_meet_the_targets_everywhere():
    """Each condition flown 20 s (realistic, Scenario 2's disturbances), the loop linearised
    at the estimate the flight ended with: every target at chi 0 and 1, u 0 and +-40 %."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rows, _ = margins_table("fixed-time", estimate="converged")
    for m in rows:
        assert m.closed_loop_stable and _meets_targets(m), m
        assert abs(m.theta_hat - (1.0 + m.uncertainty)) < 0.07, m


@pytest.mark.parametrize("u", [0.4, -0.4])
def test_effectiveness_estimate_learns_the_elevator_and_rests_on_the_probe(u):
    """F9: in 10 s of Scenario 2 the estimate reaches the true effectiveness 1 + u (the
    onboard model's g1 is nominal); the tracking targets hold meanwhile. Without the probe
    at +40 % it learns nothing (the loop's own elevator activity is no usable excitation);
    with its upper bound at 1.2 the projection holds it there."""
    r = run(
        RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=u, realistic=True, duration_s=10.0)
    )
    assert abs(r.law_state["theta_hat"] - (1.0 + u)) < 0.06
    assert not r.metrics["lost"] and r.metrics["rms_err_deg"] <= 0.05, r.metrics
    if u > 0:
        quiet = run(RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=u, realistic=True,
                            duration_s=10.0, params={"FLT_PRB_AMP": 0.0}))
        assert abs(quiet.law_state["theta_hat"] - 1.0) < 0.05
        capped = run(RunSpec(scenario=2, case="s", controller="fixed-time", uncertainty=u, realistic=True,
                             duration_s=10.0, params={"FLT_EST_MAX": 1.2}))
        assert capped.law_state["theta_hat"] == pytest.approx(1.2, abs=1e-12)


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
        farrell = run(
            RunSpec(
                scenario=3,
                case="a",
                controller="fixed-time",
                uncertainty=-0.4,
                alpha0_deg=0.0,
                realistic=True,
                # the 1 kHz law alone, as it was when this was measured (the planner F10
                # recovers it: rms 0.53 deg)
                params={"FLT_LAM1": 6.0, "FLT_LAM2": 12.0, "FLT_QD_MAX": 8.0, **F11_OFF, "FLT_MPC": 0},
            )
        ).metrics
        assert farrell["rms_err_deg"] > 5.0, farrell
