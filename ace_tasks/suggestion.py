"""Suggestion Module (SM): which actions can be applied from an observation (paper Sec. IV-A).

1. Records: every observation from which the training data applies an action, with that
   action (the first image of each action pair; optionally the second image with the
   reverse action, ``use_reverse``, off by default as in the paper).
2. Siamese training pairs: two records with the same action are *similar*, two with
   different actions *dissimilar*. All such pairs would be quadratic in the data, so a
   bounded, balanced sample is drawn (``max_pairs``, half of each, seeded).
3. A shallow Siamese network (two conv layers, latent 12) is trained with the
   contrastive loss  s * d^2 + (1 - s) * max(0, margin - d)^2  (d Euclidean), 100 epochs.
4. HDBSCAN (scikit-learn) clusters the records' embeddings; each cluster is labelled with
   the set of actions applied from its members. HDBSCAN's noise points label nothing.
5. At run time an observation gets the set of the cluster of its nearest clustered record
   in the embedding (nearest member rather than nearest centroid: HDBSCAN clusters need
   not be convex).

Sets are returned as (n, n_actions) boolean masks over the task's action ids (box: 48).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.distance import cdist
from torch import nn

from ace_tasks.compute import autocast, init_parameters, memory_format, save_bytes
from ace_tasks.progress import Progress
from ace_tasks.progress import bar as progress_bar
from ace_tasks.vae import device
from configs.schema import SMConfig
from sim.task import Task, pick_groups


class Siamese(nn.Module):
    """Two stride-2 5x5 convolutions (a 2x2 max-pool between them) and a linear map to the embedding.

    The pool makes the second convolution (and the linear map) 4x cheaper; measured in
    docs/ace.md, it does not cost suggestion quality on this task.
    """

    def __init__(self, image_size: int, channels: tuple[int, int], latent_dim: int):
        super().__init__()
        if image_size < 16 or image_size % 8:
            raise ValueError(f"the SM needs an image size that is a multiple of 8 (>= 16), got {image_size}")
        c1, c2 = channels
        self.features = nn.Sequential(
            nn.Conv2d(3, c1, 5, 2, 2), nn.ReLU(), nn.MaxPool2d(2), nn.Conv2d(c1, c2, 5, 2, 2), nn.ReLU(), nn.Flatten()
        )
        self.head = nn.Linear(c2 * (image_size // 8) ** 2, latent_dim)
        self.image_size, self.channels, self.latent_dim = image_size, (c1, c2), latent_dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))


def records(img1: np.ndarray, img2: np.ndarray, is_action: np.ndarray, action_id: np.ndarray,
            use_reverse: bool, reverse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(images (n, H, W, 3), action ids (n,)) of the observations actions were applied from.

    ``reverse``: the task's reverse of each action id (-1: none; such records are not added)."""
    act = np.nonzero(np.asarray(is_action, bool))[0]
    images, ids = [img1[act]], [np.asarray(action_id)[act].astype(np.int64)]
    if use_reverse:
        rev = np.asarray(reverse)[ids[0]]
        images.append(img2[act][rev >= 0])
        ids.append(rev[rev >= 0].astype(np.int64))
    return np.concatenate(images), np.concatenate(ids)


