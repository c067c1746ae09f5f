"""The interface both nodes share. Importing it first points numba's cache at a folder keyed
by the project's sources (``link.runtime.compile_cache``)."""

from link.runtime.compile_cache import configure as _configure_compile_cache

_configure_compile_cache()
