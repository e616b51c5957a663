"""Working files a step resumes from (an MM's training checkpoint), kept where the step state
lives, so that a training interrupted on one host resumes on another.

A checkpoint is named by its step and inputs (``scratch/<kind>-<digest>``, like the step's key).
On the default folder store the working file *is* the stored object (``$ACE_HOME/scratch/``),
as before. On a shared store (``ACE_STORAGE_URL``) the working file is this host's copy: it is
fetched from the store when the step starts (a copy there is the latest: only the holder of
the step's lock writes it), sent back after every save, and removed from both once the step
has saved its result (its artifacts; the record is committed just after).
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any

from flows.keys import canonical, digest
from storage import NotFound, settings


class Checkpoint:
    """The resumable working file of one step call (see the module docstring)."""

    def __init__(self, kind: str, **inputs: Any):
        self.key = f"scratch/{kind}-{digest(canonical(inputs, kind), 32)}"
        self.path = settings.ace_home() / self.key
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._backend = settings.backend("state")
        if not self._backend.is_local:
            self._fetch()

    def _fetch(self) -> None:
        part = self.path.with_name(f".{self.path.name}.{os.getpid()}.part")
        try:
            self._backend.download(self.key, part)
        except NotFound:
            return
        else:
            os.replace(part, self.path)  # a reader never sees half a file
        finally:
            part.unlink(missing_ok=True)

    def saved(self, path: Path) -> None:
        """Called after each save of the working file: on a shared store, send it there."""
        if not self._backend.is_local:
            self._backend.write(self.key, Path(path).read_bytes())

    def discard(self) -> None:
        """The step's result is committed: the checkpoint is of no more use anywhere."""
        self.path.unlink(missing_ok=True)
        if not self._backend.is_local:
            with contextlib.suppress(NotFound):
                self._backend.delete(self.key)
