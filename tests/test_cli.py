"""The `hmw` command line: every bad argument or path is one line naming it, exit code 2,
no traceback, nothing started; Ctrl-C during start-up is reported as the stop it is."""

import contextlib
import io
import json
import signal
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tools import cli
from tools.system.flight import SUMMARY_EVENTS, _more


class _Started(Exception):
    """Raised in place of the work a command would start: its arguments were accepted."""


def _run_main(argv) -> tuple[int, str]:
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = cli.main(argv)
        except SystemExit as exc:
            rc = exc.code
        except _Started:
            rc = "started"
    return rc, err.getvalue()


def _one_line_error(rc, err, *words):
    assert rc == 2, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hmw") and "error:" in lines[0], err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, err)


def test_argparse_errors_name_the_option_once():
    for argv, option in (
        (["run", "--scenario", "7"], "--scenario"),
        (["run", "--rate", "3000"], "--rate"),
        (["reproduce", "--scenario", "x"], "--scenario"),
        (["run", "--sysid", "256"], "--sysid"),
    ):
        rc, err = _run_main(argv)
        _one_line_error(rc, err, option)
        assert err.count(option) == 1, err


@pytest.mark.parametrize("command", [["run"], ["reproduce"], ["campaign", "--runs", "1"], ["fsw"], ["plant"]])
def test_unwritable_out_is_one_line_and_nothing_starts(tmp_path, command, monkeypatch):
    monkeypatch.chdir(tmp_path)
    afile = tmp_path / "a-file"
    afile.write_text("x")
    for out, words in (
        (afile, "is a file"),
        (afile / "below", "is a file"),
        ("/proc/hmw-no-such", "cannot write"),
    ):
        rc, err = _run_main([*command, "--out", str(out)])
        _one_line_error(rc, err, "--out", str(out), words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file"]      # no runs/ folder, no logs


def _patch_work(monkeypatch):
    """Every command's work raises _Started: the fuzz only reaches what checks arguments."""
    def started(*_a, **_k):
        raise _Started

    import flightsw.app
    import link.wire.hub
    import plant_sim.app
    import tools.analysis.campaign
    import tools.analysis.engagement_bound
    import tools.analysis.margins
    import tools.analysis.reproduce
    import tools.analysis.trim_report
    import tools.studies.bench
    import tools.studies.fuzz
    import tools.system.flight
    import tools.system.recorder

    for mod, name in (
        (tools.system.flight.Flight, "fly"),
        (tools.analysis.reproduce, "reproduce"),
        (tools.analysis.campaign, "campaign"),
        (tools.studies.fuzz, "run_fuzz"),
        (tools.studies.bench, "main"),
        (link.wire.hub, "run_hub"),
        (flightsw.app, "main"),
        (plant_sim.app, "main"),
        (tools.system.recorder, "main"),
        (tools.analysis.trim_report, "print_trim_report"),
        (tools.analysis.margins, "margins_table"),
        (tools.analysis.engagement_bound, "bound_campaign"),
        (subprocess, "call"),
    ):
        monkeypatch.setattr(mod, name, started)


_OPTIONS = [
    "--scenario",
    "--case",
    "--mode",
    "--rate",
    "--duration",
    "--inject",
    "--uncertainty",
    "--seed",
    "--servo-wn",
    "--servo-rate",
    "--controller",
    "--mavlink",
    "--sysid",
    "--stuck-samples",
    "--out",
    "--rerun",
    "--campaign",
    "--run",
    "--jobs",
    "--runs",
    "--workers",
    "--scheduler",
    "--config",
    "--target",
    "--seconds",
    "--json",
    "--port",
    "--channel",
    "--sim-rate",
    "--hub-port",
    "--phase-us",
    "--dispersion",
    "--vehicle",
    "--law",
    "--param",
    "--tolerance",
    "--estimate",
    "--realistic",
    "--quiet",
    "--no-rt",
    "--no-figures",
    "--nope",
    "-x",
]
_VALUES = st.one_of(
    st.sampled_from(
        [
            "",
            "0",
            "-1",
            "7",
            "1e400",
            "nan",
            "inf",
            "-0.5",
            "all",
            "1,9",
            "a-file",
            "a-file/x",
            "udpout:10.0.0.1:1",
            "udpout:127.0.0.1:99999",
            "connect",
            "paper",
            "FLT_K1=3",
            "FLT_K1=nan",
            "CTL_MODE=0.5",
            "sensor.alpha:stuck@3s",
            "bus:drop=200%",
            "Ts=3",
            "9",
            "realtime",
        ]
    ),
    st.text(alphabet="abc019.,:=@%-_ xyz\u00e9", max_size=12),
)
_ARGV = st.tuples(
    st.sampled_from(
        [
            "run",
            "reproduce",
            "campaign",
            "fuzz",
            "bench",
            "view",
            "hub",
            "plant",
            "fsw",
            "trim",
            "record",
            "margins",
            "bound",
            "nope",
        ]
    ),
    st.lists(st.tuples(st.sampled_from(_OPTIONS), _VALUES), max_size=4),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_ARGV)
def test_fuzzed_arguments_are_refused_in_one_line(tmp_path, monkeypatch, argv):
    """Random commands, options and values, the way `hmw fuzz` feeds files: accepted (the
    command's work would start), or refused in one line with exit code 2, never a traceback."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "a-file").write_text("x")
    _patch_work(monkeypatch)
    command, pairs = argv
    args = [command] + [x for o, v in pairs for x in ((o,) if o in ("--realistic", "--quiet", "--no-rt",
                                                                    "--no-figures") else (o, v))]
    rc, err = _run_main(args)
    if rc in ("started", 0):
        return
    _one_line_error(rc, err)


def test_events_are_merged_in_causal_order_and_collapsed_for_the_table():
    from tools.system.flight import collapse_events, merge_events

    events = merge_events({"plant": [{"t_s": 0.0, "kind": "mode", "text": "standby"},
                                     {"t_s": 0.0, "kind": "mode", "text": "run"},
                                     {"t_s": 5.0, "kind": "fault", "text": "injected plant:kill@5s"}],
                           "fsw": [{"t_s": 0.0, "kind": "mode", "text": "standby"},
                                   {"t_s": 0.0, "kind": "mode", "text": "run"},
                                   {"t_s": 4.5, "kind": "slip", "text": "tick 4500"},
                                   {"t_s": 5.0, "kind": "plant-silent", "text": "nothing"}],
                           "flight": [{"t_s": None, "kind": "stop", "text": "SIGINT received"}]})
    assert [(e["node"], e["kind"], e["t_s"]) for e in events] == [
        ("plant", "mode", 0.0), ("plant", "mode", 0.0), ("fsw", "mode", 0.0), ("fsw", "mode", 0.0),
        ("fsw", "slip", 4.5), ("plant", "fault", 5.0), ("fsw", "plant-silent", 5.0), ("flight", "stop", None)]
    assert collapse_events(events[:4]) == ["plant, fsw mode @0s: standby, run"]
    assert collapse_events(events[4:]) == [
        "fsw slip @4.5s",
        "plant fault @5s",
        "fsw plant-silent @5s",
        "flight stop",
    ]


def test_summary_says_more_events_exist():
    assert _more(0) == "none" and _more(SUMMARY_EVENTS) == ""
    assert _more(SUMMARY_EVENTS + 5) == " (+5 more: summary.json)"


def test_ctrl_c_during_start_up_is_a_stop(tmp_path):
    out = tmp_path / "run"
    p = subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "run", "--out", str(out), "--quiet", "--mavlink", "off"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    t_end = time.monotonic() + 120
    while not (out / "hub.log").exists() and time.monotonic() < t_end:    # the hub is starting
        time.sleep(0.01)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 1, (stdout, stderr)       # not completed, as a SIGTERM'd flight (test_flight.py)
    assert "Traceback" not in stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reason"] == "stopped: SIGINT received", summary["reason"]
    assert "NOT COMPLETED: stopped: SIGINT received" in stdout
    assert not summary["completed"] and summary["startup_s"] is None


def test_view_without_a_display_points_to_web(tmp_path, monkeypatch):
    (tmp_path / "flight.rrd").write_bytes(b"")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc, err = _run_main(["view", str(tmp_path)])
    _one_line_error(rc, err, "no display", f"hmw view {tmp_path} --web")
    rc, err = _run_main(["view", str(tmp_path / "nothing")])
    _one_line_error(rc, err, "no recording")


def test_refused_arguments_leave_no_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "EMPTY").mkdir()
    for argv, words in (
        (["run", "--case", "7"], "--case"),
        (["run", "--campaign", "EMPTY", "--run", "1"], "--campaign"),
        (["bound", "--runs", "2", "--seed", "1", "--campaign", "EMPTY"], "--campaign"),
        (["bound", "--runs", "2", "--seed", "1", "--bounds", "EMPTY"], "--bounds"),
        (["fsw", "--case", "7"], "--case"),
        (["plant", "--case", "7"], "--case"),
    ):
        rc, err = _run_main(argv)
        assert rc == 2 and words in err and "Traceback" not in err, (argv, err)
        assert sorted(p.name for p in tmp_path.iterdir()) == ["EMPTY"], argv     # no runs/<timestamp>/


def test_trim_of_an_empty_vehicle_file_prints_only_the_error(tmp_path):
    empty = tmp_path / "EMPTY.toml"
    empty.write_text("")
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "trim", "--vehicle", str(empty)], capture_output=True, text=True
    )
    assert r.returncode == 2 and r.stdout == "" and r.stderr.count("\n") == 1, (r.stdout, r.stderr)
    ok = subprocess.run([sys.executable, "-m", "tools.cli", "trim"], capture_output=True, text=True).stdout
    budget = ok.split("Pitch-authority budget")[1].splitlines()[1:]
    units = {line.split()[0]: line.split()[-1] for line in budget if line.strip()}
    assert units["g1_min_s2"] == "1/s^2" and units["delta_max_deg"] == "deg"          # each row its own unit
    assert units["demand_worst_sum_rad_s2"] == "rad/s^2" and units["margin_beyond_trim"] == "ratio"


def test_help_lists_the_user_commands_only_and_reads_as_written():
    top = cli.build_parser().format_help()
    listed = [line.split()[0] for line in top.split("COMMAND\n")[-1].split("options:")[0].splitlines()
              if line.startswith("    ") and not line.startswith("      ")]
    assert "run" in listed and "record" not in listed, listed       # internal: hmw run starts it
    sub = next(a for a in cli.build_parser()._actions if isinstance(a, cli.argparse._SubParsersAction))
    for name, p in sub.choices.items():
        text = p.format_help()
        assert "%%" not in text and "==SUPPRESS==" not in text, name
    assert "+-40 % aerodynamic" in " ".join(sub.choices["margins"].format_help().split())


def test_bench_table_names_each_column_once(capsys):
    from tools.studies.bench import print_table

    print_table({"command": "hmw bench", "machine": "m", "date": "d", "wall_s": 1,
                 "rows": [{"name": "x", "unit": "us", "project": 1.0, "reference": 2.0, "ratio": 0.5,
                           "reference_name": "cantools"}]})
    header = capsys.readouterr().out.splitlines()[2]
    names = [w for w in header.replace("reference is", "reference_is").split()]
    assert len(names) == len(set(names)) == 6, header


def test_run_takes_law_parameters(tmp_path):
    rc, err = _run_main(["run", "--param", "NOPE=1", "--out", str(tmp_path / "bad")])
    _one_line_error(rc, err, "--param")
    out = tmp_path / "ok"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "tools.cli",
            "run",
            "--duration",
            "0.2",
            "--param",
            "FLT_LAM1=6",
            "--out",
            str(out),
            "--rerun",
            "off",
            "--mavlink",
            "off",
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert json.loads((out / "fsw.json").read_text())["params"]["FLT_LAM1"] == 6.0     # flown with it


def test_a_standalone_node_prints_the_summary_and_the_cause(tmp_path):
    r = subprocess.run(
        [sys.executable, "-m", "tools.cli", "plant", "--out", str(tmp_path), "--hub-port", "1"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1
    rows = {line.strip().split("  ")[0]: line for line in r.stdout.splitlines() if "  " in line.strip()}
    assert "bus-lost" in rows["result"] and "Connection refused" in rows["result"], r.stdout
    assert {"flight", "went wrong", "ticks", "events", "output"} <= set(rows), r.stdout
    assert json.loads((tmp_path / "summary.json").read_text())["reason"].startswith("bus-lost")


def test_progress_bars_only_where_a_terminal_watches(monkeypatch):
    from tools import progress

    monkeypatch.setattr(progress, "watched", lambda: True)
    assert not progress.progress_bar(range(3)).disable
    assert progress.progress_bar(range(3), quiet=True).disable
    monkeypatch.setattr(progress, "watched", lambda: False)
    assert progress.progress_bar(range(3)).disable


def test_a_flight_logged_to_a_file_writes_no_progress_bar(tmp_path):
    """Not quiet, but the output goes to a file: no bar redraws, the summary at the end."""
    out, log = tmp_path / "run", tmp_path / "console.log"
    with open(log, "w") as f:
        p = subprocess.run(
            [sys.executable, "-m", "tools.cli", "run", "--duration", "1", "--out", str(out),
             "--mavlink", "off", "--rerun", "off"],
            stdout=f, stderr=subprocess.STDOUT, timeout=300,
        )
    text = log.read_text()
    assert p.returncode == 0, text
    assert "\r" not in text and "sim s [" not in text, text[:2000]
    assert "completed" in text.lower()


def test_a_standalone_node_builds_its_record_without_the_launcher(tmp_path):
    """`hmw fsw` / `hmw plant` derive their record from the flight's description
    (tools.system.node_records), not from the launcher's FlightSpec: the launcher's module is
    never imported, and the record is the one `hmw run` hands the node for the same options."""
    code = (
        "import sys, json; from tools import cli; "
        "a = cli.build_parser().parse_args("
        f"['fsw', '--scenario', '3', '--mavlink', 'off', '--out', {str(tmp_path)!r}]); "
        "s = cli._node_settings_of_command('fsw', a); "
        "print(json.dumps([s.scenario, s.mavlink, 'tools.system.flight' in sys.modules]))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1]) == [3, "off", False]
    from tools.system.flight import FlightSpec
    from tools.system.flight_case import FlightCase

    own = FlightSpec.of(FlightCase(scenario=3), out=tmp_path, fsw={"mavlink": "off"}).node_settings("fsw")
    from tools import cli

    argv = ["fsw", "--scenario", "3", "--mavlink", "off", "--out", str(tmp_path)]
    args = cli.build_parser().parse_args(argv)
    assert cli._node_settings_of_command("fsw", args) == own
