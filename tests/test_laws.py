"""The control law: formulas by hand, variants, guards, observers, allocation-free step."""

import math
from dataclasses import replace

import numpy as np
import pytest

from flightsw.control import AttitudeController
from flightsw.laws import (
    FAULT_LOW_G1,
    FAULT_NON_FINITE,
    FAULT_NONE,
    capped_sig,
    filter_rate,
    homogeneous,
    sig,
)
from flightsw.onboard_model import onboard_terms
from flightsw.params import LAW_MODES, PARAMS, ParameterSet
from link.errors import ParameterError
from link.model.vehicle import load_vehicle, vehicle_record
from tests.retained import retained_bytes

VEH = load_vehicle()


def _controller(variant="fixed-time", law="paper"):
    c = AttitudeController(VEH, ParameterSet.for_variant(variant, {"CTL_MODE": LAW_MODES[law]}))
    i = c.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"] = math.radians(6), 0.05, math.radians(5), 2400.0
    i["delta"], i["chi1"], i["chi2"] = math.radians(6), 0.3, 0.3
    i["alpha_c"], i["alpha_c_dot"], i["dt"] = math.radians(5), 0.08, 1e-3
    return c


def test_sig():
    assert sig(8.0, 1 / 3) == pytest.approx(2.0)
    assert sig(-8.0, 1 / 3) == pytest.approx(-2.0)
    assert sig(0.0, 0.5) == 0.0
    assert sig(-3.0, 1.0) == -3.0


def test_filter_reduces_to_first_order_lag_for_r_equal_1():
    assert filter_rate(0.2, 0.08, 1.0, 1.0) == pytest.approx(-2 * 0.2 / 0.08)
    assert filter_rate(0.2, 0.08, 5 / 9, 9 / 5) == pytest.approx(-(0.2 ** (5 / 9) + 0.2 ** 1.8) / 0.08)


@pytest.mark.parametrize("variant, r1, r2", [("fixed-time", 5 / 9, 9 / 5), ("finite-time", 5 / 9, 5 / 9),
                                            ("backstepping", 1.0, 1.0)])
def test_first_step_matches_eqs_44_45(variant, r1, r2):
    c = _controller(variant)
    c.step()
    i, o, p = c.inputs[0], c.outputs[0], c.params
    f_a, f_w, g1 = onboard_terms(vehicle_record(VEH)[0], i["v"], i["alpha"], i["theta"], i["omega"],
                                 i["delta"], i["chi1"], i["chi2"])
    s1 = i["alpha"] - i["alpha_c"]
    wzc = -(f_a - i["alpha_c_dot"] + p["CTL_A1"] * sig(s1, r1) + p["CTL_C1"] * sig(s1, r2) + 0.0
            + p["CTL_B1"] * np.sign(s1))
    # first step: the filter starts at its input, so omega_zd = omega_zc and omega_zd' = 0
    s2 = i["omega"] - wzc
    delta = -(f_w - 0.0 + p["CTL_A2"] * sig(s2, r1) + p["CTL_C2"] * sig(s2, r2) + s1 + 0.0
              + p["CTL_B2"] * np.sign(s2)) / g1
    delta = max(-math.radians(20), min(math.radians(20), delta))
    assert o["omega_zc"] == pytest.approx(wzc)
    assert o["s2"] == pytest.approx(s2)
    assert o["delta_cmd"] == pytest.approx(delta)
    assert o["g1"] == pytest.approx(g1) and 25 < g1 < 35
    assert o["fault"] == FAULT_NONE


def test_filter_state_follows_eq_32_between_steps():
    c = _controller()
    c.step()
    wzd0 = c.state[0]["omega_zd"]
    c.inputs[0]["alpha"] += 0.01      # virtual control moves; filter lags it
    c.step()
    o = c.outputs[0]
    assert o["omega_zd"] == pytest.approx(wzd0)
    assert o["omega_zd_dot"] == pytest.approx(filter_rate(wzd0 - o["omega_zc"], 0.08, 5 / 9, 9 / 5))
    assert c.state[0]["omega_zd"] == pytest.approx(wzd0 + 1e-3 * o["omega_zd_dot"])


