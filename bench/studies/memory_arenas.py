"""Where a sweep's resident memory goes: run a sweep in this process and, whenever the number of
anonymous mappings of one size rises, say for each of them whether a live numpy array or torch
tensor has its data inside it (issue 36's memory finding, docs/performance.md section 8).

A mapping that holds no live array or tensor is memory the C allocator keeps (glibc's per-thread
arenas), not memory the program holds. The default size, 30 000 kB, is that of 2500 images of
64 x 64 x 3 bytes (a holdout, or a T_50 training set): such an array's data begins a page before a
mapping of that size, which holds the rest of it (likely numpy's huge-page advice splitting its
pages off), and mappings of that size remain after the arrays are freed; so a buffer counts as in
a mapping when their address ranges overlap.

    ACE_HOME=/tmp/probe python bench/studies/memory_arenas.py studies/memory_trim
    ACE_HOME=/tmp/probe python bench/studies/memory_arenas.py studies/memory_trim --kb 15000 --every 5
"""

from __future__ import annotations

import argparse
import gc
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


def mappings(kb: int) -> list[tuple[int, int, str]]:
    """(start, end, name) of this process's mappings of exactly ``kb`` kB."""
    found, current = [], None
    with open("/proc/self/smaps") as f:
        for line in f:
            parts = line.split()
            if "-" in parts[0] and not parts[0].endswith(":"):
                start, end = parts[0].split("-")
                current = (int(start, 16), int(end, 16), parts[5] if len(parts) > 5 else "anonymous")
            elif parts[0] == "Size:" and parts[1] == str(kb) and current:
                found.append(current)
    return found


def live_buffers() -> tuple[list, list]:
    """Every numpy array (and its base) reachable from a tracked object, and every torch tensor,
    of over 1 MB."""
    import numpy as np
    import torch

    gc.collect()
    arrays: dict[int, np.ndarray] = {}
    tensors = []
    for obj in gc.get_objects():
        if isinstance(obj, torch.Tensor) and obj.numel() * obj.element_size() > 1_000_000:
            tensors.append(obj)
        for ref in gc.get_referents(obj):
            if isinstance(ref, np.ndarray) and ref.nbytes > 1_000_000:
                arrays[id(ref)] = ref
                if isinstance(ref.base, np.ndarray):
                    arrays[id(ref.base)] = ref.base
    return list(arrays.values()), tensors


def _overlaps(pointer: int, nbytes: int, start: int, end: int) -> bool:
    return pointer < end and pointer + nbytes > start


def report(kb: int, label: str) -> None:
    arrays, tensors = live_buffers()
    for start, end, name in mappings(kb):
        held = [f"array {a.shape} {a.dtype}" for a in arrays
                if _overlaps(a.__array_interface__["data"][0], a.nbytes, start, end)]
        held += [f"tensor {tuple(t.shape)}" for t in tensors
                 if _overlaps(t.data_ptr(), t.numel() * t.element_size(), start, end)]
        print(f"{label} {start:x} {name}: {', '.join(held) or 'nothing live (kept by the allocator)'}",
              file=sys.stderr, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("sweep", help="a sweep name or YAML file, as for ace run")
    parser.add_argument("--kb", type=int, default=30000, help="the mapping size to follow, in kB")
    parser.add_argument("--every", type=float, default=10.0, help="seconds between samples")
    args = parser.parse_args()

    def sample() -> None:
        shown = 0
        while True:
            time.sleep(args.every)
            count = len(mappings(args.kb))
            rss = int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**30
            print(f"memory: {rss:.2f} GiB resident, {count} mappings of {args.kb} kB", file=sys.stderr, flush=True)
            if count > shown:
                report(args.kb, "  mapping")
            shown = count

    threading.Thread(target=sample, daemon=True).start()
    from ops.cli import main as ace

    sys.argv = ["ace", "run", args.sweep]
    try:
        ace()
    finally:
        report(args.kb, "at the end: mapping")


if __name__ == "__main__":
    main()
