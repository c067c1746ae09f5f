"""The bus model's own cost per frame, behind docs/link.md "Bus timing" costs
(`python -m tools.studies.bus_model_cost`): one member's copy of the bus
(link.wire.bus_model.BusModel) fed a lockstep tick's frames as `hmw run --bitrate 1e6`
flies them (SIM_TICK, air data, inertial at t_k; the elevator command at t_k + 400 us),
each tick's frames popped; the process's CPU time per frame (add + pop), the best of
``--repeats`` runs of ``--ticks`` ticks, without errors, with the error model on and no
error (``ber=0``), and at ``ber=1e-4``.
"""

from __future__ import annotations

import argparse
import time

from link.wire.bus_errors import BusErrors
from link.wire.bus_model import BusModel
from link.wire.can_db import frame_transmitters

BURST = (
    (0x020, b"\x01\x02\x03"),
    (0x100, bytes.fromhex("841384bb471bc6")),
    (0x101, bytes.fromhex("04001427000110ad")),
)
COMMAND = (0x010, bytes.fromhex("ce19010007"))


def cost_us(errors: BusErrors | None, ticks: int) -> float:
    """CPU time per frame, us, of ``ticks`` ticks through one model."""
    m = BusModel(1e6, errors=errors)
    seq = 0
    t0 = time.process_time()
    for k in range(ticks):
        t = k * 1_000_000
        for can_id, data in BURST:
            m.add(t, can_id, data, 1, seq)
            seq += 1
        m.add(t + 400_000, *COMMAND, 2, seq)
        seq += 1
        while m.pop(t + 999_999) is not None:
            pass
    return (time.process_time() - t0) / (4 * ticks) * 1e6


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.studies.bus_model_cost", description=__doc__)
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    nodes = frame_transmitters()
    for name, make in (
        ("no errors", lambda: None),
        ("error model, ber=0", lambda: BusErrors(0.0, 1, [], nodes)),
        ("ber=1e-4", lambda: BusErrors(1e-4, 1, [], nodes)),
    ):
        best = min(cost_us(make(), a.ticks) for _ in range(a.repeats))
        print(f"{name:20s} {best:6.2f} us CPU per frame (add + pop), one member")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
