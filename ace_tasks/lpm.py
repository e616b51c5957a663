"""Latent Prediction Model (LPM) and its reliable variant LPM-R (paper Sec. IV-A).

The LPM approximates the latent dynamics (z, u) -> z': an MLP with two hidden layers of
100 units, trained on the action pairs' encoder means. It predicts the change of z
(z' = z + MLP(z, u)); that is the same function class, and it starts from "nothing
moves" instead of from noise.

Action encoding: the task's action features (:meth:`sim.task.Task.action_features`), a table
the model carries. Box stacking: the four grid coordinates (pick column, pick level, place
column, place level) each one-hot over {0, 1, 2}, 12 numbers; it says what is common to
actions that share a pick or a place cell, which a one-hot over the 48 ids would hide.
Folding: the pick and place bins, each coordinate one-hot.

LPM-R (paper: "reliable only if it falls within the covered subspace"): a prediction
counts only if min over T_z of its L1 distance is below epsilon, the union of epsilon
balls around the covered states (reference 7.16), not distance to node centroids.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.distance import cdist
from torch import nn

from ace_tasks.compute import init_parameters, save_bytes, torch_threads
from ace_tasks.progress import Progress
from ace_tasks.progress import bar as progress_bar
from ace_tasks.vae import device
from configs.schema import LPMConfig
from sim.task import Task


def encode_actions(action_ids: np.ndarray, features: np.ndarray) -> np.ndarray:
    """(n,) action ids -> (n, k) float32 rows of the task's action features (box: k = 12)."""
    table = np.asarray(features, np.float32)
    return table[np.asarray(action_ids, np.int64).ravel()]


class LPM(nn.Module):
    """(z, u) -> z' as z + MLP([z, features of u]); ``features`` is the task's table (n_actions, k)."""

    def __init__(self, latent_dim: int, hidden: tuple[int, ...], features: np.ndarray):
        super().__init__()
        self.features = np.asarray(features, np.float32)
        layers, width = [], latent_dim + self.features.shape[1]
        for h in hidden:
            layers += [nn.Linear(width, h), nn.ReLU()]
            width = h
        layers.append(nn.Linear(width, latent_dim))
        self.net = nn.Sequential(*layers)
        self.latent_dim, self.hidden = latent_dim, tuple(hidden)

    def forward(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return z + self.net(torch.cat([z, u], dim=1))


def transitions(z1: np.ndarray, z2: np.ndarray, action_id: np.ndarray, use_reverse: bool,
                reverse: np.ndarray):
    """The LPM's training triples (z, u, z') from action pairs (optionally both directions, where
    the task has a reverse action: ``reverse[u]``, -1 for none)."""
    z1, z2, u = np.asarray(z1), np.asarray(z2), np.asarray(action_id, dtype=np.int64)
    if use_reverse and len(u):
        rev = np.asarray(reverse)[u]
        ok = rev >= 0
        z1, z2, u = np.concatenate([z1, z2[ok]]), np.concatenate([z2, z1[ok]]), np.concatenate([u, rev[ok]])
    return z1, u, z2


@dataclass(frozen=True)
class LPMResult:
    model: LPM
    history: list[float]  # mean training L1 error per epoch


def train_lpm(z1: np.ndarray, z2: np.ndarray, action_id: np.ndarray, cfg: LPMConfig, seed: int,
              *, task: Task, progress: Progress = False) -> LPMResult:
    """Fit the LPM on action pairs (encoder means ``z1 -> z2`` under ``action_id``) with an L1 loss."""
    zin, u, zout = transitions(z1, z2, action_id, cfg.use_reverse, task.reverse_ids())
    features = task.action_features()
    if len(u) == 0:
        raise ValueError("the LPM needs at least one action pair")
    dev = device()
    with torch_threads(1):
        model = init_parameters(LPM(zin.shape[1], cfg.hidden, features),
                                torch.Generator().manual_seed(seed)).to(dev)
        opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        zt = torch.as_tensor(zin, dtype=torch.float32, device=dev)
        ut = torch.as_tensor(encode_actions(u, features), device=dev)
        yt = torch.as_tensor(zout, dtype=torch.float32, device=dev)
        gen = torch.Generator().manual_seed(seed)
        history = []
        for _ in progress_bar(range(cfg.epochs), "LPM", progress, unit="epoch"):
            model.train()
            perm = torch.randperm(len(zt), generator=gen).to(dev)
            total = 0.0
            for b in range(0, len(perm), cfg.batch_size):
                idx = perm[b : b + cfg.batch_size]
                loss = (model(zt[idx], ut[idx]) - yt[idx]).abs().sum(1).mean()
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            history.append(total / len(perm))
    model.eval()
    return LPMResult(model.cpu(), history)  # type: ignore[arg-type]  # Module.cpu() returns self


@torch.no_grad()
def predict(model: LPM, z: np.ndarray, action_ids: np.ndarray) -> np.ndarray:
    """Next latents (n, d) for latents ``z`` (n, d) under ``action_ids`` (n,)."""
    if len(action_ids) == 0:
        return np.zeros((0, model.latent_dim))
    model.eval()
    zt = torch.as_tensor(np.asarray(z), dtype=torch.float32)
    ut = torch.as_tensor(encode_actions(action_ids, np.asarray(model.features)))
    with torch_threads(1):
        return model(zt, ut).numpy().astype(np.float64)


def nearest_covered(pred: np.ndarray, covered: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """For each prediction, the index of the nearest covered state in L1 and that distance."""
    idx = np.empty(len(pred), dtype=np.int64)
    dist = np.empty(len(pred))
    for b in range(0, len(pred), chunk):
        d = cdist(pred[b : b + chunk], covered, "cityblock")
        idx[b : b + chunk] = d.argmin(1)
        dist[b : b + chunk] = d[np.arange(len(d)), idx[b : b + chunk]]
    return idx, dist


def reliable(pred: np.ndarray, covered: np.ndarray, epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    """LPM-R: (mask of reliable predictions, index of their nearest covered state).

    A prediction is reliable if its L1 distance to the nearest covered state is < epsilon.
    """
    idx, dist = nearest_covered(pred, covered)
    return dist < epsilon, idx


def save_lpm(model: LPM, path: Path) -> None:
    Path(path).write_bytes(save_bytes({"latent_dim": model.latent_dim, "hidden": list(model.hidden),
                                       "features": model.features, "state": model.state_dict()}))


def load_lpm(path: Path) -> LPM:
    d = torch.load(path, map_location="cpu", weights_only=False)
    model = LPM(d["latent_dim"], tuple(d["hidden"]), d["features"])
    model.load_state_dict(d["state"])
    return model.eval()


