"""The plant's share of `--inject` (link.runtime.faults), applied tick by tick: bus drops
and corruption, a jammed or runaway elevator, stuck wings, stuck or noisy sensors. The plant's own
death (plant:kill) is the node runtime's (link.runtime.node.Node.check_injected)."""

from __future__ import annotations

import numpy as np

from link.runtime.faults import for_node
from link.wire.frames import TxFrame
from plant_sim.dynamics import ICHI1, ICHI2, IDELTA_DOT
from plant_sim.sensors import M_ALPHA, M_OMEGA


class PlantFaults:
    def __init__(self, node, specs: list[str], seed: int):
        self.node = node
        self.faults = [f for f in for_node(specs, "plant") if f.kind != "kill"]
        self.rng = np.random.default_rng([seed, 0xFA17])
        self.active: set[str] = set()
        self.held: dict[str, float] = {}
        self.drop = self.corrupt = 0.0
        self.dropped = self.corrupted = 0

    def tick(self, t_s: float) -> None:
        for f in self.faults:
            key = f"{f.target}:{f.kind}"
            if key in self.active or t_s + 1e-9 < f.t_s:
                continue
            self.active.add(key)
            self.node.event("fault", f"injected {f.spec}")
            p = self.node.plant
            if key == "bus:drop":
                self.drop = f.value
            elif key == "bus:corrupt":
                self.corrupt = f.value
            elif key == "elevator:jam":
                p._cfg[0]["delta_rate_limit"] = 0.0
                p.x[IDELTA_DOT] = 0.0
            elif f.kind == "stuck" and f.target.startswith("sensor."):
                self.held[f.target] = p.meas[M_ALPHA if f.target == "sensor.alpha" else M_OMEGA]
            elif f.kind == "noise":
                self.held[f"{f.target}:noise"] = f.value
        if "wing.left:stuck" in self.active:
            self.node.plant.commands[1] = self.node.plant.x[ICHI1]
        if "wing.right:stuck" in self.active:
            self.node.plant.commands[2] = self.node.plant.x[ICHI2]

    def before_period(self) -> None:
        """Just before the plant flies its period: a runaway elevator's servo is driven to
        its upper limit, whatever command came."""
        if "elevator:runaway" in self.active:
            self.node.plant.commands[0] = self.node.plant._cfg[0]["delta_limit"]

    def sensors(self, m: np.ndarray) -> None:
        """Stuck or noisy channels, after the sensor model."""
        for target, channel in (("sensor.alpha", M_ALPHA), ("sensor.omega_z", M_OMEGA)):
            if target in self.held:
                m[channel] = self.held[target]
            sigma = self.held.get(f"{target}:noise")
            if sigma:
                m[channel] += sigma * self.rng.standard_normal()

    def send(self, frame: TxFrame, bus) -> None:
        """A sensor frame through the bus faults: dropped, corrupted, or sent."""
        if self.drop and self.rng.random() < self.drop:
            frame.counter = (frame.counter + 1) & 15      # the sender counted it: a gap
            frame.last_saturated = False                  # nothing went out
            self.dropped += 1
            return
        bad = bool(self.corrupt) and self.rng.random() < self.corrupt
        self.corrupted += bad
        frame.send(bus, corrupt=bad)
