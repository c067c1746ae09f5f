"""F10: the engagement planner, a constrained predictive layer over the flight law.

At engagement (the first tick, and every restart after FAILSAFE or a bus outage) the
vehicle may start away from its reference while up to 1.5 rad/s of alpha-rate
disturbance already acts; the fixed pitch-acceleration range of the command filter (F3)
builds that rate slowly and the compensating signals (F7) release what the limits took
away slowly, so the recovery rings for a second or more (docs/results.md). The planner
replaces the alpha loop while it is engaged: every FLT_MPC_DT (10 ms, a 100 Hz rate
group inside the 1 kHz step) it solves one small quadratic programme

    min  sum_k w_k (alpha_k - alpha_c,k)^2 + rho sum_k (u_k - u_{k-1})^2
    s.t. |u_k| <= delta_max,  |delta_k| <= delta_max,  |delta_k'| <= rate_max   (k = 1..N)

over the elevator commands u_0..u_{N-1} (held for h = FLT_MPC_H each, N = MPC_N), on the
onboard model linearised at the present measurement (alpha, pitch rate, the servo's
second-order response from the onboard servo model F6), with the observers' disturbance
estimates and their rates (F8) extrapolated over the horizon and the reference
extrapolated to second order. The 1 kHz step then flies the plan: its elevator command
u_0 plus a pitch-rate feedback on the plan's predicted pitch rate,

    delta_cmd = u_0 + K2 (omega_plan(t) - omega) / g1,

so that between two solutions the model's errors are corrected at the pitch loop's gain.
When the alpha error and the plan's error over the horizon are both inside
FLT_MPC_EOFF (after at least FLT_MPC_TMIN), the planner hands over to the backstepping law
bumplessly (its command filters at the plan's pitch rate, the compensating signals at
zero); an error above FLT_MPC_EON engages it again.

Solver: ADMM in the OSQP form (Stellato, Banjac, Goulart, Bemporad, Boyd, "OSQP: an
operator splitting solver for quadratic programs", Math. Prog. Comp. 12, 2020), rows
equilibrated, a fixed number of iterations (FLT_MPC_ITER) warm-started from the last plan;
the KKT matrix P + sigma I + rho_a A'A is factored once per solve (Cholesky, written here:
numba's np.linalg would need SciPy in the flight process). A solution whose primal
residual is above MPC_TOL or that is not finite is refused: the step falls back to the
1 kHz law alone and counts the event (``mpc_fallbacks``). Every array is preallocated in the
law's state record (``MPC_STATE_FIELDS``); nothing is allocated per call.

Options (issue 22, off by default; docs/control.md, F10): FLT_MPC_GATE engages the planner
only when the 1 kHz law's predicted excursion (``flightsw.laws.predicted_excursion``) asks
for it; FLT_MPC_SPRD averages the tracking cost over three models whose pitching-moment
slopes are scaled 1 -+ spread (narrowing over FLT_MPC_NARW after a (re)start);
FLT_MPC_RWMX bounds the pitch disturbance's rate the prediction extrapolates.
"""

import math

import numpy as np

from flightsw.onboard_model import onboard_terms
from link.runtime.jit import njit

MPC_N = 25            # horizon, samples of FLT_MPC_H
MPC_NX = 6            # prediction state: alpha, omega, delta, delta', time, one
MPC_NC = 3 * MPC_N    # constraint rows: command, deflection, deflection rate
MPC_PLAN_MAX_AGE_S = 0.04   # s a plan may fly on when its successors are refused
MPC_MAX_SLICES = 50   # ticks a solution's iterations may be spread over (FLT_MPC_LAT / dt)
MPC_REST_S = 0.1      # s off after a refused solution before it may engage again
MPC_TOL = 5e-3        # rad, rad/s: largest primal residual a plan is flown with
ADMM_SIGMA = 1e-6
RUIZ_PASSES = 10
UNLIMITED_ROW = 1e3
RHO_UPDATE_EVERY = 15
ADMM_ALPHA = 1.6      # over-relaxation (OSQP's default)
TERMINAL_WEIGHT = 5.0

