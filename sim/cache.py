"""A disk cache for what a simulator derives from its own code alone (folding v2's nominal states
and transition table: about a minute of one core, the same in every process).

An entry is a pickle named by what it is and a key: the SHA-256 of the source files of the modules
that compute it, of its arguments and of the numpy, shapely and GEOS versions, so an edit of that
code or an upgrade of those libraries computes it afresh. Entries are written atomically (a
temporary file, then a rename), so processes that compute one at the same time do not corrupt it.

Where: ``$ACE_SIM_CACHE`` (``off``: no disk cache, compute in every process), else
``$XDG_CACHE_HOME/ace-lsr/sim``, else ``~/.cache/ace-lsr/sim``: outside ``ACE_HOME``, since it
depends on the code and not on any run, and a test's fresh ``ACE_HOME`` can then share it.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pickle
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

T = TypeVar("T")


def cache_dir() -> Path | None:
    """The cache's folder, or None when ``ACE_SIM_CACHE=off``."""
    where = os.environ.get("ACE_SIM_CACHE")
    if where == "off":
        return None
    if where:
        return Path(where).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "ace-lsr" / "sim"


def source_key(modules: tuple[str, ...], *args: object) -> str:
    """A key from the named modules' source files, the arguments' reprs and the versions of the
    libraries the simulators compute with (numpy, shapely and its GEOS)."""
    import numpy
    import shapely

    h = hashlib.sha256(f"{numpy.__version__} {shapely.__version__} {shapely.geos_version_string}".encode())
    for name in modules:
        h.update(name.encode())
        spec = importlib.util.find_spec(name)
        if spec is None or spec.origin is None:
            raise ValueError(f"no source file for module {name!r}")
        h.update(Path(spec.origin).read_bytes())
    h.update(repr(args).encode())
    return h.hexdigest()[:24]


def stored(name: str, key: str, compute: Callable[[], T]) -> T:
    """The entry ``name``-``key`` from the disk cache, computed and stored if it is not there (or
    cannot be read)."""
    folder = cache_dir()
    if folder is None:
        return compute()
    path = folder / f"{name}-{key}.pkl"
    try:
        with path.open("rb") as f:
            return pickle.load(f)
    except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError):
        pass
    value = compute()
    tmp = None
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder, prefix=f".{name}-", delete=False) as out:
            tmp = Path(out.name)
            pickle.dump(value, out, protocol=pickle.HIGHEST_PROTOCOL)
        os.replace(tmp, path)
    except OSError:  # a read-only or full disk: computed, not stored
        if tmp is not None:
            tmp.unlink(missing_ok=True)
    return value
