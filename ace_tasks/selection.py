"""Label-free choice of a roadmap's parameter: what a user can measure without true states.

A grid of roadmaps (one per w, :mod:`ace_tasks.grid`) is scored here only with what a user
has: the latents, the pairs' similar/action labels, the roadmap's own structure (Connect's
shortcuts included) and the models' predictions. Four rules, each with one constant:

- ``cmax`` (V2): the most edges with at most ``max_components`` graph components.
- ``lcc``: the smallest w whose largest connected component holds at least ``lcc_share`` of
  the training observations (T_z): the first roadmap that is one piece for most of the data.
- ``hdbscan``: the w whose partition of T_z agrees best (adjusted mutual information, on the
  points HDBSCAN does not call noise) with an HDBSCAN partition of the same latents.
- ``heldout``: a split of the training pairs. The roadmap at each w is built again on the
  fit part; a held-out similar pair should map (nearest node, as a planning query does) to one
  node, a held-out action pair to two nodes joined by an edge carrying that action. Score:
  ``heldout_weight`` x action rate + (1 - weight) x similar rate; the best w wins.

With Connect, ``cmax`` and ``lcc`` can measure the roadmap before its shortcuts are added
(``before_shortcuts``; the grid's rows carry those counts as ``base_*``): the structure the
clustering made rather than the one the shortcuts joined. Without Connect the two are the same.

:func:`candidates` gives the choice of every rule at several constants, so that the rule and
its constant can be chosen on validation pairs (docs/selection.md) and then frozen in config;
the before-shortcuts variants are named ``cmax-base`` and ``lcc-base``.
"""

from __future__ import annotations

from dataclasses import dataclass

import networkx as nx
import numpy as np

from ace_tasks.planning import nearest_nodes
from ace_tasks.roadmap import Roadmap

RULES = ("cmax", "lcc", "hdbscan", "heldout")
# The constants compared in the selection study (docs/selection.md); the chosen one is config.
CANDIDATES: dict[str, tuple[float, ...]] = {
    "cmax": (1, 5, 10, 20, 50, 100),
    "lcc": (0.5, 0.7, 0.8, 0.85, 0.9, 0.95, 0.97, 0.99),
    "hdbscan": (5, 10, 25),
    "heldout": (0.25, 0.5, 0.75),
}


def lcc_share(roadmap: Roadmap) -> float:
    """Share of the points of T_z whose node lies in the planning graph's largest connected component."""
    g = roadmap.graph
    if not len(g):
        return 0.0
    parts = nx.weakly_connected_components(g) if roadmap.directed else nx.connected_components(g)
    sizes = np.bincount(roadmap.labels, minlength=roadmap.n_components)
    return float(max(sizes[list(c)].sum() for c in parts) / max(len(roadmap.labels), 1))


def hdbscan_partition(points: np.ndarray, min_cluster_size: int) -> np.ndarray:
    """HDBSCAN labels of the latents under L1 (-1: noise); deterministic for given points."""
    from sklearn.cluster import HDBSCAN

    if len(points) <= min_cluster_size:
        return np.full(len(points), -1, dtype=np.int64)
    return HDBSCAN(min_cluster_size=int(min_cluster_size), metric="manhattan", copy=True).fit_predict(points)


def partition_agreement(labels: np.ndarray, reference: np.ndarray) -> float:
    """Adjusted mutual information of two partitions over the points the reference does not call noise."""
    from sklearn.metrics import adjusted_mutual_info_score

    keep = reference >= 0
    if keep.sum() < 2:
        return 0.0
    return float(adjusted_mutual_info_score(reference[keep], labels[keep]))


@dataclass(frozen=True)
class HeldOutSplit:
    """Pair indices: ``fit`` builds the roadmap, ``held`` checks it."""

    fit: np.ndarray
    held: np.ndarray


def split_pairs(n_pairs: int, share: float, seed: int) -> HeldOutSplit:
    """A seeded split holding out ``share`` of the pairs (at least one pair on each side when possible)."""
    order = np.random.default_rng(seed).permutation(n_pairs)
    k = int(round(share * n_pairs))
    k = min(max(k, 1), n_pairs - 1) if n_pairs > 1 else 0
    return HeldOutSplit(fit=np.sort(order[k:]), held=np.sort(order[:k]))


