"""Symbolic box-stacking task: states, actions and the true transition function.

The scene is the front view of a 3x3 grid (3 columns on a table x 3 levels) holding
4 unique boxes (ACE paper, Sec. "Simulation results"; reference section 1.1-1.2).

Conventions used everywhere in this project:

- A state is 3 columns, each a bottom-to-top tuple of box ids (0-3); 4 boxes in all,
  at most 3 per column. There are exactly 288 states.
- Levels are counted from the ground: level 0 is the cell on the table.
  (The public LSR data uses image rows, 0 = top; we do not.)
- An action is ``(pick_col, pick_level, place_col, place_level)``. It is valid iff the
  columns differ, the pick cell holds the top box of its column, and the place cell is
  the first free cell of a column with fewer than 3 boxes. There are exactly 48
  distinct actions; each has a stable id 0-47 (lexicographic order of the 4-tuple).
- ``STATES`` fixes a canonical index 0-287 for every state.

Ground truth from this module is for data generation and scoring only.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import cache
from typing import NamedTuple

import numpy as np

N_COLUMNS = 3
N_LEVELS = 3
N_BOXES = 4
EMPTY = -1


class Action(NamedTuple):
    """A pick-and-place action; levels are counted from the ground (0 = table)."""

    pick_col: int
    pick_level: int
    place_col: int
    place_level: int

    def reversed(self) -> Action:
        """The action that undoes this one (swap pick and place)."""
        return Action(self.place_col, self.place_level, self.pick_col, self.pick_level)


@dataclass(frozen=True, order=True)
class BoxState:
    """Which box sits in which cell: ``columns[c]`` lists box ids from the ground up."""

    columns: tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]

    def __post_init__(self) -> None:
        if len(self.columns) != N_COLUMNS:
            raise ValueError(f"a state has {N_COLUMNS} columns, got {len(self.columns)}")
        boxes = sorted(b for col in self.columns for b in col)
        if boxes != list(range(N_BOXES)):
            raise ValueError(f"a state holds each of the boxes 0-{N_BOXES - 1} once, got {self.columns}")
        if any(len(col) > N_LEVELS for col in self.columns):
            raise ValueError(f"a column holds at most {N_LEVELS} boxes, got {self.columns}")

    @property
    def heights(self) -> tuple[int, int, int]:
        return tuple(len(col) for col in self.columns)  # type: ignore[return-value]

    @property
    def index(self) -> int:
        """Canonical index 0-287."""
        return _index_of()[self]

    def grid(self) -> np.ndarray:
        """Explicit grid form: ``grid[col, level]`` = box id, or -1 for an empty cell."""
        g = np.full((N_COLUMNS, N_LEVELS), EMPTY, dtype=np.int8)
        for c, col in enumerate(self.columns):
            g[c, : len(col)] = col
        return g

    @classmethod
    def from_grid(cls, grid: np.ndarray) -> BoxState:
        """Inverse of :meth:`grid`; rejects floating boxes."""
        columns = []
        for c in range(N_COLUMNS):
            col = [int(b) for b in grid[c]]
            height = sum(b != EMPTY for b in col)
            if any(b == EMPTY for b in col[:height]):
                raise ValueError(f"column {c} has a floating box: {col}")
            columns.append(tuple(col[:height]))
        return cls(tuple(columns))  # type: ignore[arg-type]

    def is_valid(self, action: Action) -> bool:
        """Whether ``action`` obeys the task's rules in this state."""
        pc, pl, qc, ql = action
        if pc == qc or not (0 <= pc < N_COLUMNS and 0 <= qc < N_COLUMNS):
            return False
        h = self.heights
        # Only the top box of a column can be picked; boxes cannot float.
        return pl == h[pc] - 1 and ql == h[qc] and h[qc] < N_LEVELS

    def apply(self, action: Action) -> BoxState:
        """The successor state; raises ``ValueError`` for an invalid action."""
        if not self.is_valid(action):
            raise ValueError(f"action {tuple(action)} is not valid in state {self.columns}")
        cols = [list(col) for col in self.columns]
        box = cols[action.pick_col].pop()
        cols[action.place_col].append(box)
        return BoxState(tuple(tuple(col) for col in cols))  # type: ignore[arg-type]

    def __str__(self) -> str:
        return "|".join("".join(str(b) for b in col) or "-" for col in self.columns)


def _enumerate_states() -> tuple[BoxState, ...]:
    """All states, ordered by height profile (lexicographic), then box permutation."""
    profiles = [
        h for h in itertools.product(range(N_LEVELS + 1), repeat=N_COLUMNS) if sum(h) == N_BOXES
    ]
    states = []
    for h in profiles:
        for perm in itertools.permutations(range(N_BOXES)):
            cols, start = [], 0
            for height in h:
                cols.append(tuple(perm[start : start + height]))
                start += height
            states.append(BoxState(tuple(cols)))  # type: ignore[arg-type]
    return tuple(states)


def _enumerate_actions() -> tuple[Action, ...]:
    """Every action valid in at least one state, in lexicographic order."""
    actions = set()
    for s in STATES:
        h = s.heights
        for pc, qc in itertools.permutations(range(N_COLUMNS), 2):
            if h[pc] > 0 and h[qc] < N_LEVELS:
                actions.add(Action(pc, h[pc] - 1, qc, h[qc]))
    return tuple(sorted(actions))


STATES: tuple[BoxState, ...] = _enumerate_states()
ACTIONS: tuple[Action, ...] = _enumerate_actions()
N_STATES = len(STATES)
N_ACTIONS = len(ACTIONS)
ACTION_ID: dict[Action, int] = {a: i for i, a in enumerate(ACTIONS)}


@cache
def _index_of() -> dict[BoxState, int]:
    return {s: i for i, s in enumerate(STATES)}


def action_id(action: Action | tuple[int, int, int, int]) -> int:
    """Stable id 0-47 of an action; ``KeyError`` for a 4-tuple that is never valid."""
    return ACTION_ID[Action(*action)]


@cache
def transition_table() -> np.ndarray:
    """``T[s, u]`` = index of the successor of state ``s`` under action id ``u``, or -1."""
    table = np.full((N_STATES, N_ACTIONS), -1, dtype=np.int16)
    for i, s in enumerate(STATES):
        for u, a in enumerate(ACTIONS):
            if s.is_valid(a):
                table[i, u] = s.apply(a).index
    table.setflags(write=False)
    return table


def reverse_action_id(u: int) -> int:
    """Id of the action that undoes action id ``u``."""
    return ACTION_ID[ACTIONS[u].reversed()]


def transition_graph():
    """The true directed transition graph as a ``networkx.DiGraph`` on state indices.

    Edge attribute ``action`` holds the action id. Used for tests and scoring only.
    """
    import networkx as nx

    g = nx.DiGraph()
    g.add_nodes_from(range(N_STATES))
    table = transition_table()
    for s, u in zip(*np.nonzero(table >= 0)):
        g.add_edge(int(s), int(table[s, u]), action=int(u))
    return g
