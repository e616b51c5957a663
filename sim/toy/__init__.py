"""The toy task: a token on a ring of cells, for tests and a first look (:mod:`sim.toy.task`;
its Gymnasium environment: :mod:`sim.toy.env`)."""

from __future__ import annotations

from configs.schema import SimConfig
from sim.toy.env import ToyEnv
from sim.toy.task import ToyTask


def make_task(sim: SimConfig | None) -> ToyTask:
    """The toy task with its environment."""
    return ToyTask(sim, env=ToyEnv)
