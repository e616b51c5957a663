"""Training data of the LSR (paper Sec. III): the pair set T_100, the holdout, subsamples, as
containers and files. Rendering them is :mod:`ace_tasks.generation` (this module knows no
simulator, so the steps that only read data do not have the simulators' code in their keys).

- T_100: ``n_pairs`` tuples (O_1, O_2, rho): :class:`PairDataset`.
- Holdout: single observations for planning evaluation: :class:`Holdout`.
- Subsamples T_80 ... T_30 (paper Sec. V-A): prefixes of one seeded permutation of the
  pair indices, so they are nested (T_30 is inside T_40 ... inside T_100) and identical
  for every method and MM seed. They are index arrays, never copies of the images.

True states and action ids are stored for scoring only.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class PairDataset:
    """Pairs (O_1, O_2, rho) with ground truth. Arrays share the first axis N.

    Attributes:
        img1, img2: (N, H, W, 3) uint8 observations.
        is_action: (N,) bool, the paper's a.
        action: (N, 4) int8 (pick_col, pick_level, place_col, place_level); -1 for similar pairs.
        action_id: (N,) int16 in 0-47; -1 for similar pairs.
        state1, state2: (N,) int16 canonical state indices (ground truth, scoring only).
        grid1, grid2: (N, 3, 3) int8 [pair, column, level from the ground] = box id or -1.
    """

    img1: np.ndarray
    img2: np.ndarray
    is_action: np.ndarray
    action: np.ndarray
    action_id: np.ndarray
    state1: np.ndarray
    state2: np.ndarray
    grid1: np.ndarray
    grid2: np.ndarray

    def __len__(self) -> int:
        return len(self.is_action)

    def subset(self, idx: np.ndarray) -> PairDataset:
        return PairDataset(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def concat(parts: list[PairDataset]) -> PairDataset:
    """One dataset of the pairs of ``parts``, in order (e.g. T_o + augmented + explored pairs)."""
    return PairDataset(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(PairDataset)})


def similar_pairs_from_points(pairs: PairDataset, point_pairs: np.ndarray) -> PairDataset:
    """New similar pairs (O_i, O_j, a = 0) between points of ``pairs`` (point 2k/2k+1 = img1/img2 of pair k).

    The true states travel with the images, for scoring only.
    """
    point_pairs = np.asarray(point_pairs, np.int64).reshape(-1, 2)

    def take(name1: str, name2: str, p: np.ndarray) -> np.ndarray:
        a, b = getattr(pairs, name1), getattr(pairs, name2)
        return np.where(((p % 2) == 0).reshape((-1,) + (1,) * (a.ndim - 1)), a[p // 2], b[p // 2])

    i, j = point_pairs[:, 0], point_pairs[:, 1]
    n = len(i)
    return PairDataset(
        img1=take("img1", "img2", i), img2=take("img1", "img2", j),
        is_action=np.zeros(n, bool), action=np.full((n, 4), -1, np.int8), action_id=np.full(n, -1, np.int16),
        state1=take("state1", "state2", i), state2=take("state1", "state2", j),
        grid1=take("grid1", "grid2", i), grid2=take("grid1", "grid2", j),
    )


@dataclass(frozen=True)
class Holdout:
    """Single observations for evaluation: images (N, H, W, 3), states (N,), grids (N, 3, 3)."""

    images: np.ndarray
    states: np.ndarray
    grids: np.ndarray

    def __len__(self) -> int:
        return len(self.states)

    def arrays(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


def code_dtype(high: int) -> type:
    """The dtype of stored action codes whose largest coordinate is ``high`` (-1 marks none)."""
    return np.int8 if high < 128 else np.int16


def subsample_name(ratio: float) -> str:
    """``0.5`` -> ``"T50"``."""
    return f"T{round(ratio * 100)}"


def draw_subsamples(n_pairs: int, ratios: tuple[float, ...], seed: int) -> dict[str, np.ndarray]:
    """Nested subsamples: ``{"T50": sorted pair indices, ...}``, prefixes of one permutation."""
    order = np.random.default_rng(seed).permutation(n_pairs)
    return {subsample_name(r): np.sort(order[: round(r * n_pairs)]).astype(np.int32) for r in ratios}


# --- storage: deterministic .npz (fixed zip timestamps, so equal data give equal bytes)


def save_npz(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` as an uncompressed .npz whose bytes depend only on the data."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name in sorted(arrays):
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_pairs(path: str | Path) -> PairDataset:
    arrays = load_npz(path)
    try:
        return PairDataset(**{f.name: arrays[f.name] for f in fields(PairDataset)})
    except KeyError as err:
        raise ValueError(f"{path} is not a pair dataset: missing array {err}") from None


def load_holdout(path: str | Path) -> Holdout:
    arrays = load_npz(path)
    try:
        return Holdout(**{f.name: arrays[f.name] for f in fields(Holdout)})
    except KeyError as err:
        raise ValueError(f"{path} is not a holdout set: missing array {err}") from None
