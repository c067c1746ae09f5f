"""The rules of who imports whom (docs/architecture.md), checked on the sources."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("flightsw", "plant_sim", "link", "tools")


def _modules() -> dict[str, Path]:
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = f
    return mods


def _imports(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Every project module each module imports, at module level or inside a function."""
    graph = {}
    for name, f in mods.items():
        pkg = name if f.name == "__init__.py" else name.rpartition(".")[0]
        deps = set()
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(
                        pkg.split(".")[: len(pkg.split(".")) - node.level + 1] + ([base] if base else [])
                    )
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in mods and t != name}
        graph[name] = deps
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, n = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10_000)
    for v in graph:
        if v not in index:
            visit(v)
    return out


def _is_package_init_edge(a: str, b: str) -> bool:
    return b in ("flightsw", "plant_sim", "link", "tools") or a in ("flightsw", "plant_sim", "link", "tools")


def test_no_import_cycle():
    graph = _imports(_modules())
    assert graph["flightsw.app"] and graph["tools.cli"], "the import graph was not read"
    # a package's __init__ (numba's cache set-up) is imported by everything below it: not a cycle of code
    pruned = {a: {b for b in deps if not _is_package_init_edge(a, b)} for a, deps in graph.items()}
    assert _cycles(pruned) == []


def test_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_nodes_share_only_link():
    graph = _imports(_modules())
    for name, deps in graph.items():
        top = name.split(".")[0]
        tops = {d.split(".")[0] for d in deps}
        if top == "flightsw":
            assert not tops & {"plant_sim", "tools"}, (name, deps)
        elif top == "plant_sim":
            assert not tops & {"flightsw", "tools"}, (name, deps)
        elif top == "link":
            assert tops <= {"link"}, (name, deps)


def test_node_modules_are_wiring_sized():
    """A node's module is its wiring and its rate groups: under 400 lines as the formatter
    lays them out (one statement a line, no packing), the rest lives in link.runtime."""
    for f in ("flightsw/app.py", "plant_sim/app.py"):
        n = len((ROOT / f).read_text().splitlines())
        assert n < 400, f"{f}: {n} lines"


MAX_FUNCTION_LINES = 80


def _long_functions(paths, root: Path = ROOT) -> list[str]:
    """Every function or method of the given files longer than MAX_FUNCTION_LINES, from its
    ``def`` line to its last line (docstring and comments included, decorators not)."""
    long = []
    for f in paths:
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_FUNCTION_LINES:
                    long.append(f"{f.relative_to(root)}:{node.lineno} {node.name}: {n} lines")
    return long


def test_no_function_is_over_80_lines():
    """No function anywhere in the project (the packages and the tests) is over 80 lines: a
    long one is split into named parts (the law's step and the planner's solve too)."""
    files = [f for d in (*PACKAGES, "tests") for f in (ROOT / d).rglob("*.py")]
    assert len(files) > 100, len(files)
    assert _long_functions(files) == []


def test_the_function_length_rule_finds_a_long_function(tmp_path):
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    f = tmp_path / "long.py"
    f.write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}")
    assert _long_functions([f], tmp_path) == ["long.py:5 long: 81 lines"]


def test_tools_has_floors():
    """tools/ keeps the command at its top and the rest in subpackages: the product composed
    (system), analyses of flights (analysis), studies and benchmarks (studies)."""
    top = sorted(p.name for p in (ROOT / "tools").glob("*.py"))
    assert len(top) <= 12, top
    assert {p.name for p in (ROOT / "tools").iterdir() if (p / "__init__.py").is_file()} >= {
        "system", "analysis", "studies"}


def test_the_control_process_never_loads_pymavlink():
    code = ("import sys, flightsw.app, flightsw.settings, link.runtime.node; "
            "assert 'flightsw.app' in sys.modules; print(sorted(m for m in sys.modules if 'mavlink' in m))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout


def test_sensor_health_bits_are_mavlinks():
    from flightsw import schema
    from flightsw.telemetry import mavlink

    assert schema.SENSOR_3D_GYRO == mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert schema.SENSOR_DIFFERENTIAL_PRESSURE == mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    assert schema.SENSOR_MOTOR_OUTPUTS == mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS


def test_the_code_is_clean_under_the_linter():
    """ruff, configured in pyproject.toml (pyflakes, pycodestyle at 110 characters, isort,
    bugbear), finds nothing: `make test` runs it through this test."""
    ruff = Path(sys.executable).with_name("ruff")
    res = subprocess.run([str(ruff), "check", "--no-cache", "--output-format", "concise", str(ROOT)],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stdout + res.stderr


def test_wire_never_reaches_up_into_the_runtime():
    """link.wire (frames, codecs, buses) knows nothing of the runtime that uses it."""
    graph = _imports(_modules())
    for name, deps in graph.items():
        if name == "link.wire" or name.startswith("link.wire."):
            assert not {d for d in deps if d == "link.runtime" or d.startswith("link.runtime.")}, (name, deps)


def test_every_exception_of_the_project_is_in_link_errors():
    """One exception hierarchy (link/errors.py): no module of link defines its own."""
    for name, f in _modules().items():
        if not name.startswith("link") or name == "link.errors":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ClassDef):
                bases = {ast.unparse(b) for b in node.bases}
                assert not bases & {"Exception", "HmwError", "ValueError", "RuntimeError", "OSError"}, (
                    name, node.name)


def test_only_the_jit_module_imports_numba():
    for name, f in _modules().items():
        if name == "link.runtime.jit":
            continue
        for node in ast.walk(ast.parse(f.read_text())):
            mods = ([a.name for a in node.names] if isinstance(node, ast.Import)
                    else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(m == "numba" or m.startswith("numba.") for m in mods), name


def test_importing_the_packages_has_no_side_effect():
    """Importing link, flightsw, plant_sim or tools neither imports numba nor points its cache
    anywhere; the first compiled function does (link.runtime.jit)."""
    code = ("import os, sys; import link, flightsw, plant_sim, tools; "
            "print('numba' in sys.modules, 'NUMBA_CACHE_DIR' in os.environ)")
    env = {k: v for k, v in __import__("os").environ.items() if k != "NUMBA_CACHE_DIR"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr


def test_log_columns_come_only_from_schema_modules():
    """A log's channels and column numbers (the flight log's L_*, the FSW log's F_*, the truth
    log's TR_*) are imported from a schema module, never from the code that writes them."""
    import re

    column = re.compile(r"^(L|F|TR)_[A-Z0-9_]+$|^(LOG|FSW|TRUTH)_CHANNELS$|^N_(LOG|FSW|TRUTH)$")
    for name, f in _modules().items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[-1] != "schema":
                bad = [a.name for a in node.names if column.match(a.name)]
                assert not bad, (name, node.module, bad)
