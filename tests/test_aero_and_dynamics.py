"""Hand-computed values of the model equations, the momentum test, trim."""

import math

import numpy as np
import pytest

from link.model.aero import aero_forces, poly_alpha, poly_delta, wing_centroid_x
from link.model.vehicle import load_vehicle, vehicle_record
from plant_sim.dynamics import (
    A_FSX,
    A_FSY,
    A_MSD,
    A_MSG,
    IALPHA,
    ICHI1,
    ICHI2,
    IOMEGA,
    ITHETA,
    IV,
    N_AUX,
    N_STATE,
    PLANT_DTYPE,
    WORK_COLS,
    WORK_ROWS,
    derivatives,
    rk4_step,
)
from plant_sim.trim import trim_point

VEH = load_vehicle()


def _cfg(**kw):
    cfg = np.zeros(1, dtype=PLANT_DTYPE)
    c = cfg[0]
    c["servo"] = 0
    c["wing_tau"], c["wing_rate_limit"] = 0.05, 1e6
    c["chi_max_left"] = c["chi_max_right"] = 1.0
    c["delta_limit"], c["delta_rate_limit"] = math.pi, 1e6
    for k, v in kw.items():
        c[k] = v
    return cfg


def test_polynomials_by_hand():
    m = np.array([[1.0, 2.0, 3.0], [0.5, -1.0, 4.0]])
    chi, a, d = 0.4, 0.1, 0.2
    assert poly_alpha(m, chi, a) == pytest.approx((1 + 0.2) + (2 - 0.4) * 0.1 + (3 + 1.6) * 0.01)
    assert poly_delta(m, chi, d) == pytest.approx((1 + 0.2) * 0.2 + (2 - 0.4) * 0.04 + (3 + 1.6) * 0.008)


def test_aero_forces_by_hand():
    rec = vehicle_record(VEH)
    v, a, d, chi = 2400.0, math.radians(5), math.radians(2), 0.5
    lift, drag, mz, q = aero_forces(rec[0], v, a, d, chi)
    q_ref = 0.5 * VEH.density_kg_m3 * v * v
    cl = 0.73175 * a * (1 + 0.25 * chi) - 0.0422 * d
    cd = (0.00528736 + 0.00608046 * a + 0.90413856 * a * a) * (1 + 0.25 * chi) + 0.0457 * d * d
    cm = -9.4833e-7 + (-0.03571979 - 0.0075034 * chi) * a + 0.0062258 * a * a + 0.0292 * d
    assert q == pytest.approx(q_ref)
    assert lift == pytest.approx(q_ref * 0.837 * cl)
    assert drag == pytest.approx(q_ref * 0.837 * cd)
    assert mz == pytest.approx(q_ref * 0.837 * 1.219 * cm)
    # uncertainty scales every coefficient
    lift2, _, mz2, _ = aero_forces(vehicle_record(VEH, 0.6)[0], v, a, d, chi)
    assert lift2 == pytest.approx(0.6 * lift) and mz2 == pytest.approx(0.6 * mz)


def test_wing_geometry():
    rec = vehicle_record(VEH)[0]
    assert wing_centroid_x(rec, 0.0) == pytest.approx(0.10)
    assert wing_centroid_x(rec, 1.0) == pytest.approx(0.10 - 0.3)


def test_rigid_derivatives_by_hand():
    """Wings at rest, omega = 0: Eq. 17 reduces to the rigid-body point-mass equations,
    plus M_SG and the panel mass carried by the fuselage acceleration."""
    rec = vehicle_record(VEH)
    x = np.zeros(N_STATE)
    x[IV], x[IALPHA], x[ITHETA] = 2400.0, math.radians(4), math.radians(6)
    x[ICHI1] = x[ICHI2] = 0.5
    delta = math.radians(3)
    dx, aux = np.zeros(N_STATE), np.zeros(N_AUX)
    derivatives(x, 0.0, delta, 0.5, 0.5, rec[0], _cfg()[0], dx, aux)
    lift, drag, mz, _ = aero_forces(rec[0], x[IV], x[IALPHA], delta, 0.5)
    m, g, a, th = VEH.mass_kg, VEH.gravity_m_s2, x[IALPHA], x[ITHETA]
    sx = 0.10 - 0.5 * 0.3
    c1, c2 = 2 * 20.0 * sx, 2 * 20.0 * sx * sx
    a0 = (lift * math.cos(a) + drag * math.sin(a) - m * g * math.cos(th)) / m
    msg = -c1 * g * math.cos(th)
    wdot = (mz + msg - c1 * a0) / (VEH.fuselage_inertia_kg_m2 + c2 - c1 * c1 / m)
    ay = a0 - c1 / m * wdot
    fsy = c1 * wdot
    assert aux[A_MSG] == pytest.approx(msg)
    assert aux[A_FSX] == pytest.approx(0.0, abs=1e-12)
    assert aux[A_FSY] == pytest.approx(fsy)
    assert aux[A_MSD] == pytest.approx(-(c1 * ay + c2 * wdot))
    assert dx[IOMEGA] == pytest.approx(wdot)
    # V' and alpha' with F_S on the inertial side (Eq. 5).
    ax = (lift * math.sin(a) - drag * math.cos(a) - m * g * math.sin(th)) / m
    assert dx[IV] == pytest.approx(ax * math.cos(a) - ay * math.sin(a))
    assert dx[IALPHA] == pytest.approx(-(ax * math.sin(a) + ay * math.cos(a)) / x[IV])
    # Equivalent textbook form when F_Sy is small: alpha' ~ -L/(mV) + g cos(theta - alpha)/V
    assert dx[IALPHA] == pytest.approx(
        -lift / (m * x[IV]) + g * math.cos(th - a) / x[IV] + fsy * math.cos(a) / (m * x[IV])
    )
    assert dx[ITHETA] == 0.0


