"""numba's ``njit``, the project's one door to numba.

The first compiled function of a process points numba's on-disk cache at the folder keyed
by the project's sources (link.runtime.compile_cache) before numba is imported; importing
a package of the project does nothing of the kind. A module that compiles writes
``from link.runtime.jit import njit`` where it would write ``from numba import njit``
(tests/test_architecture.py checks that no other module imports numba).
"""

from __future__ import annotations

import sys

from link.runtime.compile_cache import configure

_configured = False


def njit(*args, **kwargs):
    """``numba.njit``, same arguments, after the cache is configured (once per process)."""
    global _configured
    if not _configured:
        configure()
        _configured = True
        if "numba" in sys.modules:  # imported before (a test, a library): read the folder again
            from numba.core.config import reload_config

            reload_config()
    from numba import njit as numba_njit

    return numba_njit(*args, **kwargs)
