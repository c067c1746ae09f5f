"""The attitude-control component: observers + controller + filter behind one ``step``.

Configured once (parameters, nominal vehicle); its changing numbers live in preallocated
records (``state``, ``inputs``, ``outputs``) that the runner owns and may copy, reset or
snapshot. ``step()`` reads ``inputs``, writes ``outputs`` and allocates nothing: it calls
the compiled ``flightsw.laws.control_step`` (the paper's law or the flight law, by
CTL_MODE), the same function the offline loop calls.
"""

from __future__ import annotations

import numpy as np

from flightsw.laws import (
    INPUT_INDEX,
    LAW_INPUTS_DTYPE,
    LAW_OUTPUTS_DTYPE,
    LAW_STATE_DTYPE,
    control_hold,
    control_reset,
    control_step_context,
)
from flightsw.params import LAW_PARAMS_DTYPE, ParameterSet, write_law_record
from link.model.vehicle import VEHICLE_DTYPE, VehicleData, vehicle_record

# Every record of the law in one: the compiled step takes it as its only argument, which
# halves numba's dispatch cost per call from Python against five separate arrays.
CONTEXT_DTYPE = np.dtype(
    [
        ("p", LAW_PARAMS_DTYPE),
        ("veh", VEHICLE_DTYPE),
        ("state", LAW_STATE_DTYPE),
        ("inputs", LAW_INPUTS_DTYPE),
        ("outputs", LAW_OUTPUTS_DTYPE),
    ]
)


(_I_ALPHA, _I_V, _I_OMEGA, _I_THETA, _I_DELTA, _I_CHI1, _I_CHI2, _I_ALPHA_C, _I_ALPHA_C_DOT, _I_DT) = (
    INPUT_INDEX[n]
    for n in ("alpha", "v", "omega", "theta", "delta", "chi1", "chi2", "alpha_c", "alpha_c_dot", "dt")
)


class AttitudeController:
    """Inputs, state and outputs: see ``flightsw.laws`` (fields and units)."""

    def __init__(self, vehicle: VehicleData, params: ParameterSet):
        self._vehicle = vehicle
        self._ctx = np.zeros(1, dtype=CONTEXT_DTYPE)
        # Views of the context's records (one element each).
        self._veh = self._ctx["veh"]
        self._veh[0] = vehicle_record(vehicle)[0]  # nominal onboard model data
        self._p = self._ctx["p"]
        self.state = self._ctx["state"]
        self.inputs = self._ctx["inputs"]
        self.outputs = self._ctx["outputs"]
        self.params = params
        write_law_record(params, self._p, vehicle)
        # The inputs as a float64 vector (fields in flightsw.laws.INPUT_INDEX order): the
        # cheapest way to write them from Python.
        self.input_vector = self.inputs.view(np.float64)

    def set_param(self, name: str, value: float) -> None:
        """Change one parameter (checked; raises ParameterError). Call between ticks."""
        self.params.set(name, value)
        write_law_record(self.params, self._p, self._vehicle)

    def reset(self) -> None:
        """Re-initialise the law from the present inputs (bumpless for the flight law)."""
        control_reset(self._p[0], self.state[0], self.inputs[0])

    def step(self) -> None:
        control_step_context(self._ctx)

    def hold(self, delta_rad: float) -> float:
        """Command ``delta_rad`` (the failsafe's trim) through the control path: the law's
        one clamp (``flightsw.laws.limit_command``), into ``outputs["delta_cmd"]``; the
        law's state untouched. Returns the command, rad."""
        return control_hold(self._ctx, delta_rad)

    def step_on(self, alpha, v, omega, theta, delta, chi1, chi2, alpha_c, alpha_c_dot, dt) -> None:
        """Write the inputs (``flightsw.laws``' fields and units), then ``step``."""
        x = self.input_vector
        x[_I_ALPHA], x[_I_V], x[_I_OMEGA], x[_I_THETA], x[_I_DELTA] = alpha, v, omega, theta, delta
        x[_I_CHI1], x[_I_CHI2], x[_I_ALPHA_C], x[_I_ALPHA_C_DOT], x[_I_DT] = (
            chi1,
            chi2,
            alpha_c,
            alpha_c_dot,
            dt,
        )
        control_step_context(self._ctx)


def warm_up_loop(ctl: AttitudeController, v_m_s: float, period_s: float) -> None:
    """Compile (or load) every compiled function the FSW's loop calls, before the loop: the
    law on a nominal flight condition, the failsafe's trim, guidance (a first call in the
    loop loads it from the cache, 2-4 ms, and missed deadlines at every start)."""
    import math

    from flightsw.guidance import alpha_reference, morph_command
    from flightsw.onboard_model import onboard_trim

    inp = ctl.inputs[0]
    inp["v"] = v_m_s
    inp["alpha"] = inp["theta"] = inp["alpha_c"] = math.radians(5.0)
    ctl.step()
    ctl.reset()
    ctl.hold(0.0)
    onboard_trim(ctl._veh[0], inp["v"], inp["alpha"], inp["theta"], 0.0, 0.0, 0.0)
    alpha_reference(0.0)
    morph_command(0.0, 1.0, 1)
    for name in ("alpha", "theta", "alpha_c", "v"):
        inp[name] = 0.0
    inp["dt"] = period_s