def sample_pairs(action_ids: np.ndarray, max_pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A balanced sample of record pairs: (first (m,), second (m,), similar (m,) float 0/1).

    Similar pairs share the action id, dissimilar ones differ; no record is paired with itself.
    Half of ``max_pairs`` each, fewer similar ones if the data has fewer distinct such pairs.
    """
    rng = np.random.default_rng(seed)
    ids = np.asarray(action_ids)
    n, half = len(ids), max_pairs // 2
    groups = [np.nonzero(ids == u)[0] for u in np.unique(ids)]
    groups = [g for g in groups if len(g) >= 2]
    n_sim_possible = sum(len(g) * (len(g) - 1) // 2 for g in groups)
    n_sim = min(half, n_sim_possible)
    sim: set[tuple[int, int]] = set()
    if n_sim:
        sizes = np.array([len(g) * (len(g) - 1) / 2 for g in groups])
        while len(sim) < n_sim:
            for gi in rng.choice(len(groups), size=n_sim - len(sim), p=sizes / sizes.sum()):
                a, b = rng.choice(groups[gi], size=2, replace=False)
                sim.add((min(a, b), max(a, b)))
    n_dis_possible = n * (n - 1) // 2 - n_sim_possible
    n_dis = min(half, n_dis_possible)
    dis: set[tuple[int, int]] = set()
    while len(dis) < n_dis:
        a, b = rng.integers(0, n, size=(2, 4 * (n_dis - len(dis))))
        for x, y in zip(a, b):
            if ids[x] != ids[y] and len(dis) < n_dis:
                dis.add((min(x, y), max(x, y)))
    pairs = sorted(sim) + sorted(dis)
    first = np.array([p[0] for p in pairs], dtype=np.int64)
    second = np.array([p[1] for p in pairs], dtype=np.int64)
    similar = np.r_[np.ones(len(sim)), np.zeros(len(dis))].astype(np.float32)
    order = rng.permutation(len(pairs))
    return first[order], second[order], similar[order]


def contrastive_loss(e1: torch.Tensor, e2: torch.Tensor, similar: torch.Tensor, margin: float) -> torch.Tensor:
    d = (e1 - e2).pow(2).sum(1).add(1e-12).sqrt()
    return (similar * d.pow(2) + (1 - similar) * torch.relu(margin - d).pow(2)).mean() / 2


def _tensor(images: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float().div_(255.0)


@torch.no_grad()
def embed(model: Siamese, images: np.ndarray, batch_size: int = 512) -> np.ndarray:
    """Embeddings (n, latent) of uint8 images (n, H, W, 3), in eval mode."""
    model.eval()
    dev = next(model.parameters()).device
    out = [model(_tensor(images[b : b + batch_size]).to(dev)).cpu() for b in range(0, len(images), batch_size)]
    return torch.cat(out).numpy().astype(np.float64) if out else np.zeros((0, model.latent_dim))


@dataclass
class SuggestionModule:
    """The trained network, its clustered records and each cluster's action set."""

    model: Siamese
    members: np.ndarray  # (m, latent) embeddings of the clustered records
    member_cluster: np.ndarray  # (m,) cluster index of each
    cluster_actions: np.ndarray  # (K, 48) bool: actions applied from each cluster's members
    history: list[float]
    n_records: int
    n_noise: int

    def suggest(self, images: np.ndarray) -> np.ndarray:
        """(n, n_actions) bool: the action set of the cluster nearest to each observation."""
        if len(images) == 0:
            return np.zeros((0, self.cluster_actions.shape[1]), dtype=bool)
        e = embed(self.model, images)
        nearest = cdist(e, self.members).argmin(1)
        return self.cluster_actions[self.member_cluster[nearest]]

    def stats(self) -> dict[str, float]:
        sizes = self.cluster_actions.sum(1)
        return {"n_records": self.n_records, "n_clusters": len(self.cluster_actions), "n_noise": self.n_noise,
                "mean_set_size": float(sizes.mean()) if len(sizes) else 0.0,
                "final_loss": self.history[-1] if self.history else float("nan")}


def train_sm(img1: np.ndarray, img2: np.ndarray, is_action: np.ndarray, action_id: np.ndarray, cfg: SMConfig,
             seed: int, *, task: Task, precision: str = "fp32", channels_last: bool = False,
             progress: Progress = False) -> SuggestionModule:
    """Build the SM from a pair dataset's action pairs (steps 1-4 of the module docstring).

    ``precision="bf16"`` trains the network under autocast on a channels-last model (the
    contrastive loss in float32), as ``channels_last`` does in fp32; the embeddings that are
    clustered are computed in float32.
    ``cfg.group_by="pick"`` makes two records similar when their actions share the pick (the
    paper's folding SM); the clusters are still labelled with the actions applied.
    """
    images, ids = records(img1, img2, is_action, action_id, cfg.use_reverse, task.reverse_ids())
    if len(ids) < 2:
        raise ValueError("the SM needs at least two action pairs")
    keys = ids if cfg.group_by == "action" else pick_groups(task)[ids]
    first, second, similar = sample_pairs(keys, cfg.max_pairs, seed)
    dev, layout = device(), memory_format(precision, channels_last)
    model = init_parameters(Siamese(images.shape[1], cfg.channels, cfg.latent_dim),
                            torch.Generator().manual_seed(seed)).to(dev).to(memory_format=layout)  # type: ignore[call-overload]
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    x = torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2)  # uint8, converted per batch
    gen = torch.Generator().manual_seed(seed)
    history = []
    bar = progress_bar(range(cfg.epochs), "SM", progress, unit="epoch")
    for _ in bar:
        model.train()
        perm = torch.randperm(len(first), generator=gen)
        total = 0.0
        for b in range(0, len(perm), cfg.batch_size):
            idx = perm[b : b + cfg.batch_size].numpy()
            x1 = x[first[idx]].to(dev).float().div_(255.0).contiguous(memory_format=layout)
            x2 = x[second[idx]].to(dev).float().div_(255.0).contiguous(memory_format=layout)
            s = torch.from_numpy(similar[idx]).to(dev)
            with autocast(precision, dev):
                e1, e2 = model(x1), model(x2)
            loss = contrastive_loss(e1.float(), e2.float(), s, cfg.margin)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
        history.append(total / len(perm))
        bar.set_postfix(loss=f"{history[-1]:.4f}")
    model = model.cpu().to(memory_format=torch.contiguous_format).eval()
    emb = embed(model, images)
    from sklearn.cluster import HDBSCAN  # here: scikit-learn costs every process seconds to import

    labels = HDBSCAN(min_cluster_size=cfg.min_cluster_size, min_samples=cfg.min_samples, copy=True).fit(emb).labels_
    if (labels < 0).all():  # no structure found: one cluster of everything
        labels = np.zeros(len(labels), dtype=np.int64)
    keep = labels >= 0
    k = int(labels.max()) + 1
    cluster_actions = np.zeros((k, task.n_actions), dtype=bool)
    cluster_actions[labels[keep], ids[keep]] = True
    return SuggestionModule(model, emb[keep], labels[keep], cluster_actions, history, len(ids), int((~keep).sum()))


def save_sm(sm: SuggestionModule, path: Path) -> None:
    """Write the SM; an equal SM gives equal bytes (:func:`ace_tasks.compute.save_bytes`)."""
    m = sm.model
    Path(path).write_bytes(save_bytes({
        "image_size": m.image_size, "channels": list(m.channels), "latent_dim": m.latent_dim, "state": m.state_dict(),
        "members": sm.members, "member_cluster": sm.member_cluster, "cluster_actions": sm.cluster_actions,
        "history": sm.history, "n_records": sm.n_records, "n_noise": sm.n_noise}))


def load_sm(path: Path) -> SuggestionModule:
    d = torch.load(path, map_location="cpu", weights_only=False)
    model = Siamese(d["image_size"], tuple(d["channels"]), d["latent_dim"])
    model.load_state_dict(d["state"])
    return SuggestionModule(model.eval(), d["members"], d["member_cluster"], d["cluster_actions"], d["history"],
                            d["n_records"], d["n_noise"])
