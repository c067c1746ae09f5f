"""The `hmw` command: one entry point, a subcommand per job.

Bad arguments and bad data files end with a message naming the field and exit code 2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

from link.errors import HmwError
from link.wire.protocol import DEFAULT_HUB_PORT, DEFAULT_RATE_HZ

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own errors: one line naming the argument, exit 2
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


_MADE: list[Path] = []  # folders out_dir made in this command, parents first


def out_dir(text: str | Path, option: str = "--out") -> Path:
    """An output folder, made now (parents too) and proven writable, else an HmwError
    naming the option and the path: nothing has started yet. A command refused after this
    leaves none of the folders made here behind while they are empty (``_unmake``)."""
    path = Path(text)
    new = [p for p in (path, *path.parents) if not p.exists()][::-1]
    try:
        path.mkdir(parents=True, exist_ok=True)
        _MADE.extend(new)
        probe = path / f".hmw-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except FileExistsError:
        raise HmwError(f"{option}: {path} is a file, not a folder") from None
    except NotADirectoryError:
        raise HmwError(f"{option}: {path}: a part of the path is a file, not a folder") from None
    except OSError as exc:
        raise HmwError(f"{option}: cannot write to {path}: {exc.strerror or exc}") from None
    return path


def _unmake() -> None:
    """A refused command: remove the folders out_dir made that are still empty, deepest first."""
    while _MADE:
        try:
            _MADE.pop().rmdir()
        except OSError:
            pass  # not empty (something was written) or gone: kept as it is


def _scenario_list(text: str) -> list[int]:
    if text == "all":
        return [1, 2, 3, 4, 5]
    try:
        ids = [int(p) for p in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 1-5, a comma list or 'all', got {text!r}") from None
    bad = [i for i in ids if i not in (1, 2, 3, 4, 5)]
    if bad:
        raise argparse.ArgumentTypeError(f"no scenario {bad[0]} (the paper has 1-5)")
    return ids


def _int_at_least(lowest: int, words: str):
    """An argparse type: a whole number >= lowest."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}") from None
        if v < lowest:
            raise argparse.ArgumentTypeError(f"expected {words}, got {v}")
        return v

    return parse


_positive_int = _int_at_least(1, "a positive integer")
_non_negative_int = _int_at_least(0, "a whole number, 0 or more")


def _sysid(text: str) -> int:
    v = _int_at_least(1, "a MAVLink system id, 1-255")(text)
    if v > 255:
        raise argparse.ArgumentTypeError(f"expected a MAVLink system id, 1-255, got {v}")
    return v


def _float_above(lowest: float, strict: bool, words: str):
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}") from None
        if not (math.isfinite(v) and (v > lowest if strict else v >= lowest)):
            raise argparse.ArgumentTypeError(f"expected {words}, got {text!r}")
        return v

    return parse


_positive_float = _float_above(0.0, True, "a positive number")
_non_negative_float = _float_above(0.0, False, "a number, 0 or more")


def _param_override(text: str) -> tuple[str, float]:
    from flightsw.params import ParameterSet

    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    try:
        return name, ParameterSet().check(name, value)
    except HmwError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _timestamp_dir(prefix: str) -> Path:
    return Path("runs") / f"{prefix}{time.strftime('%Y%m%d-%H%M%S')}"


def cmd_reproduce(args) -> int:
    from tools.analysis.reproduce import reproduce

    servo = {k: v for k, v in (("servo_wn_rad_s", args.servo_wn), ("servo_rate_deg_s", args.servo_rate)) if v}
    if servo and not args.realistic:
        raise HmwError("--servo-wn/--servo-rate: only with --realistic (the ideal elevator has no servo)")
    if args.law:
        servo["law"] = args.law
    if args.param:
        servo["params"] = dict(args.param)
    out = out_dir(args.out if args.out else _timestamp_dir("reproduce-"))
    res = reproduce(
        args.scenario,
        args.realistic,
        out,
        args.jobs,
        progress=not args.quiet,
        duration_s=args.duration,
        figures=not args.no_figures,
        servo=servo,
    )
    print(
        f"\n{'scenario':>8} {'case':>10} {'controller':>13} {'u':>5} {'rms_err':>9} {'max_err':>9} "
        f"{'settle':>7} {'tv':>9} {'max_elev':>8}"
    )
    for sid, runs in res["scenarios"].items():
        for r in runs:
            m = r["metrics"]
            f = lambda k, w, m=m: f"{m[k]:>{w}.4g}" if m.get(k) is not None else f"{'-':>{w}}"  # noqa: E731
            print(
                f"{sid:>8} {r['case']:>10} {r['controller']:>13} {r['uncertainty']:>+5.2g} "
                f"{f('rms_err_deg', 9)} {f('max_abs_err_deg', 9)} {f('settle_s', 7)} "
                f"{f('elev_tv_deg_per_s', 9)} {f('max_abs_elev_deg', 8)}" + ("  LOST" if m["lost"] else "")
            )
    for name, c in res["claims"].items():
        print(f"{name}: {'holds' if c['holds'] else 'DOES NOT HOLD'}")
    print(f"simulation {res['wall_s']:.2f} s, total {res['total_wall_s']:.2f} s -> {out}")
    return 0


def cmd_margins(args) -> int:
    import warnings

    from tools.analysis.margins import margins_table, plot

    out = out_dir(args.out if args.out else _timestamp_dir("margins-"))
    servo = {k: v for k, v in (("servo_wn_rad_s", args.servo_wn), ("servo_rate_deg_s", args.servo_rate)) if v}
    kinds = ("nominal", "converged") if args.estimate == "both" else (args.estimate,)
    titles = {
        "nominal": "effectiveness estimate frozen at the nominal model (theta_hat = FLT_EST_INIT)",
        "converged": "effectiveness estimate converged in flight (theta_hat after 20 s at the condition)",
    }
    result = {}
    for kind in kinds:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # python-control's notes on its numerics
            rows, loops = margins_table(args.controller, dict(args.param), rate_hz=args.rate, estimate=kind,
                                        **servo)
        print(titles[kind] + ":")
        print(
            f"{'chi':>4} {'u':>5} {'theta':>6} {'GM dB':>7} {'PM deg':>7} {'DM ms':>7} {'wc rad/s':>9} "
            f"{'w180 rad/s':>10} {'closed loop':>12}"
        )
        for m in rows:
            print(
                f"{m.chi:>4g} {m.uncertainty:>+5.1f} {m.theta_hat:>6.3f} {m.gain_margin_db:>7.1f} "
                f"{m.phase_margin_deg:>7.1f} {m.delay_margin_ms:>7.1f} {m.crossover_rad_s:>9.1f} "
                f"{m.phase_crossover_rad_s:>10.1f} {'stable' if m.closed_loop_stable else 'UNSTABLE':>12}"
            )
        plot(
            rows,
            loops,
            out / ("margins.png" if kind == "nominal" else f"margins-{kind}.png"),
            title=titles[kind],
        )
        result[kind] = [m.__dict__ for m in rows]
    (out / "margins.json").write_text(json.dumps(result, indent=1))
    print(f"-> {out}/margins*.png, margins.json")
    return 0


