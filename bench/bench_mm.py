"""Benchmark: MM training throughput of the project's training step vs a plain PyTorch loop.

All run the same model, loss and batches (images per second, two images per pair). The
target ratio compares the step with a plain loop doing the same work (training batches,
then the validation pass the step's early stopping needs): what the step adds is its
bookkeeping (schedules, d_m gap, per-epoch metrics, progress). The cost of the validation
pass itself is printed too, from a third loop with training batches only.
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
from ace_tasks.compute import init_parameters
from configs.loader import load_config


def plain_loop(data: vae.PairTensors, image_size: int, cfg, seed: int, epochs: int, validate: bool) -> float:
    """The same training as train_vae with nothing else: returns seconds.

    With ``validate``, each epoch also runs the forward pass over the validation pairs that
    ``train_vae`` runs (its early stopping needs the validation loss), as any training loop
    with early stopping does; without it, training batches only.
    """
    dev = vae.device()
    noise = torch.Generator().manual_seed(seed)  # as train_vae: initial weights, then sampling noise
    model = init_parameters(vae.build_vae(image_size, cfg), noise).to(dev)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    n = len(data)
    rec_scale = (cfg.rec_reference_size / image_size) ** 2 if cfg.rec_reference_size else 1.0
    train_n = n - int(round(cfg.val_fraction * n))
    val = torch.arange(train_n, n)
    t0 = time.perf_counter()
    for _ in range(epochs):
        model.train()
        perm = torch.randperm(train_n, generator=gen)
        for b in range(train_n // cfg.batch_size):
            x1, x2, a = data.batch(perm[b * cfg.batch_size : (b + 1) * cfg.batch_size], dev)
            loss, _, _ = vae.pair_loss(model, x1, x2, a, 1.0, cfg.gamma, 1.0, rec_scale, noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if validate:
            model.eval()
            with torch.no_grad():
                for b in range(0, len(val), cfg.batch_size):
                    x1, x2, a = data.batch(val[b : b + cfg.batch_size], dev)
                    vae.pair_loss(model, x1, x2, a, 1.0, cfg.gamma, 1.0, rec_scale, noise)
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
    step_t, plain_t, bare_t = [], [], []
    for r in range(args.repeats):  # alternating, so a change in the machine's load hits all three
        t0 = time.perf_counter()
        vae.train_vae(data, size, vcfg, seed=r)
        step_t.append(time.perf_counter() - t0)
        plain_t.append(plain_loop(data, size, vcfg, r, epochs, validate=True))
        bare_t.append(plain_loop(data, size, vcfg, r, epochs, validate=False))
    s, p, b = (statistics.median(t) for t in (step_t, plain_t, bare_t))
    ratios = [pt / st for st, pt in zip(step_t, plain_t)]
    print(f"device {vae.device()}, torch threads {torch.get_num_threads()}, image {size} px, {n} pairs, "
          f"{epochs} epochs x {args.repeats} repeats (medians)")
    print("| loop | median s | training images / s | s / epoch | epochs / min |")
    print("|---|---|---|---|---|")
    for name, t in (("project step (train_vae: training + validation pass)", s),
                    ("plain PyTorch loop, same training + validation pass", p),
                    ("plain PyTorch loop, training batches only", b)):
        print(f"| {name} | {t:.2f} | {images / t:.0f} | {t / epochs:.2f} | {60 * epochs / t:.2f} |")
    print(f"throughput ratio step / plain = {statistics.median(ratios):.3f} (median of per-repeat ratios; "
          f"target >= 0.95); the validation pass itself costs {100 * (p - b) / b:.1f} % of the training time")


if __name__ == "__main__":
    main()
