"""Median and p99 of one control step and one plant RK4 step called from Python.

    python -m tools.studies.step_timing

(`hmw bench`, issue 5, will take this over.)
"""


import numpy as np

from flightsw.control import AttitudeController
from flightsw.params import ParameterSet
from link.model.vehicle import load_vehicle, vehicle_record
from plant_sim.plant import Plant
from plant_sim.sensors import sensor_record
from plant_sim.setup import initial_state
from tools.studies.bench_rows import per_call as _per_call
from tools.system.offline import RunSpec, plant_config, run, warm_up


def _percentiles(fn, n: int = 20000) -> tuple[float, float]:
    ts = _per_call(fn, n)
    return float(np.median(ts)), float(np.percentile(ts, 99))


def main() -> None:
    warm_up()
    veh = load_vehicle()
    spec = RunSpec(scenario=2, case="timing", controller="fixed-time", uncertainty=0.2)
    plant = Plant(veh, 0.2, plant_config(veh, spec), sensor_record(False),
                  initial_state(veh, vehicle_record(veh), 5.0))
    ctrl = AttitudeController(veh, ParameterSet.for_variant("fixed-time"))
    i = ctrl.inputs[0]
    i["alpha"], i["omega"], i["theta"], i["v"], i["delta"], i["dt"] = 0.09, 0.01, 0.09, 2400.0, 0.1, 1e-3
    for _ in range(1000):
        ctrl.step()
        plant.step(1e-4)
    c50, c99 = _percentiles(ctrl.step)
    p50, p99 = _percentiles(lambda: plant.step(1e-4))
    r = run(spec)
    print(f"control step   median {c50:6.2f} us  p99 {c99:6.2f} us")
    print(f"plant RK4 step median {p50:6.2f} us  p99 {p99:6.2f} us")
    print(f"compiled loop  {r.wall_s * 1e6 / 1e5:6.3f} us per 1e-4 s step (10 s run in {r.wall_s:.3f} s)")


if __name__ == "__main__":
    main()
