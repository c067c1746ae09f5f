"""The offline closed loop: the plant's RK4 truth model and the flight software's law in one
compiled loop.

This module only composes: it calls ``plant_sim.dynamics.rk4_step``, ``plant_sim.sensors.
measure`` and ``flightsw.laws.control_step`` (the same functions the two processes call), with
the sampling of the chosen mode:
- ideal: the law runs at every integration step (10 kHz), sees the exact states, and its
  command is applied at once; the elevator follows the command exactly;
- realistic: the law runs every ``ctrl_div`` steps (1 kHz) on quantized, noisy samples,
  its command goes out one control period later (zero-order hold), and the second-order
  elevator servo with its limits and the rate-limited wing drives act on the truth.
"""


import numpy as np

from flightsw.guidance import alpha_reference, morph_command
from flightsw.laws import control_step
from flightsw.onboard_model import lumped_disturbances
from link.runtime.jit import njit
from plant_sim.dynamics import (
    A_DELTA,
    A_FSX,
    A_FSY,
    A_MSD,
    A_MSG,
    IALPHA,
    ICHI1,
    ICHI2,
    IDELTA,
    IOMEGA,
    ITHETA,
    IV,
    N_AUX,
    N_STATE,
    WORK_COLS,
    WORK_ROWS,
    rk4_step,
    vehicle_lost,
)
from plant_sim.sensors import M_ALPHA, M_CHI1, M_CHI2, M_DELTA, M_OMEGA, M_THETA, M_V, N_MEAS, measure
from tools.system.schema import (
    L_ALPHA,
    L_ALPHA_REF,
    L_CHI1,
    L_CHI2,
    L_DA,
    L_DA_HAT,
    L_DELTA,
    L_DELTA_CMD,
    L_DW,
    L_DW_HAT,
    L_FAULT,
    L_FSX,
    L_FSY,
    L_MSD,
    L_MSG,
    L_OMEGA,
    L_T,
    L_THETA,
    L_TV,
    L_V,
    L_WZC,
    L_WZD,
)


@njit(cache=True)
def log_row(log, row, veh_nom, t, x0, dx, aux, delta_cmd, tv, d_alpha_hat, d_omega_hat, omega_zc, omega_zd,
            fault):
    """Row ``row`` of the flight log (tools.system.schema) from the truth at t (state ``x0``,
    its derivative ``dx``, the plant's auxiliary outputs ``aux``), the command the plant
    applied, the elevator travel so far and the law's outputs: the one writer of the
    layout, for the offline loop and for a two-process flight's join."""
    delta = aux[A_DELTA]
    # Lumped disturbances as the observer sees them: the true derivative minus the
    # onboard nominal model's prediction at the true state.
    d_alpha, d_omega = lumped_disturbances(veh_nom, x0[IV], x0[IALPHA], x0[ITHETA], x0[IOMEGA], delta,
                                           x0[ICHI1], x0[ICHI2], dx[IALPHA], dx[IOMEGA])
    log[row, L_T] = t
    log[row, L_ALPHA] = x0[IALPHA]
    log[row, L_ALPHA_REF] = alpha_reference(t)[0]
    log[row, L_DELTA] = delta
    log[row, L_DELTA_CMD] = delta_cmd
    log[row, L_OMEGA] = x0[IOMEGA]
    log[row, L_THETA] = x0[ITHETA]
    log[row, L_V] = x0[IV]
    log[row, L_CHI1] = x0[ICHI1]
    log[row, L_CHI2] = x0[ICHI2]
    log[row, L_DA] = d_alpha
    log[row, L_DA_HAT] = d_alpha_hat
    log[row, L_DW] = d_omega
    log[row, L_DW_HAT] = d_omega_hat
    log[row, L_FSX] = aux[A_FSX]
    log[row, L_FSY] = aux[A_FSY]
    log[row, L_MSG] = aux[A_MSG]
    log[row, L_MSD] = aux[A_MSD]
    log[row, L_TV] = tv
    log[row, L_WZC] = omega_zc
    log[row, L_WZD] = omega_zd
    log[row, L_FAULT] = fault


@njit(cache=True)
def simulate(x, dt, n_steps, ctrl_div, delay, law_p, law_s, law_in, law_out, veh_nom,
             veh_true, plant_cfg, sens_cfg, morph_ts, morph_enabled, log, log_div):
    """Fly ``n_steps`` integration steps of ``dt`` from t = 0; log every ``log_div`` steps.

    Returns the number of steps flown (less than n_steps if the vehicle was lost or the
    state became non-finite). Records, the state and the log come from the caller; the
    integrator's scratch arrays are made once per run, before the first step.
    """
    work = np.empty((WORK_ROWS, WORK_COLS))
    aux = np.empty(N_AUX)
    dx = np.empty(N_STATE)
    meas = np.empty(N_MEAS)
    meas_raw = np.empty(N_MEAS)
    x0 = np.empty(N_STATE)
    delta_applied = x[IDELTA]
    delta_pending = x[IDELTA]
    chi_cmd = 0.0
    tv = 0.0
    delta_prev = x[IDELTA]
    row = 0
    for k in range(n_steps):
        t = k * dt
        if k % ctrl_div == 0:
            measure(x, sens_cfg, meas, meas_raw, k // ctrl_div)
            law_in.alpha = meas[M_ALPHA]
            law_in.v = meas[M_V]
            law_in.omega = meas[M_OMEGA]
            law_in.theta = meas[M_THETA]
            law_in.delta = meas[M_DELTA]
            law_in.chi1 = meas[M_CHI1]
            law_in.chi2 = meas[M_CHI2]
            a_c, a_c_dot = alpha_reference(t)
            law_in.alpha_c = a_c
            law_in.alpha_c_dot = a_c_dot
            law_in.dt = ctrl_div * dt
            control_step(law_p, veh_nom, law_s, law_in, law_out)
            chi_cmd = morph_command(t, morph_ts, morph_enabled)
            if delay == 1:
                delta_applied = delta_pending
                delta_pending = law_out.delta_cmd
            else:
                delta_applied = law_out.delta_cmd
        log_now = k % log_div == 0 and row < log.shape[0]
        if log_now:
            for i in range(N_STATE):
                x0[i] = x[i]
        rk4_step(x, t, dt, delta_applied, chi_cmd, chi_cmd, veh_true, plant_cfg, work, aux, dx)
        if log_now:
            log_row(log, row, veh_nom, t, x0, dx, aux, delta_applied, tv, law_out.d_alpha_hat,
                    law_out.d_omega_hat, law_out.omega_zc, law_out.omega_zd, law_out.fault)
            row += 1
        tv += abs(x[IDELTA] - delta_prev)
        delta_prev = x[IDELTA]
        if vehicle_lost(x):
            return k + 1
    return n_steps
