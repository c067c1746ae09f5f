"""The README as a new user follows it: every code block and every documented command run
as written, the long ones shortened by their own options (--duration, --runs, ...), so the
README cannot drift from the code. A command added to the README without an entry in
COMMANDS fails ``test_every_documented_command_is_covered``."""

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```(\w*)\n(.*?)```", README, re.S)
INLINE = sorted({" ".join(c.split()) for c in re.findall(r"`((?:hmw|make|python -m)\b[^`]*)`", README)})
BIN = Path(sys.executable).parent
ENV = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}     # CI: no display

# Documented command -> how the test runs it: ("run", argv with {tmp} and {flight} and
# {campaign} filled in, the shortening options appended), ("help", argv) for a command the
# README names without arguments, ("serve", argv): a server, up and answering, then SIGTERM;
# ("refuse", argv): documented to refuse here (no display) in one line, exit 2;
# ("make", target): the Makefile target exists and runs what the README says it runs.
COMMANDS = {
    "hmw": ("help", []),
    "hmw reproduce": ("help", ["reproduce"]),
    "hmw reproduce --scenario all": (
        "run",
        [
            "reproduce",
            "--scenario",
            "all",
            "--duration",
            "0.3",
            "--no-figures",
            "--out",
            "{tmp}/repro-all",
            "--quiet",
        ],
    ),
    "hmw reproduce --realistic": (
        "run",
        [
            "reproduce",
            "--realistic",
            "--scenario",
            "1",
            "--duration",
            "0.3",
            "--out",
            "{tmp}/repro-real",
            "--quiet",
        ],
    ),
    "hmw run": ("help", ["run"]),
    "hmw run --scenario 2 --mode lockstep": (
        "run",
        ["run", "--scenario", "2", "--mode", "lockstep", "--duration", "1", "--out", "{flight}", "--quiet"],
    ),
    "hmw run --duration 0": ("serve", ["run", "--duration", "0", "--out", "{tmp}/until-stopped", "--quiet"]),
    "hmw run --inject SPEC": (
        "run",
        ["run", "--inject", "elevator:jam@0.5s", "--duration", "1", "--out", "{tmp}/inject", "--quiet"],
    ),
    "hmw run --rerun spawn": ("refuse", ["run", "--rerun", "spawn", "--out", "{tmp}/spawn"]),
    "hmw run --campaign DIR --run N": (
        "run",
        ["run", "--campaign", "{campaign}", "--run", "1", "--out", "{tmp}/refly", "--quiet"],
    ),
    "hmw campaign": ("help", ["campaign"]),
    "hmw campaign --runs 200 --seed 7 --out runs/campaign-200": (
        "run",
        [
            "campaign",
            "--runs",
            "2",
            "--seed",
            "7",
            "--out",
            "{campaign}",
            "--duration",
            "2",
            "--workers",
            "1",
            "--quiet",
        ],
    ),
    "hmw bound": ("help", ["bound"]),
    "hmw bound --runs 200 --seed 7 --campaign runs/campaign-200": (
        "run",
        [
            "bound",
            "--runs",
            "2",
            "--seed",
            "7",
            "--campaign",
            "{campaign}",
            "--out",
            "{tmp}/bound",
            "--quiet",
        ],
    ),
    "hmw bench": ("help", ["bench"]),
    "hmw bench --soak MINUTES": ("run", ["bench", "--soak", "0.2", "--json", "{tmp}/soak/soak-bench.json"]),
    "hmw fsw": ("help", ["fsw"]),
    "hmw plant": ("help", ["plant"]),
    "hmw fuzz": ("help", ["fuzz"]),
    "hmw hub": ("help", ["hub"]),
    "hmw hub --transport ipc --channel DIR --log can.log": (
        "serve",
        ["hub", "--transport", "ipc", "--channel", "{tmp}/hub-channel", "--log", "{tmp}/can.log"],
    ),
    "hmw margins": ("help", ["margins"]),
    "hmw trim": ("run", ["trim"]),
    "hmw view DIR": ("refuse", ["view", "{flight}"]),
    "hmw view DIR --web": ("serve", ["view", "{flight}", "--web"]),
    "python -m tools.studies.browser_check DIR --screenshot FILE": (
        "chromium",
        ["{flight}", "--screenshot", "{tmp}/shot.png"],
    ),
    "make run": ("make", "run"),
    "make test": ("make", "test"),
    "make reproduce": ("make", "reproduce"),
    "make bench": ("make", "bench"),
    "make chromium": ("make", "chromium"),
    "make rt-tests": ("make", "rt-tests"),
    # studies that need root and the machine's real-time set-up: their --help, as documented
    "python -m tools.studies.slow_target": ("module", ["tools.studies.slow_target"]),
    "python -m tools.studies.cyclictest": ("module", ["tools.studies.cyclictest"]),
}


