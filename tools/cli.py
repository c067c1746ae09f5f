"""The `hmw` command: one entry point, a subcommand per job.

Bad arguments and bad data files end with a message naming the field and exit code 2.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

from link.errors import HmwError

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: usage + message, exit 2
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"hmw: error: {message}\n")


def _scenario_list(text: str) -> list[int]:
    if text == "all":
        return [1, 2, 3, 4, 5]
    try:
        ids = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--scenario: expected 1-5, a comma list or 'all', got {text!r}") from None
    bad = [i for i in ids if i not in (1, 2, 3, 4, 5)]
    if bad:
        raise argparse.ArgumentTypeError(f"--scenario: no scenario {bad[0]} (the paper has 1-5)")
    return ids


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _timestamp_dir(prefix: str) -> Path:
    return Path("runs") / f"{prefix}{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_reproduce(args) -> int:
    from tools.reproduce import reproduce

    out = Path(args.out) if args.out else _timestamp_dir("reproduce-")
    servo = {k: v for k, v in (("servo_wn_rad_s", args.servo_wn), ("servo_rate_deg_s", args.servo_rate)) if v}
    if servo and not args.realistic:
        raise HmwError("--servo-wn/--servo-rate: only with --realistic (the ideal elevator has no servo)")
    res = reproduce(args.scenario, args.realistic, out, args.jobs, progress=not args.quiet,
                    duration_s=args.duration, figures=not args.no_figures, servo=servo)
    print(f"\n{'scenario':>8} {'case':>10} {'controller':>13} {'u':>5} {'rms_err':>9} {'max_err':>9} "
          f"{'settle':>7} {'tv':>9} {'max_elev':>8}")
    for sid, runs in res["scenarios"].items():
        for r in runs:
            m = r["metrics"]
            f = lambda k, w: f"{m[k]:>{w}.4g}" if m.get(k) is not None else f"{'-':>{w}}"  # noqa: E731
            print(f"{sid:>8} {r['case']:>10} {r['controller']:>13} {r['uncertainty']:>+5.2g} "
                  f"{f('rms_err_deg', 9)} {f('max_abs_err_deg', 9)} {f('settle_s', 7)} "
                  f"{f('elev_tv_deg_per_s', 9)} {f('max_abs_elev_deg', 8)}" + ("  LOST" if m["lost"] else ""))
    for name, c in res["claims"].items():
        print(f"{name}: {'holds' if c['holds'] else 'DOES NOT HOLD'}")
    print(f"simulation {res['wall_s']:.2f} s, total {res['total_wall_s']:.2f} s -> {out}")
    return 0


def cmd_trim(args) -> int:
    from tools.trim_report import print_trim_report

    print_trim_report(args.vehicle)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="hmw", description=(
        "Flight software of a hypersonic morphing waverider (Fang et al. 2024) and its plant "
        "simulator. Outputs go under runs/."))
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True

    r = sub.add_parser("reproduce", help="fly the paper's five scenarios offline; results, figures, report",
                       description=(
                           "Fly every case of the chosen scenarios (Tables 3-5; in Scenarios 1-2 all "
                           "three controllers; both signs of the uncertainty) in parallel worker "
                           "processes, and write DIR/results.json, DIR/figures/figNN.png (Figures "
                           "3-27) and DIR/report.md with the verdict on the paper's claims C1-C4."))
    r.add_argument("--scenario", type=_scenario_list, default=[1, 2, 3, 4, 5],
                   help="1-5, a comma list (e.g. 1,2) or 'all' (default: all)")
    r.add_argument("--realistic", action="store_true",
                   help="fly as flight software would: 1 kHz sampling with one sample of delay, "
                        "elevator servo with limits, sensor noise and CAN quantization, rate-limited wings")
    r.add_argument("--out", metavar="DIR", help="output folder (default: runs/reproduce-<timestamp>/)")
    r.add_argument("--jobs", type=_positive_int, default=None, help="worker processes (default: one per CPU)")
    r.add_argument("--duration", type=_positive_float, default=None, help="simulated seconds per run (default: 10, as the paper)")
    r.add_argument("--servo-wn", type=_positive_float, default=None, metavar="RAD_S",
                   help="with --realistic: elevator servo natural frequency (default: the vehicle file's 80 rad/s)")
    r.add_argument("--servo-rate", type=_positive_float, default=None, metavar="DEG_S",
                   help="with --realistic: elevator rate limit (default: the vehicle file's 80 deg/s)")
    r.add_argument("--no-figures", action="store_true", help="skip the figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)

    t = sub.add_parser("trim", help="print the trim table over chi and the pitch-authority budget",
                       description="Trim of the vehicle at V0 over chi and alpha, and the control-authority budget.")
    t.add_argument("--vehicle", metavar="FILE", default=None, help="vehicle data file (default: the packaged one)")
    t.set_defaults(func=cmd_trim)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "jobs", 1) is None:
        from tools.reproduce import default_jobs

        args.jobs = default_jobs()
    try:
        return args.func(args)
    except HmwError as exc:
        print(f"hmw: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hmw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
