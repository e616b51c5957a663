"""Connect (paper Algorithm 2): shortcut edges inferred by the SM and the LPM.

For every node z_i of the LSR (the kept, non-isolated nodes): decode it (done by the
caller, which holds the MM), suggest its actions with the SM, and predict z_n = LPM(z_i, u)
for each suggested u. If some other node z_j has ||z_j - z_n||_1 < reliability_factor x
epsilon (the nearest such node; LPM-R's check, whose factor the paper raised to 1.5 on
folding "to obtain more novel connections"), the shortcut i -> j carrying u is added, unless
the planning graph already joins i and j. One shortcut per node pair: the first action id
that finds it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from scipy.spatial.distance import cdist

from ace_tasks import lpm as lpm_mod
from ace_tasks.compute import torch_threads
from ace_tasks.roadmap import Roadmap
from ace_tasks.suggestion import SuggestionModule
from ace_tasks.vae import VAE, decode_latents


class Shortcut(NamedTuple):
    src: int
    dst: int
    action_id: int


def find_shortcuts(roadmap: Roadmap, suggested: np.ndarray, model: lpm_mod.LPM,
                   reliability_factor: float = 1.0) -> list[Shortcut]:
    """Algorithm 2's new edges. ``suggested`` is (len(roadmap.nodes), 48) bool, row k for node nodes[k]."""
    nodes = roadmap.nodes
    if len(nodes) < 2:
        return []
    cent = roadmap.centroids[nodes]
    k_idx, act = np.nonzero(np.asarray(suggested, bool))
    pred = lpm_mod.predict(model, cent[k_idx], act)
    d = cdist(pred, cent, "cityblock")
    d[np.arange(len(d)), k_idx] = np.inf  # i != j
    j_idx = d.argmin(1)
    hit = d[np.arange(len(d)), j_idx] < reliability_factor * roadmap.epsilon
    out, seen = [], set()
    g = roadmap.graph
    for k, j, u in zip(k_idx[hit], j_idx[hit], act[hit]):
        a, b = int(nodes[k]), int(nodes[j])
        key = (a, b) if roadmap.directed else (min(a, b), max(a, b))
        if key in seen or g.has_edge(a, b):
            continue
        seen.add(key)
        out.append(Shortcut(a, b, int(u)))
    return out


def shortcut_finder(decoder: VAE, sm: SuggestionModule, model: lpm_mod.LPM, threads: int = 1,
                    reliability_factor: float = 1.0) -> Callable[[Roadmap], list[Shortcut]]:
    """Algorithm 2 as a function of a roadmap: decode its nodes with the MM, suggest their
    actions with the SM, link them with the LPM (:func:`find_shortcuts`)."""

    def connect(roadmap: Roadmap) -> list[Shortcut]:
        if len(roadmap.nodes) < 2:
            return []
        with torch_threads(threads):
            suggested = sm.suggest(decode_latents(decoder, roadmap.centroids[roadmap.nodes]))
        return find_shortcuts(roadmap, suggested, model, reliability_factor)

    return connect
