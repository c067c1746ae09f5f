"""What the numbers of the vehicle file mean: the polynomial aerodynamic model (Eqs. 18-20)
and the wing-panel geometry.

Both the plant (with true, uncertain coefficients) and the flight software's onboard model
(with nominal ones) evaluate the same definitions, so they live with the data, in the
interface. Compiled with numba; every function is pure arithmetic on scalars and the
vehicle record (``link.model.vehicle.VEHICLE_DTYPE``).
"""

from link.runtime.jit import njit


@njit(cache=True)
def poly_alpha(m, chi, alpha):
    """chi_v^T M a_v with chi_v = [1, chi], a_v = [1, alpha, alpha^2] (Eq. 20)."""
    return ((m[0, 0] + chi * m[1, 0])
            + (m[0, 1] + chi * m[1, 1]) * alpha
            + (m[0, 2] + chi * m[1, 2]) * alpha * alpha)


@njit(cache=True)
def poly_delta(m, chi, delta):
    """chi_v^T M d_v with d_v = [delta, delta^2, delta^3] (Eq. 20)."""
    return ((m[0, 0] + chi * m[1, 0]) * delta
            + (m[0, 1] + chi * m[1, 1]) * delta * delta
            + (m[0, 2] + chi * m[1, 2]) * delta * delta * delta)


@njit(cache=True)
def aero_forces(veh, v_m_s, alpha_rad, delta_rad, chi):
    """Lift, drag (N), pitching moment about O (N m) and dynamic pressure (Pa), Eqs. 18-20.

    ``chi`` is the mean morphing rate of the two wings: the model is linear in chi, so the
    sum of the two half-wing contributions equals the contribution at their mean.
    """
    q = 0.5 * veh.rho * v_m_s * v_m_s
    qs = q * veh.s0
    lift = qs * (poly_alpha(veh.cl_a, chi, alpha_rad) + poly_delta(veh.cl_d, chi, delta_rad))
    drag = qs * (poly_alpha(veh.cd_a, chi, alpha_rad) + poly_delta(veh.cd_d, chi, delta_rad))
    moment = qs * veh.l0 * (poly_alpha(veh.mz_a, chi, alpha_rad) + poly_delta(veh.mz_d, chi, delta_rad))
    return lift, drag, moment, q


@njit(cache=True)
def elevator_moment_slope(veh, chi):
    """dM/d(delta) at delta = 0 divided by Q S0 L0: the linear elevator term of m_z^d."""
    return veh.mz_d[0, 0] + chi * veh.mz_d[1, 0]


@njit(cache=True)
def wing_centroid_x(veh, chi):
    """Body-x position of a panel centroid relative to O (m): it travels aft along the
    swept telescoping axis as the panel extends (chi = 0 stowed, 1 fully out)."""
    return veh.sx_stowed - chi * veh.sx_travel
