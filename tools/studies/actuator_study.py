"""The actuator monitor's figures in docs/reliability.md (`python -m tools.studies.actuator_study`):
detection latency of a jammed and of a runaway elevator at several instants, and the
largest residual (measured elevator - the law's onboard servo model) of clean flights
over the scenarios and the corners of the campaign's servo spread, each a lockstep
`hmw run` (deterministic: the same figures on any machine).

Prints one row per flight: the flight, the trip (the actuator-mismatch event) after the
injection, the FAILSAFE, the largest residual and the frames beyond the limit.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

FAULTS = [("elevator:jam@2s", 2.5), ("elevator:jam@3s", 3.5), ("elevator:jam@5s", 5.5),
          ("elevator:runaway@2s", 2.5), ("elevator:runaway@5s", 5.5)]
CLEAN = [[], ["--scenario", "1"], ["--scenario", "3", "--case", "4"],
         ["--scenario", "3", "--case", "4", "--uncertainty", "-0.4"], ["--scenario", "4", "--case", "1"],
         ["--scenario", "5", "--case", "1"],
         *[["--servo-wn", wn, "--servo-rate", rate] for wn in ("70", "90") for rate in ("70", "90")]]


def fly(args: list[str], duration_s: float, out: Path) -> dict:
    cmd = [sys.executable, "-m", "tools.cli", "run", "--duration", f"{duration_s:g}", "--out", str(out),
           "--rerun", "off", "--mavlink", "off", "--quiet", *args]
    subprocess.run(cmd, capture_output=True, text=True)
    s = json.loads((out / "summary.json").read_text())
    mon = json.loads((out / "fsw.json").read_text())["actuator_monitor"]
    trip = next((e["t_s"] for e in s["events"] if e["kind"] == "actuator-mismatch"), None)
    return {"flight": " ".join(["hmw run", *args, "--duration", f"{duration_s:g}"]), "trip_s": trip,
            "failsafe_s": (s.get("failsafe") or {}).get("t_s"), "residual_max_deg": mon["residual_max_deg"],
            "frames_beyond": mon["frames_beyond"], "max_err_deg": s["metrics"].get("max_abs_err_deg")}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.actuator_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--jobs", type=int, default=3, help="flights at once (default: 3)")
    p.add_argument("--duration", type=float, default=10.0, help="clean flights' seconds (default: 10)")
    a = p.parse_args(argv)
    cases = [(["--inject", f], d) for f, d in FAULTS] + [(c, a.duration) for c in CLEAN]
    with tempfile.TemporaryDirectory(prefix="hmw-actuator-") as tmp, ThreadPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(lambda ic: fly(ic[1][0], ic[1][1], Path(tmp) / str(ic[0])), enumerate(cases)))
    print(f"{'flight':<62} {'trip after':>10} {'failsafe':>9} {'max |r| deg':>11} {'beyond':>6}")
    for (args, _), r in zip(cases, rows):
        t0 = float(args[1].split("@")[1].rstrip("s")) if args[:1] == ["--inject"] else None
        after = f"{(r['trip_s'] - t0) * 1e3:.0f} ms" if t0 is not None and r["trip_s"] is not None else \
            ("none" if r["trip_s"] is None else f"@{r['trip_s']:g}s")
        fs = "-" if r["failsafe_s"] is None else f"{r['failsafe_s']:g} s"
        print(f"{r['flight']:<62} {after:>10} {fs:>9} {r['residual_max_deg']:>11.3f} {r['frames_beyond']:>6}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
