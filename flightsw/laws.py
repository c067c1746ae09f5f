"""The attitude control law: fixed-time disturbance observers (Eqs. 38-41), the
backstepping controller (Eqs. 44-45) and the nonlinear first-order filter (Eq. 32).

Compiled with numba's numpy error model: a division by zero gives inf or nan, never an
exception, and the non-finite guard turns it into the safe output. Pure arithmetic on
preallocated records: ``law_step(params, veh, state, inp, out)`` reads
the inputs, updates the state in place and writes the outputs; it allocates nothing, does
no I/O, reads no clock and logs nothing. Compiled with numba so that the offline runner,
the flight software process and the Monte Carlo campaigns all call this one function.

The three variants of the paper differ only in the exponents r1, r2 (``flightsw.params``).

Records (field: unit):
  inputs   alpha, omega, theta: rad, rad/s, rad (measured); v: m/s; delta: rad (achieved
           deflection, measured); chi1, chi2: measured morph rate of each wing;
           alpha_c, alpha_c_dot: reference, rad and rad/s; dt: s (time since the last step)
  state    alpha_hat, d_alpha_hat, omega_hat, d_omega_hat (observers); omega_zd (filter);
           initialized (0/1)
  outputs  delta_cmd: rad; omega_zc (virtual control), omega_zd, omega_zd_dot, s1, s2,
           d_alpha_hat, d_omega_hat, f_alpha, f_omega, g1; fault: 0 none, 1 low g1,
           2 non-finite (the output is then the last good command and the state is reset)
"""

import math

import numpy as np
from numba import njit

from flightsw.onboard_model import onboard_terms

LAW_INPUTS_DTYPE = np.dtype([
    ("alpha", "f8"), ("omega", "f8"), ("theta", "f8"), ("v", "f8"), ("delta", "f8"),
    ("chi1", "f8"), ("chi2", "f8"), ("alpha_c", "f8"), ("alpha_c_dot", "f8"), ("dt", "f8"),
])
LAW_STATE_DTYPE = np.dtype([
    ("alpha_hat", "f8"), ("d_alpha_hat", "f8"), ("omega_hat", "f8"), ("d_omega_hat", "f8"),
    ("omega_zd", "f8"), ("initialized", "i8"), ("last_good_delta", "f8"),
])
LAW_OUTPUTS_DTYPE = np.dtype([
    ("delta_cmd", "f8"), ("omega_zc", "f8"), ("omega_zd", "f8"), ("omega_zd_dot", "f8"),
    ("s1", "f8"), ("s2", "f8"), ("d_alpha_hat", "f8"), ("d_omega_hat", "f8"),
    ("f_alpha", "f8"), ("f_omega", "f8"), ("g1", "f8"), ("fault", "i8"),
])

FAULT_NONE, FAULT_LOW_G1, FAULT_NON_FINITE = 0, 1, 2


@njit(cache=True, error_model="numpy")
def sig(x, r):
    """sig(x)^r = |x|^r sign(x)."""
    if x > 0.0:
        return x ** r
    if x < 0.0:
        return -((-x) ** r)
    return 0.0


@njit(cache=True, error_model="numpy")
def sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def observer_rates(e_scaled, kappa_a, kappa_b, eps, a_o, b_o):
    """Innovation terms of Eqs. 38-41 for one channel, e_scaled = (y - y_hat) / eps:
    returns (kappa_a phi_a(e), (kappa_b / eps) phi_b(e))."""
    phi_a = sig(e_scaled, a_o) + sig(e_scaled, b_o)
    phi_b = sig(e_scaled, 2.0 * a_o - 1.0) + sig(e_scaled, 2.0 * b_o - 1.0)
    return kappa_a * phi_a, kappa_b / eps * phi_b


@njit(cache=True, error_model="numpy")
def filter_rate(y1, tau, r1, r2):
    """Nonlinear first-order filter, Eq. 32: omega_zd' for y1 = omega_zd - omega_zc."""
    return -(sig(y1, r1) + sig(y1, r2)) / tau


@njit(cache=True, error_model="numpy")
def reset_state(state, inp):
    """(Re-)initialise the law at the measured state: observers at the measurement with
    zero disturbance estimates; the filter output is set on the next step."""
    state.alpha_hat = inp.alpha
    state.omega_hat = inp.omega
    state.d_alpha_hat = 0.0
    state.d_omega_hat = 0.0
    state.omega_zd = 0.0
    state.initialized = 0


