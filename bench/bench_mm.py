"""Benchmark: MM training throughput of the project's training step vs a plain PyTorch loop.

Both run the same model, loss and batches (images per second, two images per pair);
the ratio tells what the step adds (schedules, gap bookkeeping, validation, progress).
Runs alternate, several repetitions, medians quoted. Target ratio >= 0.95.

    python bench/bench_mm.py           # default profile image size, T_100-sized data
    python bench/bench_mm.py --tiny    # seconds, for CI
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from ace_tasks import vae
from configs.loader import load_config


def plain_loop(data: vae.PairTensors, image_size: int, cfg, seed: int, epochs: int) -> float:
    """The same training as train_vae with nothing else: returns seconds."""
    dev = vae.device()
    torch.manual_seed(seed)
    model = vae.build_vae(image_size, cfg).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    n = len(data)
    rec_scale = (cfg.rec_reference_size / image_size) ** 2 if cfg.rec_reference_size else 1.0
    train_n = n - int(round(cfg.val_fraction * n))
    t0 = time.perf_counter()
    for _ in range(epochs):
        model.train()
        perm = torch.randperm(train_n, generator=gen)
        for b in range(train_n // cfg.batch_size):
            x1, x2, a = data.batch(perm[b * cfg.batch_size : (b + 1) * cfg.batch_size], dev)
            loss, _, _ = vae.pair_loss(model, x1, x2, a, 1.0, cfg.gamma, 1.0, rec_scale)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config("smoke" if args.tiny else "default")
    size, n = cfg.sim.image_size, (64 if args.tiny else 2500)
    epochs = 1 if args.tiny else args.epochs
    vcfg = cfg.vae.model_copy(update={"max_epochs": epochs, "min_epochs": epochs})
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    data = vae.PairTensors.from_arrays(img, img[::-1].copy(), np.arange(n) % 3 != 0)
    train_n = n - int(round(vcfg.val_fraction * n))
    images = 2 * (train_n // vcfg.batch_size) * vcfg.batch_size * epochs
    step_t, plain_t = [], []
    for r in range(args.repeats):
        t0 = time.perf_counter()
        vae.train_vae(data, size, vcfg, seed=r)
        step_t.append(time.perf_counter() - t0)
        plain_t.append(plain_loop(data, size, vcfg, r, epochs))
    s, p = statistics.median(step_t), statistics.median(plain_t)
    print(f"device {vae.device()}, torch threads {torch.get_num_threads()}, image {size} px, {n} pairs, "
          f"{epochs} epochs x {args.repeats} repeats")
    print("| loop | median s | images / s | s / epoch |")
    print("|---|---|---|---|")
    print(f"| project step (train_vae, incl. validation) | {s:.2f} | {images / s:.0f} | {s / epochs:.2f} |")
    print(f"| plain PyTorch loop | {p:.2f} | {images / p:.0f} | {p / epochs:.2f} |")
    print(f"throughput ratio step / plain = {p / s:.3f} (target >= 0.95)")


if __name__ == "__main__":
    main()
