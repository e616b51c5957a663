"""What a task's data collection shows, before anything is rendered: the pairs (:class:`PairDraw`)
and the holdout observations (:class:`HoldoutDraw`), with their true states (for scoring only).

A *scene* is what one image shows: a state index for the tasks with a few states, a cloth
configuration for folding v2, whose configurations carry on without snapping to a state
(:mod:`sim.folding.lines_task`). The task renders a scene (``render_scene``);
:mod:`ace_tasks.generation` renders every scene of a draw with its own generator.

Every draw and every image takes its own generator, seeded by (dataset seed, split, index)
(:func:`seeded`), so the data do not depend on the order they are made in and the same seed gives
the same bytes.

:class:`TableCollection` is how a task with a transition table collects (box stacking, the
eight-fold folding task, the toy): an *action pair* starts in a state the task's
``sample_states`` visits (box stacking uniform, folding at the end of a random folding sequence)
and takes a random valid action; a *similar pair* shows one state twice. The share of action
pairs is exact: ``round(action_fraction * n_pairs)``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from configs.schema import DatasetConfig

SPLIT_PLAN, SPLIT_TRAIN, SPLIT_HOLDOUT, SPLIT_ACTION, SPLIT_EPISODE = 0, 1, 2, 3, 4


def seeded(seed: int, split: int, index: int = 0) -> np.random.Generator:
    """The generator of draw (or image) ``index`` of ``split`` of a dataset seed."""
    return np.random.default_rng([seed, split, index])


@dataclass(frozen=True)
class PairDraw:
    """The pairs of a collection, before rendering: pair i shows ``scene1[i]`` then ``scene2[i]``."""

    is_action: np.ndarray  # (N,) bool
    action: np.ndarray  # (N, 4) int64 recorded action codes, rows of -1 for similar pairs
    action_id: np.ndarray  # (N,) int16 the task's action of each recorded code, -1 for similar pairs
    state1: np.ndarray  # (N,) int16 true states (scoring only)
    state2: np.ndarray
    grid1: np.ndarray  # the task's small ground-truth pictures of what each image shows
    grid2: np.ndarray
    scene1: Sequence[Any]
    scene2: Sequence[Any]


@dataclass(frozen=True)
class HoldoutDraw:
    """The holdout's single observations, before rendering."""

    states: np.ndarray  # (n,) int16 true states (scoring only)
    grids: np.ndarray
    scenes: Sequence[Any]


class _TableTask(Protocol):
    n_actions: int

    def transition_table(self) -> np.ndarray: ...

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray: ...

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]: ...

    def state_arrays(self, states: np.ndarray) -> np.ndarray: ...

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]: ...


def plan_pairs(cfg: DatasetConfig, task: _TableTask) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Choose which pairs are action pairs, their start states and action ids.

    Returns:
        is_action (N,) bool, state1 (N,) int16, action_id (N,) int16 (-1 for similar).
    """
    rng = seeded(cfg.seed, SPLIT_PLAN)
    n = cfg.n_pairs
    is_action = np.zeros(n, dtype=bool)
    is_action[rng.permutation(n)[: round(cfg.action_fraction * n)]] = True
    state1 = task.sample_states(rng, n)
    table = task.transition_table()
    action_id = np.full(n, -1, dtype=np.int16)
    for i in np.nonzero(is_action)[0]:
        valid = np.nonzero(table[state1[i]] >= 0)[0]
        while not len(valid):  # a dead end (a fully folded shirt): an action pair starts elsewhere
            state1[i] = task.sample_states(rng, 1)[0]
            valid = np.nonzero(table[state1[i]] >= 0)[0]
        action_id[i] = valid[rng.integers(len(valid))]
    return is_action, state1, action_id


class TableCollection:
    """The data collection of a task with a transition table (mixed into its class)."""

    def draw_pairs(self: _TableTask, cfg: DatasetConfig) -> PairDraw:
        """:func:`plan_pairs`, each action's recorded code (``record_action``: the box task's grid
        cells; the folding robot's pick and place pixels, scattered in their bins) and the states
        the pairs end in."""
        is_action, state1, action_id = plan_pairs(cfg, self)
        table = self.transition_table()
        state2 = np.where(is_action, table[state1, np.maximum(action_id, 0)], state1).astype(np.int16)
        action = np.full((cfg.n_pairs, 4), -1, dtype=np.int64)
        recorded = [self.record_action(int(action_id[i]), seeded(cfg.seed, SPLIT_ACTION, int(i)))
                    for i in np.nonzero(is_action)[0]]
        action[is_action] = np.array(recorded, dtype=np.int64).reshape(-1, 4)
        return PairDraw(is_action, action, action_id, state1, state2, self.state_arrays(state1),
                        self.state_arrays(state2), [int(s) for s in state1], [int(s) for s in state2])

    def draw_holdout(self: _TableTask, cfg: DatasetConfig) -> HoldoutDraw:
        """``n_holdout`` states the data collection visits."""
        states = self.sample_states(seeded(cfg.seed, SPLIT_HOLDOUT), cfg.n_holdout)
        return HoldoutDraw(states, self.state_arrays(states), [int(s) for s in states])

    def render_scene(self: _TableTask, scene: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """A scene of these tasks is a state: :meth:`render` it."""
        return self.render(int(scene), rng)

    def action_set(self: _TableTask) -> np.ndarray:
        """Every action is one the robot can command."""
        return np.ones(self.n_actions, bool)
