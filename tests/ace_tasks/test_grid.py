"""The grid of roadmaps (ace_tasks/grid.py), LSR-v2's clustering and cut optimisation
(ace_tasks/roadmap.py) and the label-free selection rules (ace_tasks/selection.py)."""

import itertools

import numpy as np
import pytest
from scipy.spatial.distance import cdist

from ace_tasks import selection
from ace_tasks.grid import HEADLINE, choose_w, evaluate_grid, example_plans, headline_metrics
from ace_tasks.roadmap import Cut, LinkageTree, best_cut, build_roadmap, optimise_cut, points_of
from ace_tasks.scoring import EvalPairs
from configs.schema import RoadmapConfig, SelectionConfig
from tests.ace_tasks.test_scoring import S0, S2, S4, U01, U12, hand_roadmap


def roadmap_cfg(**selection_kw) -> RoadmapConfig:
    return RoadmapConfig(selection=SelectionConfig(**selection_kw))


def test_choose_w():
    rows = [
        {"w": -0.5, "n_graph_components": 40, "n_edges": 900, "test_pct_any": 50, "test_pct_all": 40, "val_pct_any": 45,
         "val_pct_all": 40},
        {"w": 0.0, "n_graph_components": 15, "n_edges": 700, "test_pct_any": 70, "test_pct_all": 60, "val_pct_any": 72,
         "val_pct_all": 60},
        {"w": 0.5, "n_graph_components": 3, "n_edges": 400, "test_pct_any": 80, "test_pct_all": 70, "val_pct_any": 60,
         "val_pct_all": 50},
        {"w": -0.9, "epsilon": -1.0, "skipped": "epsilon <= 0"},
    ]
    cmax = roadmap_cfg(rule="cmax", max_components=20)
    assert choose_w(rows, cmax) == {"label_free": 0.0, "validation": 0.0, "test_best": 0.5}
    assert choose_w(rows, roadmap_cfg(rule="cmax", max_components=2))["label_free"] == 0.5  # none: fewest


def test_example_plans_carry_the_path_latents_actions_and_verdict():

    rm, ns = hand_roadmap()
    holdout_z = np.array([[0.1, 0.0], [20.2, 0.0], [30.0, 0.0]])  # near nodes 0, 2 and 3
    holdout_states = np.array([S0, S2, S4])
    pairs = EvalPairs(np.array([0, 1]), np.array([1, 2]), np.array([], int), np.array([], int))
    plans = example_plans(rm, ns, holdout_z, holdout_states, pairs, max_paths=10, n=2)
    assert [(p["start"], p["goal"]) for p in plans] == [(0, 1), (1, 2)]
    assert plans[0]["path"] == [[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]]  # nodes 0-1-2, their centroids
    assert plans[0]["actions"] == [list(U01), list(U12)] and plans[0]["correct"] is True
    assert plans[1]["correct"] is False  # 2-1-0-3 ends in S4, but 0 -> 3 is no single action


def test_headline_metrics_report_the_label_free_row_and_the_diagnostics_beside_it():

    def row(w, any_):
        r = {"w": w, "epsilon": 1 + w, "n_nodes": 5, "n_edges": 7, "node_purity": 0.9, "states_covered": 4,
             "true_transitions_covered": 3, "collapsed_pairs": 0, "n_graph_components": 2}
        return r | {f"test_{k}": 0.0 for k in HEADLINE} | {"test_pct_any": any_}

    res = {"rows": [row(-0.5, 40.0), row(0.0, 60.0), {"w": -2.0, "skipped": "epsilon <= 0"}],
           "choices": {"label_free": -0.5, "validation": 0.0, "test_best": None}}
    m = headline_metrics(res)
    assert m["eval/w"] == -0.5 and m["eval/pct_any"] == 40.0 and m["eval_val/pct_any"] == 60.0
    assert m["eval/lsr_n_graph_components"] == 2 and not any(k.startswith("eval_testbest") for k in m)