def cmd_trim(args) -> int:
    from tools.analysis.trim_report import print_trim_report

    print_trim_report(args.vehicle)
    return 0


def _flight_duration(text: str) -> float:
    """Simulated seconds; 0 or 'inf': until stopped (returned as 0)."""
    if text.strip().lower() in ("inf", "infinity"):
        return 0.0
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected seconds (0 or 'inf': until stopped), got {text!r}"
        ) from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"expected seconds (0 or 'inf': until stopped), got {text!r}")
    return v


def _uncertainty(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number between -0.9 and 0.9, got {text!r}") from None
    if not (math.isfinite(v) and -0.9 <= v <= 0.9):
        raise argparse.ArgumentTypeError(f"expected a number between -0.9 and 0.9, got {text!r}")
    return v


def _scenario_id(text: str) -> int:
    ids = _scenario_list(text)
    if len(ids) != 1:
        raise argparse.ArgumentTypeError(f"one scenario (1-5), got {text!r}")
    return ids[0]


def _bitrate(text: str) -> float:
    """--bitrate: 0 (no bus timing) or 10 kbit/s to 10 Mbit/s."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a number of bit/s, e.g. 1e6 or 500000, got {text!r}"
        ) from None
    if not (v == 0 or 1e4 <= v <= 1e7):
        raise argparse.ArgumentTypeError(f"expected 0 (no bus timing) or 10000 to 1e7 bit/s, got {text!r}")
    return v


def TOPOLOGY_BITRATE() -> float:  # noqa: N802 - read when the parser is built
    from tools.system.topology import load_topology

    return load_topology().bitrate


def _rate(text: str) -> float:
    from link.wire.protocol import period_steps

    v = _positive_float(text)
    try:
        period_steps(v)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--rate: ")) from None
    return v


def _flight_args(p: argparse.ArgumentParser, node: str | None) -> None:
    """Arguments shared by `hmw run`, `hmw plant` and `hmw fsw`; their defaults are the
    settings records' (flightsw.settings, plant_sim.settings), written there once."""
    _flight_common_args(p)
    if node in (None, "plant"):
        _plant_args(p)
    if node in (None, "fsw"):
        _fsw_args(p)
    if node is not None:
        _node_process_args(p, node)


def _flight_common_args(p: argparse.ArgumentParser) -> None:
    from flightsw.settings import FswSettings as F
    from link.wire.protocol import DBCS

    p.add_argument(
        "--scenario",
        type=_scenario_id,
        default=F.scenario,
        help=f"the paper's scenario 1-5 (default: {F.scenario})",
    )
    p.add_argument(
        "--case",
        default=None,
        help="case of the scenario: 1-based index or name, e.g. 'Ts=3' (default: the first)",
    )
    p.add_argument(
        "--mode",
        choices=("lockstep", "realtime"),
        default=F.mode,
        help="lockstep: deterministic, the tick is the clock (default); realtime: both nodes on the wall "
        "clock",
    )
    p.add_argument(
        "--rate",
        type=_rate,
        default=F.rate_hz,
        metavar="HZ",
        help=f"control rate; must divide 10 kHz (default: {F.rate_hz:g})",
    )
    p.add_argument(
        "--duration",
        type=_flight_duration,
        default=F.duration_s,
        metavar="S",
        help=f"simulated seconds; 0 or inf: until Ctrl-C or SIGTERM (default: {F.duration_s:g})",
    )
    p.add_argument(
        "--bitrate",
        type=_bitrate,
        default=TOPOLOGY_BITRATE(),
        metavar="BIT_S",
        help="CAN's timing on the bus (link.wire.bus_model): each frame on the bus for its exact bits at "
        "this rate, arbitration by identifier; 0: none (default: link/data/topology.toml's, "
        f"{TOPOLOGY_BITRATE():g})",
    )
    p.add_argument(
        "--fd",
        action="store_true",
        help="with --bitrate: CAN FD, every frame sent as an FD frame with bit-rate switch "
        "(its data phase at --data-bitrate; link.wire.can_timing.fd_frame_bits)",
    )
    p.add_argument(
        "--data-bitrate",
        type=_bitrate,
        default=5e6,
        metavar="BIT_S",
        help="with --fd: the data phase's bitrate (default: 5e6)",
    )
    p.add_argument(
        "--dbc",
        choices=DBCS,
        default=F.can_dbc,
        help="the CAN database: classic (link/data/hmw.dbc) or fd (link/data/hmw_fd.dbc, with --fd: a "
        f"tick's plant frames packed into one 32-byte FD frame; link.wire.packed) (default: {F.can_dbc})",
    )
    p.add_argument(
        "--no-rt",
        action="store_true",
        help="realtime mode: skip SCHED_FIFO, CPU pinning and mlockall (lockstep never uses them)",
    )
    p.add_argument(
        "--inject",
        action="append",
        type=_fault_spec,
        default=[],
        metavar="SPEC",
        help="inject a fault, repeatable: TARGET:FAULT[=VALUE][@TIME], e.g. sensor.alpha:stuck@3s, "
        "bus:drop=5%%, plant:kill@5s, timing:slow_tick=3ms@6s (the list: link/runtime/faults.py)",
    )


def _plant_args(p: argparse.ArgumentParser) -> None:
    from plant_sim.settings import PlantSettings as P

    p.add_argument(
        "--uncertainty",
        type=_uncertainty,
        default=None,
        metavar="U",
        help="aerodynamic uncertainty factor (default: the scenario's positive value, e.g. +0.2 in "
        "Scenario 2)",
    )
    p.add_argument("--seed", type=int, default=P.seed, help=f"sensor-noise seed (default: {P.seed})")
    p.add_argument(
        "--servo-wn",
        type=_positive_float,
        default=None,
        metavar="RAD_S",
        help="elevator servo natural frequency (default: the vehicle file's 80 rad/s)",
    )
    p.add_argument(
        "--servo-rate",
        type=_positive_float,
        default=None,
        metavar="DEG_S",
        help="elevator servo rate limit (default: the vehicle file's 80 deg/s)",
    )


def _fsw_args(p: argparse.ArgumentParser) -> None:
    from flightsw.settings import LAWS
    from flightsw.settings import FswSettings as F
    from link.model.scenarios import CONTROLLERS

    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=F.controller,
        help=f"control law variant (default: {F.controller})",
    )
    p.add_argument(
        "--law",
        choices=LAWS,
        default=F.law,
        help="flight: the law made to fly the vehicle's servo (default); paper: Eqs. 32, 38-45 as "
        "printed (it needs a servo no vehicle has, e.g. --servo-wn 600 --servo-rate 2000)",
    )
    p.add_argument(
        "--mavlink",
        default=F.mavlink,
        metavar="URL",
        help="ground station for MAVLink 2 telemetry and parameters: udpout:127.0.0.1:PORT, or 'off' "
        f"(default: {F.mavlink}, where ground stations listen)",
    )
    p.add_argument(
        "--sysid",
        type=_sysid,
        default=F.sysid,
        metavar="ID",
        help=f"MAVLink system id, 1-255 (default: {F.sysid}); two flights to one ground station need two ids",
    )
    p.add_argument(
        "--stuck-samples",
        type=_non_negative_int,
        default=F.stuck_samples,
        metavar="N",
        help="alpha bit-identical in N air-data frames in a row is a stuck sensor: FAILSAFE, "
        f"latched (default: {F.stuck_samples}; 0 turns the check off)",
    )
    p.add_argument(
        "--param",
        action="append",
        type=_param_override,
        default=[],
        metavar="NAME=VALUE",
        help="override a law parameter (flightsw/params.py, e.g. FLT_LAM1=6), repeatable; checked "
        "(a ground station can still change it in flight)",
    )
    p.add_argument(
        "--actuator-residual",
        dest="actuator_residual_deg",
        type=_non_negative_float,
        default=None,
        metavar="DEG",
        help="the elevator further than DEG from the law's onboard servo model in "
        f"{F.actuator_samples} actuator frames in a row is jammed or running away: FAILSAFE, "
        f"latched (default: {F.actuator_residual_deg:g}; 0 turns the monitor off; off by "
        "default with a --servo-wn or --servo-rate more than 12.5 %% from the vehicle file's)",
    )


