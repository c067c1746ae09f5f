import link  # noqa: F401  (numba cache keyed by the sources: link.compile_cache)