# The planner's preallocated workspace and its status, fields of the law's state record.
MPC_STATE_FIELDS = [
    ("mpc_on", "i8"),              # 1 while the planner flies the vehicle
    ("mpc_clock", "f8"),           # s since the last solution
    ("mpc_age", "f8"),             # s since the planner was engaged
    ("mpc_plan_age", "f8"),        # s since the plan flown was solved
    ("mpc_stale", "i8"),           # solutions refused while an older plan flew on
    ("mpc_rest", "f8"),            # s the planner stays off after a refused solution
    ("mpc_valid", "i8"),           # 1 when the plan held is a converged solution
    ("mpc_solves", "i8"), ("mpc_fallbacks", "i8"), ("mpc_handovers", "i8"),
    ("mpc_iters", "i8"),           # iterations of the last solve
    ("mpc_resid", "f8"),           # primal residual of the last solve
    ("mpc_acd_prev", "f8"), ("mpc_acdd", "f8"),   # the reference's rate, previous, and its rate
    ("mpc_since", "f8"),           # s since the last (re)start (the model spread narrows with it)
    ("mpc_excursion", "f8"),       # rad: the excursion the 1 kHz law is predicted to fly (the gate)
    # The solve in progress, spread over the ticks of FLT_MPC_LAT (its rate group's slices):
    # 1 while a solve is in progress, s since the last snapshot and since the solve's own
    # snapshot, the snapshot (deflection, pitch rate, alpha error), iterations per slice,
    # the iterations done, the ADMM step, whether K must be refactored, a failed factor.
    ("mpc_phase", "i8"), ("mpc_snap", "f8"), ("mpc_s_age", "f8"), ("mpc_chunk", "i8"),
    ("mpc_s_delta0", "f8"), ("mpc_s_omega", "f8"), ("mpc_s_err", "f8"),
    ("mpc_it", "i8"), ("mpc_rho_a", "f8"), ("mpc_refac", "i8"), ("mpc_fbad", "i8"),
    ("mpc_u", "f8", (MPC_N,)),      # the plan's commands (rad)
    ("mpc_w", "f8", (MPC_N + 1,)),  # the plan's pitch rate at the samples (rad/s)
    ("mpc_e", "f8", (MPC_N + 1,)),  # the plan's alpha error at the samples (rad)
    ("mpc_x", "f8", (MPC_N,)), ("mpc_z", "f8", (MPC_NC,)), ("mpc_y", "f8", (MPC_NC,)),
    ("mpc_lo", "f8", (MPC_NC,)), ("mpc_hi", "f8", (MPC_NC,)), ("mpc_rs", "f8", (MPC_NC,)),
    ("mpc_A", "f8", (MPC_NC, MPC_N)), ("mpc_K", "f8", (MPC_N, MPC_N)),
    ("mpc_P", "f8", (MPC_N, MPC_N)), ("mpc_AtA", "f8", (MPC_N, MPC_N)),
    ("mpc_D", "f8", (MPC_N,)), ("mpc_Er", "f8", (MPC_NC,)), ("mpc_Ax", "f8", (MPC_NC,)),
    ("mpc_rho", "f8"),             # the ADMM step the last solve ended with (scaled problem)
    ("mpc_q", "f8", (MPC_N,)), ("mpc_r", "f8", (MPC_N,)), ("mpc_t", "f8", (MPC_N,)),
    ("mpc_fa", "f8", (MPC_N + 1,)), ("mpc_fw", "f8", (MPC_N + 1,)),
    ("mpc_fd", "f8", (MPC_N + 1,)), ("mpc_fr", "f8", (MPC_N + 1,)),
    ("mpc_pa", "f8", (MPC_N,)), ("mpc_pw", "f8", (MPC_N,)),
    ("mpc_pd", "f8", (MPC_N,)), ("mpc_pr", "f8", (MPC_N,)),
    ("mpc_M", "f8", (MPC_NX + 1, MPC_NX + 1)), ("mpc_E", "f8", (MPC_NX + 1, MPC_NX + 1)),
    ("mpc_T", "f8", (MPC_NX + 1, MPC_NX + 1)), ("mpc_S", "f8", (MPC_NX + 1, MPC_NX + 1)),
    ("mpc_v", "f8", (MPC_NX,)), ("mpc_v2", "f8", (MPC_NX,)),
]