@njit(cache=True, error_model="numpy")
def law_step(p, veh, state, inp, out):
    """One step of observer + controller + filter (see module docstring)."""
    if state.initialized == 0:
        state.alpha_hat = inp.alpha
        state.omega_hat = inp.omega
        state.d_alpha_hat = 0.0
        state.d_omega_hat = 0.0
    dt = inp.dt
    f_alpha, f_omega, g1 = onboard_terms(veh, inp.v, inp.alpha, inp.theta, inp.omega,
                                         inp.delta, inp.chi1, inp.chi2)
    d_alpha_hat = state.d_alpha_hat
    d_omega_hat = state.d_omega_hat

    # Controller, Eq. 44: virtual control of the alpha loop.
    s1 = inp.alpha - inp.alpha_c
    omega_zc = -(f_alpha - inp.alpha_c_dot + p.a1 * sig(s1, p.r1) + p.c1 * sig(s1, p.r2)
                 + d_alpha_hat + p.b1 * sign(s1))
    if state.initialized == 0:
        state.omega_zd = omega_zc
        state.initialized = 1
    # Filter, Eq. 32.
    omega_zd = state.omega_zd
    omega_zd_dot = filter_rate(omega_zd - omega_zc, p.tau, p.r1, p.r2)
    # Controller, Eq. 45: elevator command of the pitch-rate loop.
    s2 = inp.omega - omega_zd
    demand = (f_omega - omega_zd_dot + p.a2 * sig(s2, p.r1) + p.c2 * sig(s2, p.r2) + s1
              + d_omega_hat + p.b2 * sign(s2))

    fault = FAULT_NONE
    if not (g1 > p.g1_min):   # also catches NaN
        fault = FAULT_LOW_G1
    delta_cmd = -demand / g1 if fault == FAULT_NONE else state.last_good_delta
    if delta_cmd > p.delta_limit:
        delta_cmd = p.delta_limit
    elif delta_cmd < -p.delta_limit:
        delta_cmd = -p.delta_limit

    # Observers, Eqs. 38-41 (forward Euler over dt), driven by the achieved deflection.
    ia, ida = observer_rates((inp.alpha - state.alpha_hat) / p.eps1, p.k1, p.k2, p.eps1, p.a1o, p.b1o)
    iw, idw = observer_rates((inp.omega - state.omega_hat) / p.eps2, p.k3, p.k4, p.eps2, p.a2o, p.b2o)
    alpha_hat = state.alpha_hat + dt * (ia + d_alpha_hat + f_alpha + inp.omega)
    d_alpha_hat_next = d_alpha_hat + dt * ida
    omega_hat = state.omega_hat + dt * (iw + d_omega_hat + f_omega + g1 * inp.delta)
    d_omega_hat_next = d_omega_hat + dt * idw
    omega_zd_next = omega_zd + dt * omega_zd_dot

    if fault == FAULT_NONE and not math.isfinite(
            delta_cmd + alpha_hat + d_alpha_hat_next + omega_hat + d_omega_hat_next + omega_zd_next):
        fault = FAULT_NON_FINITE
    if fault != FAULT_NONE:
        # Safe output, and never propagate a bad state: start over from the measurement.
        out.delta_cmd = state.last_good_delta
        reset_state(state, inp)
    else:
        out.delta_cmd = delta_cmd
        state.last_good_delta = delta_cmd
        state.alpha_hat = alpha_hat
        state.d_alpha_hat = d_alpha_hat_next
        state.omega_hat = omega_hat
        state.d_omega_hat = d_omega_hat_next
        state.omega_zd = omega_zd_next
    out.fault = fault
    out.omega_zc = omega_zc
    out.omega_zd = omega_zd
    out.omega_zd_dot = omega_zd_dot
    out.s1 = s1
    out.s2 = s2
    out.d_alpha_hat = d_alpha_hat
    out.d_omega_hat = d_omega_hat
    out.f_alpha = f_alpha
    out.f_omega = f_omega
    out.g1 = g1


@njit(cache=True, error_model="numpy")
def law_step_arrays(p, veh, state, inp, out):
    """``law_step`` on the one-element record arrays themselves: called from Python, numba
    types arrays faster than record scalars (1.5 us against 6 us a call)."""
    law_step(p[0], veh[0], state[0], inp[0], out[0])


# Index of each input field in the input record viewed as float64 (every field is f8).
INPUT_INDEX = {name: i for i, name in enumerate(LAW_INPUTS_DTYPE.names)}
assert all(LAW_INPUTS_DTYPE[n] == np.float64 for n in LAW_INPUTS_DTYPE.names)
