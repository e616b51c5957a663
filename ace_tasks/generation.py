"""Rendering the data of a task: T_100 (pairs), the holdout, the nested subsamples, the card.

- T_100: ``n_pairs`` tuples (O_1, O_2, rho). The task's data collection says what each image shows
  (:meth:`sim.task.Task.draw_pairs`: for box stacking an action pair renders a random state s,
  then T(s, u) for a random valid u, and a similar pair renders s twice; folding v2 records
  episodes of folds): :mod:`sim.collection`. Every image has its own nuisance (drop offsets,
  lighting, pose).
- Holdout: ``n_holdout`` single observations, for planning evaluation.
- Subsamples: :func:`ace_tasks.datasets.draw_subsamples`.

Every observation draws from its own generator, seeded by (dataset seed, split, index),
so the data does not depend on generation order and the same seed gives the same bytes.
True states and action ids are stored for scoring only. The containers and their files live in
:mod:`ace_tasks.datasets`, which knows no simulator: a model step that reads data does not have
the simulators' code in its cache key.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ace_tasks.datasets import Holdout, PairDataset, code_dtype, draw_subsamples
from ace_tasks.progress import Progress
from ace_tasks.progress import bar as progress_bar
from configs.schema import DatasetConfig, SimConfig
from sim.task import SPLIT_HOLDOUT, SPLIT_TRAIN, Task, seeded


def n_transitions(task: Task) -> int:
    """Directed (state, valid action) pairs of the task's true graph (box stacking: 1152)."""
    return int((task.transition_table() >= 0).sum())


def generate_pairs(sim: SimConfig, cfg: DatasetConfig, task: Task,
                   progress: Progress = False) -> tuple[PairDataset, int]:
    """Render T_100. Returns the dataset and the number of drops redone because a box toppled.

    The pairs record each action's code (:meth:`sim.task.Task.draw_pairs`: the box task's grid
    cells; the folding robot's pick and place pixels)."""
    draw = task.draw_pairs(cfg)
    size = sim.image_size
    img1 = np.empty((cfg.n_pairs, size, size, 3), dtype=np.uint8)
    img2 = np.empty_like(img1)
    redone = 0
    for i in progress_bar(range(cfg.n_pairs), "rendering pairs", progress, unit="pair"):
        rng = seeded(cfg.seed, SPLIT_TRAIN, i)
        img1[i], r1 = task.render_scene(draw.scene1[i], rng)
        img2[i], r2 = task.render_scene(draw.scene2[i], rng)
        redone += r1 + r2
    pairs = PairDataset(
        img1=img1,
        img2=img2,
        is_action=draw.is_action,
        action=draw.action.astype(code_dtype(task.code_high())),
        action_id=draw.action_id.astype(np.int16),
        state1=draw.state1.astype(np.int16),
        state2=draw.state2.astype(np.int16),
        grid1=draw.grid1,
        grid2=draw.grid2,
    )
    return pairs, redone


def generate_holdout(sim: SimConfig, cfg: DatasetConfig, task: Task,
                     progress: Progress = False) -> tuple[Holdout, int]:
    """Render the holdout observations. Returns them and the number of redone drops."""
    draw = task.draw_holdout(cfg)
    size = sim.image_size
    images = np.empty((cfg.n_holdout, size, size, 3), dtype=np.uint8)
    redone = 0
    for i in progress_bar(range(cfg.n_holdout), "rendering holdout", progress, unit="obs"):
        images[i], r = task.render_scene(draw.scenes[i], seeded(cfg.seed, SPLIT_HOLDOUT, i + 1))
        redone += r
    return Holdout(images=images, states=draw.states.astype(np.int16), grids=draw.grids), redone


@dataclass(frozen=True)
class Dataset:
    """Everything ``dataset`` config describes: T_100, the holdout, the nested subsamples."""

    pairs: PairDataset
    holdout: Holdout
    subsamples: dict[str, np.ndarray]
    redone_drops: int


def build_dataset(sim: SimConfig, cfg: DatasetConfig, task: Task, progress: Progress = False) -> Dataset:
    """Render T_100 and the holdout and draw the nested subsamples (the step, ``ace dataset``
    and bench/studies/calibration.py all build data with this)."""
    pairs, redone_pairs = generate_pairs(sim, cfg, task, progress)
    holdout, redone_holdout = generate_holdout(sim, cfg, task, progress)
    subsamples = draw_subsamples(cfg.n_pairs, cfg.ratios, cfg.subsample_seed)
    return Dataset(pairs, holdout, subsamples, redone_pairs + redone_holdout)


def describe_pairs(pairs: PairDataset, task: Task) -> dict:
    """Counts per state and per action and transition coverage of a pair set."""
    act = pairs.is_action
    state_counts = np.bincount(np.concatenate([pairs.state1, pairs.state2]), minlength=task.n_states)
    action_counts = np.bincount(pairs.action_id[act], minlength=task.n_actions)
    start, action = pairs.state1[act], pairs.action_id[act]
    known = task.transition_table()[start, action] >= 0  # folding v2 records folds its table does not hold
    transitions = {(int(s), int(u)) for s, u in zip(start[known], action[known])}
    return {
        "n_pairs": len(pairs),
        "n_action_pairs": int(act.sum()),
        "n_similar_pairs": int((~act).sum()),
        "states_covered": int((state_counts > 0).sum()),
        "transitions_covered": len(transitions),
        "transition_coverage": len(transitions) / n_transitions(task),
        "state_counts": state_counts.tolist(),
        "action_counts": action_counts.tolist(),
    }


def describe_dataset(pairs: PairDataset, holdout: Holdout, subsamples: dict[str, np.ndarray],
                     task: Task) -> dict:
    """The dataset card: ``{"subsets": {"T100": ..., "T50": ...}, "holdout": ...}``."""
    return {
        "subsets": {name: describe_pairs(pairs.subset(idx), task) for name, idx in subsamples.items()},
        "holdout": {
            "n_observations": len(holdout),
            "states_covered": int(len(np.unique(holdout.states))),
            "state_counts": np.bincount(holdout.states, minlength=task.n_states).tolist(),
        },
    }


def card_markdown(card: dict, task: Task) -> str:
    """A human-readable summary of :func:`describe_dataset`'s card."""
    n_states, n_trans = task.n_states, n_transitions(task)
    lines = [
        "| subset | pairs | action | similar | states covered | transitions covered | "
        "obs per state (min / median / max) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in card["subsets"].items():
        sc = np.array(c["state_counts"])
        lines.append(
            f"| {name} | {c['n_pairs']} | {c['n_action_pairs']} | {c['n_similar_pairs']} | "
            f"{c['states_covered']}/{n_states} | {c['transitions_covered']}/{n_trans} "
            f"({100 * c['transition_coverage']:.1f}%) | {sc.min()} / {int(np.median(sc))} / {sc.max()} |"
        )
    h = card["holdout"]
    lines.append(f"\nHoldout: {h['n_observations']} observations of {h['states_covered']}/{n_states} states.")
    if "redone_drops" in card and task.redo_label:
        lines.append(f"{task.redo_label}: {card['redone_drops']}.")
    return "\n".join(lines) + "\n"
