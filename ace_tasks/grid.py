"""A grid of roadmaps: build the LSR at every w, score it, and choose w three ways.

The parameter is w, the distance threshold being mu_0 + w sigma_0 for both methods
(``roadmap.method``: the eps-LSR's single linkage over ``roadmap.w_grid``, LSR-v2's average
linkage over ``roadmap.v2_grid``, plus, for v2, the cut of V2's own c_max optimisation). At
every w the roadmap (with Connect's shortcuts when asked) gets

- its label-free structure and the features of the selection rules (:mod:`ace_tasks.selection`);
- its ground-truth diagnostics and planning scores on the test and the validation pairs.

Three choices of w: ``label_free`` (the headline: the configured rule, no labels, no test
data), ``validation`` (best % any on validation pairs, which reads true states: a
diagnostic) and ``test_best`` (best % any on the test pairs: what the paper most likely did;
comparison only). ``candidates`` holds every rule's choice at every compared constant.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from ace_tasks import selection
from ace_tasks.planning import nearest_nodes
from ace_tasks.roadmap import (
    METHODS,
    LinkageTree,
    Roadmap,
    RoadmapError,
    build_roadmap,
    epsilon_for,
    optimise_cut,
    with_shortcuts,
)
from ace_tasks.scoring import EvalPairs, Truth, node_states, score_cases, score_shortcuts, truth_diagnostics
from configs.schema import RoadmapConfig, SelectionConfig
from sim.task import Task

Connect = Callable[[Roadmap], list]


class _Family:
    """One method's trees (all pairs, and the fit part of the held-out split) and its features."""

    def __init__(self, points: np.ndarray, is_action: np.ndarray, action: np.ndarray, cfg: RoadmapConfig,
                 connect: Connect | None, task: Task):
        sel = cfg.selection
        self.cfg, self.connect = cfg, connect
        self.codes = task.codes()
        self.code_high = task.code_high()
        self.rules = selection.RULES if sel.compare else (rule_of(sel, connect is not None),)
        self.points, self.is_action, self.action = points, np.asarray(is_action, bool), np.asarray(action)
        self.tree = LinkageTree(points, METHODS[cfg.method])
        if "heldout" in self.rules:
            self.split = selection.split_pairs(len(self.is_action), sel.heldout_share, sel.seed)
            fit_rows = np.stack([2 * self.split.fit, 2 * self.split.fit + 1], 1).ravel()
            self.fit_points = points[fit_rows]
            self.fit_tree = LinkageTree(self.fit_points, METHODS[cfg.method])
        self.hdbscan = {}
        if "hdbscan" in self.rules:
            sizes = {sel.hdbscan_min_cluster_size} | ({int(c) for c in selection.CANDIDATES["hdbscan"]}
                                                      if sel.compare else set())
            self.hdbscan = {m: selection.hdbscan_partition(points, m) for m in sorted(sizes)}

    def roadmap(self, eps: float) -> tuple[Roadmap, list, dict[str, float]]:
        """The planning roadmap at ``eps`` (with Connect's shortcuts), the shortcuts, and, with
        Connect, the counts of the roadmap before them (``base_*``: the selection rules'
        ``before_shortcuts`` view)."""
        rm = build_roadmap(self.points, self.tree.cut(eps), self.is_action, self.action, eps, self.cfg.directed,
                           self.code_high)
        if self.connect is None:
            return rm, [], {}
        base = {selection.BASE + k: v for k, v in rm.diagnostics().items() if k in ("n_edges", "n_graph_components")}
        base[selection.BASE + "sel_lcc_share"] = selection.lcc_share(rm)
        shortcuts = self.connect(rm)
        return (with_shortcuts(rm, shortcuts, self.codes) if shortcuts else rm), shortcuts, base

    def features(self, rm: Roadmap, eps: float) -> dict[str, float]:
        """The selection rules' label-free measurements of one roadmap (see :mod:`ace_tasks.selection`)."""
        out = {"sel_lcc_share": selection.lcc_share(rm)}
        out.update({f"sel_hdbscan_ami_{m}": selection.partition_agreement(rm.labels, ref)
                    for m, ref in self.hdbscan.items()})
        if "heldout" not in self.rules:
            return out
        fit, held = self.split.fit, self.split.held
        fit_rm = build_roadmap(self.fit_points, self.fit_tree.cut(eps), self.is_action[fit], self.action[fit], eps,
                               self.cfg.directed, self.code_high)
        if self.connect is not None:
            fit_rm = with_shortcuts(fit_rm, self.connect(fit_rm), self.codes)
        similar, action = selection.heldout_rates(fit_rm, self.points[2 * held], self.points[2 * held + 1],
                                                  self.is_action[held], self.action[held])
        out.update(sel_heldout_similar=similar, sel_heldout_action=action)
        return out

    def optimised_w(self, mu0: float, sigma0: float) -> float | None:
        """w of V2's c_max optimisation over the v2 grid's threshold range (None if it has no range)."""
        lo = max(mu0 + self.cfg.v2_grid.start * sigma0, 1e-9)
        hi = mu0 + self.cfg.v2_grid.stop * sigma0
        if not hi > lo or sigma0 <= 0:
            return None
        best, _ = optimise_cut(self.tree, self.points, self.is_action, self.action,
                               self.cfg.selection.max_components, (lo, hi))
        return round((best.threshold - mu0) / sigma0, 6)