def _node_process_args(p: argparse.ArgumentParser, node: str) -> None:
    from flightsw.settings import FswSettings as F

    p.add_argument(
        "--settings",
        type=Path,
        default=None,
        metavar="FILE",
        help="the node's whole settings record (JSON, as `hmw run` writes it: DIR/<node>.settings.json); "
        "the other options are then ignored",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        default=None,
        help=f"where {node}.arrows and {node}.json go (default: runs/{node}-<timestamp>/)",
    )
    p.add_argument(
        "--can-interface",
        default=None,
        help="python-can interface, e.g. socketcan, remote (default: python-can's config, else the hub)",
    )
    p.add_argument(
        "--can-channel",
        default=None,
        help=f"python-can channel, e.g. can0, ws://127.0.0.1:{DEFAULT_HUB_PORT}/",
    )
    p.add_argument(
        "--hub-port",
        type=_positive_int,
        default=F.hub_port,
        help=f"port of the hub when no interface is configured (default: {F.hub_port})",
    )
    p.add_argument("--ready-file", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument("--start-file", type=Path, default=None, help=argparse.SUPPRESS)
    p.add_argument(
        "--dispersion",
        type=_dispersion_file,
        default=None,
        metavar="FILE",
        help="a campaign run's dispersions (JSON, written by `hmw run --campaign`)",
    )


def _node_settings_of_command(node: str, args):
    """`hmw fsw` / `hmw plant`: the record from --settings, or from the options."""
    from flightsw.settings import FswSettings
    from plant_sim.settings import PlantSettings

    cls = FswSettings if node == "fsw" else PlantSettings
    if args.settings is not None:
        return cls.load(args.settings)
    extra = dict(
        out=out_dir(args.out if args.out else _timestamp_dir(f"{node}-")),
        can_interface=args.can_interface,
        can_channel=args.can_channel,
        hub_port=args.hub_port,
        ready_file=args.ready_file,
        start_file=args.start_file,
        dispersion=args.dispersion,
    )
    if node == "fsw":
        extra.update(sensor_wait_us=args.sensor_wait_us, **_fsw_own(args))
    from tools.system.node_records import node_settings

    if args.dbc == "fd" and not args.fd:
        raise HmwError("--dbc fd: the FD DBC's 32-byte frame needs CAN FD (--fd)")
    return node_settings(node, flight_case(args), mode=args.mode, out=extra["out"], rt=not args.no_rt,
                         inject=args.inject, bitrate=args.bitrate, dbc=args.dbc, own=extra)


def _fault_spec(text: str) -> str:
    from link.runtime.faults import parse_fault

    try:
        parse_fault(text)
    except HmwError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("--inject ")) from None
    return text


def _dispersion_file(text: str) -> dict:
    import json

    try:
        d = json.loads(Path(text).read_text())
    except (OSError, ValueError) as exc:
        raise argparse.ArgumentTypeError(f"cannot read {text!r}: {exc}") from None
    if not isinstance(d, dict):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a JSON object")
    return d


def cmd_hub(args) -> int:
    from link.wire.hub import run_hub
    from link.wire.hub_settings import HubSettings

    if args.settings is not None:
        settings = HubSettings.load(args.settings)
    else:
        settings = HubSettings(
            transport=args.transport, port=args.port, channel=args.channel, log=args.log,
            stats=args.stats, ready_file=args.ready_file, sim_rate_hz=args.sim_rate,
            append=args.append, sim_start_s=args.sim_start, bitrate=args.bitrate, rt=args.rt,
        ).check()
    if settings.rt:
        from link.runtime.rt import apply_and_report
        from tools.system.topology import load_topology

        hub = load_topology()["hub"]
        apply_and_report("hub", hub.priority, hub.cpus("realtime", os.sched_getaffinity(0)))
    return run_hub(settings)


def _fly_node(node: str, args) -> int:
    """`hmw plant` / `hmw fsw`: fly the node, then (on its own, not under `hmw run`, which
    writes the flight's summary itself) the summary table `hmw run` prints."""
    import time as _time

    from tools.system.flight import print_summary, standalone_summary

    settings = _node_settings_of_command(node, args)
    if node == "plant":
        from plant_sim.app import main as node_main
    else:
        from flightsw.app import main as node_main
    t0 = _time.monotonic()
    code = node_main(settings)
    if settings.start_file is None:  # on its own; under hmw run's start gate the launcher sums up
        print_summary(standalone_summary(node, settings, _time.monotonic() - t0), settings.out)
    return code


def cmd_plant(args) -> int:
    return _fly_node("plant", args)


def cmd_fsw(args) -> int:
    return _fly_node("fsw", args)


