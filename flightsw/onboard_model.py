"""The onboard nominal model: f_alpha, f_omega and g1 of the strict-feedback form (Eq. 28).

Evaluated every control tick from the measured states and the measured chi of each wing,
with the nominal vehicle data (no uncertainty; the flight software never sees the truth).

What it keeps of the wing-mass terms (docs/control.md):
- the gravity moment of the panels M_SG and the quasi-static part of M_SD (panel mass
  carried along with the fuselage's body-y acceleration), with the omega_z' coupling
  solved exactly: it appears as the effective inertia
  J_eff = J_f + sum m_i S_xi^2 - (sum m_i S_xi)^2 / m;
- the centripetal part of F_Sx.
It neglects the panels' own motion (S_x', S_x'': Coriolis and relative acceleration): the
observers see those as part of the lumped disturbances.
"""

import math

from link.model.aero import aero_forces, elevator_moment_slope, wing_centroid_x
from link.runtime.jit import njit


@njit(cache=True, error_model="numpy")
def onboard_terms(veh, v_m_s, alpha, theta, omega, delta, chi1, chi2):
    """Returns (f_alpha [rad/s], f_omega [rad/s^2], g1 [1/s^2]) of Eq. 28.

    ``delta`` is the achieved elevator deflection (its square and cube terms belong to
    f_omega; the linear term is g1 * delta).
    """
    chi = 0.5 * (chi1 + chi2)
    lift, drag, m_z, q = aero_forces(veh, v_m_s, alpha, delta, chi)
    sa, ca = math.sin(alpha), math.cos(alpha)
    m, g = veh.m, veh.g
    mw = veh.m_wing
    sx1 = wing_centroid_x(veh, chi1)
    sx2 = wing_centroid_x(veh, chi2)
    c1 = mw * (sx1 + sx2)
    c2 = mw * (sx1 * sx1 + sx2 * sx2)
    j_eff = veh.j_f + c2 - c1 * c1 / m
    qsl = q * veh.s0 * veh.l0
    m_delta = qsl * elevator_moment_slope(veh, chi)
    g1 = m_delta / j_eff
    a0 = (lift * ca + drag * sa - m * g * math.cos(theta)) / m   # body-y accel, aero + gravity
    m_sg = -c1 * g * math.cos(theta)
    # Everything of omega_z' but the linear elevator term.
    f_omega = (m_z - m_delta * delta + m_sg - c1 * a0) / j_eff
    omega_dot = f_omega + g1 * delta
    f_sx = -c1 * omega * omega
    f_sy = c1 * omega_dot
    f_alpha = (-lift + m * g * math.cos(theta - alpha) + f_sx * sa + f_sy * ca) / (m * v_m_s)
    return f_alpha, f_omega, g1


@njit(cache=True, error_model="numpy")
def lumped_disturbances(veh, v_m_s, alpha, theta, omega, delta, chi1, chi2, alpha_dot, omega_dot):
    """The lumped disturbances of Eq. 28 as the observers see them: the true derivatives
    (``alpha_dot``, ``omega_dot``) minus the onboard model's prediction at the true state.
    Returns (d_alpha [rad/s], d_omega [rad/s^2]); the offline loop's log writer and the
    recorder's both call this (tools.system.closed_loop.log_row, tools.system.recorder)."""
    f_alpha, f_omega, g1 = onboard_terms(veh, v_m_s, alpha, theta, omega, delta, chi1, chi2)
    return alpha_dot - omega - f_alpha, omega_dot - g1 * delta - f_omega


@njit(cache=True, error_model="numpy")
def onboard_trim(veh, v_m_s, alpha, theta, chi1, chi2, delta0):
    """The elevator deflection that zeroes the onboard model's pitch acceleration at this
    flight condition (omega = 0): delta = -f_omega(delta) / g1, iterated from delta0 (the
    square and cube terms of f_omega in delta are small). The failsafe command."""
    delta = delta0
    for _ in range(6):
        f_alpha, f_omega, g1 = onboard_terms(veh, v_m_s, alpha, theta, 0.0, delta, chi1, chi2)
        if not g1 > 0.0:
            return delta0
        delta = -f_omega / g1
    return delta