@njit(cache=True, error_model="numpy")
def _matmul(a, b, out):
    n = a.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += a[i, k] * b[k, j]
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def expm_into(m, e, term, tmp):
    """e = exp(m) for a small square matrix: scaling and squaring with a 12-term Taylor
    series (the prediction model's discretisation; ||m|| here is at most a few units)."""
    n = m.shape[0]
    norm = 0.0
    for i in range(n):
        row = 0.0
        for j in range(n):
            row += abs(m[i, j])
        norm = max(norm, row)
    s = 0
    while norm > 0.5 and s < 30:
        norm *= 0.5
        s += 1
    scale = 0.5 ** s
    for i in range(n):
        for j in range(n):
            e[i, j] = 1.0 if i == j else 0.0
            term[i, j] = e[i, j]
    for k in range(1, 13):
        _matmul(term, m, tmp)
        for i in range(n):
            for j in range(n):
                term[i, j] = tmp[i, j] * scale / k
                e[i, j] += term[i, j]
    for _ in range(s):
        _matmul(e, e, tmp)
        for i in range(n):
            for j in range(n):
                e[i, j] = tmp[i, j]


@njit(cache=True, error_model="numpy")
def cholesky_in_place(k):
    """Lower Cholesky factor of the symmetric positive definite k, in its lower triangle.
    False if a pivot is not positive (the QP is then refused)."""
    n = k.shape[0]
    for j in range(n):
        s = k[j, j]
        for m in range(j):
            s -= k[j, m] * k[j, m]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        k[j, j] = d
        for i in range(j + 1, n):
            s = k[i, j]
            for m in range(j):
                s -= k[i, m] * k[j, m]
            k[i, j] = s / d
    return True


