"""Loop-rate trade study (docs/timing.md): Scenarios 1 and 2, realistic, at control rates
100, 200, 500, 1000 and 2000 Hz, the flight law on the vehicle file's servo by default,
the verdict on claims C1 and C2 at each rate, and whether every Scenario-2 run meets the
flight law's targets (not lost, rms <= 0.05 deg, max <= 0.2 deg, elevator on its rate
limit < 5 % of the time): the lowest rate that does is the answer.

    python -m tools.studies.rate_study [--out DIR] [--law flight|paper] [--servo-wn W] [--servo-rate R]

Writes DIR/rate_study.json, DIR/rate_study.md and DIR/rate_study.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tools.analysis.claims import evaluate_claims
from tools.analysis.reproduce import build_specs, default_jobs, run_all

RATES = (100.0, 200.0, 500.0, 1000.0, 2000.0)
CONTROLLERS = ("fixed-time", "finite-time", "backstepping")


TARGETS = {"rms_err_deg": 0.05, "max_abs_err_deg": 0.2, "rate_limit_frac": 0.05}


def meets_targets(row: dict) -> bool:
    return not row["lost"] and all(row.get(k) is not None and row[k] <= v for k, v in TARGETS.items())


def specs_at(rate: float, servo_wn: float | None, servo_rate: float | None, law: str = "flight") -> list:
    """Scenarios 1 and 2, realistic, at one control rate (Hz): the study's runs."""
    servo = {"servo_wn_rad_s": servo_wn, "servo_rate_deg_s": servo_rate, "rate_hz": rate, "law": law}
    return build_specs([1, 2], True, servo=servo)


def study(servo_wn: float | None, servo_rate: float | None, jobs: int, law: str = "flight") -> dict:
    out = {}
    for rate in RATES:
        scenarios, _, wall = run_all(specs_at(rate, servo_wn, servo_rate, law), jobs=jobs, progress=True)
        claims = evaluate_claims(scenarios)
        rows = [
            {"scenario": sid, "controller": r["controller"], "uncertainty": r["uncertainty"], **r["metrics"]}
            for sid, runs in scenarios.items()
            for r in runs
        ]
        s2 = [row for row in rows if row["scenario"] == "2"]
        out[str(int(rate))] = {"rows": rows, "C1": claims["C1"]["holds"], "C2": claims["C2"]["holds"],
                               "targets_met": all(meets_targets(row) for row in s2),
                               "evidence": {k: claims[k]["evidence"] for k in ("C1", "C2")}, "wall_s": wall}
    return out


def write(res: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "rate_study.json").write_text(json.dumps(res, indent=1))
    lines = [
        "| rate (Hz) | controller | u | rms err (deg) | max err (deg) | elevator travel, total variation "
        "(deg/s) | on rate limit | d_alpha rel rms | d_omega rel rms | lost |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    fmt = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731
    for rate, r in res.items():
        for row in r["rows"]:
            if row["scenario"] != "2":
                continue
            lines.append(
                f"| {rate} | {row['controller']} | {row['uncertainty']:+g} | {fmt(row['rms_err_deg'])} | "
                f"{fmt(row['max_abs_err_deg'])} | {fmt(row['elev_tv_deg_per_s'])} | "
                f"{fmt(row.get('rate_limit_frac'))} | "
                f"{fmt(row['dhat_alpha_rel_rms'])} | {fmt(row['dhat_omega_rel_rms'])} | {row['lost']} |"
            )
    lines += ["", "| rate (Hz) | C1 | C2 | Scenario 2 meets the targets |", "|---|---|---|---|"]
    lines += [
        f"| {rate} | {'holds' if r['C1'] else 'does not hold'} | {'holds' if r['C2'] else 'does not hold'} | "
        f"{'yes' if r['targets_met'] else 'no'} |"
        for rate, r in res.items()
    ]
    (out / "rate_study.md").write_text("\n".join(lines) + "\n")
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    rates = [int(r) for r in res]
    for c in CONTROLLERS:
        for u, style in ((0.2, "-o"), (-0.2, "--x")):
            rms = [next((row["rms_err_deg"] for row in res[str(r)]["rows"] if row["scenario"] == "2"
                         and row["controller"] == c and row["uncertainty"] == u), None) for r in rates]
            tv = [next((row["elev_tv_deg_per_s"] for row in res[str(r)]["rows"] if row["scenario"] == "2"
                        and row["controller"] == c and row["uncertainty"] == u), None) for r in rates]
            ax[0].plot(
                rates, [v if v is not None else float("nan") for v in rms], style, label=f"{c} u={u:+g}"
            )
            ax[1].plot(
                rates, [v if v is not None else float("nan") for v in tv], style, label=f"{c} u={u:+g}"
            )
    for a, title in zip(ax, ("rms tracking error (deg)", "elevator total variation (deg/s)")):
        a.set_xscale("log")
        a.set_yscale("log")
        a.set_xlabel("control rate (Hz)")
        a.set_title(f"Scenario 2, realistic: {title}")
        a.grid(True, which="both", alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "rate_study.png", dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.studies.rate_study", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("runs/rate-study"))
    p.add_argument("--law", choices=("flight", "paper"), default="flight")
    p.add_argument("--servo-wn", type=float, default=None, help="default: the vehicle file's")
    p.add_argument("--servo-rate", type=float, default=None, help="default: the vehicle file's")
    a = p.parse_args(argv)
    res = study(a.servo_wn, a.servo_rate, default_jobs(), a.law)
    write(res, a.out)
    for rate, r in res.items():
        print(f"{rate:>5} Hz: C1 {'holds' if r['C1'] else 'fails'}, C2 {'holds' if r['C2'] else 'fails'}, "
              f"targets {'met' if r['targets_met'] else 'not met'}")
    print(f"-> {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
