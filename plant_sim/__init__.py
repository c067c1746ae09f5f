import link  # noqa: F401  (numba cache keyed by the sources: link.runtime.compile_cache)