def _rerun_mode(values: list[str]) -> list[str]:
    mode = values[0]
    if (
        mode not in ("save", "spawn", "connect", "off")
        or (mode == "connect") != (len(values) == 2)
        or len(values) > 2
    ):
        raise HmwError(f"--rerun: expected save, spawn, off or 'connect URL', got {' '.join(values)!r}")
    if mode == "spawn":
        from tools.system.viewer import HEADLESS_ENV, NO_DISPLAY, has_display

        if not has_display() and not os.environ.get(HEADLESS_ENV):
            raise HmwError(
                f"--rerun spawn: {NO_DISPLAY}: fly with --rerun save (the default), then serve the "
                "recording with `hmw view DIR --web` and open the URL it prints"
            )
    if mode == "connect":
        from urllib.parse import urlparse

        if urlparse(values[1]).hostname not in ("127.0.0.1", "localhost"):
            raise HmwError(f"--rerun: the viewer must be on 127.0.0.1, got {values[1]!r}")
    return values


def cmd_record(args) -> int:
    from tools.system.recorder import main as record_main
    from tools.system.recorder_settings import RecorderSettings

    if args.settings is not None:
        return record_main(RecorderSettings.load(args.settings))
    if args.out is None:
        raise HmwError("--out: the flight's folder is required (or --settings FILE)")
    return record_main(RecorderSettings(args.out, args.mode, args.url, args.ready_file).check())


def cmd_view(args) -> int:
    from tools.system.viewer import view

    return view(args.dir, args.web, args.port)


def cmd_bench(args) -> int:
    if args.soak is not None:
        from tools.studies.soak import main as soak_main

        out = Path(args.json).parent if args.json else _timestamp_dir("soak-")
        return soak_main(args.soak, out, args.soak_mode or "lockstep")
    if args.soak_mode is not None:
        raise HmwError("--soak-mode: only with --soak MINUTES")
    try:
        import control  # noqa: F401
        import scipy  # noqa: F401
    except ImportError as exc:
        raise HmwError(
            f"hmw bench needs the bench extra ({exc.name} is missing): "
            "pip install -e '.[bench]' or make bench"
        ) from None
    from tools.studies.bench import main as bench_main

    out = Path(args.json) if args.json else _timestamp_dir("bench-") / "bench.json"
    out_dir(out.parent, "--json")
    return bench_main(args.quick, out)


def cmd_fuzz(args) -> int:
    try:
        import atheris  # noqa: F401
    except ImportError:
        raise HmwError("hmw fuzz needs atheris (the test extra): pip install -e '.[test]'") from None
    from tools.studies.fuzz import TARGETS, print_table, run_fuzz

    targets = args.target or list(TARGETS)
    out = out_dir(args.out if args.out else Path("runs/fuzz"))
    rows = run_fuzz(targets, out, args.runs, args.seconds, quiet=args.quiet)
    print_table(rows)
    (out / "fuzz.json").write_text(json.dumps(rows, indent=1))
    print(f"-> {out / 'fuzz.json'}")
    return 1 if any(r["crashes"] for r in rows) else 0


def cmd_campaign(args) -> int:
    from tools.analysis.campaign import campaign, load_config, write_outputs, write_report

    if args.scheduler is not None and args.workers is not None:
        raise HmwError("--workers: not with --scheduler (the cluster has its own workers)")
    table = load_config(args.config)
    out = out_dir(args.out if args.out else _timestamp_dir("campaign-"))
    res = campaign(
        args.runs,
        args.seed,
        args.workers,
        args.scheduler,
        args.controller,
        table,
        args.duration,
        progress=not args.quiet,
        params=dict(args.param),
    )
    command = " ".join(["hmw campaign", *sys.argv[2:]])
    s = write_outputs(res, out, args.seed, command)
    write_report(res, s, out)
    t = res["timing"]
    print(
        f"\n{s['runs']} runs, {s['lost']} lost, {s['errors']} raised; {t['workers']} workers, "
        f"{t['runs_per_s']:.2f} runs/s ({t['wall_s']:.1f} s)"
    )
    fmt = lambda v: "-" if v is None else f"{v:.4g}"  # noqa: E731 - a metric no run has (t >= 3 s of a 1 s run)
    for k, p in s["percentiles"].items():
        print(f"  {k:<20} " + "  ".join(f"{q} {fmt(p.get(q))}" for q in ("p50", "p90", "p95", "p99")))
    print(f"-> {out}")
    return 0


def cmd_bound(args) -> int:
    from tools.analysis.campaign import load_config
    from tools.analysis.engagement_bound import TIME_LIMIT_S, bound_campaign, reused_bounds, write_report

    table = load_config(args.config)
    if args.campaign is not None and not (Path(args.campaign) / "runs.parquet").exists():
        raise HmwError(f"--campaign: no runs.parquet in {args.campaign}")
    if args.bounds is not None:  # a bound solved before for the same draws, beside another campaign
        rows = reused_bounds(args.bounds, args.runs, args.seed)
    out = out_dir(args.out if args.out else _timestamp_dir("bound-"))
    if args.bounds is None and not args.causal:
        rows = bound_campaign(
            args.runs,
            args.seed,
            table,
            workers=args.workers,
            progress=not args.quiet,
            time_limit_s=args.time_limit or TIME_LIMIT_S,
        )
    if args.causal:  # beside the oracle's rows (solved now or reused), the causal bound of each run
        from tools.analysis.causal_bound import causal_campaign

        rows = causal_campaign(rows if args.bounds is not None else None, args.runs, args.seed, table,
                               workers=args.workers, progress=not args.quiet,
                               time_limit_s=args.time_limit or TIME_LIMIT_S, learn_s=args.learn_s)
    command = " ".join(["hmw bound", *sys.argv[2:]])
    s = write_report(rows, out, command, args.tolerance, args.campaign, seed=args.seed)
    p = s["percentiles_deg"]
    print(
        f"\n{s['runs']} runs: {s['above_tolerance']} cannot reach {args.tolerance:g} deg by any law "
        f"(linearised truth, oracle disturbances); bound p50 {p.get('p50', float('nan')):.3g}, "
        f"p95 {p.get('p95', float('nan')):.3g} deg; {s['unsolved']} LPs unsolved (time limit "
        f"{args.time_limit or TIME_LIMIT_S:g} s)"
    )
    g = s["gap"]
    if g:
        share = g["easy_flown_below_share"]
        print(
            f"flown - bound: p50 {g['gap_p50_deg']:.3g}, p95 {g['gap_p95_deg']:.3g} deg; flown p95 "
            f"{g['flown_p95_deg']:.3g} against the bound's {g['bound_p95_deg']:.3g} deg; of the "
            f"{g['easy_runs']} runs "
            f"the bound allows below 0.5 deg, {100 * share if share is not None else float('nan'):.0f} % "
            "flown "
            f"below 0.75 deg; {len(g['runs_over_gap'])} runs with a gap over {g['gap_tolerance_deg']:g} deg "
            "(report.md)"
        )
    c = s["causal"]
    if c:
        print(
            f"causal bound (sensor-limited, {len(c['unsolved_runs'])} unsolved): "
            f"p95 {c['causal_p95_deg']:.3g} "
            f"against the oracle's {c['oracle_p95_deg']:.3g} deg; regret p50 {c['regret_p50_deg']:.3g}, p95 "
            f"{c['regret_p95_deg']:.3g} deg; out of reach for any causal law: "
            + (", ".join(k for k, v in c["out_of_reach"].items() if v) or "none of the three targets")
        )
    print(f"-> {out}")
    return 0