def grid_values(cfg: RoadmapConfig) -> tuple[float, ...]:
    """The w values a method's grid evaluates (before V2's optimised cut is added)."""
    return cfg.w_grid.values if cfg.method == "epsilon" else cfg.v2_grid.values


def evaluate_grid(
    points: np.ndarray,
    point_states: np.ndarray,
    is_action: np.ndarray,
    action: np.ndarray,
    mu0: float,
    sigma0: float,
    holdout_z: np.ndarray,
    holdout_states: np.ndarray,
    pairs: EvalPairs,
    cfg: RoadmapConfig,
    max_paths: int,
    *,
    task: Task,
    connect: Connect | None = None,
    keep_plans: int = 0,
    keep_roadmap: bool = False,
) -> dict:
    """Build and score the roadmap at every w of the configured method's grid; choose w.

    Returns ``{"method", "rows": [per-w dict], "choices": {"label_free", "validation",
    "test_best"}, "candidates": {"rule:constant": w}, "plans": [...]}``. ``connect``, if
    given, returns shortcut edges (src, dst, action id) for a roadmap (Algorithm 2); they are
    added before scoring (and before the selection features), and scored as ``connect_*``; the
    rows then carry the roadmap's counts before them too (``base_*``).
    ``keep_plans``: the first that many test cases at the label-free w (:func:`example_plans`).
    ``keep_roadmap``: add ``"roadmap"``, the label-free w's :class:`Roadmap` (shortcuts included;
    not JSON: the caller stores it), for closed-loop execution.
    """
    truth = Truth.of(task)
    family = _Family(np.asarray(points, np.float64), is_action, action, cfg, connect, task)
    values = list(grid_values(cfg))
    optimised = family.optimised_w(mu0, sigma0) if cfg.method == "v2" else None
    if optimised is not None and optimised not in values:
        values = sorted([*values, optimised])
    rows: list[dict[str, Any]] = []
    roadmaps: dict[float, tuple[Roadmap, np.ndarray, list]] = {}
    for w in values:
        try:
            eps = epsilon_for(mu0, sigma0, w)
        except RoadmapError:
            rows.append({"w": w, "epsilon": mu0 + w * sigma0, "skipped": "threshold <= 0"})
            continue
        rm, shortcuts, base = family.roadmap(eps)
        ns, purity = node_states(rm.labels, point_states, rm.n_components, truth)
        row: dict[str, Any] = {"w": w, **({"optimised": True} if w == optimised else {}), **rm.diagnostics(),
                               **base, **family.features(rm, eps), **truth_diagnostics(rm, ns, purity, truth)}
        if connect is not None:
            row.update({f"connect_{k}": v for k, v in score_shortcuts(ns, shortcuts, truth).items()})
        for split, (s_idx, g_idx) in {"test": (pairs.test_start, pairs.test_goal),
                                      "val": (pairs.val_start, pairs.val_goal)}.items():
            if len(s_idx) == 0:
                continue
            m, _ = score_cases(rm, ns, nearest_nodes(rm, holdout_z[s_idx]), nearest_nodes(rm, holdout_z[g_idx]),
                               holdout_states[s_idx], holdout_states[g_idx], max_paths, truth=truth)
            row.update({f"{split}_{k}": v for k, v in m.items()})
        rows.append(row)
        roadmaps[w] = (rm, ns, shortcuts)
    choices = choose_w(rows, cfg, connected=connect is not None)
    plans: list[dict] = []
    picture: dict[str, Any] = {}
    chosen: dict[str, Any] = {}
    if choices["label_free"] is not None:
        rm, ns, shortcuts = roadmaps[choices["label_free"]]
        picture = projection(rm, shortcuts)
        if keep_plans:
            plans = example_plans(rm, ns, holdout_z, holdout_states, pairs, max_paths, keep_plans, truth)
        if keep_roadmap:
            chosen["roadmap"] = rm
    return {"method": cfg.method, "rows": rows, "choices": choices,
            "candidates": selection.candidates(rows, family.rules), "plans": plans, "projection": picture, **chosen}


def projection(rm: Roadmap, shortcuts: list) -> dict[str, Any]:
    """A 2-D picture of a roadmap: its kept nodes on the first two principal components of their
    centroids (``xy``), its edges and its shortcut edges as index pairs into ``xy``."""
    nodes = rm.nodes
    centred = rm.centroids[nodes] - rm.centroids[nodes].mean(axis=0) if len(nodes) else np.zeros((0, 2))
    if len(nodes) > 1:
        _, _, vt = np.linalg.svd(centred, full_matrices=False)
        xy = centred @ vt[:2].T
    else:
        xy = np.zeros((len(nodes), 2))
    xy = np.pad(xy, ((0, 0), (0, 2 - xy.shape[1]))) if xy.shape[1] < 2 else xy
    index = {int(n): i for i, n in enumerate(nodes)}
    cut = {(min(int(a), int(b)), max(int(a), int(b))) for a, b, _ in shortcuts}
    edges: list[list[int]] = []
    extra: list[list[int]] = []
    for a, b in rm.graph.edges:
        (extra if (min(a, b), max(a, b)) in cut else edges).append([index[int(a)], index[int(b)]])
    return {"xy": np.round(xy, 4).tolist(), "edges": edges, "shortcuts": extra}


