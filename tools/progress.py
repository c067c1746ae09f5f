"""Progress bars on long work, only where someone watches them.

A bar is drawn on standard error when it is a terminal and the command was not asked to be
quiet; written to a file or a pipe (a CI log, `hmw run ... 2>&1 | tee`), the bar would be a
line per redraw, so it is off there and the command's summary at the end is what is left.
"""

from __future__ import annotations

import sys

from tqdm import tqdm


def watched() -> bool:
    """True when standard error is a terminal: a bar drawn there is seen, not logged."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # closed or replaced by an object without a descriptor
        return False


def progress_bar(iterable=None, *, quiet: bool = False, **kw) -> tqdm:
    """tqdm with the house rule: disabled when quiet or when no terminal watches it."""
    return tqdm(iterable, disable=quiet or not watched(), **kw)