def test_observer_recovers_a_known_disturbance():
    """alpha' = omega + f_alpha + d with d = 0.5 rad/s and omega' = g1 delta + f_omega - 1.2:
    integrate the true channels next to the law and check d_hat after 1 s."""
    c = _controller()
    rec = vehicle_record(VEH)[0]
    i = c.inputs[0]
    i["dt"] = 1e-4
    alpha, omega, delta = i["alpha"], i["omega"], i["delta"]
    for _ in range(10000):
        i["alpha"], i["omega"], i["delta"] = alpha, omega, delta
        c.step()
        f_a, f_w, g1 = onboard_terms(rec, 2400.0, alpha, i["theta"], omega, delta, 0.3, 0.3)
        alpha += 1e-4 * (omega + f_a + 0.5)
        omega += 1e-4 * (g1 * delta + f_w - 1.2)
        delta = c.outputs[0]["delta_cmd"]
    assert c.outputs[0]["d_alpha_hat"] == pytest.approx(0.5, rel=1e-3)
    assert c.outputs[0]["d_omega_hat"] == pytest.approx(-1.2, rel=1e-3)


@pytest.mark.parametrize("law", ["paper", "flight"])
def test_low_authority_gives_safe_output_and_reset(law):
    c = _controller(law=law)
    c.step()
    last = c.outputs[0]["delta_cmd"]
    c.inputs[0]["v"] = 1.0          # dynamic pressure ~ 0: no authority
    c.step()
    assert c.outputs[0]["fault"] == FAULT_LOW_G1
    assert c.outputs[0]["delta_cmd"] == last
    assert c.state[0]["initialized"] == 0


@pytest.mark.parametrize("law", ["paper", "flight"])
def test_non_finite_input_is_never_propagated(law):
    c = _controller(law=law)
    c.step()
    last = c.outputs[0]["delta_cmd"]
    c.inputs[0]["alpha"] = float("nan")
    c.step()
    assert c.outputs[0]["fault"] == FAULT_NON_FINITE
    assert c.outputs[0]["delta_cmd"] == last
    c.inputs[0]["alpha"] = math.radians(6)
    c.step()
    assert c.outputs[0]["fault"] == FAULT_NONE
    assert all(math.isfinite(c.state[0][f]) for f in ("alpha_hat", "d_alpha_hat", "omega_hat", "omega_zd"))


def test_parameters_are_checked():
    ps = ParameterSet()
    assert ps["CTL_TAU"] == 0.08 and ps["DOB_EPS1"] == 0.015
    for name, value, words in [("CTL_A1", float("nan"), "not finite"), ("CTL_TAU", -1.0, "outside"),
                               ("NO_SUCH", 1.0, "unknown"), ("DOB_A1", 0.4, "outside")]:
        with pytest.raises(ParameterError, match=words):
            ps.set(name, value)
    with pytest.raises(ParameterError, match="variant"):
        ParameterSet.for_variant("pid")
    assert all(len(p.name) <= 16 and p.minimum <= p.default <= p.maximum for p in PARAMS)


@pytest.mark.parametrize("law", ["paper", "flight"])
def test_step_allocates_nothing(law):
    """No memory is retained per step. One retained object per step would be >= 1 MB over
    20000 steps; what numba's dispatcher and the interpreter's free lists keep or release
    once (a few hundred bytes to a few kB, varying run to run) stays far under the bound."""
    c = _controller(law=law)
    grown = retained_bytes(c.step, warm=1000, n=20000)
    assert grown < 64 * 1024, f"{grown} bytes retained over 20000 steps"


# --- the flight law (CTL_MODE = 1) -------------------------------------------------------

def test_flight_law_homogeneous_terms_are_linear_inside_the_layer_and_continuous():
    k, layer = 6.0, 0.01
    assert homogeneous(0.004, k, layer, 5 / 9, 9 / 5, 0.5) == pytest.approx(k * 0.004)
    for r1, r2 in ((5 / 9, 9 / 5), (5 / 9, 5 / 9), (1.0, 1.0)):
        inside = homogeneous(layer * (1 - 1e-9), k, layer, r1, r2, 0.5)
        outside = homogeneous(layer * (1 + 1e-9), k, layer, r1, r2, 0.5)
        assert outside == pytest.approx(inside, rel=1e-6)
        z = 30.0        # the paper's shape outside: z^r1 and z^r2 with z = |v| / layer
        assert homogeneous(-z * layer, k, layer, r1, r2, 0.5) == pytest.approx(
            -k * layer * 0.5 * (z ** r1 + z ** r2))
    assert homogeneous(0.5, k, layer, 1.0, 1.0, 0.5) == pytest.approx(k * 0.5)   # backstepping: k v
    assert capped_sig(0.3, 0.6) == 0.3 and capped_sig(-4.0, 0.5) == pytest.approx(-2.0)


