"""How torch computes here: thread counts, seeded initialisation, byte-stable files.

Determinism by construction (the same config and seed give the same floats, whatever else
runs in the process):

- No model step touches torch's process-global generator. Two sweep cells run as threads
  of one process; seeding the global generator inside ``fork_rng`` in both lets their
  draws interleave. Every random draw (initial weights, batch order, the VAE's sampling
  noise, dropout) comes from a ``torch.Generator`` the step owns (:func:`init_parameters`,
  :class:`SeededDropout`).
- The float results of convolutions and matrix products depend on the number of intra-op
  threads (measured: 3 training steps of the default VAE give different weights with 1 and
  2 threads). The thread count is therefore a config value (``compute.threads``), set for
  each model step with :func:`torch_threads`, never taken from the machine.
- ``torch.save`` names the records inside its zip archive after the file it writes, so the
  same weights saved under two temporary names differ in bytes (and in content hash).
  :func:`save_bytes` serialises to memory (a fixed archive name), so equal weights give
  equal bytes and equal hashes.
- Checkpoints are written to a temporary file, fsynced and renamed (:func:`save_atomic`);
  one that does not load is discarded with a warning naming it (:func:`load_checkpoint`).

Precision (``compute.precision``): ``fp32``, or ``bf16`` mixed precision: the convolutions and
matrix products of the MM and SM run under ``torch.autocast`` in bfloat16 on a channels-last
model, while the weights, the optimiser, the latent heads (mu, log-variance), the sampling
noise, the losses and their sums, and the d_m gap statistics stay float32. ``auto`` is bf16 where
the hardware has native bf16 units (a CUDA GPU that supports it; a CPU with the ``amx_bf16`` or
``avx512_bf16`` flags) and fp32 elsewhere; flows resolve it before any key is computed
(:func:`resolve_precision`), so a cache key or MLflow param never says ``auto``. Inference
(encoding the latents written to the store, SM embeddings) is always float32.

Tiny models (the LPM, batch-of-one encoding while exploring) run many small operations;
with more than one thread each pays a synchronisation cost (measured on the 2-core
machine while another training ran: 60 LPM epochs took 40.7 s with 2 threads and 0.53 s
with 1), so they always use one thread.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn

log = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16")


def cpu_has_native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether this CPU has bf16 units (Linux ``/proc/cpuinfo`` flags ``amx_bf16`` or
    ``avx512_bf16``). oneDNN runs bf16 on other x86 CPUs too, emulated and slower than fp32."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.partition(":")[2].split())
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def resolve_precision(precision: str, dev: torch.device | None = None) -> str:
    """``fp32`` or ``bf16`` for a configured precision on device ``dev`` (default: the one the
    models use). ``auto`` is bf16 where the hardware has native bf16, else fp32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if precision != "auto":
        return precision
    dev = dev or torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if dev.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if cpu_has_native_bf16() else "fp32"


def autocast(precision: str, dev: torch.device):
    """The mixed-precision context of a model's forward pass (a no-op for fp32).

    Autocast's cache of bf16 weight copies is off: it is emptied only when the outermost
    autocast block of the *process* exits, so with two cells training in two threads it was
    never emptied and a thread went on using bf16 copies of weights its optimiser had since
    changed (measured: two concurrent bf16 trainings gave other weights than the same two
    run one after the other; without the cache they give the same, and a single training
    gives the same floats either way, since the cast is deterministic)."""
    if precision == "bf16":
        return torch.autocast(dev.type, dtype=torch.bfloat16, cache_enabled=False)
    if precision != "fp32":
        raise ValueError(f"autocast needs a resolved precision (fp32 or bf16), got {precision!r}")
    return contextlib.nullcontext()


def full_precision(dev: torch.device):
    """Inside :func:`autocast`, run a block in float32 (cast its inputs with ``.float()``)."""
    return torch.autocast(dev.type, enabled=False)


def memory_format(precision: str, channels_last: bool = False) -> torch.memory_format:
    """Channels-last for bf16 (oneDNN's fast layout for bf16 convolutions) and for fp32 when
    ``channels_last`` (``compute.channels_last``: oneDNN's transposed convolutions and batch
    norms are faster in it on CPU, with other floats); otherwise the default layout, whose
    floats are exactly those of a plain model."""
    return torch.channels_last if precision == "bf16" or channels_last else torch.contiguous_format


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """Run the block with ``n`` intra-op threads (of this thread), then restore the previous count."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


_INIT_LAYERS = (nn.Linear, nn.Conv1d, nn.Conv2d, nn.ConvTranspose1d, nn.ConvTranspose2d)


@torch.no_grad()
def init_parameters(model: nn.Module, gen: torch.Generator) -> nn.Module:
    """Re-initialise ``model``'s layers as torch's defaults do, drawing from ``gen`` only.

    Same draws in the same order as the layers' own ``reset_parameters`` (Kaiming-uniform
    weight with a = sqrt(5), then a uniform bias in +-1/sqrt(fan_in)), in registration
    order, which is construction order for the models here; normalisation layers start at
    ones and zeros and draw nothing. So a model built under ``torch.manual_seed(s)`` and one
    initialised here from ``torch.Generator().manual_seed(s)`` have the same weights.
    """
    for m in model.modules():
        if isinstance(m, _INIT_LAYERS):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=gen)
            if m.bias is not None:
                fan_in, _ = nn.init._calculate_fan_in_and_fan_out(m.weight)
                bound = 1 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                nn.init.uniform_(m.bias, -bound, bound, generator=gen)
        elif isinstance(m, nn.Dropout) and m.p > 0:
            raise TypeError("nn.Dropout draws from the global generator; use ace_tasks.compute.SeededDropout")
    return model


class SeededDropout(nn.Module):
    """Dropout whose mask comes from a generator the owner sets (``self.gen``), not the global one."""

    def __init__(self, p: float):
        super().__init__()
        self.p = p
        self.gen: torch.Generator | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0:
            return x
        if self.gen is None:
            raise RuntimeError("SeededDropout in training mode needs a generator (set .gen)")
        keep = torch.rand(x.shape, generator=self.gen).to(x.device) >= self.p
        return x * keep / (1 - self.p)


def set_generator(model: nn.Module, gen: torch.Generator | None) -> None:
    """Give every :class:`SeededDropout` of ``model`` the generator ``gen``."""
    for m in model.modules():
        if isinstance(m, SeededDropout):
            m.gen = gen


def save_bytes(obj: Any) -> bytes:
    """``torch.save`` into memory: the same object gives the same bytes (see the module docstring)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a kill or crash at any instant leaves the old content or
    the new, never a part: a temporary file in the same folder, fsynced, renamed, folder fsynced."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.{threading.get_ident()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to ``path`` through a temporary file, fsynced, then renamed."""
    write_atomic(path, save_bytes(obj))


def load_checkpoint(path: Path | None, required: tuple[str, ...], map_location: Any = "cpu") -> dict | None:
    """The checkpoint (a dict with the ``required`` keys) at ``path``, or None when there is none
    or it does not load or lacks a key (then it is deleted, with a warning naming it, and the
    work it held is redone: a checkpoint only saves time)."""
    if path is None or not Path(path).exists():
        return None
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
        missing = [k for k in required if k not in state]
        if missing:
            raise KeyError(f"missing {', '.join(missing)} (written by another version?)")
        return state
    except Exception as err:  # noqa: BLE001 - any unreadable checkpoint is discarded, never fatal
        log.warning("checkpoint %s does not load (%s: %s); discarding it and starting over", path,
                    type(err).__name__, err)
        Path(path).unlink(missing_ok=True)
        return None
