"""The task interface both simulated tasks implement, and the registry that builds them.

A task is a finite set of states (indices 0..n_states-1) and of actions (ids 0..n_actions-1)
with a true transition table, a renderer of noisy observations, an action code (the
coordinates a pair records and the LPM reads), a Gymnasium environment that carries actions
out, and ground-truth equivalence of configurations. Everything here is ground truth: data
generation and scoring use it; a model or a selection rule never does.

    task = get_task(TaskConfig(name="folding"), SimConfig())
    env = task.make_env(); obs, info = env.reset(seed=0, options={"state": 0})
    obs, _, _, _, info = env.step(u)      # info["state_index"], info["valid"]
"""

from __future__ import annotations

from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from configs.schema import DatasetConfig, SimConfig, TaskConfig, TaskName
from sim.collection import SPLIT_HOLDOUT as SPLIT_HOLDOUT  # re-exported: the renderer seeds its images by them
from sim.collection import SPLIT_TRAIN as SPLIT_TRAIN
from sim.collection import HoldoutDraw, PairDraw
from sim.collection import seeded as seeded

Split = Literal["test", "validation"]  # which goals a protocol names


@runtime_checkable
class Task(Protocol):
    """What ace_tasks and flows may know of a task."""

    name: str
    n_states: int
    n_actions: int

    def transition_table(self) -> np.ndarray:
        """``T[s, u]``: the state action ``u`` leads to from state ``s``, or -1 if invalid there."""
        ...

    def reverse_action(self, u: int) -> int | None:
        """The action that undoes ``u`` (where valid), or None if the task has none."""
        ...

    def action_code(self, u: int) -> tuple[int, ...]:
        """The coordinates of action ``u`` (box: grid cells; folding: pick/place pixels)."""
        ...

    def observe(self, state: int, rng: np.random.Generator) -> np.ndarray:
        """One noisy RGB observation ``uint8 (H, W, 3)`` of ``state``."""
        ...

    def render(self, state: int, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """:meth:`observe`, and how many physics attempts were redone (box: a toppled drop; else 0)."""
        ...

    def action_of_code(self, code) -> int | None:
        """The action whose code this is (the inverse of :meth:`action_code`; folding bins pixels), or None."""
        ...

    def make_env(self) -> Any:
        """A Gymnasium env whose ``step(u)`` carries ``u`` out; ``info["state_index"]``, ``info["valid"]``."""
        ...

    def describe_state(self, state: int) -> str: ...

    def describe_action(self, u: int) -> str: ...

    def codes(self) -> np.ndarray:
        """``(n_actions, 4)`` action codes, row u = :meth:`action_code` of u."""
        ...

    def code_high(self) -> int:
        """The largest value of an action code's coordinates (a mean action is clipped to it)."""
        ...

    def record_action(self, u: int, rng: np.random.Generator) -> tuple[int, ...]:
        """The code a pair records for action u (box: exact; folding: pixels scattered in their bins)."""
        ...

    def action_features(self) -> np.ndarray:
        """``(n_actions, k)`` float32: what the LPM reads of each action."""
        ...

    def reverse_ids(self) -> np.ndarray:
        """``(n_actions,)``: :meth:`reverse_action` of each action, -1 where there is none."""
        ...

    def sample_states(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``(n,) int16`` states the data collection visits (box: uniform; folding: along folding sequences)."""
        ...

    def draw_pairs(self, cfg: DatasetConfig) -> PairDraw:
        """What each pair of a dataset shows and records, before rendering (:mod:`sim.collection`)."""
        ...

    def draw_holdout(self, cfg: DatasetConfig) -> HoldoutDraw:
        """What each holdout observation shows, before rendering."""
        ...

    def render_scene(self, scene: Any, rng: np.random.Generator) -> tuple[np.ndarray, int]:
        """:meth:`render` of a draw's scene (a state; folding v2: a cloth configuration)."""
        ...

    def action_set(self) -> np.ndarray:
        """``(n_actions,) bool``: the actions the robot can command (what a random explorer draws
        from; folding v2: the binned actions a canonical fold's grasp gives somewhere)."""
        ...

    def state_arrays(self, states: np.ndarray) -> np.ndarray:
        """A small ground-truth picture of each state (box: the 3x3 grid; folding: a 16x16 layer-count map)."""
        ...

    def goal_protocol(self, split: Split = "test") -> tuple[int, tuple[int, ...]] | None:
        """The closed-loop protocol's fixed start state and goal states (folding: the flat shirt and
        the five goal folds; ``split="validation"``: other goals, for choosing settings without
        reading a test goal), or None where plans are executed between test pairs (box stacking)."""
        ...

    def describe_code(self, code: tuple[int, ...]) -> str:
        """A short caption of an action code (what a visual plan writes over an edge)."""
        ...

    #: What a picture of pairs adds to its title about how states are written ("" if nothing).
    state_note: str
    #: How a visual plan's edge captions read (its title's legend).
    action_legend: str
    #: What the count of re-done renders in the data card means, or None where no render is redone.
    redo_label: str | None


def pick_groups(task: Task) -> np.ndarray:
    """``(n_actions,)``: a group id per action, equal for actions with the same pick (the first two
    coordinates of every task's action code are its pick)."""
    return np.unique(task.codes()[:, :2], axis=0, return_inverse=True)[1].ravel()


TASKS: tuple[str, ...] = ("box_stacking", "folding", "toy")


def get_task(task: TaskConfig | TaskName, sim: SimConfig | None) -> Task:
    """The task a :class:`TaskConfig` (or a bare task name, with that task's default settings) describes.

    ``sim`` is what renders observations and drives the env; ``None`` builds the task symbolic only
    (its states, actions and transitions: what scoring reads), and rendering then refuses.
    """
    if not isinstance(task, TaskConfig) and task not in TASKS:
        raise ValueError(f"unknown task {task!r} (one of {', '.join(TASKS)})")
    spec = task if isinstance(task, TaskConfig) else TaskConfig.model_validate(task)
    if spec.name == "box_stacking":
        from sim.box.task import BoxStackingTask

        return BoxStackingTask(sim)
    if spec.name == "folding":
        from sim.folding import make_task

        return make_task(spec.folding, sim)
    if spec.name == "toy":
        from sim.toy import make_task as make_toy

        return make_toy(sim)
    raise ValueError(f"unknown task {spec.name!r} (one of {', '.join(TASKS)})")