def test_flight_law_first_command_is_the_held_deflection():
    """Bumpless start: whatever the error, the first command is the deflection the actuator
    holds, and the compensated errors start at zero; the same after a re-initialisation."""
    c = _controller(law="flight")
    c.inputs[0]["alpha"] = math.radians(9.0)        # 4 deg off the reference
    c.step()
    o = c.outputs[0]
    assert o["delta_cmd"] == pytest.approx(c.inputs[0]["delta"], abs=1e-9)
    assert o["xi1"] == pytest.approx(o["s1"]) and o["xi2"] == 0.0
    c.inputs[0]["delta"] = math.radians(3.0)
    c.reset()
    c.step()
    assert c.outputs[0]["delta_cmd"] == pytest.approx(math.radians(3.0), abs=1e-9)


def test_flight_law_restart_keeps_the_effectiveness_estimate():
    """F9: a restart (bus outage, FAILSAFE) keeps what was learnt; a non-finite estimate is
    replaced by FLT_EST_INIT; with FLT_EST_GAIN = 0 the estimate never moves."""
    c = _controller(law="flight")
    c.step()
    assert c.outputs[0]["theta_hat"] == 1.0
    c.state[0]["theta_hat"] = 1.3
    c.reset()
    c.step()
    assert c.outputs[0]["theta_hat"] == 1.3
    c.state[0]["theta_hat"] = float("nan")
    c.reset()
    c.step()
    assert c.outputs[0]["theta_hat"] == 1.0
    frozen = AttitudeController(
        VEH, ParameterSet({"FLT_EST_GAIN": 0.0, "FLT_EST_INIT": 0.7, "FLT_EST_HOLD": 0.0})
    )
    frozen.inputs[0] = c.inputs[0]
    for k in range(2000):
        frozen.inputs[0]["delta"] = math.radians(6.0 + 0.5 * math.sin(30e-3 * k))
        frozen.step()
    assert frozen.outputs[0]["theta_hat"] == 0.7


def test_flight_law_commands_respect_the_servo_limits():
    """A demand far beyond the travel: the command stays within the travel and moves no
    faster than the servo can follow, while the unlimited demand is beyond the travel."""
    c = _controller(law="flight")
    c.step()
    c.inputs[0]["alpha_c"] = math.radians(40.0)
    prev = c.outputs[0]["delta_cmd"]
    lim = VEH.elevator_limit_rad
    worst_rate = 0.0
    for _ in range(400):
        c.step()
        d = c.outputs[0]["delta_cmd"]
        assert abs(d) <= lim + 1e-12
        worst_rate = max(worst_rate, abs(d - prev) / 1e-3)
        prev = d
    assert abs(c.outputs[0]["delta_demand"]) > lim
    assert worst_rate < 2.0 * VEH.elevator_rate_limit_rad_s


def test_ctl_mode_is_a_whole_number():
    with pytest.raises(ParameterError, match="whole number"):
        ParameterSet({"CTL_MODE": 0.5})


@pytest.mark.parametrize("law", ["paper", "flight"])
def test_every_command_is_clamped_at_the_vehicle_files_limit(law):
    """The elevator's limit has one source, the vehicle file: both laws' commands, on a
    demand far beyond the travel, stay inside it (a vehicle with a narrower travel moves the
    clamp with it), and the failsafe's trim handed back through ``hold`` is clamped by the
    same function into the outputs."""
    for travel_deg in (20.0, 12.0):
        veh = replace(VEH, elevator_limit_rad=math.radians(travel_deg))
        c = AttitudeController(veh, ParameterSet.for_variant("fixed-time", {"CTL_MODE": LAW_MODES[law]}))
        i = c.inputs[0]
        i["alpha"], i["omega"], i["theta"], i["v"] = math.radians(6), 0.05, math.radians(5), 2400.0
        i["delta"], i["chi1"], i["chi2"], i["dt"] = math.radians(6), 0.3, 0.3, 1e-3
        i["alpha_c"] = math.radians(60.0)
        lim = veh.elevator_limit_rad
        peak = 0.0
        for _ in range(400):
            c.step()
            peak = max(peak, abs(c.outputs[0]["delta_cmd"]))
        assert abs(c.outputs[0]["delta_demand" if law == "flight" else "delta_cmd"]) >= lim
        assert peak == pytest.approx(lim, rel=1e-12) and peak <= lim
        state = c.state.copy()
        assert c.hold(1.0) == lim and c.outputs[0]["delta_cmd"] == lim
        assert c.hold(-1.0) == -lim and c.hold(0.01) == 0.01
        assert c.state.tobytes() == state.tobytes()       # the law's state untouched
