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

from flightsw.engagement_mpc import (
    MPC_MAX_SLICES,
    MPC_PLAN_MAX_AGE_S,
    MPC_REST_S,
    MPC_STATE_FIELDS,
    admm_run,
    plan_command,
    plan_complete,
    plan_error_bound,
    plan_pitch_rate,
    plan_setup,
)
from flightsw.onboard_model import onboard_terms
from link.runtime.jit import njit

LAW_INPUTS_DTYPE = np.dtype([
    ("alpha", "f8"), ("omega", "f8"), ("theta", "f8"), ("v", "f8"), ("delta", "f8"),
    ("chi1", "f8"), ("chi2", "f8"), ("alpha_c", "f8"), ("alpha_c_dot", "f8"), ("dt", "f8"),
])
N_DELAY_SLOTS = 4   # the flight law's elevator command history (FLT_DELAY_TK <= 4)
LAW_STATE_DTYPE = np.dtype([
    ("alpha_hat", "f8"), ("d_alpha_hat", "f8"), ("omega_hat", "f8"), ("d_omega_hat", "f8"),
    ("omega_zd", "f8"), ("initialized", "i8"), ("last_good_delta", "f8"),
    # Flight law only: command filter of the pitch rate (omega_zd above and its rate),
    # the onboard servo model (deflection and rate), compensating signals, command history.
    # Each filter and servo model twice: with the limits (what will happen) and without
    # (what the law asked for); the compensating signals are split the same way.
    ("omega_zd_dot", "f8"), ("wzu", "f8"), ("wzu_dot", "f8"),
    ("delta_f", "f8"), ("delta_f_dot", "f8"), ("dfu", "f8"), ("dfu_dot", "f8"),
    ("srv_delta", "f8"), ("srv_rate", "f8"), ("sru", "f8"), ("sru_rate", "f8"),
    ("cmd_hist", "f8", (N_DELAY_SLOTS,)), ("cmu_hist", "f8", (N_DELAY_SLOTS,)),
    ("xi1", "f8"), ("xi2", "f8"), ("xi1s", "f8"), ("xi2s", "f8"),
    ("r_alpha_hat", "f8"), ("r_omega_hat", "f8"),
    # Flight law, F9: the elevator-effectiveness estimate theta_hat (share of the model's
    # g1), the regressor's replica of the pitch observer (e, d, r), the high-pass filters'
    # low-pass states of the regressor and of the target, the probe's phase, the lock-in's
    # demodulated regressor and target (cos, sin parts), the hold after a (re)start (s).
    ("theta_hat", "f8"), ("est_e", "f8"), ("est_d", "f8"), ("est_r", "f8"),
    ("est_phi_lp", "f8"), ("est_phi_lpd", "f8"), ("est_y_lp", "f8"), ("est_y_lpd", "f8"),
    ("probe_phase", "f8"), ("est_phi_c", "f8"), ("est_phi_s", "f8"), ("est_y_c", "f8"), ("est_y_s", "f8"),
    ("est_hold", "f8"),
    # Flight law, F11: the confidence in the estimate (0 at start, 1 learnt) and the low-pass
    # of the pitch disturbance estimate the command uses until then.
    ("est_conf", "f8"), ("d_omega_lp", "f8"),
    # Flight law, F10: the engagement planner's status and preallocated workspace.
    *MPC_STATE_FIELDS,
])
LAW_OUTPUTS_DTYPE = np.dtype([
    ("delta_cmd", "f8"), ("omega_zc", "f8"), ("omega_zd", "f8"), ("omega_zd_dot", "f8"),
    ("s1", "f8"), ("s2", "f8"), ("d_alpha_hat", "f8"), ("d_omega_hat", "f8"),
    ("f_alpha", "f8"), ("f_omega", "f8"), ("g1", "f8"), ("fault", "i8"),
    # Flight law only (0 in the paper law): compensating signals, the servo model's
    # predicted deflection, the unlimited command.
    ("xi1", "f8"), ("xi2", "f8"), ("xi1s", "f8"), ("xi2s", "f8"), ("delta_model", "f8"),
    ("delta_demand", "f8"), ("theta_hat", "f8"),
    ("mpc_on", "i8"),        # F10: 1 while the engagement planner flies the vehicle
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
def write_outputs(out, fault, omega_zc, omega_zd, omega_zd_dot, s1, s2, d_alpha_hat, d_omega_hat,
                  f_alpha, f_omega, g1):
    """The outputs both laws report."""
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
def limit_command(p, delta):
    """The elevator command's one clamp, at ``p.delta_limit`` (the vehicle file's travel,
    ``flightsw.params.write_law_record``): the paper law's command and the failsafe's
    (``control_hold``) go through it; the flight law's ends in its servo model's travel, the
    same limit (docs/control.md, "Guards")."""
    lim = p.delta_limit
    return lim if delta > lim else (-lim if delta < -lim else delta)


@njit(cache=True, error_model="numpy", inline="always")
def command_or_restart(state, inp, out, fault, delta_cmd):
    """Both laws' guard at the output: on a fault the last good command and a restart from
    the measurement (a bad state is never propagated); else ``delta_cmd``, which becomes the
    last good one. Returns True when the caller commits its next state."""
    if fault != FAULT_NONE:
        out.delta_cmd = state.last_good_delta
        reset_state(state, inp)
        return False
    out.delta_cmd = delta_cmd
    state.last_good_delta = delta_cmd
    return True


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
    delta_cmd = limit_command(p, -demand / g1 if fault == FAULT_NONE else state.last_good_delta)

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
    if command_or_restart(state, inp, out, fault, delta_cmd):
        state.alpha_hat = alpha_hat
        state.d_alpha_hat = d_alpha_hat_next
        state.omega_hat = omega_hat
        state.d_omega_hat = d_omega_hat_next
        state.omega_zd = omega_zd_next
    write_outputs(out, fault, omega_zc, omega_zd, omega_zd_dot, s1, s2, d_alpha_hat, d_omega_hat,
                  f_alpha, f_omega, g1)


# Index of each input field in the input record viewed as float64 (every field is f8).
INPUT_INDEX = {name: i for i, name in enumerate(LAW_INPUTS_DTYPE.names)}
assert all(LAW_INPUTS_DTYPE[n] == np.float64 for n in LAW_INPUTS_DTYPE.names)


# ---------------------------------------------------------------------------------------
# The flight law (CTL_MODE = 1, docs/control.md "Flight law"): the paper's observers,
# backstepping and command filter, made to fly the vehicle's elevator servo.
# ---------------------------------------------------------------------------------------

@njit(cache=True, error_model="numpy")
def capped_sig(x, r):
    """sig(x)^r outside |x| < 1, x inside: continuous, slope 1 at zero (for the observers'
    scaled errors, whose layer is |y - y_hat| < eps)."""
    if x > 1.0:
        return x ** r
    if x < -1.0:
        return -((-x) ** r)
    return x


@njit(cache=True, error_model="numpy")
def observer3_rates(e, w, eps, a, b):
    """Innovation terms of the flight law's observer for one channel, e = (y - y_hat) / eps:
    the paper's uniform powers a, 2a - 1 (and b, 2b - 1) extended by one order (3a - 2,
    3b - 2) for the disturbance's rate, each term linear inside |e| < 1. Inside the layer
    the observer is linear with a triple pole at -w: gains 3w, 3w^2, w^3.
    Returns (y_hat' term, d_hat' term, r_hat' term)."""
    p1 = 0.5 * (capped_sig(e, a) + capped_sig(e, b))
    p2 = 0.5 * (capped_sig(e, 2.0 * a - 1.0) + capped_sig(e, 2.0 * b - 1.0))
    p3 = 0.5 * (capped_sig(e, 3.0 * a - 2.0) + capped_sig(e, 3.0 * b - 2.0))
    return 3.0 * w * eps * p1, 3.0 * w * w * eps * p2, w * w * w * eps * p3


@njit(cache=True, error_model="numpy")
def homogeneous(v, k, layer, r1, r2, w1):
    """The flight law's a sig(v)^r1 + c sig(v)^r2: k v inside |v| <= layer; outside,
    k layer (w1 z^r1 + (1 - w1) z^r2) sign(v) with z = |v| / layer, w1 = a / (a + c).
    Continuous at the layer; linear gain k there (the budgeted bandwidth)."""
    z = v / layer
    if z > 1.0:
        return k * layer * (w1 * z ** r1 + (1.0 - w1) * z ** r2)
    if z < -1.0:
        return -k * layer * (w1 * (-z) ** r1 + (1.0 - w1) * (-z) ** r2)
    return k * v


@njit(cache=True, error_model="numpy")
def saturate(x):
    """sign(x) with a boundary layer: x inside |x| < 1."""
    return 1.0 if x > 1.0 else (-1.0 if x < -1.0 else x)


@njit(cache=True, error_model="numpy")
def clip(x, limit):
    return limit if x > limit else (-limit if x < -limit else x)


@njit(cache=True, error_model="numpy")
def second_order_limited(q, q_dot, target, wn, zeta, rate_limit, dt):
    """One step of dt of Farrell's magnitude-free command filter
    q'' = 2 zeta wn (S_R(wn / (2 zeta) (target - q)) - q'), with S_R the rate limit: the
    form of the elevator servo itself (plant_sim.dynamics). Integrated in sub-steps of at
    most 0.2 ms (semi-implicit Euler). Returns (q, q_dot)."""
    n = int(dt / 2e-4) + 1
    if n > 50:
        n = 50
    h = dt / n
    for _ in range(n):
        rate_cmd = clip(wn / (2.0 * zeta) * (target - q), rate_limit)
        q_dot += h * 2.0 * zeta * wn * (rate_cmd - q_dot)
        q += h * q_dot
    return q, q_dot


@njit(cache=True, error_model="numpy")
def tracking_filter(q, q_dot, target, wn, magnitude_limit, rate_limit, dt):
    """One step of dt of a type-2 command filter: q' = S_R(q_dot + 2 wn e), q_dot' = wn^2 e,
    e = S_M(target) - q (critically damped; tracks a ramp without lag, so in the linear
    range it adds no delay to the loop), with magnitude limit S_M and rate limit S_R.
    q_dot is the smooth estimate of the command's derivative; while the rate limit acts
    it is held inside the limit (no wind-up). Returns (q, q_dot)."""
    e = clip(target, magnitude_limit) - q
    rate = q_dot + 2.0 * wn * e
    if rate > rate_limit or rate < -rate_limit:
        rate = clip(rate, rate_limit)
    else:
        q_dot += dt * wn * wn * e
    q_dot = clip(q_dot, rate_limit)
    return q + dt * rate, q_dot


@njit(cache=True, error_model="numpy")
def high_pass(x, lp, lpd, wn, dt):
    """One step of dt of the second-order high-pass x - L(x), L a critically damped
    low-pass at wn (lp'' = wn^2 (x - lp) - 2 wn lp'). Returns (x - lp, lp, lpd) with lp, lpd
    advanced; started at lp = x, lpd = 0 it starts at zero (no step at engagement)."""
    y = x - lp
    lpd_next = lpd + dt * (wn * wn * y - 2.0 * wn * lpd)
    return y, lp + dt * lpd, lpd_next


@njit(cache=True, error_model="numpy")
def effectiveness_update(p, state, g1_model_delta, d_omega_hat, in_layer, dt):
    """F9: one step of the projection-bounded, normalised gradient estimator of theta, the
    elevator effectiveness as a share of the onboard model's g1 (docs/control.md).
    Regressor phi = H T[g1_model delta] (T: the pitch observer's own linear response from an
    unmodelled pitch acceleration to d_omega_hat, run on a replica; H: high-pass at
    FLT_EST_WH, which removes the slow disturbances); target
    y = H[d_omega_hat + theta_hat T[g1_model delta]] = H T[omega' - f_omega], about theta phi.
    Both are demodulated at the probe's frequency wp (a lock-in: Phi = LPF[phi e^(-j wp t)],
    Y likewise, low-pass at EST_DEMOD_W), so the estimate rests on the probe's line and not
    on the loop's broadband response to sensor noise:
        epsilon = Y - theta_hat Phi,  theta_hat' = gamma Re(epsilon Phi*) / (nu + |Phi|^2),
    held (lock-in included) while the pitch observer is outside its linear layer (in_layer
    false) and for FLT_EST_HOLD after a (re)start, projected onto [FLT_EST_MIN,
    FLT_EST_MAX]. Writes the advanced filters to ``state``; returns theta_hat's next value."""
    w = p.obs_wq
    # Replica of the observer's linear dynamics (F8 inside the layer), input g1_model delta.
    e, d, r = state.est_e, state.est_d, state.est_r
    state.est_e = e + dt * (g1_model_delta - d - 3.0 * w * e)
    state.est_d = d + dt * (3.0 * w * w * e + r)
    state.est_r = r + dt * (w * w * w * e)
    theta = state.theta_hat
    phi, state.est_phi_lp, state.est_phi_lpd = high_pass(d, state.est_phi_lp, state.est_phi_lpd, p.est_wh, dt)
    # d_omega_hat + theta_hat T[g1_model delta] = T[omega' - f_omega]: what the observer
    # would hold with no elevator term at all, whatever theta_hat it was run with.
    y, state.est_y_lp, state.est_y_lpd = high_pass(d_omega_hat + theta * d, state.est_y_lp, state.est_y_lpd,
                                                   p.est_wh, dt)
    if state.est_hold > 0.0:     # after a (re)start: the filters settle, nothing is learnt
        state.est_hold -= dt
        return theta
    if not in_layer:
        return theta
    c, sn = math.cos(state.probe_phase), math.sin(state.probe_phase)
    k = dt * EST_DEMOD_W
    state.est_phi_c += k * (phi * c - state.est_phi_c)
    state.est_phi_s += k * (phi * sn - state.est_phi_s)
    state.est_y_c += k * (y * c - state.est_y_c)
    state.est_y_s += k * (y * sn - state.est_y_s)
    if p.est_gain > 0.0:
        pc, ps = state.est_phi_c, state.est_phi_s
        ec, es = state.est_y_c - theta * pc, state.est_y_s - theta * ps     # the lock-in's error
        theta += dt * p.est_gain * (pc * ec + ps * es) / (p.est_nu + pc * pc + ps * ps)
        theta = p.est_min if theta < p.est_min else (p.est_max if theta > p.est_max else theta)
    return theta


EST_DEMOD_W = 0.3   # rad/s: low-pass of the lock-in's products (F9)


@njit(cache=True, error_model="numpy")
def probe_signal(p, state, dt):
    """F9: the probe added to the elevator command, FLT_PRB_AMP sin(phase), and the phase
    advanced by FLT_PRB_W dt (kept in [0, 2 pi)). Off (0) while the estimator is off."""
    value = p.prb_amp * math.sin(state.probe_phase) if p.est_gain > 0.0 else 0.0
    phase = state.probe_phase + p.prb_w * dt
    if phase >= 2.0 * math.pi:
        phase -= 2.0 * math.pi
    return value, phase


@njit(cache=True, error_model="numpy")
def confident_disturbance(p, state, d_omega_hat, first, dt):
    """F11: the pitch disturbance estimate the command uses, k d + (1 - k) LPF[d], k = c0 +
    (1 - c0) c (c0 = FLT_CONF_C0), with c the
    confidence in the effectiveness estimate: c grows by dt / FLT_CONF_T while F9 learns
    (its adaptation on, its hold after a (re)start over) and survives a restart, as theta_hat
    does. Before F9 has learnt, the observer's inversion of the model's g1 reaches the
    command only below FLT_CONF_W (the margins with the estimate at its start value);
    learnt, the law is F0-F10. FLT_CONF_T = 0: off (c = 1, d itself)."""
    if p.conf_t <= 0.0:
        return d_omega_hat
    lp = d_omega_hat if first else state.d_omega_lp
    c = state.est_conf
    if p.est_gain > 0.0 and state.est_hold <= 0.0 and c < 1.0:
        c = min(1.0, c + dt / p.conf_t)
    state.est_conf = c
    state.d_omega_lp = lp + dt * p.conf_w * (d_omega_hat - lp)
    k = p.conf_c0 + (1.0 - p.conf_c0) * c      # the share passed unfiltered: FLT_CONF_C0 at start
    return k * d_omega_hat + (1.0 - k) * lp


@njit(cache=True, error_model="numpy")
def flight_reset(p, state, inp):
    """Bumpless (re-)start from the measured state and the deflection the actuator holds:
    observers at the measurement; the pitch-rate command filters at the measured rate; the
    elevator filters, servo models and command histories at the measured deflection; the
    compensating signals at the present errors (xi1 = s1, so the compensated errors
    v1 = v2 = 0); the pitch disturbance estimate at the value that makes the first command
    the held deflection (set on the first step, when f_omega and g1 are known)."""
    state.alpha_hat = inp.alpha
    state.omega_hat = inp.omega
    state.d_alpha_hat = 0.0
    state.d_omega_hat = 0.0
    state.r_alpha_hat = 0.0
    state.r_omega_hat = 0.0
    state.omega_zd = inp.omega
    state.omega_zd_dot = 0.0
    state.wzu = inp.omega
    state.wzu_dot = 0.0
    state.delta_f = inp.delta
    state.delta_f_dot = 0.0
    state.dfu = inp.delta
    state.dfu_dot = 0.0
    state.srv_delta = inp.delta
    state.srv_rate = 0.0
    state.sru = inp.delta
    state.sru_rate = 0.0
    for i in range(N_DELAY_SLOTS):
        state.cmd_hist[i] = inp.delta
        state.cmu_hist[i] = inp.delta
    state.xi1 = inp.alpha - inp.alpha_c
    state.xi2 = 0.0
    state.xi1s = 0.0
    state.xi2s = 0.0
    # F9: what was learnt about the elevator survives a restart (a bus outage, FAILSAFE);
    # an estimate outside its bounds (the zeroed record at start, a non-finite value) is
    # replaced by FLT_EST_INIT. Its filters restart at rest on the first step.
    if not (p.est_min <= state.theta_hat <= p.est_max):
        state.theta_hat = (
            p.est_min if p.est_init < p.est_min else (p.est_max if p.est_init > p.est_max else p.est_init)
        )
    state.probe_phase = 0.0
    state.est_phi_c = state.est_phi_s = state.est_y_c = state.est_y_s = 0.0
    state.est_hold = p.est_hold
    # F10: every (re)start is an engagement: the planner flies until it hands over (with
    # FLT_MPC_GATE > 0 only when the gate asks for it).
    state.mpc_on = 1 if p.mpc_enable == 1 and p.mpc_gate <= 0.0 else 0
    state.mpc_since = 0.0
    state.mpc_excursion = 0.0
    state.mpc_valid = 0
    state.mpc_age = 0.0
    state.mpc_clock = 0.0
    state.mpc_phase = 0
    state.mpc_snap = 0.0
    state.mpc_acd_prev = inp.alpha_c_dot
    state.mpc_acdd = 0.0
    state.initialized = 0


UNLIMITED = 1e9


@njit(cache=True, error_model="numpy")
def _push(hist, value):
    for i in range(N_DELAY_SLOTS - 1, 0, -1):
        hist[i] = hist[i - 1]
    hist[0] = value


@njit(cache=True, error_model="numpy")
def predicted_excursion(s1, rate_deficit, qd_max):
    """F10 gate: how much the alpha error |s1| grows before the pitch rate, built at the
    command filter's FLT_QD_MAX (the fastest the 1 kHz law changes it), has made up the
    deficit rate_deficit = alpha_c' - (f_alpha + d_alpha_hat + omega) (rad/s) to what holds
    alpha on its reference: alpha - alpha_c moves by -sign(D) D^2 / (2 qd_max). Negative
    when that motion takes the error towards zero (the law's own recovery)."""
    grow = rate_deficit * rate_deficit / (2.0 * qd_max)
    e_pred = s1 - grow if rate_deficit > 0.0 else s1 + grow
    return abs(e_pred) - abs(s1)


@njit(cache=True, error_model="numpy", inline="always")
def flight_model_terms(p, veh, state, inp, first):
    """The onboard model's terms with the estimated elevator effectiveness (F0, F9); on the
    first step after a (re)start, the law restarted at them (bumpless, F9's filters at rest).
    Returns (f_alpha, f_omega, g1_model, theta_hat, g1_hat_model, g1)."""
    if first:
        flight_reset(p, state, inp)
    f_alpha, f_omega, g1_model = onboard_terms(veh, inp.v, inp.alpha, inp.theta, inp.omega,
                                               inp.delta, inp.chi1, inp.chi2)
    # F9: the estimated effectiveness theta_hat g1_model, what the observer predicts with
    # (f_omega + g1 delta below is f_model + theta_hat g1_model delta).
    theta_hat = state.theta_hat
    g1_hat_model = theta_hat * g1_model
    # F0: the elevator effectiveness the law designs with (FLT_G1_SCALE of the estimate); the
    # rest of the estimate's g1 delta goes to the pitch observer like any other model error.
    g1 = p.g1_scale * g1_hat_model
    f_omega += (g1_hat_model - g1) * inp.delta
    if first:
        state.d_omega_hat = -(f_omega + g1 * inp.delta)     # bumpless: first command = held deflection
        # F9's filters at rest on the present signals (no step through the high-passes).
        state.est_e = 0.0
        state.est_d = g1_model * inp.delta
        state.est_r = 0.0
        state.est_phi_lp = state.est_d
        state.est_phi_lpd = 0.0
        state.est_y_lp = state.d_omega_hat + state.theta_hat * state.est_d
        state.est_y_lpd = 0.0
        state.initialized = 1
    return f_alpha, f_omega, g1_model, theta_hat, g1_hat_model, g1


@njit(cache=True, error_model="numpy", inline="always")
def planner_slice(p, veh, state, inp, first, g1_hat_model, d_alpha_hat, d_omega_hat, dt):
    """F10's rate group, one tick's slice of it. A solution is due every FLT_MPC_DT (at once
    while no plan flies); its work is spread over the ticks of FLT_MPC_LAT: the first tick
    builds the QP on a snapshot of the measurement, the next n = round(FLT_MPC_LAT / dt)
    run FLT_MPC_ITER / n iterations each (rounded up), and the last of them publishes the
    plan, its clock at the snapshot's age, so the plan flies from where it was computed for
    (FLT_MPC_LAT = 0: the whole solve in one tick). A refused solution is counted (the last
    plan flies on while it is young, else the 1 kHz law alone)."""
    if state.mpc_phase == 0 and (state.mpc_valid == 0 or state.mpc_snap >= p.mpc_dt - 1e-9):
        state.mpc_solves += 1
        state.mpc_snap = 0.0
        u_prev = inp.delta if first else state.last_good_delta    # at engagement: the held deflection
        spread = p.mpc_spread * max(0.0, 1.0 - state.mpc_since / p.mpc_narrow)
        plan_setup(p, veh, state, inp, g1_hat_model, d_alpha_hat, state.r_alpha_hat, d_omega_hat,
                   clip(state.r_omega_hat, p.mpc_rwmax), state.srv_rate, u_prev, spread)
        state.mpc_phase = 1
        slices = min(int(round(p.mpc_lat / dt)), MPC_MAX_SLICES) if dt > 0.0 else 0
        state.mpc_chunk = -(-p.mpc_iter // slices) if slices > 0 else p.mpc_iter
        if slices > 0:
            state.mpc_snap += dt
            return
    elif state.mpc_phase >= 1:
        state.mpc_s_age += dt
    if state.mpc_phase >= 1:
        if admm_run(p, state, state.mpc_chunk):
            state.mpc_phase = 0
            had_plan = state.mpc_valid == 1 and state.mpc_plan_age < MPC_PLAN_MAX_AGE_S
            if plan_complete(state):
                state.mpc_valid = 1
                state.mpc_clock = state.mpc_s_age
                state.mpc_plan_age = state.mpc_s_age
            elif had_plan:        # not converged: the last plan flies on while it is young
                state.mpc_stale += 1
                state.mpc_snap = p.mpc_dt          # and the next solve starts now
            else:                 # no plan to fly: the 1 kHz law alone, counted
                state.mpc_valid = 0
                state.mpc_fallbacks += 1
                state.mpc_on = 0
                state.mpc_rest = MPC_REST_S
                return
    state.mpc_snap += dt


@njit(cache=True, error_model="numpy", inline="always")
def engagement_step(p, veh, state, inp, first, s1, f_alpha, g1_hat_model, d_alpha_hat, d_omega_hat, dt):
    """F10: the engagement planner, a 100 Hz rate group of the flight law's step: its clocks,
    the engagement (the gate or FLT_MPC_EON), while engaged a solution every FLT_MPC_DT, and
    the fallback to the 1 kHz law when no plan can fly. Returns (active, w_plan, w_plan_dot):
    while active, the plan's pitch rate and its slope replace the command filter's."""
    if p.mpc_enable == 1:         # the reference's second derivative and the rest after a refusal
        if not first:
            state.mpc_acdd = (inp.alpha_c_dot - state.mpc_acd_prev) / dt if dt > 0.0 else 0.0
        state.mpc_acd_prev = inp.alpha_c_dot
        if state.mpc_rest > 0.0:
            state.mpc_rest -= dt
        state.mpc_since += dt
        if p.mpc_gate > 0.0:      # F10 gate: the excursion the 1 kHz law is predicted to add
            state.mpc_excursion = predicted_excursion(s1, inp.alpha_c_dot - f_alpha - d_alpha_hat - inp.omega,
                                                      p.qd_max)
    if p.mpc_enable == 1 and state.mpc_on == 0 and state.mpc_rest <= 0.0 and (
            state.mpc_excursion > p.mpc_gate if p.mpc_gate > 0.0 else abs(s1) > p.mpc_eon):
        state.mpc_on = 1
        state.mpc_valid = 0
        state.mpc_age = 0.0
        state.mpc_phase = 0
    if state.mpc_on == 1:
        planner_slice(p, veh, state, inp, first, g1_hat_model, d_alpha_hat, d_omega_hat, dt)
        if state.mpc_valid == 1:
            w_plan, w_plan_dot = plan_pitch_rate(p, state)
            return True, w_plan, w_plan_dot
    return False, 0.0, 0.0


@njit(cache=True, error_model="numpy", inline="always")
def elevator_command(p, state, inp, f_omega, omega_zd, omega_zd_dot, v1, xi2, w2, d_omega_hat, g1,
                     mpc_active, w_plan, first, dt):
    """F4-F6 and F9's probe: the pitch-rate loop's demand, the elevator command filter with its
    lead (limited, and unlimited), the probe on both commands; while the planner flies (F10),
    the plan's command. Returns (s2, fault, delta_demand, delta_f, delta_f_dot, dfu, dfu_dot,
    probe_phase_next, delta_cmd, cmd_unlimited)."""
    # F4-F5: pitch-rate loop on v2 = s2 - xi2, cross term v1 (Farrell et al. 2009).
    s2 = inp.omega - omega_zd
    v2 = s2 - xi2
    d_omega_cmd = confident_disturbance(p, state, d_omega_hat, first, dt)    # F11
    demand = (f_omega - omega_zd_dot + homogeneous(v2, p.k2f, p.l2f, p.r1, p.r2, w2)
              + p.k2f * state.xi2 + p.lam2 * state.xi2s + v1 + d_omega_cmd + p.b2 * saturate(v2 / p.l2f))
    fault = FAULT_NONE
    if not (g1 > p.g1_min):
        fault = FAULT_LOW_G1
    delta_demand = -demand / g1 if fault == FAULT_NONE else state.last_good_delta
    # F6: the elevator command filter (the servo's travel and rate limits) and the lead that
    # cancels part of the servo's lag, the transport delay and half a hold; the same
    # without the limits.
    lag_s = 2.0 * p.srv_zeta / p.srv_wn + (p.delay_ticks + 0.5) * dt
    delta_f, delta_f_dot = tracking_filter(state.delta_f, state.delta_f_dot, delta_demand, p.wfe,
                                           p.srv_limit, p.srv_rate, dt)
    dfu, dfu_dot = tracking_filter(state.dfu, state.dfu_dot, delta_demand, p.wfe, UNLIMITED, UNLIMITED, dt)
    # F9: the probe rides on both commands (the servo models see it, so the compensating
    # signals take the pitch response it causes out of the tracking errors).
    probe, probe_phase_next = probe_signal(p, state, dt)
    delta_cmd = clip(delta_f + p.lead * lag_s * delta_f_dot + probe, p.srv_limit)
    cmd_unlimited = dfu + p.lead * lag_s * dfu_dot + probe
    if mpc_active:     # F10: the plan's command, the pitch rate held to the plan at the loop's gain,
        delta_demand = plan_command(p, state) + p.k2f * (w_plan - inp.omega) / g1
        # with FLT_MPC_RLIM moved at most at the command filter's rate (F5), so that neither the servo nor
        # its onboard model (F6) saturates in rate at the plan's steps (at its own rate,
        # a servo faster than the model's would lead it: the actuator monitor's mismatch)
        step = dt * p.srv_rate if p.mpc_rate_limited == 1 else UNLIMITED
        held = state.delta_f + clip(clip(delta_demand, p.srv_limit) - state.delta_f, step)
        delta_cmd = clip(held + probe, p.srv_limit)
        cmd_unlimited = delta_cmd
        delta_f, delta_f_dot, dfu, dfu_dot = delta_cmd - probe, 0.0, delta_cmd - probe, 0.0
    return (s2, fault, delta_demand, delta_f, delta_f_dot, dfu, dfu_dot, probe_phase_next, delta_cmd,
            cmd_unlimited)


@njit(cache=True, error_model="numpy", inline="always")
def servo_models(p, state, delta_cmd, cmd_unlimited, dt):
    """F6: the onboard servo model, driven by each command as the servo receives it (after
    the transport delay): what the elevator will do, and what it would do unlimited.
    Returns (srv_delta, srv_rate, sru, sru_rate)."""
    nd = p.delay_ticks
    arriving = delta_cmd if nd <= 0 else state.cmd_hist[nd - 1]
    arriving_unl = cmd_unlimited if nd <= 0 else state.cmu_hist[nd - 1]
    srv_delta, srv_rate = second_order_limited(state.srv_delta, state.srv_rate, arriving,
                                               p.srv_wn, p.srv_zeta, p.srv_rate, dt)
    srv_delta = clip(srv_delta, p.srv_limit)
    sru, sru_rate = second_order_limited(state.sru, state.sru_rate, arriving_unl, p.srv_wn,
                                         p.srv_zeta, UNLIMITED, dt)
    return srv_delta, srv_rate, sru, sru_rate


@njit(cache=True, error_model="numpy", inline="always")
def command_filters_and_compensation(p, state, s1, omega_zc, omega_zd, omega_zd_dot, g1, delta_model,
                                     delta_model_unl, delta_demand, mpc_active, dt):
    """F3 and F7: both pitch-rate command filters advanced, the compensating signals; while
    the planner flies (F10), the filters on the plan, nothing to compensate, and the
    hand-over to the backstepping law when the plan is done. Returns (wzd_next,
    wzd_dot_next, wzu_next, wzu_dot_next, xi1l, xi1s, xi2l, xi2s)."""
    # F3: both pitch-rate command filters advanced towards the new virtual command.
    wzd_next, wzd_dot_next = tracking_filter(omega_zd, omega_zd_dot, omega_zc, p.wf, p.q_max,
                                             p.qd_max, dt)
    wzu_next, wzu_dot_next = tracking_filter(state.wzu, state.wzu_dot, omega_zc, p.wf, UNLIMITED,
                                             UNLIMITED, dt)
    # F7: compensating signals. The linear part (lag of the servo, the delay and the filters)
    # decays at the loop's gain; the part the limits took away at the slower lam1, lam2.
    xi2l = state.xi2 + dt * (-p.k2f * state.xi2 + g1 * (delta_model_unl - delta_demand))
    xi2s = state.xi2s + dt * (-p.lam2 * state.xi2s + g1 * (delta_model - delta_model_unl))
    xi1l = state.xi1 + dt * (-p.k1f * state.xi1 + (state.wzu - omega_zc) + state.xi2)
    xi1s = state.xi1s + dt * (-p.lam1 * state.xi1s + (omega_zd - state.wzu) + state.xi2s)
    if mpc_active:     # F10: the command filters follow the plan, nothing is left to compensate
        state.mpc_clock += dt
        state.mpc_plan_age += dt
        state.mpc_age += dt
        wzd_next, wzd_dot_next = plan_pitch_rate(p, state)
        wzu_next, wzu_dot_next = wzd_next, wzd_dot_next
        xi1l = xi1s = xi2l = xi2s = 0.0
        if state.mpc_age >= p.mpc_tmin and abs(s1) < p.mpc_eoff and plan_error_bound(state) < p.mpc_eoff:
            state.mpc_on = 0          # hand over to the backstepping law, bumpless
            state.mpc_valid = 0
            state.mpc_phase = 0       # a solve in progress is dropped
            state.mpc_handovers += 1
    return wzd_next, wzd_dot_next, wzu_next, wzu_dot_next, xi1l, xi1s, xi2l, xi2s


@njit(cache=True, error_model="numpy", inline="always")
def flight_observers(p, state, inp, d_alpha_hat, d_omega_hat, f_alpha, f_omega, g1, dt):
    """F8: observers (Eqs. 38-41 extended by the disturbance's rate, linear inside the
    layer), driven by the measured (achieved) deflection. Returns (alpha_hat, d_alpha_hat,
    r_alpha_hat, omega_hat, d_omega_hat, r_omega_hat), advanced by dt."""
    ia, ida, ira = observer3_rates((inp.alpha - state.alpha_hat) / p.eps_a, p.obs_w, p.eps_a, p.a1o, p.b1o)
    iw, idw, irw = observer3_rates((inp.omega - state.omega_hat) / p.eps_w, p.obs_wq, p.eps_w, p.a2o, p.b2o)
    alpha_hat = state.alpha_hat + dt * (ia + d_alpha_hat + f_alpha + inp.omega)
    d_alpha_hat_next = d_alpha_hat + dt * (ida + state.r_alpha_hat)
    r_alpha_hat = state.r_alpha_hat + dt * ira
    omega_hat = state.omega_hat + dt * (iw + d_omega_hat + f_omega + g1 * inp.delta)
    d_omega_hat_next = d_omega_hat + dt * (idw + state.r_omega_hat)
    r_omega_hat = state.r_omega_hat + dt * irw
    return alpha_hat, d_alpha_hat_next, r_alpha_hat, omega_hat, d_omega_hat_next, r_omega_hat


@njit(cache=True, error_model="numpy", inline="always")
def flight_state_finite(delta_cmd, theta_next, obs, filt, srv, elev):
    """Every number the flight law's next state is made of is finite (obs, filt, srv, elev:
    the tuples of ``flight_observers``, ``command_filters_and_compensation``,
    ``servo_models`` and the elevator filters (dfu, dfu_dot, delta_f, delta_f_dot))."""
    alpha_hat, d_alpha_hat_next, r_alpha_hat, omega_hat, d_omega_hat_next, r_omega_hat = obs
    wzd_next, wzd_dot_next, wzu_next, wzu_dot_next, xi1l, xi1s, xi2l, xi2s = filt
    srv_delta, srv_rate, sru, sru_rate = srv
    dfu, dfu_dot, delta_f, delta_f_dot = elev
    return math.isfinite(
        delta_cmd
        + alpha_hat
        + d_alpha_hat_next
        + r_alpha_hat
        + omega_hat
        + d_omega_hat_next
        + r_omega_hat
        + theta_next
        + wzd_next
        + wzd_dot_next
        + wzu_next
        + wzu_dot_next
        + xi1l
        + xi1s
        + xi2l
        + xi2s
        + srv_delta
        + srv_rate
        + sru
        + sru_rate
        + dfu
        + dfu_dot
        + delta_f
        + delta_f_dot
    )


@njit(cache=True, error_model="numpy", inline="always")
def commit_flight_state(state, delta_cmd, cmd_unlimited, theta_next, probe_phase_next, obs, filt, srv,
                        elev):
    """The flight law's next state into its record (the tuples of ``flight_state_finite``;
    the command itself by ``command_or_restart``)."""
    (state.alpha_hat, state.d_alpha_hat, state.r_alpha_hat, state.omega_hat, state.d_omega_hat,
     state.r_omega_hat) = obs
    state.theta_hat = theta_next
    state.probe_phase = probe_phase_next
    (state.omega_zd, state.omega_zd_dot, state.wzu, state.wzu_dot, state.xi1, state.xi1s, state.xi2,
     state.xi2s) = filt
    state.dfu, state.dfu_dot, state.delta_f, state.delta_f_dot = elev
    state.srv_delta, state.srv_rate, state.sru, state.sru_rate = srv
    _push(state.cmd_hist, delta_cmd)
    _push(state.cmu_hist, cmd_unlimited)


@njit(cache=True, error_model="numpy")
def flight_step(p, veh, state, inp, out):
    """One step of the flight law (docs/control.md, "Flight law", Eqs. F0-F10), by parts:
    the model's terms, the alpha loop, the planner, the elevator command, the servo models,
    the command filters and compensating signals, the observers, the estimator, then the
    state committed (or, on a fault, the last good command and a restart)."""
    dt = inp.dt
    first = state.initialized == 0
    f_alpha, f_omega, g1_model, theta_hat, g1_hat_model, g1 = flight_model_terms(p, veh, state, inp, first)
    d_alpha_hat = state.d_alpha_hat
    d_omega_hat = state.d_omega_hat
    w1 = p.a1 / (p.a1 + p.c1) if p.a1 + p.c1 > 0.0 else 0.5
    w2 = p.a2 / (p.a2 + p.c2) if p.a2 + p.c2 > 0.0 else 0.5
    xi1s_now, xi2s_now = state.xi1s, state.xi2s
    xi1, xi2 = state.xi1 + xi1s_now, state.xi2 + xi2s_now

    # F1-F2: alpha loop on the compensated error v1 = s1 - xi1.
    s1 = inp.alpha - inp.alpha_c
    v1 = s1 - xi1
    omega_zc = -(f_alpha - inp.alpha_c_dot + homogeneous(v1, p.k1f, p.l1f, p.r1, p.r2, w1)
                 + p.k1f * state.xi1 + p.lam1 * state.xi1s + d_alpha_hat + p.b1 * saturate(v1 / p.l1f))
    # F3: the pitch-rate command filter's present output (limited), or the plan's (F10).
    omega_zd = state.omega_zd
    omega_zd_dot = state.omega_zd_dot
    mpc_active, w_plan, w_plan_dot = engagement_step(p, veh, state, inp, first, s1, f_alpha, g1_hat_model,
                                                     d_alpha_hat, d_omega_hat, dt)
    if mpc_active:
        omega_zd, omega_zd_dot = w_plan, w_plan_dot
    (s2, fault, delta_demand, delta_f, delta_f_dot, dfu, dfu_dot, probe_phase_next, delta_cmd,
     cmd_unlimited) = elevator_command(p, state, inp, f_omega, omega_zd, omega_zd_dot, v1, xi2, w2,
                                       d_omega_hat, g1, mpc_active, w_plan, first, dt)
    delta_model = state.srv_delta
    delta_model_unl = state.sru
    srv = servo_models(p, state, delta_cmd, cmd_unlimited, dt)
    filt = command_filters_and_compensation(p, state, s1, omega_zc, omega_zd, omega_zd_dot, g1, delta_model,
                                            delta_model_unl, delta_demand, mpc_active, dt)
    obs = flight_observers(p, state, inp, d_alpha_hat, d_omega_hat, f_alpha, f_omega, g1, dt)
    # F9: the effectiveness estimate, on the achieved deflection and the pitch observer's
    # disturbance estimate; held outside the observer's linear layer.
    in_layer = abs(inp.omega - state.omega_hat) < p.eps_w
    theta_next = effectiveness_update(p, state, g1_model * inp.delta, d_omega_hat, in_layer, dt)

    elev = (dfu, dfu_dot, delta_f, delta_f_dot)
    if fault == FAULT_NONE and not flight_state_finite(delta_cmd, theta_next, obs, filt, srv, elev):
        fault = FAULT_NON_FINITE
    if command_or_restart(state, inp, out, fault, delta_cmd):
        commit_flight_state(state, delta_cmd, cmd_unlimited, theta_next, probe_phase_next, obs, filt, srv,
                            elev)
    # The pitch disturbance reported is the lumped d_omega of Eq. 28, i.e. against the nominal
    # model's g1: the observer's estimate plus the effectiveness error it no longer carries.
    write_outputs(out, fault, omega_zc, omega_zd, omega_zd_dot, s1, s2, d_alpha_hat,
                  d_omega_hat + (theta_hat - 1.0) * g1_model * inp.delta, f_alpha, f_omega, g1)
    out.xi1 = xi1
    out.xi2 = xi2
    out.xi1s = xi1s_now
    out.xi2s = xi2s_now
    out.delta_model = delta_model
    out.delta_demand = delta_demand
    out.theta_hat = theta_hat
    out.mpc_on = 1 if mpc_active else 0


@njit(cache=True, error_model="numpy")
def control_step(p, veh, state, inp, out):
    """The law selected by CTL_MODE: 0 the paper's (``law_step``), 1 the flight law."""
    if p.mode == 1:
        flight_step(p, veh, state, inp, out)
    else:
        law_step(p, veh, state, inp, out)


@njit(cache=True, error_model="numpy")
def control_step_context(ctx):
    """``control_step`` on one context array holding all five records
    (``flightsw.control.CONTEXT_DTYPE``): one argument to type per call from Python."""
    c = ctx[0]
    control_step(c.p, c.veh, c.state, c.inputs, c.outputs)


@njit(cache=True, error_model="numpy")
def control_hold(ctx, delta):
    """A command the law did not compute (the failsafe's trim) handed back to the control
    path: clamped by ``limit_command`` into the outputs' ``delta_cmd``, the law's state
    untouched. Returns the command, rad."""
    c = ctx[0]
    c.outputs.delta_cmd = limit_command(c.p, delta)
    return c.outputs.delta_cmd


@njit(cache=True, error_model="numpy")
def control_reset(p, state, inp):
    """Re-initialise the selected law from the measurement (bumpless for the flight law)."""
    if p.mode == 1:
        flight_reset(p, state, inp)
    else:
        reset_state(state, inp)
