"""numba's on-disk cache, keyed by the project's sources.

numba invalidates a cached function when its own source file changes, not when a compiled
function it calls from another module does: ``tools.system.closed_loop.simulate`` compiles
``flightsw.laws.control_step`` into itself, and after an edit of laws.py alone it would load
the old law from its cache, silently. So the cache folder is named by a hash of every module
of the project's four packages: any change to a source starts a fresh cache. Called by
link.runtime.jit before the first compiled function of a process; a
``NUMBA_CACHE_DIR`` set by the user wins. The three newest folders are kept.
"""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("flightsw", "plant_sim", "link", "tools")
KEEP = 3


def sources_digest() -> str:
    h = hashlib.sha1()
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            h.update(f.relative_to(ROOT).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:16]


def configure() -> None:
    if "NUMBA_CACHE_DIR" in os.environ:
        return
    base = ROOT / ".numba-cache"
    here = base / sources_digest()
    os.environ["NUMBA_CACHE_DIR"] = str(here)
    try:
        here.mkdir(parents=True, exist_ok=True)
        old = sorted((p for p in base.iterdir() if p != here and p.is_dir()),
                     key=lambda p: p.stat().st_mtime, reverse=True)
        for p in old[KEEP - 1:]:
            shutil.rmtree(p, ignore_errors=True)
    except OSError:
        pass          # a read-only install: numba falls back to its own locations
