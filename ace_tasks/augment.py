"""Augment (paper Algorithm 1) and the A_b baseline: new similar pairs from the training data.

Points are T_z in pair order (pair i at rows 2i and 2i + 1, :func:`ace_tasks.roadmap.points_of`).
A new pair joins two points of *different* training pairs (a point's own partner is
already in the data). Results are point-index pairs (i < j), each found once.

Algorithm 1, as written, for every z_i:
  U_i = SM(O_i); L_i = the points within the search radius r (L1 < r), sorted by distance
  ("descent sort": farthest first by default, ``order``); for z_j in L_i until one is found:
  if U_j = U_i, predict with LPM-R from z_i and from z_j for every u in U_i; Z^n = the
  nearest covered states of the reliable predictions. If Z^n_i = Z^n_j, (O_i, O_j) is a
  new similar pair. "Z^n_i = Z^n_j" is read per action: the same actions are reliable from
  both, and each leads to the same nearest covered state; an empty set matches nothing.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist

from ace_tasks import lpm as lpm_mod
from ace_tasks.roadmap import epsilon_for
from configs.schema import AugmentConfig


def partner(i: np.ndarray | int):
    """The other point of the same training pair."""
    return np.bitwise_xor(i, 1)


def predicted_neighbours(points: np.ndarray, suggested: np.ndarray, model: lpm_mod.LPM, epsilon: float
                         ) -> list[frozenset[tuple[int, int]]]:
    """Z^n of every point: {(action, nearest covered point)} over its reliable LPM-R predictions."""
    src, act = np.nonzero(suggested)
    pred = lpm_mod.predict(model, points[src], act)
    ok, nearest = lpm_mod.reliable(pred, points, epsilon)
    out: list[set] = [set() for _ in range(len(points))]
    for p, u, n in zip(src[ok], act[ok], nearest[ok]):
        out[p].add((int(u), int(n)))
    return [frozenset(s) for s in out]


def augment(points: np.ndarray, suggested: np.ndarray, model: lpm_mod.LPM, epsilon: float, radius: float,
            order: str = "descending") -> np.ndarray:
    """Algorithm 1: the new similar pairs, (m, 2) point indices with i < j.

    Args:
        points: (2N, d) encoder means of the training observations.
        suggested: (2N, 48) bool, the SM's action set of every observation.
        model: the LPM; ``epsilon`` its LPM-R threshold (the covered subspace of ``points``).
        radius: the search radius r (paper: mu_0).
        order: "descending" (paper: farthest candidate first) or "ascending".
    """
    points = np.asarray(points, np.float64)
    keys = [row.tobytes() for row in np.asarray(suggested, bool)]
    zn = predicted_neighbours(points, suggested, model, epsilon)
    found: set[tuple[int, int]] = set()
    for i in range(len(points)):
        if not zn[i]:
            continue  # nothing reliable from z_i: no set can match
        d = cdist(points[i : i + 1], points, "cityblock")[0]
        cand = np.nonzero(d < radius)[0]
        cand = cand[(cand != i) & (cand != partner(i))]
        cand = cand[np.argsort(-d[cand] if order == "descending" else d[cand], kind="stable")]
        for j in cand:
            if keys[j] == keys[i] and zn[j] == zn[i]:
                found.add((min(i, int(j)), max(i, int(j))))
                break
    return np.array(sorted(found), dtype=np.int64).reshape(-1, 2)


def augment_baseline(points: np.ndarray) -> np.ndarray:
    """A_b: every point paired with its nearest other point (L1, not its partner); (m, 2), i < j, unique."""
    points = np.asarray(points, np.float64)
    found = set()
    for b in range(0, len(points), 2048):
        d = cdist(points[b : b + 2048], points, "cityblock")
        rows = np.arange(len(d))
        d[rows, b + rows] = np.inf
        d[rows, partner(b + rows)] = np.inf
        for i, j in zip(b + rows, d.argmin(1)):
            found.add((min(int(i), int(j)), max(int(i), int(j))))
    return np.array(sorted(found), dtype=np.int64).reshape(-1, 2)


def augment_points(mode: str, points: np.ndarray, mu0: float, sigma0: float, w: float | None, cfg: AugmentConfig,
                   reliability_factor: float, suggested: np.ndarray | None = None, model: lpm_mod.LPM | None = None
                   ) -> tuple[np.ndarray, dict[str, float]]:
    """New similar point pairs and the settings used: Algorithm 1 (``mode="ace"``; LPM-R's
    reliability epsilon = reliability_factor x (mu_0 + w sigma_0) at the eps-LSR's label-free w,
    search radius r = radius_factor x mu_0) or A_b (``mode="baseline"``)."""
    if mode == "baseline":
        return augment_baseline(points), {}
    if mode != "ace":
        raise ValueError(f"unknown augment mode {mode!r}")
    if w is None:
        raise ValueError("Augment needs an epsilon, but no w of the grid gave a roadmap")
    if suggested is None or model is None:
        raise ValueError("Augment (ace) needs the SM's suggestions and the LPM")
    eps = epsilon_for(mu0, sigma0, w) * reliability_factor
    radius = cfg.radius_factor * mu0
    return augment(points, suggested, model, eps, radius, cfg.order), {"epsilon": eps, "radius": radius}
