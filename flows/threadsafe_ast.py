"""One thread at a time in ``ast.parse``: a workaround for a CPython bug.

CPython (3.11 here) keeps the counter that guards the AST builder's recursion per interpreter,
not per thread, so two threads building syntax trees at once can fail with ``SystemError: AST
constructor recursion depth mismatch`` (python/cpython#106905). A sweep's cells are threads,
and numpy parses the header of every ``.npy`` it loads with ``ast.literal_eval`` (which calls
``ast.parse``), as the cache keys' code hashing does: CI's test of two cells at once failed on it
once. :func:`install` puts ``ast.parse`` under a process-wide lock (re-entrant), for everything
in the process, libraries included; parsing is a small part of a step's time.
"""

from __future__ import annotations

import ast
import functools
import threading

_LOCK = threading.RLock()


def install() -> None:
    """Guard ``ast.parse`` (idempotent)."""
    if getattr(ast.parse, "_ace_guarded", False):
        return
    unguarded = ast.parse

    @functools.wraps(unguarded)
    def parse(*args, **kwargs):
        with _LOCK:
            return unguarded(*args, **kwargs)

    parse._ace_guarded = True  # type: ignore[attr-defined]
    ast.parse = parse  # type: ignore[assignment]