@njit(cache=True, error_model="numpy")
def cholesky_solve(lo, b):
    """Solve (L L') x = b in place of b, L the lower triangle of lo."""
    n = lo.shape[0]
    for i in range(n):
        s = b[i]
        for m in range(i):
            s -= lo[i, m] * b[m]
        b[i] = s / lo[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for m in range(i + 1, n):
            s -= lo[m, i] * b[m]
        b[i] = s / lo[i, i]


@njit(cache=True, error_model="numpy")
def _advance(e, z, zn):
    """z <- E z over the prediction state (the input column of E not applied)."""
    for i in range(MPC_NX):
        s = 0.0
        for j in range(MPC_NX):
            s += e[i, j] * z[j]
        zn[i] = s
    for i in range(MPC_NX):
        z[i] = zn[i]


@njit(cache=True, error_model="numpy")
def _predict(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, scale):
    """Free response (command held at the measured deflection) and pulse responses of the
    linearised onboard model over the horizon, into the state's workspace; the pitching
    moment's slopes in alpha, pitch rate and deflection times ``scale`` (1: the onboard
    model; the observers' d_omega keeps the present pitch acceleration whatever the scale)."""
    h = p.mpc_h
    f_a, f_w, _ = onboard_terms(veh, inp.v, inp.alpha, inp.theta, inp.omega, inp.delta, inp.chi1, inp.chi2)
    da = 1e-4
    f_ap, f_wp, _ = onboard_terms(
        veh, inp.v, inp.alpha + da, inp.theta, inp.omega, inp.delta, inp.chi1, inp.chi2
    )
    f_aw, f_ww, _ = onboard_terms(
        veh, inp.v, inp.alpha, inp.theta, inp.omega + da, inp.delta, inp.chi1, inp.chi2
    )
    m = st.mpc_M
    for i in range(MPC_NX + 1):
        for j in range(MPC_NX + 1):
            m[i, j] = 0.0
    wn, zeta = p.srv_wn, p.srv_zeta
    # alpha' = f_a + omega + d_alpha + r_alpha t, linearised in alpha (and omega through f_a)
    m[0, 0] = (f_ap - f_a) / da
    m[0, 1] = 1.0 + (f_aw - f_a) / da
    m[0, 4] = r_alpha
    m[0, 5] = f_a + inp.omega + d_alpha
    # omega' = f_w + g1 delta + d_omega + r_omega t
    m[1, 0] = scale * (f_wp - f_w) / da
    m[1, 1] = scale * (f_ww - f_w) / da
    m[1, 2] = scale * g1
    m[1, 4] = r_omega
    m[1, 5] = f_w + g1 * inp.delta + d_omega
    m[2, 3] = 1.0                                     # the servo (F6's form, unlimited)
    m[3, 2] = -wn * wn
    m[3, 3] = -2.0 * zeta * wn
    m[3, 6] = wn * wn                                 # the command's deviation from delta0
    m[4, 5] = 1.0                                     # time
    for i in range(MPC_NX + 1):
        for j in range(MPC_NX + 1):
            m[i, j] *= h
    expm_into(m, st.mpc_E, st.mpc_T, st.mpc_S)
    e = st.mpc_E
    z, zn = st.mpc_v, st.mpc_v2
    for i in range(MPC_NX):
        z[i] = 0.0
    z[3] = srv_rate
    z[5] = 1.0
    st.mpc_fa[0], st.mpc_fw[0], st.mpc_fd[0], st.mpc_fr[0] = 0.0, 0.0, 0.0, srv_rate
    for k in range(MPC_N):                            # free response, deviations
        _advance(e, z, zn)
        st.mpc_fa[k + 1], st.mpc_fw[k + 1], st.mpc_fd[k + 1], st.mpc_fr[k + 1] = z[0], z[1], z[2], z[3]
    for i in range(MPC_NX):                           # pulse: a unit command over one sample
        z[i] = e[i, 6]
    for k in range(MPC_N):
        st.mpc_pa[k], st.mpc_pw[k], st.mpc_pd[k], st.mpc_pr[k] = z[0], z[1], z[2], z[3]
        _advance(e, z, zn)


@njit(cache=True, error_model="numpy")
def qp_cost(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, u_prev, spread):
    """The QP's Hessian P and gradient q (``st.mpc_P``, ``st.mpc_q``) over the commands'
    deviations from the measured deflection: the tracking cost, the mean over the models
    (one, or three with ``spread`` > 0), plus rho sum (v_k - v_{k-1})^2. The onboard model
    is predicted last: its free and pulse responses stay in the workspace for the plan."""
    n, h = MPC_N, p.mpc_h
    delta0 = inp.delta
    q, P = st.mpc_q, st.mpc_P
    rho = p.mpc_rho
    for i in range(n):
        q[i] = 0.0
        for j in range(n):
            P[i, j] = 0.0
    n_models = 3 if spread > 0.0 else 1
    for mi in range(n_models):            # the onboard model last: its prediction is the plan's
        scale = 1.0 if mi == n_models - 1 else (1.0 - spread if mi == 0 else 1.0 + spread)
        _predict(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, scale)
        # Reference over the horizon, to second order; the tracking residual of the free response.
        for k in range(n):
            t = (k + 1) * h
            ref = inp.alpha_c + inp.alpha_c_dot * t + 0.5 * st.mpc_acdd * t * t
            st.mpc_t[k] = inp.alpha + st.mpc_fa[k + 1] - ref
        # Hessian P and gradient q of the mean over the models of sum_k w_k (f_k + G_k v)^2.
        for k in range(n):
            w = p.mpc_q * (TERMINAL_WEIGHT if k == n - 1 else 1.0) / n_models
            for i in range(k + 1):            # G[k, i] = pa[k - i]
                gi = st.mpc_pa[k - i]
                q[i] += 2.0 * w * gi * st.mpc_t[k]
                for j in range(k + 1):
                    P[i, j] += 2.0 * w * gi * st.mpc_pa[k - j]
    # + rho sum (v_k - v_{k-1})^2.
    for i in range(n):
        P[i, i] += 2.0 * rho * (2.0 if i < n - 1 else 1.0)
        if i > 0:
            P[i, i - 1] -= 2.0 * rho
            P[i - 1, i] -= 2.0 * rho
    q[0] -= 2.0 * rho * (u_prev - delta0)


@njit(cache=True, error_model="numpy")
def qp_constraints(p, st, delta0):
    """The QP's constraint rows l <= A v <= u (``st.mpc_A``, ``mpc_lo``, ``mpc_hi``): the
    command, the deflection, its rate, from the predicted free and pulse responses."""
    n = MPC_N
    A, lo, hi = st.mpc_A, st.mpc_lo, st.mpc_hi
    lim, rate = p.mpc_auth * p.srv_limit, p.mpc_auth * p.srv_rate
    for r in range(MPC_NC):
        for j in range(n):
            A[r, j] = 0.0
    for k in range(n):
        A[k, k] = 1.0
        lo[k], hi[k] = -lim - delta0, lim - delta0
        for j in range(k + 1):
            A[n + k, j] = st.mpc_pd[k - j]
            A[2 * n + k, j] = st.mpc_pr[k - j]
        # The deflection and its rate, from the second sample on (the first is what the servo
        # does already); a free motion past a limit is given the limit's width around itself.
        slack = UNLIMITED_ROW if k == 0 else 0.0
        lo[n + k], hi[n + k] = (
            -lim - delta0 - st.mpc_fd[k + 1] - slack,
            lim - delta0 - st.mpc_fd[k + 1] + slack,
        )
        lo[2 * n + k], hi[2 * n + k] = -rate - st.mpc_fr[k + 1] - slack, rate - st.mpc_fr[k + 1] + slack
    for r in range(MPC_NC):
        if lo[r] > hi[r]:       # the free motion already past a limit: the row asks the nearest
            mid = 0.5 * (lo[r] + hi[r])
            lo[r], hi[r] = mid, mid


@njit(cache=True, error_model="numpy", inline="always")
def row_span(r):
    """The columns row r of A can hold (every other entry is zero by construction): the
    command rows one, the deflection and rate rows a lower triangle. Returns [first, end)."""
    n = MPC_N
    if r < n:
        return r, r + 1
    return 0, (r - n if r < 2 * n else r - 2 * n) + 1


@njit(cache=True, error_model="numpy", inline="always")
def column_rows(j, b):
    """The rows of A's column j that can be nonzero, block b (0: the command row j, 1: the
    deflection rows, 2: the rate rows). Returns [first, end); ascending over b, r."""
    n = MPC_N
    if b == 0:
        return j, j + 1
    return b * n + j, (b + 1) * n


@njit(cache=True, error_model="numpy")
def ruiz_pass(st):
    """One pass of Ruiz equilibration: D P D, E A D, scaled in place (D in ``st.mpc_D``, E
    in ``st.mpc_Er``, the pass's column scale in ``st.mpc_rs``)."""
    n = MPC_N
    P, A, q, lo, hi, rs = st.mpc_P, st.mpc_A, st.mpc_q, st.mpc_lo, st.mpc_hi, st.mpc_rs
    D, Er = st.mpc_D, st.mpc_Er
    for j in range(n):
        c = 0.0
        for i in range(n):
            c = max(c, abs(P[i, j]))
        for b in range(3):
            r0, r1 = column_rows(j, b)
            for r in range(r0, r1):
                c = max(c, abs(A[r, j]))
        rs[j] = 1.0 / math.sqrt(c) if c > 1e-12 else 1.0
    for r in range(MPC_NC):
        j0, j1 = row_span(r)
        c = 0.0
        for j in range(j0, j1):
            c = max(c, abs(A[r, j]))
        er = 1.0 / math.sqrt(c) if c > 1e-12 else 1.0
        Er[r] *= er
        lo[r] *= er
        hi[r] *= er
        for j in range(j0, j1):
            A[r, j] *= er * rs[j]
    for i in range(n):
        D[i] *= rs[i]
        q[i] *= rs[i]
        for j in range(n):
            P[i, j] *= rs[i] * rs[j]


@njit(cache=True, error_model="numpy")
def qp_equilibrate(st):
    """Ruiz equilibration (OSQP's scaling): D P D, E A D, the cost scaled by c; then A'A
    (``st.mpc_AtA``) of the scaled rows."""
    n = MPC_N
    P, A, q = st.mpc_P, st.mpc_A, st.mpc_q
    D, Er = st.mpc_D, st.mpc_Er
    for j in range(n):
        D[j] = 1.0
    for r in range(MPC_NC):
        Er[r] = 1.0
    for _ in range(RUIZ_PASSES):
        ruiz_pass(st)
    c = 0.0
    for j in range(n):
        cj = 0.0
        for i in range(n):
            cj = max(cj, abs(P[i, j]))
        c += cj / n
    qmax = 0.0
    for j in range(n):
        qmax = max(qmax, abs(q[j]))
    c = 1.0 / max(c, qmax, 1e-12)
    for i in range(n):
        q[i] *= c
        for j in range(n):
            P[i, j] *= c
    AtA = st.mpc_AtA
    for i in range(n):
        for j in range(i + 1):       # rows holding both columns: j <= i, ascending
            s = 0.0
            for b in range(3):
                r0, r1 = column_rows(i, b)
                for r in range(r0 if b > 0 or i == j else r1, r1):
                    s += A[r, i] * A[r, j]
            AtA[i, j] = s
            AtA[j, i] = s


@njit(cache=True, error_model="numpy")
def admm_warm_start(st, delta0):
    """Warm start: the last plan's commands (scaled, as deviations from the measured
    deflection), z their rows clipped to the bounds, duals from zero."""
    n = MPC_N
    A, lo, hi, D = st.mpc_A, st.mpc_lo, st.mpc_hi, st.mpc_D
    x, z, y = st.mpc_x, st.mpc_z, st.mpc_y
    for j in range(n):        # the last plan's commands, as deviations from the measured deflection
        xj = st.mpc_u[j] - delta0 if st.mpc_valid == 1 else 0.0
        x[j] = xj / D[j] if math.isfinite(xj) else 0.0
    for r in range(MPC_NC):
        s = 0.0
        for j in range(n):
            s += A[r, j] * x[j]
        z[r] = min(max(s, lo[r]), hi[r])
        y[r] = 0.0


@njit(cache=True, error_model="numpy")
def admm_factor(st, rho_a):
    """K = P + sigma I + rho_a A'A, factored in place (``st.mpc_K``). False if not positive
    definite."""
    n = MPC_N
    P, AtA, K = st.mpc_P, st.mpc_AtA, st.mpc_K
    for i in range(n):
        for j in range(n):
            K[i, j] = P[i, j] + rho_a * AtA[i, j]
        K[i, i] += ADMM_SIGMA
    return cholesky_in_place(K)


@njit(cache=True, error_model="numpy")
def admm_iteration(st, rho_a):
    """One ADMM iteration in the OSQP form (over-relaxed): x, z, y updated in place, A x in
    ``st.mpc_Ax``. Returns the primal residual, unscaled (rad, rad/s)."""
    n = MPC_N
    A, K, q, lo, hi, Er = st.mpc_A, st.mpc_K, st.mpc_q, st.mpc_lo, st.mpc_hi, st.mpc_Er
    x, z, y, rhs, ax = st.mpc_x, st.mpc_z, st.mpc_y, st.mpc_r, st.mpc_Ax
    for j in range(n):
        s = ADMM_SIGMA * x[j] - q[j]
        for b in range(3):
            r0, r1 = column_rows(j, b)
            for r in range(r0, r1):
                s += A[r, j] * (rho_a * z[r] - y[r])
        rhs[j] = s
    cholesky_solve(K, rhs)
    resid = 0.0
    for r in range(MPC_NC):
        j0, j1 = row_span(r)
        s = 0.0
        for j in range(j0, j1):
            s += A[r, j] * rhs[j]
        ax[r] = s
        zr = ADMM_ALPHA * s + (1.0 - ADMM_ALPHA) * z[r]
        zn = min(max(zr + y[r] / rho_a, lo[r]), hi[r])
        y[r] += rho_a * (zr - zn)
        z[r] = zn
        resid = max(resid, abs(s - zn) / Er[r])
    for j in range(n):
        x[j] = ADMM_ALPHA * rhs[j] + (1.0 - ADMM_ALPHA) * x[j]
    return resid


@njit(cache=True, error_model="numpy")
def admm_step_ratio(st):
    """OSQP's step update: the ratio of the scaled primal and dual residuals."""
    n = MPC_N
    P, A, q = st.mpc_P, st.mpc_A, st.mpc_q
    x, z, y, ax = st.mpc_x, st.mpc_z, st.mpc_y, st.mpc_Ax
    rp, rp_n, rd, rd_n = 0.0, 1e-12, 0.0, 1e-12
    for r in range(MPC_NC):
        rp = max(rp, abs(ax[r] - z[r]))
        rp_n = max(rp_n, abs(ax[r]), abs(z[r]))
    for i in range(n):
        px, aty = 0.0, 0.0
        for j in range(n):
            px += P[i, j] * x[j]
        for b in range(3):
            r0, r1 = column_rows(i, b)
            for r in range(r0, r1):
                aty += A[r, i] * y[r]
        rd = max(rd, abs(px + q[i] + aty))
        rd_n = max(rd_n, abs(px), abs(aty), abs(q[i]))
    return math.sqrt((rp / rp_n) / max(rd / rd_n, 1e-12))


@njit(cache=True, error_model="numpy")
def admm_run(p, st, n_max):
    """Up to ``n_max`` of the solve's FLT_MPC_ITER ADMM iterations, resumed where the last
    call stopped (the iterate, the step and its factor are in the state), K refactored when
    the step changes. Returns True once all FLT_MPC_ITER have run (or the factor failed,
    ``st.mpc_fbad``)."""
    rho_a = st.mpc_rho_a
    for _ in range(n_max):
        if st.mpc_it >= p.mpc_iter:
            break
        if st.mpc_refac == 1:
            if not admm_factor(st, rho_a):
                st.mpc_fbad = 1
                return True
            st.mpc_refac = 0
        st.mpc_it += 1
        it = st.mpc_it
        st.mpc_resid = admm_iteration(st, rho_a)
        if it % RHO_UPDATE_EVERY == 0 and it < p.mpc_iter:
            ratio = admm_step_ratio(st)
            if ratio > 5.0 or ratio < 0.2:
                rho_a = min(max(rho_a * ratio, 1e-6), 1e6)
                st.mpc_refac = 1
    st.mpc_rho_a = rho_a
    return st.mpc_it >= p.mpc_iter


@njit(cache=True, error_model="numpy")
def admm_finish(st):
    """The solution x back in deflections (rad) and the solve's status into the state.
    True if it converged (primal residual below MPC_TOL, every command finite)."""
    if st.mpc_fbad == 1:
        return False
    n = MPC_N
    x, D = st.mpc_x, st.mpc_D
    st.mpc_rho = st.mpc_rho_a
    for j in range(n):        # back to deflections (rad)
        x[j] *= D[j]
    st.mpc_iters = st.mpc_it
    resid = st.mpc_resid
    ok = math.isfinite(resid) and resid < MPC_TOL
    for j in range(n):
        ok = ok and math.isfinite(x[j])
    return ok


@njit(cache=True, error_model="numpy")
def store_plan(st):
    """The plan: its commands, pitch rate and alpha error at the samples, from the solve's
    snapshot."""
    n = MPC_N
    x = st.mpc_x
    delta0, omega0 = st.mpc_s_delta0, st.mpc_s_omega
    for j in range(n):
        st.mpc_u[j] = delta0 + x[j]
    st.mpc_w[0] = omega0
    st.mpc_e[0] = st.mpc_s_err
    for k in range(n):
        sw, se = st.mpc_fw[k + 1], st.mpc_t[k]
        for j in range(k + 1):
            sw += st.mpc_pw[k - j] * x[j]
            se += st.mpc_pa[k - j] * x[j]
        st.mpc_w[k + 1] = omega0 + sw
        st.mpc_e[k + 1] = se


@njit(cache=True, error_model="numpy")
def plan_setup(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, u_prev, spread=0.0):
    """A solve's first slice: the snapshot of the present measurement, the QP built on it
    (cost, constraints, equilibration) and the warm start; no iteration yet.
    With ``spread`` > 0 the tracking cost is the mean over three models, the pitching
    moment's slopes times 1 - spread, 1 + spread and 1 (a scenario QP: one plan for all
    three; the deflection's rows do not depend on the aerodynamics)."""
    delta0 = inp.delta
    st.mpc_s_delta0, st.mpc_s_omega, st.mpc_s_err = delta0, inp.omega, inp.alpha - inp.alpha_c
    st.mpc_s_age = 0.0
    qp_cost(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, u_prev, spread)
    qp_constraints(p, st, delta0)
    qp_equilibrate(st)
    admm_warm_start(st, delta0)
    st.mpc_it = 0
    st.mpc_rho_a = p.mpc_admm_rho
    st.mpc_refac = 1
    st.mpc_fbad = 0
    st.mpc_resid = 0.0


@njit(cache=True, error_model="numpy")
def plan_complete(st):
    """A solve's last slice: the solution checked and, if it converged, the plan stored
    from the solve's snapshot. Returns True if it converged."""
    if not admm_finish(st):
        return False
    store_plan(st)
    return True


@njit(cache=True, error_model="numpy")
def plan(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, u_prev, spread=0.0):
    """Solve the planner's QP at the present measurement in one call (every slice of
    ``plan_setup``, ``admm_run`` and ``plan_complete``); the plan (its commands, pitch rate
    and alpha error at the samples) into the state. Returns True if it converged."""
    plan_setup(p, veh, st, inp, g1, d_alpha, r_alpha, d_omega, r_omega, srv_rate, u_prev, spread)
    admm_run(p, st, p.mpc_iter)
    return plan_complete(st)


@njit(cache=True, error_model="numpy")
def plan_pitch_rate(p, st):
    """The plan's pitch rate at its age (linear between samples) and its slope."""
    h = p.mpc_h
    x = st.mpc_clock / h
    k = int(x)
    if k >= MPC_N:
        k = MPC_N - 1
    f = x - k
    w0, w1 = st.mpc_w[k], st.mpc_w[k + 1]
    return w0 + f * (w1 - w0), (w1 - w0) / h


@njit(cache=True, error_model="numpy")
def plan_command(p, st):
    """The plan's elevator command at its age (held over each sample, rad)."""
    k = int(st.mpc_clock / p.mpc_h)
    return st.mpc_u[MPC_N - 1 if k >= MPC_N else k]


@njit(cache=True, error_model="numpy")
def plan_error_bound(st):
    """The largest |alpha error| the plan holds over its horizon (rad)."""
    m = 0.0
    for k in range(MPC_N + 1):
        m = max(m, abs(st.mpc_e[k]))
    return m


def plan_workspace_bytes() -> int:
    """The planner's share of the law's state record (bytes), for docs and tests."""
    return int(sum(np.dtype([f]).itemsize for f in MPC_STATE_FIELDS))


def planner_report(st) -> dict:
    """F10's counters from the law's state at the end of the flight: solutions started,
    refused while an older plan flew on (stale) or with none to fly (fallbacks, each a
    return to the 1 kHz law), hand-overs to it, the last solve's iterations and residual."""
    return {"solves": int(st["mpc_solves"]), "stale": int(st["mpc_stale"]),
            "fallbacks": int(st["mpc_fallbacks"]), "handovers": int(st["mpc_handovers"]),
            "last_iterations": int(st["mpc_iters"]), "last_residual": float(st["mpc_resid"])}
