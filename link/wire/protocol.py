"""The bench protocol both nodes follow (docs/link.md): modes, ticks, status codes and
timeouts (the start gate and the lockstep watch that use them: link.runtime.peers).

lockstep: the plant sends the sensor frames of tick k, then SIM_TICK(k); the FSW runs its
  tick k and sends its commands, FSW_ELEVATOR_CMD(k) last; only then does the plant fly
  the period [t_k, t_k+1) and move to tick k + 1. The clock of both is the tick.
realtime: the plant ticks on the monotonic clock from the epoch and sends its sensors;
  the FSW ticks at the same rate, offset by a phase, and uses the newest data.
In both, a command computed from the sample of tick k acts on the plant from t_k+1.
"""

from __future__ import annotations

MODES = ("lockstep", "realtime")
DBCS = ("classic", "fd")  # the CAN database: link/data/hmw.dbc, its FD variant link/data/hmw_fd.dbc
DEFAULT_RATE_HZ = 1000.0
DEFAULT_HUB_PORT = 54701       # the hub's TCP port on 127.0.0.1 when none is given
PLANT_STEP_S = 1e-4            # the truth model's RK4 step (10 kHz)
TICK_MOD = 4096                # ticks are 12-bit on the wire
LOCKSTEP_TIMEOUT_S = 2.0       # lockstep, wall clock: the other node silent this long (bus up) -> stop
LOCKSTEP_BUS_TIMEOUT_S = 5.0   # lockstep, wall clock: the bus down this long -> stop

# Status frame `mode` values
NODE_INIT, NODE_STANDBY, NODE_RUN, NODE_DONE, NODE_FAILSAFE, NODE_LOST, NODE_DEGRADED = 0, 1, 2, 3, 4, 5, 6
NODE_MODE_NAMES = {NODE_INIT: "init", NODE_STANDBY: "standby", NODE_RUN: "run",
                   NODE_DONE: "done", NODE_FAILSAFE: "failsafe", NODE_LOST: "vehicle-lost",
                   NODE_DEGRADED: "degraded"}

# PLANT_ACTUATORS `status` bits
ACT_ELEVATOR_AT_LIMIT, ACT_ELEVATOR_RATE_LIMITED, ACT_LEFT_AT_LIMIT, ACT_RIGHT_AT_LIMIT = 1, 2, 4, 8


UNLIMITED_TICKS = 1 << 62      # --duration 0: fly until stopped


def flight_ticks(duration_s: float, rate_hz: float) -> int:
    """Ticks of a flight of ``duration_s`` (0: unlimited, until a stop is requested)."""
    return UNLIMITED_TICKS if duration_s == 0 else int(round(duration_s * rate_hz))


def wire_tick(tick: int) -> int:
    return tick % TICK_MOD


def period_steps(rate_hz: float, step_s: float = PLANT_STEP_S) -> int:
    """Plant steps per control period (the control rate must divide 10 kHz)."""
    n = round(1.0 / (rate_hz * step_s))
    if n < 1 or abs(n * rate_hz * step_s - 1.0) > 1e-9:
        raise ValueError(f"--rate: {rate_hz:g} Hz does not divide the plant's {1 / step_s:g} Hz")
    return n