def test_every_documented_command_is_covered():
    assert set(INLINE) <= set(COMMANDS), sorted(set(INLINE) - set(COMMANDS))
    first = [line.split("#")[0].split() for line in BLOCKS[0][1].splitlines() if line.strip()]
    assert [c[:2] for c in first] == [["make", "run"], ["make", "test"]]


def _hmw(argv: list[str], d: dict, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "hmw"), *(a.format(**d) for a in argv)], capture_output=True, text=True,
                          env=ENV, cwd=d["tmp"], timeout=600, **kw)


def _ok(r: subprocess.CompletedProcess, what: str) -> None:
    assert r.returncode == 0 and "Traceback" not in r.stdout + r.stderr, (
        what,
        r.stdout[-2000:],
        r.stderr[-2000:],
    )


FLIGHT = "hmw run --scenario 2 --mode lockstep"
CAMPAIGN = "hmw campaign --runs 200 --seed 7 --out runs/campaign-200"


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """The folders the commands write."""
    tmp = tmp_path_factory.mktemp("readme")
    return {"tmp": str(tmp), "flight": str(tmp / "flight"), "campaign": str(tmp / "campaign")}


@pytest.fixture(scope="module")
def flight(dirs):
    """`make run`'s flight, shortened: the DIR the view, browser and Python examples read."""
    _ok(_hmw(COMMANDS[FLIGHT][1], dirs), FLIGHT)
    return dirs


@pytest.fixture(scope="module")
def campaign(dirs):
    """The worked example's campaign, shortened: the DIR of `hmw bound` and `hmw run --campaign`."""
    _ok(_hmw(COMMANDS[CAMPAIGN][1], dirs), CAMPAIGN)
    return dirs


def test_the_documented_flight_and_campaign_run(flight, campaign):
    s = __import__("json").loads((Path(flight["flight"]) / "summary.json").read_text())
    assert s["completed"] and s["duration_s"] == 1.0
    assert (Path(campaign["campaign"]) / "runs.parquet").exists()


@pytest.mark.parametrize("doc", sorted(c for c, (kind, _) in COMMANDS.items()
                                       if kind == "run" and c not in (FLIGHT, CAMPAIGN)))
def test_documented_command_runs_as_written(doc, flight, campaign):
    _ok(_hmw(COMMANDS[doc][1], flight), doc)


@pytest.mark.parametrize("doc", sorted(c for c, (kind, _) in COMMANDS.items() if kind == "help"))
def test_documented_command_explains_itself(doc):
    r = subprocess.run(
        [str(BIN / "hmw"), *COMMANDS[doc][1], "--help"], capture_output=True, text=True, env=ENV
    )
    _ok(r, doc)
    assert r.stdout.startswith("usage: hmw")