def test_disturbances_enter_alpha_and_omega():
    rec = vehicle_record(VEH)
    x = np.zeros(N_STATE)
    x[IV], x[IALPHA], x[ITHETA] = 2400.0, 0.05, 0.05
    base, dist, aux = np.zeros(N_STATE), np.zeros(N_STATE), np.zeros(N_AUX)
    derivatives(x, 0.7, 0.1, 0.0, 0.0, rec[0], _cfg()[0], base, aux)
    derivatives(x, 0.7, 0.1, 0.0, 0.0, rec[0], _cfg(d_alpha_amp=1.0, d_omega_amp=0.8)[0], dist, aux)
    assert dist[IALPHA] - base[IALPHA] == pytest.approx(math.sin(0.7))
    assert dist[IOMEGA] - base[IOMEGA] == pytest.approx(0.8 * math.cos(0.7))
    assert dist[IV] == base[IV]   # the lumped disturbance is not a force


def _inertial_momentum(x, rec, chi_rate):
    """m v_f + sum m_i v_Si, in the inertial frame (v_Si = S_i' + omega x S_i)."""
    m = rec["m"]
    v, a, th, w = x[IV], x[IALPHA], x[ITHETA], x[IOMEGA]
    p_body = np.array([m * v * math.cos(a), -m * v * math.sin(a)])
    for chi, rate in ((x[ICHI1], chi_rate[0]), (x[ICHI2], chi_rate[1])):
        sx = rec["sx_stowed"] - chi * rec["sx_travel"]
        p_body += rec["m_wing"] * np.array([-rec["sx_travel"] * rate, w * sx])
    c, s = math.cos(th), math.sin(th)
    return np.array([c * p_body[0] - s * p_body[1], s * p_body[0] + c * p_body[1]])


def test_moving_wings_conserve_total_momentum():
    """Aerodynamics and gravity off: the wing motion must leave the total momentum of
    fuselage plus wings unchanged. This fixes the sign of F_S in V' and alpha'.

    The panels move asymmetrically (left out, right part-way) while the vehicle pitches,
    so the relative, Coriolis, Euler and centripetal terms of F_S all act."""
    rec = vehicle_record(VEH, aero_scale=0.0)
    rec[0]["g"] = 0.0
    cfg = _cfg(wing_tau=0.3)
    x = np.zeros(N_STATE)
    x[IV], x[IALPHA], x[ITHETA], x[IOMEGA] = 50.0, 0.3, 0.1, 0.4
    cmd = (1.0, 0.3)
    work, aux, dx = np.zeros((WORK_ROWS, WORK_COLS)), np.zeros(N_AUX), np.zeros(N_STATE)
    derivatives(x, 0.0, 0.0, cmd[0], cmd[1], rec[0], cfg[0], dx, aux)
    p0 = _inertial_momentum(x, rec[0], dx[[ICHI1, ICHI2]])
    exchanged = rec[0]["m_wing"] * rec[0]["sx_travel"] * float(np.max(np.abs(dx[[ICHI1, ICHI2]])))
    dt, worst, pushed = 1e-4, 0.0, 0.0
    for k in range(20000):   # 2 s
        rk4_step(x, k * dt, dt, 0.0, cmd[0], cmd[1], rec[0], cfg[0], work, aux, dx)
        derivatives(x, (k + 1) * dt, 0.0, cmd[0], cmd[1], rec[0], cfg[0], dx, aux)
        p = _inertial_momentum(x, rec[0], dx[[ICHI1, ICHI2]])
        worst = max(worst, float(np.max(np.abs(p - p0))))
        pushed = max(pushed, abs(aux[A_FSX]) + abs(aux[A_FSY]))
    assert pushed > 1.0                        # the wings did push on the fuselage
    assert exchanged > 5.0                     # kg m/s carried by the panels at the start
    assert worst < 1e-8 * exchanged            # conserved to RK4 round-off
    assert 0.5 < x[ICHI1] < 1.0 and 0.2 < x[ICHI2] < 0.3


def test_fuselage_recoils_against_the_wings():
    """F_S is on the inertial side (Eq. 5): the fuselage accelerates against the wings'
    relative acceleration. The printed sign of Eq. 17 would push it the same way."""
    rec = vehicle_record(VEH, aero_scale=0.0)[0]
    x = np.zeros(N_STATE)
    x[IV] = 50.0
    dx, aux = np.zeros(N_STATE), np.zeros(N_AUX)
    derivatives(x, 0.0, 0.0, 1.0, 1.0, rec, _cfg()[0], dx, aux)
    assert abs(aux[A_FSX]) > 1.0
    assert dx[IV] == pytest.approx(-aux[A_FSX] / VEH.mass_kg)


@pytest.mark.parametrize("chi", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("alpha_deg", [0.0, 5.0, 10.0])
def test_trim_is_an_equilibrium(chi, alpha_deg):
    rec = vehicle_record(VEH)
    tp = trim_point(rec, 2400.0, math.radians(alpha_deg), chi)
    assert abs(tp["omega_dot_rad_s2"]) < 1e-9
    assert abs(math.degrees(tp["delta_rad"])) < 15.0            # well inside +-20 deg
    if alpha_deg == 5.0:
        assert abs(tp["alpha_dot_rad_s"]) < 1e-3                # lift ~ weight at the design point
    if alpha_deg == 5.0 and chi == 0.5:
        assert abs(tp["lift_n"] / (VEH.mass_kg * VEH.gravity_m_s2) - 1.0) < 0.005
