"""Training the Mapping Module (the VAE of ``ace_tasks/vae.py``) with the V2 loss and schedules.

Loss per batch of pairs (x1, x2, a), as in the public V2 code (``MM_algorithm.py``):

    L = (L(x1) + L(x2)) / 2 + gamma * mean_batch(D),   L(x) = REC(x) + beta * KL(x)
    D = (1 - a) * d + a * max(0, d_m - d),              d = ||z1 - z2||_1 of *sampled* latents

REC is the unit-variance Gaussian NLL summed over pixels (constant dropped). Because it is
a sum, a smaller image weakens it against beta*KL and gamma*D; ``rec_reference_size``
scales it by (reference / H)^2 to keep the public 256-px balance (reference section 6).
beta ramps up in steps; d_m grows by ``dm_step`` every ``dm_every`` epochs while the
classes still overlap (gap = min action distance - max similar distance <= 0, computed on
the epoch's sampled training distances, as in V2).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ace_tasks.compute import autocast, init_parameters, load_checkpoint, memory_format, save_atomic, set_generator
from ace_tasks.progress import Progress
from ace_tasks.progress import bar as progress_bar
from ace_tasks.progress import finish as finish_bar
from ace_tasks.vae import VAE, build_vae, device
from configs.schema import VAEConfig

# --- schedules -----------------------------------------------------------------------


def beta_at(epoch: int, cfg: VAEConfig) -> float:
    """V2's stepped ramp: beta_max / beta_steps more every beta_max_epoch / beta_steps epochs."""
    if cfg.beta_max_epoch <= 0:
        return cfg.beta_max
    period = cfg.beta_max_epoch / cfg.beta_steps
    return cfg.beta_max * min(1.0, math.floor(epoch / period) / cfg.beta_steps)


def lr_at(epoch: int, cfg: VAEConfig) -> float:
    lr = cfg.lr_schedule[0][1]
    for start, value in cfg.lr_schedule:
        if epoch >= start:
            lr = value
    return lr


# --- data ----------------------------------------------------------------------------


@dataclass(frozen=True)
class PairTensors:
    """Pairs for training, images kept as uint8 (N, 3, H, W) until a batch is drawn."""

    x1: torch.Tensor
    x2: torch.Tensor
    is_action: torch.Tensor  # (N,) float 0/1

    @classmethod
    def from_arrays(cls, img1: np.ndarray, img2: np.ndarray, is_action: np.ndarray) -> PairTensors:
        def chw(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).permute(0, 3, 1, 2).contiguous()

        return cls(chw(img1), chw(img2), torch.from_numpy(is_action.astype(np.float32)))

    def __len__(self) -> int:
        return len(self.is_action)

    def batch(self, idx: torch.Tensor, dev: torch.device, layout: torch.memory_format = torch.contiguous_format):
        def f(t: torch.Tensor) -> torch.Tensor:
            return t[idx].to(dev, non_blocking=True).float().div_(255.0).contiguous(memory_format=layout)

        return f(self.x1), f(self.x2), self.is_action[idx].to(dev)