def cmd_bus_schedule(args) -> int:
    from flightsw.settings import FswSettings
    from link.wire.can_db import schedule
    from link.wire.can_timing import format_schedule

    if args.dbc == "fd" and not args.fd:
        raise HmwError("--dbc fd: the FD DBC's 32-byte frame needs CAN FD (--fd)")
    s = schedule(args.bitrate, args.fd, args.data_bitrate, args.mode == "lockstep", args.rate, dbc=args.dbc)
    phase = None if args.mode == "lockstep" else FswSettings().phase_us * 1e-6
    print("\n".join(format_schedule(s, phase)))
    return 0


def flight_case(args):
    """What `hmw run`, `hmw fsw` or `hmw plant` flies (tools.system.flight_case.FlightCase):
    from its options (a node's own only), or run N of a campaign (`hmw run --campaign DIR
    --run N`) with the options' --param overrides on top."""
    from tools.system.flight_case import FlightCase

    if getattr(args, "campaign", None) is not None:
        case = FlightCase.campaign_run(args.campaign, args.run)
        case.params.update(dict(args.param))
        case.law = args.law
        return case
    own = (("controller", "controller"), ("uncertainty", "uncertainty"), ("law", "law"), ("seed", "seed"),
           ("servo_wn_rad_s", "servo_wn"), ("servo_rate_deg_s", "servo_rate"))
    return FlightCase(scenario=args.scenario, case=args.case, params=dict(getattr(args, "param", [])),
                      rate_hz=args.rate, duration_s=args.duration,
                      **{f: getattr(args, a) for f, a in own if hasattr(args, a)})


def _fsw_own(args) -> dict:
    """The FSW's own settings among the options (those given)."""
    names = ("mavlink", "sysid", "stuck_samples", "actuator_residual_deg", "phase_us")
    return {k: getattr(args, k) for k in names if getattr(args, k, None) is not None}


def flight_spec(args, out: Path, **kw):
    """The FlightSpec of parsed `hmw run` arguments: the case, flown as the options say
    (tools.system.node_records derives each node's record from it)."""
    fsw = _fsw_own(args)
    from tools.system.flight import FlightSpec

    return FlightSpec.of(
        flight_case(args),
        mode=args.mode,
        out=out,
        rt=not args.no_rt,
        inject=list(args.inject),
        fsw=fsw,
        bitrate=args.bitrate,
        fd_data_bitrate=args.data_bitrate if getattr(args, "fd", False) else 0.0,
        dbc=getattr(args, "dbc", "classic"),
        **kw,
    )


def cmd_run(args) -> int:
    from tools.system.flight import Flight, print_summary

    _rerun_mode(args.rerun)
    out = out_dir(args.out if args.out else _timestamp_dir(""))
    spec = flight_spec(
        args,
        out,
        quiet=args.quiet,
        rerun=args.rerun[0],
        rerun_url=args.rerun[1] if len(args.rerun) > 1 else None,
    )
    summary = Flight(spec).fly()  # the nodes' records are checked here: exit 2 before anything starts
    print_summary(summary, out, verbose=args.verbose)
    if not summary["completed"]:
        return 1
    for what, hit in (("failsafe", summary.get("failsafe")), ("problems", summary.get("problems"))):
        if what in args.fail_on and hit:
            print(
                f"hmw run: --fail-on {what}: "
                + (
                    f"FAILSAFE from {hit['t_s']:g} s ({hit['text']})"
                    if what == "failsafe"
                    else f"{len(hit)} problems"
                ),
                flush=True,
            )
            return 1
    return 0


def _parser_reproduce(sub) -> None:
    r = sub.add_parser(
        "reproduce",
        help="fly the paper's five scenarios offline; results, figures, report",
        description=(
            "Fly every case of the chosen scenarios (Tables 3-5; in Scenarios 1-2 all "
            "three controllers; both signs of the uncertainty) in parallel worker "
            "processes, and write DIR/results.json, DIR/figures/figNN.png (Figures "
            "3-27) and DIR/report.md with the verdict on the paper's claims C1-C4."
        ),
    )
    r.add_argument(
        "--scenario",
        type=_scenario_list,
        default=[1, 2, 3, 4, 5],
        help="1-5, a comma list (e.g. 1,2) or 'all' (default: all)",
    )
    r.add_argument(
        "--realistic",
        action="store_true",
        help="fly as flight software would: 1 kHz sampling with one sample of delay, "
        "elevator servo with limits, sensor noise and CAN quantization, rate-limited wings",
    )
    r.add_argument("--out", metavar="DIR", help="output folder (default: runs/reproduce-<timestamp>/)")
    r.add_argument("--jobs", type=_positive_int, default=None, help="worker processes (default: one per CPU)")
    r.add_argument(
        "--duration",
        type=_positive_float,
        default=None,
        help="simulated seconds per run (default: 10, as the paper)",
    )
    r.add_argument(
        "--servo-wn",
        type=_positive_float,
        default=None,
        metavar="RAD_S",
        help="with --realistic: elevator servo natural frequency (default: the vehicle file's 80 rad/s)",
    )
    r.add_argument(
        "--servo-rate",
        type=_positive_float,
        default=None,
        metavar="DEG_S",
        help="with --realistic: elevator rate limit (default: the vehicle file's 80 deg/s)",
    )
    r.add_argument(
        "--param",
        action="append",
        type=_param_override,
        default=[],
        metavar="NAME=VALUE",
        help="override a law parameter (flightsw/params.py, e.g. FLT_LAM1=6), repeatable; checked",
    )
    r.add_argument(
        "--law",
        choices=("flight", "paper"),
        default=None,
        help="the law flown (default: paper in the ideal loop, the reproduction; flight with --realistic)",
    )
    r.add_argument("--no-figures", action="store_true", help="skip the figures")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_reproduce)


