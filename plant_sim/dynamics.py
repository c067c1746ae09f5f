"""Truth model of the variable-span HMW: longitudinal dynamics with the moving wings.

Implements Eq. 17 of the paper with the additional force F_S (Eq. 14) and moments
M_SG, M_SD (Eq. 15) of each wing panel, the elevator servo and the wing actuators, and
integrates all of it with fixed-step RK4.

Decisions (docs/model.md gives the derivations):
- F_S sits on the inertial side (Eq. 5: m dv_f/dt = F_a + G - F_S), so it enters V' and
  alpha' with the opposite sign to the printed Eq. 17. Proven by the momentum test.
- The fuselage body-y acceleration (v_y' + v_x omega_z) inside M_SD comes from the forces
  (aero, gravity, F_S), and omega_z' appears on both sides: the 2x2 linear system in
  (a_y, omega_z') is solved exactly at every derivative evaluation.
- The lumped disturbances d_alpha, d_omega are added to alpha' and omega_z' after that
  solve: they are model error, not forces, and do not enter the wing-mass terms.

State vector x (units SI, angles rad):
    V, alpha, theta, omega_z, delta, delta_dot, chi_1 (left), chi_2 (right)
Inputs held over a step: elevator command (rad), each wing's chi command.
"""

import math

import numpy as np

from link.model.aero import aero_forces, wing_centroid_x
from link.runtime.jit import njit

# State indices.
IV, IALPHA, ITHETA, IOMEGA, IDELTA, IDELTA_DOT, ICHI1, ICHI2 = range(8)
N_STATE = 8
STATE_NAMES = ("v_m_s", "alpha_rad", "theta_rad", "omega_z_rad_s", "delta_rad",
               "delta_dot_rad_s", "chi_left", "chi_right")

# Auxiliary outputs of one derivative evaluation (for logs and the observer's truth).
(A_FSX, A_FSY, A_MSG, A_MSD, A_LIFT, A_DRAG, A_MZ, A_Q,
 A_DALPHA, A_DOMEGA, A_DELTA, A_CHI1, A_CHI2) = range(13)
N_AUX = 13
AUX_NAMES = ("f_sx_n", "f_sy_n", "m_sg_n_m", "m_sd_n_m", "lift_n", "drag_n", "m_z_n_m",
             "q_pa", "d_alpha_rad_s", "d_omega_rad_s2", "delta_rad", "chi_left", "chi_right")

# Plant configuration record: what the scenario and the actuator models set.
PLANT_DTYPE = np.dtype([
    ("d_alpha_amp", "f8"),      # rad/s, Eq. 64: d_alpha = amp sin(t + phase)
    ("d_omega_amp", "f8"),      # rad/s^2, Eq. 65: d_omega = amp cos(t + phase)
    ("d_phase", "f8"),          # rad
    ("servo", "i8"),            # 1: second-order elevator servo; 0: delta follows the command
    ("servo_wn", "f8"), ("servo_zeta", "f8"),
    ("delta_limit", "f8"), ("delta_rate_limit", "f8"),
    ("wing_tau", "f8"), ("wing_rate_limit", "f8"),
    ("chi_max_left", "f8"), ("chi_max_right", "f8"),   # travel limit of each panel
])


@njit(cache=True)
def _clip(x, lo, hi):
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True)
def _wing_rate(chi, chi_cmd, chi_max, cfg):
    """Rate-limited first-order telescoping drive: returns (chi', chi'')."""
    target = _clip(chi_cmd, 0.0, chi_max)
    rate = (target - chi) / cfg.wing_tau
    if rate > cfg.wing_rate_limit:
        return cfg.wing_rate_limit, 0.0
    if rate < -cfg.wing_rate_limit:
        return -cfg.wing_rate_limit, 0.0
    return rate, -rate / cfg.wing_tau   # the command is held over the step