def rule_of(sel: SelectionConfig, connected: bool) -> str:
    """The label-free rule of a grid: ``connect_rule`` where Connect adds shortcuts (if set), else ``rule``."""
    return sel.connect_rule if connected and sel.connect_rule is not None else sel.rule


def choose_w(rows: list[dict], cfg: RoadmapConfig, connected: bool = False) -> dict[str, float | None]:
    """The three choices of w: the configured label-free rule (:func:`rule_of`; ``connected``: the
    rows' roadmaps carry Connect's shortcuts), best validation and best test % any."""
    valid = [r for r in rows if "skipped" not in r]

    def best(key: str) -> float | None:
        scored = [r for r in valid if key in r]
        if not scored:
            return None
        return max(scored, key=lambda r: (r[key], r[key.replace("pct_any", "pct_all")], -abs(r["w"])))["w"]

    sel = cfg.selection
    rule = rule_of(sel, connected)
    constant = {"cmax": sel.max_components, "lcc": sel.lcc_share, "hdbscan": sel.hdbscan_min_cluster_size,
                "heldout": sel.heldout_weight}[rule]
    return {"label_free": selection.choose(rows, rule, constant, sel.before_shortcuts),
            "validation": best("val_pct_any"),
            "test_best": best("test_pct_any")}


def example_plans(rm: Roadmap, node_state: np.ndarray, holdout_z: np.ndarray, holdout_states: np.ndarray,
                  pairs: EvalPairs, max_paths: int, n: int, truth: Truth) -> list[dict]:
    """The first ``n`` test cases, each with its first plan: start and goal holdout indices, the
    latent centroids along the path (empty without a path), its actions and whether it is correct."""
    s_idx, g_idx = pairs.test_start[:n], pairs.test_goal[:n]
    _, kept = score_cases(rm, node_state, nearest_nodes(rm, holdout_z[s_idx]), nearest_nodes(rm, holdout_z[g_idx]),
                          holdout_states[s_idx], holdout_states[g_idx], max_paths, keep_cases=len(s_idx), truth=truth)
    out = []
    for s, g, case in zip(s_idx, g_idx, kept):
        path = case["paths"][0] if case["paths"] else []
        out.append({"start": int(s), "goal": int(g), "path": rm.centroids[path].tolist() if path else [],
                    "actions": [[int(x) for x in np.ravel(a)] if a is not None else None for a in case["actions"][0]]
                    if path else [],
                    "correct": bool(case["correct"][0]) if path else None})
    return out


HEADLINE = ("pct_any", "pct_all", "pct_any_strict", "pct_all_strict", "pct_trans", "pct_trans_strict",
            "plans_per_case", "plans_per_case_std", "mean_plan_actions",
            "no_path_cases", "truncated_cases", "pct_fail_ends", "pct_fail_no_path", "pct_fail_edges",
            "pct_trans_shortcut", "pct_wrong_on_shortcuts")
_ROADMAP_STATS = ("n_nodes", "n_edges", "node_purity", "states_covered", "true_transitions_covered",
                  "collapsed_pairs", "n_graph_components")


def headline_metrics(res: dict) -> dict[str, float]:
    """The scores of a w grid (:func:`evaluate_grid`) that a run reports: ``eval/*`` at the
    label-free w (the headline), ``eval_val/*`` and ``eval_testbest/*`` (diagnostics) beside it,
    and ``connect/*`` at the headline w. ``eval/val_pairs_*`` are the validation pairs' scores at
    the headline w (no test pair in them: the split to choose settings on)."""
    rows = {r["w"]: r for r in res["rows"] if "skipped" not in r}
    out: dict[str, float] = {}
    for prefix, choice in (("eval", "label_free"), ("eval_val", "validation"), ("eval_testbest", "test_best")):
        w = res["choices"][choice]
        if w is None:
            continue
        row = rows[w]
        out[f"{prefix}/w"] = w
        out[f"{prefix}/epsilon"] = row["epsilon"]
        out.update({f"{prefix}/{k}": row[f"test_{k}"] for k in HEADLINE})
        if prefix == "eval":  # the validation pairs' scores at the headline w: what settings are chosen on
            out.update({f"eval/val_pairs_{k}": row[f"val_{k}"] for k in ("pct_any", "pct_all") if f"val_{k}" in row})
        out.update({f"{prefix}/lsr_{k}": row[k] for k in _ROADMAP_STATS})
        for k in ("n_edges", "pct_edges"):
            if f"connect_{k}" in row:
                out[f"{prefix}/connect_{k}"] = row[f"connect_{k}"]
                if prefix == "eval":
                    out[f"connect/{k}"] = row[f"connect_{k}"]
    return out