def _parser_trim(sub) -> None:
    t = sub.add_parser(
        "trim",
        help="print the trim table over chi and the pitch-authority budget",
        description="Trim of the vehicle at V0 over chi and alpha, and the control-authority budget.",
    )
    t.add_argument(
        "--vehicle", metavar="FILE", default=None, help="vehicle data file (default: the packaged one)"
    )
    t.set_defaults(func=cmd_trim)


def _parser_margins(sub) -> None:
    mg = sub.add_parser(
        "margins",
        help="stability margins of the flight law, loop broken at the elevator command",
        description=(
            "Linearise the sampled closed loop (plant with the elevator servo, one-sample "
            "delay, zero-order hold, the whole flight law) about trim at chi = 0 and 1 and "
            "at +-40 % aerodynamic uncertainty, and print gain, phase and delay margins "
            "(python-control); writes DIR/margins.png (Bode and Nichols) and margins.json."
        ),
    )
    mg.add_argument(
        "--controller",
        choices=("fixed-time", "finite-time", "backstepping"),
        default="fixed-time",
        help="variant (default: fixed-time)",
    )
    mg.add_argument(
        "--rate",
        type=_rate,
        default=DEFAULT_RATE_HZ,
        metavar="HZ",
        help=f"control rate (default: {DEFAULT_RATE_HZ:g})",
    )
    mg.add_argument(
        "--servo-wn",
        type=_positive_float,
        default=None,
        metavar="RAD_S",
        help="the plant's servo natural frequency (default: the vehicle file's)",
    )
    mg.add_argument(
        "--servo-rate", type=_positive_float, default=None, metavar="DEG_S", help=argparse.SUPPRESS
    )
    mg.add_argument(
        "--param",
        action="append",
        type=_param_override,
        default=[],
        metavar="NAME=VALUE",
        help="override a law parameter (flightsw/params.py, e.g. FLT_CONF_T=2), repeatable; checked",
    )
    mg.add_argument(
        "--estimate",
        choices=("nominal", "converged", "both"),
        default="both",
        help="where the law's elevator-effectiveness estimate is held: frozen at the nominal model, "
        "converged in a 20 s flight at each condition, or both tables (default: both)",
    )
    mg.add_argument(
        "--out", metavar="DIR", default=None, help="output folder (default: runs/margins-<timestamp>/)"
    )
    mg.set_defaults(func=cmd_margins)


def _parser_run(sub) -> None:
    f = sub.add_parser(
        "run",
        help="fly one scenario as three processes (hub, plant, flight software) over CAN",
        description=(
            "Start the hub, the plant simulator and the flight software as three "
            "processes, start both nodes on one epoch, wait for the flight, collect the "
            "artifacts and print a summary. Writes DIR/summary.json, DIR/can.log (every "
            "frame, decodable with link/data/hmw.dbc), DIR/plant.arrows and DIR/fsw.arrows (per-tick "
            "logs, Arrow IPC streams written as the flight goes; tools.system.flight.flight_log reads "
            "them), DIR/flight.rrd and each process's log. Exit 0 only if the flight completed "
            "(--duration 0: until stopped, then exit 0, reason 'stopped'). Ctrl-C stops all three."
        ),
    )
    _flight_args(f, None)
    f.add_argument("--out", metavar="DIR", default=None, help="output folder (default: runs/<timestamp>/)")
    f.add_argument(
        "--campaign",
        type=Path,
        default=None,
        metavar="DIR",
        help="re-fly one run of a campaign (DIR of `hmw campaign`) as a two-process flight; with --run",
    )
    f.add_argument("--run", type=int, default=None, metavar="N", help="with --campaign: the run's index")
    f.add_argument(
        "--rerun",
        nargs="+",
        default=["save"],
        metavar="MODE",
        help="flight recording: 'save' (DIR/flight.rrd, default), 'spawn' (open the viewer live), "
        "'connect URL' (a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy), or 'off'",
    )
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    from flightsw.settings import FswSettings as F

    f.add_argument(
        "--phase-us",
        type=float,
        default=None,
        help=f"the FSW's tick phase after the plant's (realtime; lockstep with --bitrate) "
        f"(default: {F.phase_us:g})",
    )
    f.add_argument(
        "--verbose", action="store_true", help="the summary also shows each start-up stage's seconds"
    )
    f.add_argument(
        "--fail-on",
        action="append",
        choices=("failsafe", "problems"),
        default=[],
        help="exit 1 also when the flight completed but the FSW entered FAILSAFE ('failsafe') or "
        "anything went wrong ('problems': the summary's 'went wrong' row); repeatable",
    )
    f.set_defaults(func=cmd_run)


def _parser_record(sub) -> None:
    rc = sub.add_parser(
        "record",
        description="The flight recorder, started by `hmw run`: read the nodes' "
        "shared-memory logs of the flight in DIR and write them into one Rerun recording.",
    )
    rc.add_argument("--out", type=Path, default=None, metavar="DIR", help="the flight's folder")
    rc.add_argument("--mode", choices=("save", "spawn", "connect"), default="save")
    rc.add_argument("--url", default=None, help="with --mode connect: the viewer's URL")
    rc.add_argument("--ready-file", type=Path, default=None, help=argparse.SUPPRESS)
    rc.add_argument(
        "--settings",
        type=Path,
        default=None,
        metavar="FILE",
        help="the recorder's whole settings record (JSON, as `hmw run` writes it: "
        "DIR/record.settings.json); the other options are then ignored",
    )
    rc.set_defaults(func=cmd_record)


def _parser_campaign(sub) -> None:
    c = sub.add_parser(
        "campaign",
        help="Monte Carlo dispersion campaign of the offline realistic loop, on Dask",
        description=(
            "Fly N dispersed runs (tools/analysis/campaign.py lists the dispersions and their "
            "ranges) on an embedded Dask LocalCluster or an existing scheduler, and write "
            "DIR/runs.parquet and DIR/summary.json. Run i depends only on (seed, i)."
        ),
    )
    c.add_argument("--runs", type=_positive_int, required=True, metavar="N")
    c.add_argument("--seed", type=int, default=1)
    c.add_argument(
        "--workers", type=_positive_int, default=None, help="LocalCluster workers (default: one per CPU)"
    )
    c.add_argument(
        "--scheduler", default=None, metavar="tcp://127.0.0.1:8786", help="an existing Dask scheduler"
    )
    c.add_argument(
        "--controller", choices=("fixed-time", "finite-time", "backstepping"), default="fixed-time"
    )
    c.add_argument(
        "--config", type=Path, default=None, metavar="FILE", help="TOML overrides of the dispersions"
    )
    c.add_argument(
        "--param",
        action="append",
        type=_param_override,
        default=[],
        metavar="NAME=VALUE",
        help="override a law parameter in every run (e.g. FLT_QD_MAX=6), repeatable; checked",
    )
    c.add_argument(
        "--duration",
        type=_positive_float,
        default=10.0,
        metavar="S",
        help="simulated seconds per run (default: 10)",
    )
    c.add_argument(
        "--out", metavar="DIR", default=None, help="output folder (default: runs/campaign-<timestamp>/)"
    )
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_campaign)


