"""`hmw fuzz`: coverage-guided fuzzing of everything the software reads from outside.

Each target runs under atheris (libFuzzer for Python) in its own process, with the
project's own modules instrumented for coverage (``link``, ``flightsw``), so the fuzzer
keeps the inputs that reach new branches and mutates those. A target's contract is
the one of docs/reliability.md: bad input is refused with the project's own error
(HmwError, ParameterError, DataFileError: a message naming the field) or counted;
anything else raised is a crash, and libFuzzer stops and writes the input that caused
it to ``DIR/TARGET/crash-*``.

Targets, what each reads, and the contract it checks:
- frames: CAN frames (random ids, lengths, payloads, flags) fed to both nodes' frame tables
  and the hub's log clock. Never raises; every frame counted once (valid, repeat, unknown or
  invalid by reason); a valid frame's values finite and in the DBC range.
- mavlink: MAVLink datagrams (PARAM_SET / PARAM_REQUEST_READ / PARAM_REQUEST_LIST packets
  with fuzzed fields, then byte flips, truncation or pure garbage) into the telemetry
  process's receiver; PARAM_SET reaches the FSW's parameter checks. Never raises; a refused
  PARAM_SET is a ParameterError.
- files: vehicle and scenario TOML files, the shipped ones mutated, or any bytes.
  DataFileError naming the field, or a valid model.
- faults: `--inject` specs. A Fault, or HmwError saying what was expected.

The corpus of each target is kept in ``DIR/TARGET/corpus`` (runs/fuzz by default), so a
second run starts where the first stopped.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

TARGETS = ("frames", "mavlink", "files", "faults")
DEFAULT_DIR = Path("runs/fuzz")


# --- the targets (run in the fuzzing process) ---------------------------------------------

def _frames_target():
    import atheris
    import can

    from link.wire.codec import DECODE_ERRORS, all_codecs
    from link.wire.hub import SimClock
    from link.wire.transport import RxTable

    ids = sorted(all_codecs())
    fsw_names = ["PLANT_AIR_DATA", "PLANT_INERTIAL", "PLANT_ACTUATORS", "SIM_TICK", "PLANT_STATUS"]
    plant_names = ["FSW_ELEVATOR_CMD", "FSW_MORPH_CMD", "FSW_STATUS"]

    def one_input(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        tables = (RxTable(fsw_names), RxTable(plant_names))
        clock = SimClock(1000.0, fdp.ConsumeIntInRange(0, 1 << 20))
        n = 0
        while fdp.remaining_bytes() > 0 and n < 64:
            fid = (
                ids[fdp.ConsumeIntInRange(0, len(ids) - 1)]
                if fdp.ConsumeBool()
                else fdp.ConsumeIntInRange(0, 0x7FF)
            )
            payload = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 8))
            msg = can.Message(
                arbitration_id=fid,
                data=payload,
                is_extended_id=fdp.ConsumeBool() and fdp.ConsumeBool(),
                is_remote_frame=fdp.ConsumeProbability() < 0.05,
                check=False,
            )
            for table in tables:
                f = table.feed(msg)
                if f is not None:
                    for sig, v in zip(f.codec.signals, f.values):
                        if not math.isfinite(v):
                            raise AssertionError(f"{f.codec.name}.{sig}: decoded {v}")
            t = clock.stamp(msg)
            if not (math.isfinite(t) and t >= 0.0):
                raise AssertionError(f"log stamp {t}")
            n += 1
        for table in tables:
            c = table.counts()
            used = c["unknown"] + sum(c["invalid"].values()) + sum(c["per_frame"].values()) + c["repeats"]
            if c["rx"] != n or used != n:
                raise AssertionError(f"{n} frames, {c['rx']} counted, {used} accounted for: {c}")
            if set(c["invalid"]) != set(DECODE_ERRORS.values()):
                raise AssertionError(f"reasons {c['invalid']}")

    return one_input


def _mavlink_target():
    import os

    os.environ.setdefault("MAVLINK20", "1")
    import atheris

    from flightsw.params import PARAMS, ParameterSet
    from flightsw.telemetry import Telemetry
    from link.errors import ParameterError

    names = [p.name.encode() for p in PARAMS]

    class Node:                          # the FSW's side of the PARAM protocol, with its real checks
        params = {p.name: p.default for p in PARAMS}
        checks = ParameterSet.for_variant("fixed-time")

        def new_acks(self):
            return ()

        def new_events(self):
            return ()

        def request_param_set(self, index, name, value):
            try:
                self.checks.set(name, value)
            except ParameterError:
                pass

    tm = Telemetry(Node(), "udpout:127.0.0.1:9", None, 1000.0)
    mav = tm.mav

    def one_input(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        kind = fdp.ConsumeIntInRange(0, 4)
        pid = names[fdp.ConsumeIntInRange(0, len(names) - 1)] if fdp.ConsumeBool() else fdp.ConsumeBytes(16)
        if kind == 0:
            msg = mav.param_set_encode(fdp.ConsumeIntInRange(0, 255), fdp.ConsumeIntInRange(0, 255), pid,
                                       fdp.ConsumeFloat(), fdp.ConsumeIntInRange(0, 255))
        elif kind == 1:
            msg = mav.param_request_read_encode(1, 1, pid, fdp.ConsumeIntInRange(-32768, 32767))
        elif kind == 2:
            msg = mav.param_request_list_encode(fdp.ConsumeIntInRange(0, 255), fdp.ConsumeIntInRange(0, 255))
        else:
            msg = None
        try:
            blob = bytearray(msg.pack(mav)) if msg is not None else bytearray()
        except Exception:               # noqa: BLE001 - a field pymavlink itself cannot pack: not our input
            return
        for _ in range(fdp.ConsumeIntInRange(0, 3)):          # flips
            if blob:
                i = fdp.ConsumeIntInRange(0, len(blob) - 1)
                blob[i] ^= fdp.ConsumeIntInRange(1, 255)
        if fdp.ConsumeBool() and blob:                         # truncation
            blob = blob[:fdp.ConsumeIntInRange(0, len(blob))]
        blob += fdp.ConsumeBytes(fdp.remaining_bytes())        # and whatever is left, as garbage
        tm._receive(bytes(blob), ("127.0.0.1", 5555))
        tm.queue.clear()

    return one_input


def _files_target():
    import atheris

    from link.errors import DataFileError
    from link.model.scenarios import DEFAULT_SCENARIO_FILE, load_scenarios
    from link.model.vehicle import DEFAULT_VEHICLE_FILE, load_vehicle

    seeds = (DEFAULT_VEHICLE_FILE.read_bytes(), DEFAULT_SCENARIO_FILE.read_bytes())
    tmp = Path(tempfile.mkdtemp(prefix="hmw-fuzz-"))

    def one_input(data: bytes) -> None:
        fdp = atheris.FuzzedDataProvider(data)
        which = fdp.ConsumeIntInRange(0, 1)
        if fdp.ConsumeBool():            # the shipped file, one line changed
            lines = seeds[which].splitlines(keepends=True)
            i = fdp.ConsumeIntInRange(0, len(lines) - 1)
            lines[i] = fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 80)) + b"\n"
            text = b"".join(lines)
        else:
            text = fdp.ConsumeBytes(fdp.remaining_bytes())
        path = tmp / ("vehicle.toml" if which == 0 else "scenarios.toml")
        path.write_bytes(text)
        try:
            (load_vehicle if which == 0 else load_scenarios)(path)
        except DataFileError:
            pass

    return one_input


def _faults_target():
    from link.errors import HmwError
    from link.runtime.faults import parse_fault

    def one_input(data: bytes) -> None:
        text = data.decode("utf-8", errors="replace")
        try:
            f = parse_fault(text)
        except HmwError:
            return
        if not (math.isfinite(f.t_s) and f.t_s >= 0.0):
            raise AssertionError(f"{text!r}: time {f.t_s}")
        if f.value is not None and not math.isfinite(f.value):
            raise AssertionError(f"{text!r}: value {f.value}")

    return one_input


# Whose branches count as coverage, per target: the project's code (and the codecs it
# generates from the DBC), and the library code that parses the same input.
_PROJECT = ("/link/", "/flightsw/", "<codec ")
_COVERED = {"frames": _PROJECT, "mavlink": (*_PROJECT, "/pymavlink/"),
            "files": (*_PROJECT, "/tomllib/"), "faults": _PROJECT}


def _instrument(patterns: tuple[str, ...]) -> int:
    """atheris.instrument_all restricted to the functions whose file matches: the project's
    modules load through the editable install's finder, which atheris's import hook does
    not see, and instrumenting every loaded function (numpy included) takes 20 s."""
    import gc
    import types

    import atheris

    n = 0
    for obj in gc.get_objects():
        if isinstance(obj, types.FunctionType) and any(p in obj.__code__.co_filename for p in patterns):
            try:
                atheris.instrument_func(obj)
                n += 1
            except Exception:           # noqa: BLE001 - a function atheris cannot patch stays as it is
                pass
    return n


def _seed_corpus(target: str, corpus: Path) -> None:
    """A first corpus of valid inputs, so mutation starts from input that parses."""
    if not corpus.is_dir() or any(corpus.iterdir()):
        return
    seeds: list[bytes] = []
    if target == "faults":
        from link.runtime.faults import FAULTS

        value = {"drop": "=5%", "corrupt": "=5%", "noise": "=0.01", "slow_tick": "=3ms"}
        seeds = [f"{t}:{k}{value.get(k, '')}@2s".encode() for t, k in FAULTS]
    elif target == "files":
        from link.model.scenarios import DEFAULT_SCENARIO_FILE
        from link.model.vehicle import DEFAULT_VEHICLE_FILE

        seeds = [
            b"\x01" + DEFAULT_VEHICLE_FILE.read_bytes()[:400],
            b"\x00\x01" + DEFAULT_SCENARIO_FILE.read_bytes()[:400],
        ]
    elif target == "frames":
        import random

        from link.wire.codec import all_codecs
        rng = random.Random(1)
        for c in all_codecs().values():
            data = bytearray(c.length)
            c.encode([0.0] * len(c.signals), rng.randrange(16), data)
            seeds.append(bytes([0, 0, 0, 1, c.length]) + bytes(data) + bytes(data))
    for i, blob in enumerate(seeds):
        (corpus / f"seed-{i:02d}").write_bytes(blob)


_MAKERS = {
    "frames": _frames_target,
    "mavlink": _mavlink_target,
    "files": _files_target,
    "faults": _faults_target,
}


def _fuzz_main(argv: list[str]) -> None:
    """python -m tools.studies.fuzz TARGET [libFuzzer flags] CORPUS"""
    import atheris

    target = argv[1]
    one_input = _MAKERS[target]()
    _instrument(_COVERED[target])
    _seed_corpus(target, Path(argv[-1]))
    atheris.Setup([argv[0], *argv[2:]], one_input)
    atheris.Fuzz()


# --- the driver (`hmw fuzz`) ----------------------------------------------------------------

_DONE = re.compile(r"#(\d+)\s+DONE\s+cov: (\d+) ft: (\d+) corp: (\d+)")
_STAT = re.compile(r"stat::(\w+):\s+(\d+)")


def fuzz_target(target: str, out: Path, runs: int, seconds: float, seed: int = 1) -> dict:
    """Fuzz one target in its own process; its figures from libFuzzer's final report."""
    corpus = out / target / "corpus"
    corpus.mkdir(parents=True, exist_ok=True)
    crash_dir = out / target
    before = {p.name for p in crash_dir.glob("crash-*")}
    cmd = [sys.executable, "-m", "tools.studies.fuzz", target, f"-runs={runs}", f"-seed={seed}",
           f"-max_total_time={max(1, math.ceil(seconds))}", "-print_final_stats=1", "-max_len=512",
           f"-artifact_prefix={crash_dir}/", str(corpus)]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 600)
    wall = time.monotonic() - t0
    log = proc.stdout + proc.stderr
    (out / target / "fuzz.log").write_text(log)
    stats = {k: int(v) for k, v in _STAT.findall(log)}
    done = _DONE.findall(log)
    crashes = sorted({p.name for p in crash_dir.glob("crash-*")} - before)
    return {"target": target, "execs": stats.get("number_of_executed_units", int(done[-1][0]) if done else 0),
            "execs_per_s": round(stats.get("number_of_executed_units", 0) / wall) if wall > 0 else 0,
            "coverage": int(done[-1][1]) if done else None, "features": int(done[-1][2]) if done else None,
            "corpus": int(done[-1][3]) if done else len(list(corpus.iterdir())),
            "crashes": len(crashes) + (1 if proc.returncode != 0 and not crashes else 0),
            "crash_files": [str(crash_dir / c) for c in crashes], "exit_code": proc.returncode,
            "wall_s": round(wall, 1), "log": str(out / target / "fuzz.log")}


def run_fuzz(targets: list[str], out: Path, runs: int, seconds: float, quiet: bool = False) -> list[dict]:
    from tools.progress import progress_bar

    rows = []
    for target in progress_bar(targets, desc="fuzz", unit="target", quiet=quiet, leave=False):
        rows.append(fuzz_target(target, out, runs, seconds))
    return rows


def print_table(rows: list[dict]) -> None:
    head = ("target", "execs", "execs/s (wall)", "coverage", "corpus", "crashes", "wall s")
    table = [(r["target"], str(r["execs"]), str(r["execs_per_s"]), str(r["coverage"]), str(r["corpus"]),
              str(r["crashes"]), f"{r['wall_s']:.0f}") for r in rows]
    widths = [max(len(h), *(len(t[i]) for t in table)) for i, h in enumerate(head)]
    print("  ".join(h.rjust(w) for h, w in zip(head, widths)))
    for t in table:
        print("  ".join(c.rjust(w) for c, w in zip(t, widths)))
    for r in rows:
        for c in r["crash_files"]:
            print(f"crash: {r['target']}: {c} (reproduce: python -m tools.studies.fuzz {r['target']} {c})")


if __name__ == "__main__":
    _fuzz_main(sys.argv)
