"""Run by tests/test_flight.py in a fresh interpreter: both nodes' warm-up, then 300 ticks
of each in-process; exit 1 naming any compiled function first called inside a tick."""

import gc
import sys
from pathlib import Path

from flightsw.app import FswNode
from flightsw.settings import FswSettings
from link.wire.frames import TxFrame
from link.wire.hub import BoundedVirtualBus
from link.wire.transport import NodeBus
from plant_sim.app import PlantNode
from plant_sim.settings import PlantSettings
from tests.test_flight import _plant_stand_in


def compiled_overloads() -> dict:
    """Every numba dispatcher in the process, with the signatures it has compiled or loaded."""
    from numba.core.registry import CPUDispatcher

    return {d: len(d.overloads) for d in gc.get_objects() if isinstance(d, CPUDispatcher)}


def main(out: Path) -> int:
    bus = BoundedVirtualBus(channel="t-warm")
    plant = BoundedVirtualBus(channel="t-warm")
    node = FswNode(FswSettings(out=out / "fsw", duration_s=1.0, mavlink="off", actuator_residual_deg=0.0),
                   bus=bus)                   # the stand-in's elevator never moves: no actuator monitor
    pnode = PlantNode(PlantSettings(out=out / "plant", duration_s=1.0))
    pnode.bus = NodeBus(BoundedVirtualBus(channel="t-warm-plant"))
    node.warm_up()
    pnode.warm_up()
    sensors = {n: TxFrame(n) for n in ("PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK")}
    sensors["PLANT_AIR_DATA"].values[:] = [5.0, 2400.0, 100000.0]
    sensors["PLANT_ACTUATORS"].values[:] = [6.0, 0.1, 0.1, 0]

    def inputs(k):
        sensors["PLANT_INERTIAL"].values[:] = [0.1, 5.0, k % 4096]

    before = compiled_overloads()
    try:
        node.exec.run_lockstep(_plant_stand_in(node, plant, sensors, {"k": 0, "stop": 300}, inputs), 300)
        for _ in range(300):                      # the plant's tick: record, sensors, one period
            pnode.record()
            pnode.send_sensors()
            pnode.fly_period()
            pnode.tick += 1
        after = compiled_overloads()
    finally:
        node.release()
        pnode.ring.close()
        for b in (bus, plant):
            b.shutdown()
        pnode.bus.shutdown()
    if not (node.exec.ticks == 300 and node.inputs_ready and pnode.tick == 300):
        print(f"the ticks did not run: fsw {node.exec.ticks}, plant {pnode.tick}")
        return 1
    grown = [d.py_func.__qualname__ for d, n in after.items() if n > before.get(d, 0)]
    if grown:
        print("first called inside the loop: " + ", ".join(sorted(grown)))
        return 1
    print("no compiled function first called in 300 ticks of either node")
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