def _parser_bound(sub) -> None:
    bd = sub.add_parser(
        "bound",
        help="what the physics allows each campaign run: least max error by any law (LP)",
        description=(
            "For every run of `hmw campaign --runs N --seed S` (same draws), the least max "
            "abs(alpha - alpha_ref) over t >= 1 s that any elevator command could reach with the "
            "run's travel, rate, servo, aerodynamics and disturbances (known in advance), in the "
            "truth model linearised about trim; a linear programme per run (scipy HiGHS). "
            "Writes DIR/bound.json and DIR/report.md (tools/analysis/engagement_bound.py)."
        ),
    )
    bd.add_argument("--runs", type=_positive_int, required=True, metavar="N")
    bd.add_argument("--seed", type=int, default=1)
    bd.add_argument(
        "--config", type=Path, default=None, metavar="FILE", help="TOML overrides of the dispersions"
    )
    bd.add_argument(
        "--campaign",
        type=Path,
        default=None,
        metavar="DIR",
        help="a campaign's folder: report each bound beside the max error the run flew",
    )
    bd.add_argument(
        "--tolerance",
        type=_positive_float,
        default=0.5,
        metavar="DEG",
        help="the target on max error (default: 0.5, the issue's p95 target)",
    )
    bd.add_argument("--workers", type=_positive_int, default=2, help="processes (default: 2)")
    bd.add_argument(
        "--time-limit",
        type=_positive_float,
        default=None,
        metavar="S",
        help="HiGHS' time limit per run's LP; a run not solved by then is reported unsolved and holds "
        "up no other (default: tools.analysis.engagement_bound.TIME_LIMIT_S, 60 s)",
    )
    bd.add_argument(
        "--bounds",
        type=Path,
        default=None,
        metavar="DIR",
        help="reuse the bounds of an earlier `hmw bound` of the same --runs and --seed (DIR/bound.json) "
        "instead of solving them again: a candidate law's campaign against them in seconds",
    )
    bd.add_argument(
        "--causal",
        action="store_true",
        help="also the causal bound: the elevator held until the disturbance shows above the sensor noise "
        "and shared with two twins of another pitching moment until the gyro tells them apart "
        "(tools/analysis/causal_bound.py); with --bounds the oracle's rows are reused",
    )
    bd.add_argument(
        "--learn-s",
        type=_non_negative_float,
        default=None,
        metavar="S",
        help="with --causal: the time to tell the twins apart after detection, fixed (default: derived "
        "per run from the gyro's noise and the elevator's rate)",
    )
    bd.add_argument(
        "--out", metavar="DIR", default=None, help="output folder (default: runs/bound-<timestamp>/)"
    )
    bd.add_argument("--quiet", action="store_true", help="no progress bar")
    bd.set_defaults(func=cmd_bound)


def _parser_bus_schedule(sub) -> None:
    bs = sub.add_parser(
        "bus-schedule",
        help="worst-case response time of every DBC frame on a CAN bus (Davis et al. 2007)",
        description=(
            "Every frame of link/data/hmw.dbc at its rate (GenMsgCycleTime; the 1 ms frames at "
            "the control rate): worst-case transmission time with stuff bits, worst-case "
            "response time by the revised CAN analysis of Davis, Burns, Bril and Lukkien "
            "(Real-Time Systems 35, 2007) against its period, the bus utilisation, and the "
            "smallest FSW phase offset at which every sensor frame of a tick has arrived "
            "(link/wire/can_timing.py)."
        ),
    )
    bs.add_argument(
        "--bitrate",
        type=_positive_float,
        default=1e6,
        metavar="BIT_S",
        help="nominal bit rate (default: 1e6)",
    )
    bs.add_argument("--fd", action="store_true", help="CAN FD frames with bit-rate switch")
    bs.add_argument(
        "--data-bitrate",
        type=_positive_float,
        default=5e6,
        metavar="BIT_S",
        help="with --fd: the data-phase bit rate (default: 5e6)",
    )
    bs.add_argument(
        "--dbc",
        choices=("classic", "fd"),
        default="classic",
        help="with --fd: fd, the FD DBC's frames (link/data/hmw_fd.dbc; default: classic)",
    )
    bs.add_argument(
        "--mode",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="lockstep adds SIM_TICK to the bus (default: realtime)",
    )
    bs.add_argument(
        "--rate",
        type=_positive_float,
        default=DEFAULT_RATE_HZ,
        metavar="HZ",
        help=f"control rate of the 1 ms frames (default: {DEFAULT_RATE_HZ:g})",
    )
    bs.set_defaults(func=cmd_bus_schedule)


def _parser_fuzz(sub) -> None:
    fz = sub.add_parser(
        "fuzz",
        help="coverage-guided fuzzing (atheris) of frames, MAVLink, data files, fault specs",
        description=(
            "Fuzz what the software reads from outside, one target per process under atheris "
            "(libFuzzer), with coverage from the project's code and the parsers it calls: CAN "
            "frames into both nodes' frame tables, MAVLink datagrams into the telemetry receiver and "
            "the parameter checks, vehicle and scenario files, --inject specs. A crash is any "
            "exception but the project's own refusal; its input is kept as DIR/TARGET/crash-*. "
            "Corpora are kept in DIR/TARGET/corpus, so runs build on each other. Exit 1 on a crash."
        ),
    )
    fz.add_argument(
        "--target",
        action="append",
        choices=("frames", "mavlink", "files", "faults"),
        default=None,
        help="a target, repeatable (default: all four)",
    )
    fz.add_argument("--runs", type=_positive_int, default=100_000, help="inputs per target (default: 100000)")
    fz.add_argument(
        "--seconds", type=_positive_float, default=600.0, help="time limit per target (default: 600)"
    )
    fz.add_argument(
        "--out", metavar="DIR", default=None, help="corpora, crashes and fuzz.json (default: runs/fuzz)"
    )
    fz.add_argument("--quiet", action="store_true", help="no progress bar")
    fz.set_defaults(func=cmd_fuzz)