def split_train_val(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Shuffle pair indices with ``seed``; the first ``val_fraction`` are validation (V2: 15%)."""
    order = np.random.default_rng(seed).permutation(n)
    n_val = int(round(val_fraction * n)) if n > 1 else 0
    n_val = min(max(n_val, 1 if val_fraction > 0 and n > 2 else 0), n - 1)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


# --- loss ----------------------------------------------------------------------------


def pair_loss(model: VAE, x1, x2, a, beta: float, gamma: float, dm: float, rec_scale: float,
              gen: torch.Generator | None = None, precision: str = "fp32"):
    """The MM loss of a batch (sampling noise from ``gen`` in training mode); returns (total,
    parts dict, d per pair). With ``precision="bf16"`` the networks run under autocast; the
    loss and everything it sums are computed in float32."""
    with autocast(precision, x1.device):
        r1, mu1, lv1, z1 = model(x1, gen)
        r2, mu2, lv2, z2 = model(x2, gen)
    r1, r2 = r1.float(), r2.float()  # no-ops in fp32

    def rec_kl(x, r, mu, lv):
        rec = 0.5 * (x - r).pow(2).flatten(1).sum(1).mean() * rec_scale  # (B, 3, H, W) -> scalar
        kl = (-0.5 * (1 + lv - mu.pow(2) - lv.exp()).sum(1)).mean()  # (B, latent) -> scalar
        return rec, kl

    rec1, kl1 = rec_kl(x1, r1, mu1, lv1)
    rec2, kl2 = rec_kl(x2, r2, mu2, lv2)
    d = (z1 - z2).abs().sum(1)  # (B,) L1 distance of the sampled latents
    act = ((1 - a) * d + a * torch.relu(dm - d)).mean()
    rec, kl = (rec1 + rec2) / 2, (kl1 + kl2) / 2
    total = rec + beta * kl + gamma * act
    return total, {"rec": rec.item(), "kl": kl.item(), "action": act.item()}, d.detach()


# --- training ------------------------------------------------------------------------


@dataclass(frozen=True)
class WarmStart:
    """Where to continue a trained MM from: its weights, the epoch its schedules (learning
    rate, beta) had reached, and the d_m its next epoch would use (paper Algorithm 4,
    "update models", read as continued training; ``ace.update.mm: continue``)."""

    weights: dict[str, torch.Tensor]
    epoch: int
    dm: float


@dataclass(frozen=True)
class TrainResult:
    """The trained model (final weights, in eval mode) and one dict of metrics per epoch.

    ``end_epoch`` is the epoch the schedules reached (the first epoch plus the epochs run)
    and ``dm`` the d_m a next epoch would use: what :class:`WarmStart` continues from."""

    model: VAE
    history: list[dict[str, float]]
    stop_reason: str
    end_epoch: int
    dm: float


def train_vae(
    pairs: PairTensors,
    image_size: int,
    cfg: VAEConfig,
    seed: int,
    *,
    checkpoint: Path | None = None,
    on_checkpoint: Callable[[Path], None] | None = None,
    init: WarmStart | None = None,
    precision: str = "fp32",
    channels_last: bool = False,
    progress: Progress = False,
) -> TrainResult:
    """Train the MM on pairs with the V2 loss and schedules.

    Args:
        pairs: the training pairs (all of them; the validation split is drawn here).
        image_size: H = W of the images.
        cfg: architecture, loss weights and schedule.
        seed: seeds the initial weights and the sampling noise (one generator, in that order),
            and the batch order (a second one); the split has its own ``cfg.split_seed``.
        checkpoint: if given, the state is saved there after every epoch and training
            resumes from it (same config and seed) after an interruption.
        on_checkpoint: called with ``checkpoint`` after each save (e.g. to copy it to a store
            other hosts resume from).
        init: continue a trained model instead of starting from random weights: its
            weights, d_m and schedule position; epochs then run from ``init.epoch`` up to
            ``cfg.max_epochs`` (``min_epochs`` counts from epoch 0 as well). The optimiser
            starts afresh.
        precision: ``fp32`` or ``bf16`` (mixed precision on a channels-last model; see
            ace_tasks/compute.py). fp32 gives exactly the floats of a plain fp32 loop, unless
            ``channels_last``.
        channels_last: the model and batches in channels-last memory in fp32 too (faster on CPU,
            other floats: :func:`ace_tasks.compute.memory_format`).
        progress: show a progress bar with the losses.

    Returns:
        The final model in eval mode (default memory layout), the per-epoch history and why training stopped.
    """
    data = _TrainingData.split(pairs, image_size, cfg, precision, channels_last)
    run = _start_training(image_size, cfg, seed, init, data)
    resumed = _resume_from_checkpoint(run, checkpoint, data.dev)
    stop_reason = "max_epochs"
    # Updated by hand (not iterated) so that an early stop can close it at 100 %.
    bar = progress_bar(None, "MM", progress, unit="epoch", initial=run.first + resumed, total=cfg.max_epochs)
    for epoch in range(run.first + resumed, cfg.max_epochs):
        record = _train_epoch(run, data, cfg, epoch)
        run.history.append(record)
        bar.update(1)
        bar.set_postfix(loss=f"{record['train_loss']:.1f}", rec=f"{record['train_rec']:.1f}",
                        dm=f"{record['dm']:.1f}", gap=f"{record['gap']:.2f}")
        stop_reason = run.end_epoch(epoch, record, cfg)
        if checkpoint is not None:
            save_atomic(run.checkpoint_state(), checkpoint)
            if on_checkpoint is not None:
                on_checkpoint(checkpoint)
        if stop_reason != "max_epochs":
            break
    finish_bar(bar)  # at 100 % after an early stop too
    run.model.to(memory_format=torch.contiguous_format).eval()  # type: ignore[call-overload]
    return TrainResult(run.model, run.history, stop_reason, end_epoch=run.first + len(run.history), dm=run.dm)


@dataclass(frozen=True)
class _TrainingData:
    """The pairs as one training sees them: its train/validation split, the device and memory
    layout batches go to, the precision and the REC scale (module docstring)."""

    pairs: PairTensors
    train_idx: np.ndarray
    val_idx: np.ndarray
    dev: torch.device
    layout: torch.memory_format
    precision: str
    rec_scale: float

    @classmethod
    def split(cls, pairs: PairTensors, image_size: int, cfg: VAEConfig, precision: str,
              channels_last: bool = False) -> _TrainingData:
        train_idx, val_idx = split_train_val(len(pairs), cfg.val_fraction, cfg.split_seed)
        rec_scale = (cfg.rec_reference_size / image_size) ** 2 if cfg.rec_reference_size else 1.0
        return cls(pairs, train_idx, val_idx, device(), memory_format(precision, channels_last), precision,
                   rec_scale)


@dataclass
class _Training:
    """What a training carries from epoch to epoch; all of it but ``first`` is its checkpoint."""

    model: VAE
    opt: torch.optim.Optimizer
    gen: torch.Generator  # the batch order
    noise: torch.Generator  # the initial weights, then the sampling noise and dropout
    first: int  # the schedules' epoch at the first epoch: 0, or a warm start's
    dm: float
    history: list[dict[str, float]] = field(default_factory=list)
    best_val: float = math.inf
    since_best: int = 0  # epochs since the best validation loss (patience)

    def end_epoch(self, epoch: int, record: dict[str, float], cfg: VAEConfig) -> str:
        """After ``epoch`` (its ``record`` in the history): the d_m update, the patience count
        and why training stops here (``max_epochs``: it does not)."""
        self.dm = _next_dm(epoch, record["gap"], self.dm, cfg)
        if record["val_loss"] < self.best_val:
            self.best_val, self.since_best = record["val_loss"], 0
        else:
            self.since_best += 1
        return _stop_reason(epoch, record["gap"], self.since_best, cfg)

    def checkpoint_state(self) -> dict:
        return {"model": self.model.state_dict(), "opt": self.opt.state_dict(), "gen": self.gen.get_state(),
                "noise": self.noise.get_state(), "history": self.history, "dm": self.dm,
                "best_val": self.best_val, "since_best": self.since_best}


_CHECKPOINT_KEYS = ("model", "opt", "gen", "noise", "history", "dm", "best_val", "since_best")


def _start_training(image_size: int, cfg: VAEConfig, seed: int, init: WarmStart | None,
                    data: _TrainingData) -> _Training:
    """The model (random initial weights from ``seed``, or a warm start's), a fresh Adam at the
    first epoch's learning rate, and the two generators."""
    noise = torch.Generator().manual_seed(seed)  # initial weights, then sampling noise and dropout
    model = init_parameters(build_vae(image_size, cfg), noise).to(data.dev).to(memory_format=data.layout)  # type: ignore[call-overload]
    set_generator(model, noise)
    first, dm = 0, cfg.dm_start
    if init is not None:
        if init.epoch >= cfg.max_epochs:
            raise ValueError(f"warm start at epoch {init.epoch}, but max_epochs is {cfg.max_epochs}")
        model.load_state_dict(init.weights)
        first, dm = init.epoch, init.dm
    opt = torch.optim.Adam(model.parameters(), lr=lr_at(first, cfg))
    gen = torch.Generator().manual_seed(seed)
    return _Training(model, opt, gen, noise, first, dm)


def _resume_from_checkpoint(run: _Training, checkpoint: Path | None, dev: torch.device) -> int:
    """Load ``checkpoint`` into ``run`` if there is one that loads; the epochs it had done (else 0)."""
    if (state := load_checkpoint(checkpoint, _CHECKPOINT_KEYS, map_location=dev)) is None:
        return 0
    run.model.load_state_dict(state["model"])
    run.opt.load_state_dict(state["opt"])
    run.gen.set_state(state["gen"])
    run.noise.set_state(state["noise"])
    run.history, run.dm, run.best_val, run.since_best = (state["history"], state["dm"], state["best_val"],
                                                         state["since_best"])
    return len(run.history)


def _train_epoch(run: _Training, data: _TrainingData, cfg: VAEConfig, epoch: int) -> dict[str, float]:
    """One epoch at the schedules' ``epoch`` (learning rate, beta) and the current d_m: its
    optimisation steps, then its record: mean training losses, validation loss, schedule
    values, the gap and the mean distances of the epoch's sampled latents."""
    beta, lr = beta_at(epoch, cfg), lr_at(epoch, cfg)
    losses, d_act, d_sim = _optimise(run, data, cfg, beta, lr)
    gap = _gap(d_act, d_sim, cfg.dm_gap_percentile)
    return {
        **losses,
        "val_loss": _validate(run.model, data, beta, cfg, run.dm),
        "beta": beta, "lr": lr, "dm": run.dm, "gap": gap,
        "mean_action_dist": float(d_act.mean()) if len(d_act) else math.nan,
        "mean_similar_dist": float(d_sim.mean()) if len(d_sim) else math.nan,
    }


def _optimise(run: _Training, data: _TrainingData, cfg: VAEConfig, beta: float, lr: float
              ) -> tuple[dict[str, float], torch.Tensor, torch.Tensor]:
    """An epoch's optimisation steps at learning rate ``lr``: (the mean losses, ``train_``-named;
    the sampled latent distances d of its action pairs; those of its similar pairs)."""
    for g in run.opt.param_groups:
        g["lr"] = lr
    run.model.train()
    sums = {"rec": 0.0, "kl": 0.0, "action": 0.0, "loss": 0.0}
    d_act, d_sim, n_batches = [], [], 0
    n_take = steps_per_epoch(len(data.train_idx), cfg) * cfg.batch_size
    if cfg.steps_reference_pairs is None:
        n_take = min(n_take, len(data.train_idx))  # one pass; a set smaller than a batch is one batch
    perm = _epoch_order(data.train_idx, n_take, run.gen)
    for b in range(-(-len(perm) // cfg.batch_size)):
        idx = perm[b * cfg.batch_size : (b + 1) * cfg.batch_size]
        x1, x2, a = data.pairs.batch(idx, data.dev, data.layout)
        loss, parts, d = pair_loss(run.model, x1, x2, a, beta, cfg.gamma, run.dm, data.rec_scale, run.noise,
                                   data.precision)
        run.opt.zero_grad(set_to_none=True)
        loss.backward()
        run.opt.step()
        for k, v in parts.items():
            sums[k] += v
        sums["loss"] += loss.item()
        n_batches += 1
        d_act.append(d[a > 0.5].cpu())
        d_sim.append(d[a < 0.5].cpu())
    return {f"train_{k}": v / n_batches for k, v in sums.items()}, torch.cat(d_act), torch.cat(d_sim)


def _next_dm(epoch: int, gap: float, dm: float, cfg: VAEConfig) -> float:
    """d_m for the next epoch: it grows while the classes still overlap (V2: checked every 5
    epochs after 0; with ``dm_always_grow``, at every check)."""
    if epoch > 0 and epoch % cfg.dm_every == 0 and (cfg.dm_always_grow or not gap > 0):
        dm += cfg.dm_step
    return dm


def _stop_reason(epoch: int, gap: float, since_best: int, cfg: VAEConfig) -> str:
    """Why training stops after ``epoch``: ``separated`` (gap > 0) or ``patience`` once
    ``min_epochs`` are done, else ``max_epochs`` (go on, up to the cap)."""
    done = epoch + 1 >= cfg.min_epochs
    if done and gap > 0 and cfg.stop_when_separated:
        return "separated"
    if done and since_best > cfg.patience:
        return "patience"
    return "max_epochs"


def steps_per_epoch(n_train: int, cfg: VAEConfig) -> int:
    """Optimisation steps per epoch: one pass over the training pairs (drop_last, as V2, but at
    least one batch), or over ``steps_reference_pairs`` pairs' training split when that is set."""
    if cfg.steps_reference_pairs is not None:
        n_train = cfg.steps_reference_pairs - int(round(cfg.val_fraction * cfg.steps_reference_pairs))
    return max(1, n_train // cfg.batch_size)


def _epoch_order(train_idx: np.ndarray, n: int, gen: torch.Generator) -> torch.Tensor:
    """``n`` training indices: whole shuffled passes over the data, as many as the epoch needs."""
    idx = torch.from_numpy(train_idx)
    passes = [idx[torch.randperm(len(idx), generator=gen)] for _ in range(max(1, -(-n // len(idx))))]
    return torch.cat(passes)[:n]


def _gap(d_act: torch.Tensor, d_sim: torch.Tensor, percentile: float) -> float:
    if len(d_act) == 0 or len(d_sim) == 0:
        return math.nan
    lo = torch.quantile(d_act, percentile / 100.0) if percentile else d_act.min()
    hi = torch.quantile(d_sim, 1 - percentile / 100.0) if percentile else d_sim.max()
    return float(lo - hi)


@torch.no_grad()
def _validate(model: VAE, data: _TrainingData, beta: float, cfg: VAEConfig, dm: float) -> float:
    if len(data.val_idx) == 0:
        return math.nan
    model.eval()
    total, n = 0.0, 0
    idx_all = torch.from_numpy(data.val_idx)
    for b in range(0, len(idx_all), cfg.batch_size):
        idx = idx_all[b : b + cfg.batch_size]
        x1, x2, a = data.pairs.batch(idx, data.dev, data.layout)
        loss, _, _ = pair_loss(model, x1, x2, a, beta, cfg.gamma, dm, data.rec_scale, precision=data.precision)
        total += loss.item() * len(idx)
        n += len(idx)
    return total / n


