"""Progress bars for long loops: off, on, or on and named (a sweep names each bar after its cell).

``progress`` arguments across ace_tasks take a :data:`Progress`: ``False`` (no bar), ``True``
(a bar), or a string, the bar's name prefix (e.g. ``"table1/eps-lsr__T50__seed0"``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from tqdm.auto import tqdm

Progress = bool | str


def bar(iterable: Iterable | None, name: str, progress: Progress, **kwargs: Any) -> tqdm:
    """A tqdm bar called ``name`` (after the label when ``progress`` is one), disabled when ``progress`` is falsy."""
    desc = f"{progress} {name}" if isinstance(progress, str) and progress else name
    return tqdm(iterable, desc=desc, disable=not progress, **kwargs)


def finish(b: tqdm) -> None:
    """Close a bar at 100 % even when its loop stopped early (early stopping is not a failure).
    The bar must be updated by hand: iterating a tqdm closes it when the loop breaks."""
    if b.total is not None and b.n < b.total:
        b.total = b.n
        b.refresh()
    b.close()