@pytest.mark.parametrize("doc", sorted(c for c, (kind, _) in COMMANDS.items() if kind == "module"))
def test_documented_study_explains_itself(doc):
    r = subprocess.run(
        [sys.executable, "-m", *COMMANDS[doc][1], "--help"],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    _ok(r, doc)
    assert r.stdout.startswith("usage:")


@pytest.mark.parametrize("doc", sorted(c for c, (kind, _) in COMMANDS.items() if kind == "refuse"))
def test_documented_command_says_what_to_do_without_a_display(doc, flight):
    dirs = flight
    r = _hmw(COMMANDS[doc][1], dirs)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "--web" in r.stderr, r.stderr
    assert not (Path(dirs["tmp"]) / "spawn").exists()


@pytest.mark.parametrize("doc", sorted(c for c, (kind, _) in COMMANDS.items() if kind == "serve"))
def test_documented_server_comes_up_and_stops_on_sigterm(doc, flight):
    dirs = flight
    argv = [str(BIN / "hmw"), *(a.format(**dirs) for a in COMMANDS[doc][1])]
    p = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, cwd=dirs["tmp"]
    )
    try:
        if "view" in doc:                         # serving: the URL to open, on 127.0.0.1
            line = p.stdout.readline()
            assert "open http://127.0.0.1:" in line, line
        else:  # flying (past its start) or serving, for a while
            started = (
                Path(dirs["tmp"]) / "until-stopped" / "start.json" if doc.startswith("hmw run") else None
            )
            t_end = time.monotonic() + 180
            while (
                started is not None and not started.exists() and p.poll() is None and time.monotonic() < t_end
            ):
                time.sleep(0.2)
            time.sleep(3.0)
            assert p.poll() is None, p.stdout.read()
    finally:
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=120)
    assert "Traceback" not in out, out[-2000:]
    if doc.startswith("hmw run"):  # the README: then writes everything and exits 0, reason stopped
        assert p.returncode == 0 and "stopped after" in out, out[-2000:]
    else:
        assert p.returncode in (0, -signal.SIGTERM), out[-2000:]


def test_the_python_block_runs_on_a_flight(flight):
    dirs = flight
    code = next(b for lang, b in BLOCKS if lang == "python").replace("runs/X", dirs["flight"])
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=ENV)
    _ok(r, code)
    assert "{b'unit': b'rad'}" in r.stdout                  # the comment's promise


def test_the_toml_block_is_a_campaign_config_that_flies(dirs):
    cfg = Path(dirs["tmp"]) / "readme.toml"
    cfg.write_text(next(b for lang, b in BLOCKS if lang == "toml"))
    _ok(
        _hmw(
            [
                "campaign",
                "--runs",
                "2",
                "--seed",
                "7",
                "--config",
                str(cfg),
                "--duration",
                "2",
                "--workers",
                "1",
                "--out",
                "{tmp}/campaign-toml",
                "--quiet",
            ],
            dirs,
        ),
        "toml block",
    )


def test_the_synopsis_lists_only_options_the_commands_take():
    from tools import cli

    sub = next(a for a in cli.build_parser()._actions if isinstance(a, cli.argparse._SubParsersAction))
    synopsis = next(b for lang, b in BLOCKS if b.startswith("hmw run ["))
    command = None
    for line in synopsis.splitlines():
        for part in line.split(" / "):
            words = part.split("#")[0].split()
            if words[:1] == ["hmw"] and len(words) > 1 and not words[1].startswith("-"):
                command = words[1]
                assert command in sub.choices, command
            for opt in re.findall(r"--[a-z][a-z-]*", part.split("#")[0]):
                takes = (
                    {o for a in sub.choices[command]._actions for o in a.option_strings}
                    if command != "--help"
                    else {"--help"}
                )
                assert opt in takes or opt == "--help", (command, opt)


def test_the_timing_block_and_make_targets():
    block = next(b for lang, b in BLOCKS if "HMW_TIMING=strict" in b)
    assert "--timing=strict" in block
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "-m",
            "timing",
            "--timing=strict",
            "--collect-only",
            "-q",
            "tests/timing",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
    )
    assert r.returncode == 0 and "test_loop.py" in r.stdout, r.stdout[-2000:]
    dry = subprocess.run(["make", "-n", *[t for kind, t in COMMANDS.values() if kind == "make"]],
                         capture_output=True, text=True, cwd=ROOT, env={**ENV, "PYTHON": sys.executable})
    assert dry.returncode == 0, dry.stderr
    assert "hmw run --scenario 2 --mode lockstep" in dry.stdout  # `make run` is what the README says it is
    assert "hmw reproduce --scenario all" in dry.stdout and "pytest -q tests" in dry.stdout


@pytest.mark.skipif(not Path("/usr/bin/chromium").exists(), reason="needs Debian's chromium (make chromium)")
def test_the_browser_check_runs_as_documented(flight):
    dirs = flight
    argv = [
        a.format(**dirs) for a in COMMANDS["python -m tools.studies.browser_check DIR --screenshot FILE"][1]
    ]
    r = subprocess.run(
        [sys.executable, "-m", "tools.studies.browser_check", *argv],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=ENV,
        timeout=600,
    )
    _ok(r, "browser_check")