@njit(cache=True)
def derivatives(x, t, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, dx, aux):
    """dx/dt of the truth model at (x, t); fills ``aux`` with forces and moments."""
    v = x[IV]
    alpha = x[IALPHA]
    theta = x[ITHETA]
    omega = x[IOMEGA]

    # Elevator: ideal (follows the command) or a rate-limited second-order servo.
    if cfg.servo == 1:
        delta = x[IDELTA]
        rate_cmd = cfg.servo_wn / (2.0 * cfg.servo_zeta) * (
            _clip(delta_cmd, -cfg.delta_limit, cfg.delta_limit) - delta)
        rate_cmd = _clip(rate_cmd, -cfg.delta_rate_limit, cfg.delta_rate_limit)
        dx[IDELTA] = x[IDELTA_DOT]
        dx[IDELTA_DOT] = 2.0 * cfg.servo_zeta * cfg.servo_wn * (rate_cmd - x[IDELTA_DOT])
    else:
        delta = delta_cmd
        dx[IDELTA] = 0.0
        dx[IDELTA_DOT] = 0.0

    # Wing panels: chi, chi', chi'' -> S_x, S_x', S_x'' (Eq. 13).
    chi1 = x[ICHI1]
    chi2 = x[ICHI2]
    chi1_d, chi1_dd = _wing_rate(chi1, chi1_cmd, cfg.chi_max_left, cfg)
    chi2_d, chi2_dd = _wing_rate(chi2, chi2_cmd, cfg.chi_max_right, cfg)
    dx[ICHI1] = chi1_d
    dx[ICHI2] = chi2_d
    travel = veh.sx_travel
    sx1 = wing_centroid_x(veh, chi1)
    sx2 = wing_centroid_x(veh, chi2)
    sx1_d, sx2_d = -travel * chi1_d, -travel * chi2_d
    sx1_dd, sx2_dd = -travel * chi1_dd, -travel * chi2_dd
    mw = veh.m_wing

    # Aerodynamics (Eqs. 18-20) at the mean morphing rate of the two panels.
    lift, drag, m_z, q = aero_forces(veh, v, alpha, delta, 0.5 * (chi1 + chi2))
    sa, ca = math.sin(alpha), math.cos(alpha)
    m = veh.m
    g = veh.g
    fa_x = lift * sa - drag * ca          # lift along (sin a, cos a), drag along -v_hat
    fa_y = lift * ca + drag * sa
    g_x = -m * g * math.sin(theta)
    g_y = -m * g * math.cos(theta)

    # Implicit coupling of M_SD and F_Sy through a_y and omega_z' (Eqs. 14-15).
    c1 = mw * (sx1 + sx2)                          # sum m_i S_xi
    c2 = mw * (sx1 * sx1 + sx2 * sx2)              # sum m_i S_xi^2
    k3 = 2.0 * omega * mw * (sx1 * sx1_d + sx2 * sx2_d)
    a0 = (fa_y + g_y - 2.0 * omega * mw * (sx1_d + sx2_d)) / m
    m_sg = -c1 * g * math.cos(theta)               # Eq. 15, M_SG
    omega_dot0 = (m_z + m_sg - c1 * a0 - k3) / (veh.j_f + c2 - c1 * c1 / m)
    a_y = a0 - c1 / m * omega_dot0                 # fuselage body-y acceleration
    m_sd = -(c1 * a_y + c2 * omega_dot0 + k3)      # Eq. 15, M_SD
    f_sx = mw * (sx1_dd + sx2_dd) - c1 * omega * omega
    f_sy = c1 * omega_dot0 + 2.0 * omega * mw * (sx1_d + sx2_d)
    a_x = (fa_x + g_x - f_sx) / m

    # Lumped disturbances (Eqs. 64-65).
    d_alpha = cfg.d_alpha_amp * math.sin(t + cfg.d_phase)
    d_omega = cfg.d_omega_amp * math.cos(t + cfg.d_phase)

    dx[IV] = a_x * ca - a_y * sa
    dx[IALPHA] = omega - (a_x * sa + a_y * ca) / v + d_alpha
    dx[ITHETA] = omega
    dx[IOMEGA] = omega_dot0 + d_omega

    aux[A_FSX] = f_sx
    aux[A_FSY] = f_sy
    aux[A_MSG] = m_sg
    aux[A_MSD] = m_sd
    aux[A_LIFT] = lift
    aux[A_DRAG] = drag
    aux[A_MZ] = m_z
    aux[A_Q] = q
    aux[A_DALPHA] = d_alpha
    aux[A_DOMEGA] = d_omega
    aux[A_DELTA] = delta
    aux[A_CHI1] = chi1
    aux[A_CHI2] = chi2


LOST_ALPHA_RAD = 1.0   # |alpha| beyond 57 deg: the vehicle is lost


@njit(cache=True)
def vehicle_lost(x):
    """True when |alpha| left the envelope or the state is no longer finite."""
    return not (abs(x[IALPHA]) < LOST_ALPHA_RAD and math.isfinite(x[IV] + x[IOMEGA] + x[ITHETA]))


# Workspace of rk4_step: rows k1..k4, stage state, stage auxiliaries; wide enough for both.
WORK_ROWS = 6
WORK_COLS = max(N_STATE, N_AUX)


@njit(cache=True)
def rk4_step(x, t, dt, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, work, aux, dx_out):
    """Advance x by one RK4 step in place. ``aux`` and ``dx_out`` receive the forces and
    the derivative at the start of the step (time t). ``work`` is (WORK_ROWS, WORK_COLS);
    its last row receives the auxiliaries of the later stages."""
    assert work.shape[0] >= WORK_ROWS and work.shape[1] >= WORK_COLS
    k1, k2, k3, k4, xs, scratch = work[0], work[1], work[2], work[3], work[4], work[5]
    derivatives(x, t, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, k1, aux)
    for i in range(N_STATE):
        dx_out[i] = k1[i]
        xs[i] = x[i] + 0.5 * dt * k1[i]
    derivatives(xs, t + 0.5 * dt, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, k2, scratch)
    for i in range(N_STATE):
        xs[i] = x[i] + 0.5 * dt * k2[i]
    derivatives(xs, t + 0.5 * dt, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, k3, scratch)
    for i in range(N_STATE):
        xs[i] = x[i] + dt * k3[i]
    derivatives(xs, t + dt, delta_cmd, chi1_cmd, chi2_cmd, veh, cfg, k4, scratch)
    for i in range(N_STATE):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    # Hard stops of the actuators.
    if cfg.servo == 1:
        if x[IDELTA] > cfg.delta_limit:
            x[IDELTA] = cfg.delta_limit
            x[IDELTA_DOT] = min(x[IDELTA_DOT], 0.0)
        elif x[IDELTA] < -cfg.delta_limit:
            x[IDELTA] = -cfg.delta_limit
            x[IDELTA_DOT] = max(x[IDELTA_DOT], 0.0)
    else:
        x[IDELTA] = delta_cmd
    x[ICHI1] = _clip(x[ICHI1], 0.0, cfg.chi_max_left)
    x[ICHI2] = _clip(x[ICHI2], 0.0, cfg.chi_max_right)
