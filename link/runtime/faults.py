"""Fault injection specs (`hmw run --inject SPEC`, repeatable), shared by both nodes.

Grammar: ``TARGET:FAULT[=VALUE][@TIME]``, TIME in simulated seconds (``3s`` or ``3``;
default 0), VALUE a number with an optional unit (``%`` for probabilities, ``ms``).

| spec | who | effect |
|---|---|---|
| ``sensor.alpha:stuck@3s`` | plant | the alpha measurement holds its value from t = 3 s |
| ``sensor.omega_z:stuck@3s`` | plant | likewise the pitch rate |
| ``sensor.omega_z:noise=0.01@2s`` | plant | extra white noise, rad/s (rad for alpha), from t = 2 s |
| ``sensor.alpha:noise=0.001@2s`` | plant | likewise on alpha |
| ``bus:drop=5%`` | plant | each sensor frame is not sent with this probability |
| ``bus:corrupt=1%`` | plant | each sensor frame goes out with one byte flipped |
| ``bus:ber=1e-4`` | bus | each bit in error with this probability (``--bitrate``) |
| ``bus.plant:busoff=50ms@1s`` | bus | the plant bus-off at 1 s, recovering from 50 ms later |
| ``bus.fsw:busoff=50ms@1s`` | bus | likewise the FSW (link.wire.bus_errors: the rules) |
| ``elevator:jam@5s`` | plant | the elevator servo freezes where it is |
| ``elevator:runaway@5s`` | plant | the elevator servo runs to its upper travel limit, whatever the command |
| ``wing.right:stuck@2s``, ``wing.left:stuck@2s`` | plant | that wing's actuator holds its position |
| ``plant:kill@5s`` | plant | the plant process dies (SIGKILL to itself) |
| ``fsw:kill@5s`` | FSW | the flight software process dies |
| ``timing:slow_tick=3ms@6s`` | FSW | one tick takes 3 ms longer |
| ``hub:restart@4s`` | flight | the hub is stopped (SIGTERM: its log flushed) and started again on its port |
| ``hub:kill@4s`` | flight | the hub dies (SIGKILL: its unflushed log is lost) and is started again |

``bus`` faults are carried out by the bus model every member of the bus runs (each node's
and the log tap's; link.wire.bus_errors), identically; they need CAN's timing
(``--bitrate``). ``flight`` faults are carried out by `hmw run`, which supervises the hub: it restarts a
hub that dies for any reason, injected or not, and both nodes reconnect with back-off
(link.wire.transport.NodeBus).

Random faults draw from a generator seeded by the run's seed, so a lockstep run with
faults is as reproducible as one without.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from link.errors import HmwError

FAULTS = {
    ("sensor.alpha", "stuck"): "plant",
    ("sensor.omega_z", "stuck"): "plant",
    ("sensor.alpha", "noise"): "plant",
    ("sensor.omega_z", "noise"): "plant",
    ("bus", "drop"): "plant",
    ("bus", "corrupt"): "plant",
    ("bus", "ber"): "bus",
    ("bus.plant", "busoff"): "bus",
    ("bus.fsw", "busoff"): "bus",
    ("elevator", "jam"): "plant",
    ("elevator", "runaway"): "plant",
    ("wing.right", "stuck"): "plant",
    ("wing.left", "stuck"): "plant",
    ("plant", "kill"): "plant",
    ("fsw", "kill"): "fsw",
    ("timing", "slow_tick"): "fsw",
    ("hub", "restart"): "flight",
    ("hub", "kill"): "flight",
}
NEEDS_VALUE = {"noise", "drop", "corrupt", "slow_tick", "ber", "busoff"}
_SPEC = re.compile(r"^(?P<target>[a-z_.]+):(?P<fault>[a-z_]+)(=(?P<value>[-+0-9.eE]+)(?P<unit>%|ms|s)?)?"
                   r"(@(?P<time>[0-9.eE+]+)s?)?$")


@dataclass(frozen=True)
class Fault:
    target: str
    kind: str
    value: float | None
    t_s: float
    node: str
    spec: str


def parse_fault(spec: str) -> Fault:
    """One --inject spec; HmwError saying what was expected."""
    expected = ("expected TARGET:FAULT[=VALUE][@TIME], e.g. sensor.alpha:stuck@3s, bus:drop=5%, "
                "timing:slow_tick=3ms@6s; faults: " + ", ".join(sorted(f"{t}:{f}" for t, f in FAULTS)))
    m = _SPEC.match(spec.strip())
    if not m:
        raise HmwError(f"--inject {spec!r}: {expected}")
    target, kind = m["target"], m["fault"]
    if (target, kind) not in FAULTS:
        raise HmwError(f"--inject {spec!r}: no fault {target}:{kind}; {expected}")
    value = None
    if m["value"] is not None:
        try:
            value = float(m["value"])
        except ValueError:
            raise HmwError(f"--inject {spec!r}: bad value {m['value']!r}") from None
        if m["unit"] == "%":
            if not 0.0 <= value <= 100.0:
                raise HmwError(f"--inject {spec!r}: a probability is 0-100 %")
            value /= 100.0
        elif m["unit"] == "ms":
            value /= 1000.0
    if value is not None and not math.isfinite(value):
        raise HmwError(f"--inject {spec!r}: the value must be a finite number")
    if value is not None and kind in ("noise", "slow_tick") and value <= 0.0:
        raise HmwError(f"--inject {spec!r}: {kind} must be larger than 0")
    if (kind in NEEDS_VALUE) != (value is not None):
        raise HmwError(f"--inject {spec!r}: {kind} {'needs' if kind in NEEDS_VALUE else 'takes no'} =VALUE")
    if kind in ("drop", "corrupt") and m["unit"] != "%":
        raise HmwError(f"--inject {spec!r}: {kind} takes a percentage, e.g. {kind}=5%")
    if kind == "ber" and (m["unit"] is not None or not 0.0 < value < 1.0):
        raise HmwError(f"--inject {spec!r}: ber is a bit-error probability in (0, 1), e.g. ber=1e-4")
    if kind == "busoff" and (m["unit"] not in ("ms", "s") or value < 0.0):
        raise HmwError(f"--inject {spec!r}: busoff takes its hold before recovery, e.g. busoff=50ms@1s")
    try:
        t_s = float(m["time"]) if m["time"] else 0.0
    except ValueError:
        raise HmwError(f"--inject {spec!r}: bad time {m['time']!r}; expected seconds, e.g. @3s") from None
    if not math.isfinite(t_s):
        raise HmwError(f"--inject {spec!r}: the time must be a finite number of seconds")
    return Fault(target, kind, value, t_s, FAULTS[(target, kind)], spec)


def for_node(specs: list[str], node: str) -> list[Fault]:
    return [f for f in (parse_fault(s) for s in specs) if f.node == node]