def _parser_bench(sub) -> None:
    b = sub.add_parser(
        "bench",
        help="benchmarks against references measured in the same run",
        description=(
            "Measure the project's figures and their references in one run: control and "
            "plant steps against the compiled limit, the offline Scenario 1 against "
            "python-control and solve_ivp, codecs against cantools, hub round trip, lockstep "
            "real-time factor at 100-2000 Hz, realtime lateness with and without SCHED_FIFO, "
            "telemetry cost, and how cost grows with duration. Prints a table, writes JSON "
            "(default runs/bench-<timestamp>/bench.json). A full run takes about 7 minutes."
        ),
    )
    b.add_argument(
        "--quick",
        action="store_true",
        help="short flights: a smoke run (about 2 minutes), not figures for the docs",
    )
    b.add_argument(
        "--json",
        metavar="FILE",
        default=None,
        help="where the JSON goes (with --soak: its folder takes the soak's files)",
    )
    b.add_argument(
        "--soak",
        type=_positive_float,
        default=None,
        metavar="MINUTES",
        help="instead: a lockstep flight of MINUTES wall minutes, every process's memory sampled "
        "every 5 s; writes soak.csv, soak.png, soak.json (growth per hour per process)",
    )
    b.add_argument(
        "--soak-mode",
        choices=("lockstep", "realtime"),
        default=None,
        help="with --soak: the flight's mode (default lockstep); realtime adds each node's misses "
        "and lateness, sensor-to-actuator max and frames lost to soak.json",
    )
    b.set_defaults(func=cmd_bench)


def _parser_view(sub) -> None:
    v = sub.add_parser(
        "view",
        help="open a finished flight's recording in the Rerun viewer",
        description=(
            "Open DIR/flight.rrd (written by `hmw run`) in the Rerun viewer, on 127.0.0.1. "
            "Without a display: --web serves the web viewer and prints the URL to open."
        ),
    )
    v.add_argument("dir", type=Path, metavar="DIR")
    v.add_argument(
        "--web", action="store_true", help="serve the web viewer (127.0.0.1) instead of opening a window"
    )
    v.add_argument(
        "--port",
        type=_positive_int,
        default=None,
        metavar="PORT",
        help="with --web: the web viewer's HTTP port (default: a free one)",
    )
    v.set_defaults(func=cmd_view)


def _parser_hub(sub) -> None:
    h = sub.add_parser(
        "hub",
        help="the CAN bus between processes (python-can-remote on 127.0.0.1)",
        description=(
            "Serve a python-can virtual bus over python-can-remote's WebSocket protocol "
            "on 127.0.0.1, with bounded per-client queues; optionally log every frame. "
            "Clients: can.Bus(interface='remote', channel='ws://127.0.0.1:PORT/')."
        ),
    )
    h.add_argument(
        "--transport",
        choices=("remote", "ipc"),
        default="remote",
        help="remote: python-can-remote WebSocket hub; ipc: the hmw_ipc bus's log tap, clients "
        "can.Bus(interface='hmw_ipc', channel=CHANNEL) (default: remote)",
    )
    h.add_argument(
        "--port",
        type=int,
        default=DEFAULT_HUB_PORT,
        help=f"TCP port on 127.0.0.1; 0 picks a free one (default: {DEFAULT_HUB_PORT})",
    )
    h.add_argument("--channel", default="hmw", help="virtual channel name (default: hmw)")
    h.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="FILE",
        help="write every frame to FILE (python-can .log format)",
    )
    h.add_argument(
        "--sim-rate",
        type=_rate,
        default=None,
        metavar="HZ",
        help="lockstep: stamp the log in simulated time at this control rate (byte-identical reruns)",
    )
    h.add_argument(
        "--append",
        action="store_true",
        help="append to the --log file instead of replacing it (a restarted hub)",
    )
    h.add_argument(
        "--sim-start",
        type=float,
        default=0.0,
        metavar="S",
        help="with --sim-rate: the simulated time the bus is at (a hub restarted during a flight)",
    )
    h.add_argument(
        "--bitrate",
        type=_bitrate,
        default=0.0,
        metavar="BIT_S",
        help="with --transport ipc: CAN's timing, the log stamped with each frame's last bit "
        "(default: 0, none)",
    )
    h.add_argument(
        "--stats", type=Path, default=None, metavar="FILE", help="write frame counts to FILE (JSON) on exit"
    )
    h.add_argument(
        "--rt",
        action="store_true",
        help="SCHED_FIFO at the hub's priority and CPU of link/data/topology.toml (the FSW's CPU: same-CPU "
        "wake-ups are cheaper)",
    )
    h.add_argument("--ready-file", type=Path, default=None, help=argparse.SUPPRESS)
    h.add_argument(
        "--settings",
        type=Path,
        default=None,
        metavar="FILE",
        help="the hub's whole settings record (JSON, as `hmw run` writes it: DIR/hub.settings.json); "
        "the other options are then ignored",
    )
    h.set_defaults(func=cmd_hub)


def _parser_plant(sub) -> None:
    pl = sub.add_parser(
        "plant",
        help="the plant simulator process on its own",
        description="Run the plant simulator node against a CAN bus (the hub by default, or any python-can "
        "bus).",
    )
    _flight_args(pl, "plant")
    pl.set_defaults(func=cmd_plant)


def _parser_fsw(sub) -> None:
    fs = sub.add_parser(
        "fsw",
        help="the flight software process on its own",
        description="Run the flight software node against a CAN bus (the hub by default, or any python-can "
        "bus).",
    )
    _flight_args(fs, "fsw")
    from flightsw.settings import FswSettings as F

    fs.add_argument(
        "--phase-us",
        type=float,
        default=F.phase_us,
        help=f"realtime: tick phase after the plant's sample (default: {F.phase_us:g})",
    )
    fs.add_argument(
        "--sensor-wait-us",
        type=float,
        default=F.sensor_wait_us,
        help="realtime: how long a tick may wait for its own inertial sample (default: "
        f"{F.sensor_wait_us:g})",
    )
    fs.set_defaults(func=cmd_fsw)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="hmw",
        description=(
            "Flight software of a hypersonic morphing waverider (Fang et al. 2024) and its plant "
            "simulator. Outputs go under runs/."
        ),
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    _parser_reproduce(sub)
    _parser_trim(sub)
    _parser_margins(sub)
    _parser_run(sub)
    _parser_record(sub)
    _parser_campaign(sub)
    _parser_bound(sub)
    _parser_bus_schedule(sub)
    _parser_fuzz(sub)
    _parser_bench(sub)
    _parser_view(sub)
    _parser_hub(sub)
    _parser_plant(sub)
    _parser_fsw(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    _MADE.clear()
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "jobs", 1) is None:
        from tools.analysis.reproduce import default_jobs

        args.jobs = default_jobs()
    try:
        return args.func(args)
    except HmwError as exc:
        _unmake()
        print(f"hmw: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("hmw: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
