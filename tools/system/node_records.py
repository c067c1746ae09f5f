"""A node's settings record from a flight's description: what `hmw run` hands each node
(through tools.system.flight.FlightSpec) and what `hmw fsw` / `hmw plant` fly on their own,
from the same FlightCase, without the launcher."""

from __future__ import annotations

import math
import os
from pathlib import Path

from flightsw.settings import FswSettings
from link.errors import SettingsError
from link.runtime.settings import NodeSettings
from plant_sim.settings import PlantSettings
from tools.system.flight_case import FlightCase
from tools.system.topology import load_topology

TOPOLOGY = load_topology()


def node_settings(
    node: str,
    spec: FlightCase,
    *,
    mode: str = NodeSettings.mode,
    out: Path = NodeSettings.out,
    rt: bool = True,
    inject=(),
    bitrate: float = 0.0,
    dbc: str = NodeSettings.can_dbc,
    own: dict | None = None,
) -> NodeSettings:
    """The checked settings record of ``node`` ("fsw" or "plant") flying the case ``spec``
    in ``mode`` with its output in ``out`` (``rt`` False: realtime without SCHED_FIFO),
    ``inject`` (link.runtime.faults specs), CAN's timing at ``bitrate`` and the CAN database
    ``dbc`` (classic, fd: link.wire.packed); ``own``: the
    node's own settings on top (field -> value). The one place a flight's description
    becomes a node's settings."""
    common = dict(
        scenario=spec.scenario,
        case=spec.case,
        mode=mode,
        rate_hz=spec.rate_hz,
        duration_s=spec.duration_s,
        out=Path(out),
        inject=list(inject),
        bus_bitrate=bitrate,
        can_dbc=dbc,
        **placement(node, mode, rt),
    )
    if spec.dispersion or spec.provenance:
        common["dispersion"] = {**spec.dispersion, **(spec.provenance or {})}
    if node == "plant":
        rec = PlantSettings(
            **common,
            uncertainty=spec.uncertainty,
            seed=spec.seed,
            servo_wn_rad_s=spec.servo_wn_rad_s,
            servo_rate_deg_s=spec.servo_rate_deg_s,
        )
    else:
        rec = FswSettings(**common, controller=spec.controller)
        if spec.law is not None:
            rec.law = spec.law
        if spec.params:
            rec.params = dict(spec.params)
        if not servo_is_monitored(spec.servo_wn_rad_s, spec.servo_rate_deg_s):
            rec.actuator_residual_deg = 0.0  # unless asked for: off, the model is not this servo
    for k, v in (own or {}).items():
        if not hasattr(rec, k):
            raise SettingsError(f"{k}: not a setting of the {node} node")
        setattr(rec, k, v)
    return rec.check()


# The plant's servo within this share of the vehicle file's (the campaign's spread, 70-90 about
# 80 rad/s and 80 deg/s) is one the actuator monitor was validated on (docs/reliability.md);
# another servo (e.g. --servo-wn 600 --servo-rate 2000) is not the one the law's servo model
# describes, and the FSW flies it with the monitor off unless --actuator-residual is given.
MONITORED_SERVO_SPREAD = 0.125


def placement(node: str, mode: str, rt: bool) -> dict:
    """A node's real-time priority and CPUs for ``mode`` (link/data/topology.toml), as its
    settings record's fields; ``rt`` False (--no-rt): realtime without SCHED_FIFO, unpinned."""
    proc = TOPOLOGY[node]
    # the node pins itself once warmed up (link.runtime.node), so both start on every CPU:
    # in lockstep the two would otherwise import and compile on the one CPU they fly on
    pinned = mode == "lockstep" or rt
    return {
        "realtime_priority": proc.realtime_priority(mode, rt),
        "cpus": proc.cpus(mode, os.sched_getaffinity(0)) if pinned else None,
    }


def servo_is_monitored(wn_rad_s: float | None, rate_deg_s: float | None) -> bool:
    from link.model.vehicle import load_vehicle

    veh = load_vehicle()
    return all(
        v is None or abs(v / nominal - 1.0) <= MONITORED_SERVO_SPREAD + 1e-9
        for v, nominal in (
            (wn_rad_s, veh.elevator_wn_rad_s),
            (rate_deg_s, math.degrees(veh.elevator_rate_limit_rad_s)),
        )
    )
