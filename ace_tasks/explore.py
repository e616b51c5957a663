"""Explore (paper Algorithm 3) and the E_b baseline, executed in the simulator.

The simulator is the task's Gymnasium environment (box: :class:`sim.box.env.BoxStackEnv`); an episode
starts from a random state (uniform over the 288, seeded). At each of the
``n_steps`` attempts the explorer proposes an action for the current observation O_i:

- ``ace`` (Algorithm 3): the SM's suggested set, minus the reverse of the last executed
  action (``no_undo``, paper Sec. V); for each u, z_n = LPM(z_i, u) and its L1 distance to
  the nearest covered state; the action whose prediction is farthest from every covered
  state is chosen. If the set is empty, a uniform draw from the allowed actions is used
  (counted as ``fallbacks``).
- ``baseline`` (E_b): a uniform draw from all 48 actions (minus the reverse of the last).

The simulator executes the action. A valid action gives O_{i+1} and the new action pair
(O_i, O_{i+1}, u), whose two observations join the covered states (T_z grows, as in
Algorithm 4 where every explored tuple joins the data). An invalid action changes
nothing physically; the state is reset to a new random one (paper Sec. V). The share of
valid attempts is the paper's % explore. True states are recorded for scoring only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from ace_tasks import lpm as lpm_mod
from ace_tasks import vae
from ace_tasks.compute import torch_threads
from ace_tasks.datasets import PairDataset, code_dtype
from ace_tasks.progress import Progress
from ace_tasks.progress import bar as progress_bar
from ace_tasks.suggestion import SuggestionModule
from configs.schema import ExploreConfig, SimConfig
from sim.task import Task


@dataclass(frozen=True)
class ExploreResult:
    """The new action pairs and what happened at every attempt."""

    pairs: PairDataset
    states: np.ndarray  # (n_steps,) true state when each action was proposed (scoring and tests only)
    attempted: np.ndarray  # (n_steps,) action id proposed
    valid: np.ndarray  # (n_steps,) bool, executed successfully
    fallbacks: int

    def stats(self) -> dict[str, float]:
        n = len(self.valid)
        return {"n_attempts": n, "n_valid": int(self.valid.sum()),
                "pct_valid": 100.0 * float(self.valid.mean()) if n else 0.0,
                "n_new_pairs": len(self.pairs), "n_resets": int((~self.valid).sum()), "fallbacks": self.fallbacks,
                "distinct_actions": int(len(np.unique(self.attempted)))}


def choose_farthest(z: np.ndarray, candidates: np.ndarray, model: lpm_mod.LPM, covered: np.ndarray) -> int:
    """Algorithm 3, lines 5-9: the candidate whose predicted next state is farthest from T_z."""
    pred = lpm_mod.predict(model, np.repeat(z[None], len(candidates), 0), candidates)
    _, dist = lpm_mod.nearest_covered(pred, covered)
    return int(candidates[int(np.argmax(dist))])


def explore(
    mode: Literal["ace", "baseline"],
    mm: vae.VAE,
    sm: SuggestionModule | None,
    lpm: lpm_mod.LPM | None,
    covered: np.ndarray,
    sim: SimConfig,
    cfg: ExploreConfig,
    seed: int,
    *,
    task: Task,
    progress: Progress = False,
) -> ExploreResult:
    """Run ``cfg.n_steps`` exploration attempts; returns the new pairs and the attempt log."""
    if mode == "ace" and (sm is None or lpm is None):
        raise ValueError("ACE exploration needs the SM and the LPM")
    with torch_threads(1):  # one observation at a time: many tiny operations (ace_tasks/compute.py)
        return _explore(mode, mm, sm, lpm, covered, task, sim.image_size, cfg, seed,
                        progress)


def _explore(mode, mm, sm, lpm, covered, task: Task, size: int, cfg, seed, progress) -> ExploreResult:
    env = task.make_env()
    reverse = task.reverse_ids()
    env_seed = int(np.random.SeedSequence([cfg.seed, seed]).generate_state(1)[0])
    rng = np.random.default_rng([cfg.seed, seed, 1])  # the explorer's own draws
    covered = [np.asarray(covered, np.float64)]
    img1, img2, acts, s1, s2 = [], [], [], [], []
    attempted = np.empty(cfg.n_steps, np.int64)
    visited = np.empty(cfg.n_steps, np.int64)
    valid = np.zeros(cfg.n_steps, bool)
    fallbacks = 0

    img, info = env.reset(seed=env_seed)
    z = vae.encode_images(mm, img[None])[0].astype(np.float64)
    last = None
    for t in progress_bar(range(cfg.n_steps), f"explore ({mode})", progress, unit="step"):
        allowed = task.action_set().copy()
        if cfg.no_undo and last is not None and reverse[last] >= 0:
            allowed[reverse[last]] = False
        if mode == "ace":
            cand = np.nonzero(sm.suggest(img[None])[0] & allowed)[0]
            if len(cand):
                u = choose_farthest(z, cand, lpm, np.concatenate(covered))
            else:
                fallbacks += 1
                u = int(rng.choice(np.nonzero(allowed)[0]))
        else:
            u = int(rng.choice(np.nonzero(allowed)[0]))
        attempted[t], visited[t] = u, info["state_index"]
        nimg, _, _, _, next_info = env.step(u)
        if next_info["valid"]:
            nz = vae.encode_images(mm, nimg[None])[0].astype(np.float64)
            img1.append(img)
            img2.append(nimg)
            acts.append(u)
            s1.append(info["state_index"])
            s2.append(next_info["state_index"])
            covered.append(np.stack([z, nz]))
            valid[t] = True
            img, info, z, last = nimg, next_info, nz, u
        else:  # nothing moved; start again from a new random state (paper Sec. V)
            img, info = env.reset()
            z = vae.encode_images(mm, img[None])[0].astype(np.float64)
            last = None
    return ExploreResult(_action_pairs(img1, img2, acts, s1, s2, task, size), visited, attempted, valid, fallbacks)


def _action_pairs(img1, img2, acts, s1, s2, task: Task, size: int) -> PairDataset:
    n = len(acts)
    ids = np.asarray(acts, np.int16)
    st1, st2 = np.asarray(s1, np.int16), np.asarray(s2, np.int16)
    dtype = code_dtype(task.code_high())
    return PairDataset(
        img1=np.stack(img1) if n else np.zeros((0, size, size, 3), np.uint8),
        img2=np.stack(img2) if n else np.zeros((0, size, size, 3), np.uint8),
        is_action=np.ones(n, bool),
        action=task.codes()[ids.astype(np.int64)].astype(dtype).reshape(n, 4),
        action_id=ids,
        state1=st1,
        state2=st2,
        grid1=task.state_arrays(st1),
        grid2=task.state_arrays(st2),
    )