def heldout_rates(roadmap: Roadmap, z1: np.ndarray, z2: np.ndarray, is_action: np.ndarray,
                  action: np.ndarray) -> tuple[float, float]:
    """(similar rate, action rate) of held-out pairs on a roadmap built without them.

    A similar pair succeeds if both observations map to one node; an action pair if they map to
    two nodes whose edge carries exactly the pair's action (Connect's shortcuts count).
    """
    a, b = nearest_nodes(roadmap, z1), nearest_nodes(roadmap, z2)
    act = np.asarray(is_action, bool)
    sim = ~act
    similar = float(np.mean((a[sim] == b[sim]) & (a[sim] >= 0))) if sim.any() else 0.0
    hits = [x >= 0 and x != y and roadmap.edge_action(int(x), int(y)) == tuple(int(v) for v in u)
            for x, y, u in zip(a[act], b[act], np.asarray(action)[act])]
    return similar, float(np.mean(hits)) if hits else 0.0


BASE = "base_"  # the prefix of a grid row's counts before Connect's shortcuts


def base_view(row: dict) -> dict:
    """A grid row as cmax and lcc see it before Connect's shortcuts: its ``base_*`` counts in place
    of the planning graph's (the row itself when it has none: a roadmap without Connect)."""
    return {**row, **{k[len(BASE):]: v for k, v in row.items() if k.startswith(BASE)}}


def choose(rows: list[dict], rule: str, constant: float, before_shortcuts: bool = False) -> float | None:
    """The w one rule picks from a grid's rows (those with ``skipped`` are ignored); None if no row.
    ``before_shortcuts``: cmax and lcc count the roadmap without Connect's shortcuts."""
    valid = [r for r in rows if "skipped" not in r]
    if not valid:
        return None
    if before_shortcuts and rule in ("cmax", "lcc"):
        valid = [base_view(r) for r in valid]
    if rule == "cmax":
        ok = [r for r in valid if 0 < r["n_graph_components"] <= constant]
        if ok:
            return max(ok, key=lambda r: (r["n_edges"], r["w"]))["w"]
        return min(valid, key=lambda r: (r["n_graph_components"] or np.inf, -r["n_edges"]))["w"]
    if rule == "lcc":
        ok = [r for r in valid if r["sel_lcc_share"] >= constant]
        if ok:
            return min(ok, key=lambda r: r["w"])["w"]
        return max(valid, key=lambda r: (r["sel_lcc_share"], -r["w"]))["w"]
    if rule == "hdbscan":
        key = f"sel_hdbscan_ami_{int(constant)}"
        return max(valid, key=lambda r: (r[key], -r["w"]))["w"]
    if rule == "heldout":
        def score(r: dict) -> float:
            return constant * r["sel_heldout_action"] + (1 - constant) * r["sel_heldout_similar"]
        return max(valid, key=lambda r: (score(r), -r["w"]))["w"]
    raise ValueError(f"unknown selection rule {rule!r} (one of {', '.join(RULES)})")


def candidates(rows: list[dict], rules: tuple[str, ...] = RULES) -> dict[str, float | None]:
    """{"rule:constant": the w it picks} for every constant of :data:`CANDIDATES` of the given rules
    (those whose features the rows carry: cmax and lcc always do), and ``cmax-base:c``,
    ``lcc-base:x`` (before Connect's shortcuts) when the rows carry ``base_*`` counts."""
    rules = tuple(dict.fromkeys(("cmax", "lcc", *rules)))
    valid = [r for r in rows if "skipped" not in r]
    out = {f"{rule}:{c:g}": choose(rows, rule, c) for rule in rules for c in CANDIDATES[rule]
           if rule != "hdbscan" or all(f"sel_hdbscan_ami_{int(c)}" in r for r in valid)}
    if valid and all(f"{BASE}n_graph_components" in r for r in valid):
        out.update({f"{rule}-base:{c:g}": choose(rows, rule, c, before_shortcuts=True)
                    for rule in ("cmax", "lcc") for c in CANDIDATES[rule]})
    return out
