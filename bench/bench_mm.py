"""Benchmark: MM (and SM) training throughput: fp32 against bf16 mixed precision, and the
project's training step against a plain PyTorch loop.

All run the same model, loss and batches (images per second, two images per pair). Two ratios:

- bf16 / fp32: the project step with ``precision="bf16"`` (autocast, channels-last; see
  ace_tasks/compute.py) against the same step in fp32. Target >= 1.8 on a CPU with AMX.
- step / plain: the step against a plain loop doing the same work (training batches, then the
  validation pass the step's early stopping needs): what the step adds is its bookkeeping
  (schedules, d_m gap, per-epoch metrics, progress). Target >= 0.95, in each precision.
- fp32 channels-last / fp32 (issue 36): the step with ``compute.channels_last`` (oneDNN's
  kernels for that layout; other floats) against the default layout, for the MM and the SM.

bf16 runs only where the CPU has bf16 units (or with ``--bf16``): elsewhere oneDNN emulates it,
about 10 times slower than fp32, and nobody would train that way.

The cost of the validation pass itself is printed too, from a loop with training batches only.
The SM's training (the Siamese network, contrastive loss) is timed in both precisions as well.
Runs alternate, several repetitions, medians quoted.

    python bench/bench_mm.py           # default profile image size, T_100-sized data
    python bench/bench_mm.py --tiny    # seconds, for CI (one repetition)
    python bench/bench_mm.py --profile # also torch's profile of the fp32 step, by operator
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from ace_tasks import suggestion, vae, vae_training
from ace_tasks.compute import cpu_has_native_bf16, init_parameters, memory_format
from configs.loader import load_config
from sim.task import get_task


def plain_loop(data: vae_training.PairTensors, image_size: int, cfg, seed: int, epochs: int, validate: bool,
               precision: str = "fp32") -> float:
    """The same training as train_vae with nothing else: returns seconds.

    With ``validate``, each epoch also runs the forward pass over the validation pairs that
    ``train_vae`` runs (its early stopping needs the validation loss), as any training loop
    with early stopping does; without it, training batches only.
    """
    dev, layout = vae.device(), memory_format(precision)
    noise = torch.Generator().manual_seed(seed)  # as train_vae: initial weights, then sampling noise
    model = init_parameters(vae.build_vae(image_size, cfg), noise).to(dev, memory_format=layout)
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
            x1, x2, a = data.batch(perm[b * cfg.batch_size : (b + 1) * cfg.batch_size], dev, layout)
            loss, _, _ = vae_training.pair_loss(model, x1, x2, a, 1.0, cfg.gamma, 1.0, rec_scale, noise, precision)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        if validate:
            model.eval()
            with torch.no_grad():
                for b in range(0, len(val), cfg.batch_size):
                    x1, x2, a = data.batch(val[b : b + cfg.batch_size], dev, layout)
                    vae_training.pair_loss(model, x1, x2, a, 1.0, cfg.gamma, 1.0, rec_scale, noise, precision)
    return time.perf_counter() - t0


def sm_seconds(img1, img2, act, aid, cfg, seed: int, precision: str, channels_last: bool = False) -> float:
    t0 = time.perf_counter()
    suggestion.train_sm(img1, img2, act, aid, cfg, seed, task=get_task("box_stacking", None), precision=precision,
                        channels_last=channels_last)
    return time.perf_counter() - t0


def profile_step(data: vae_training.PairTensors, size: int, vcfg, channels_last: bool) -> str:
    """torch's profile of one epoch of the fp32 step, the operators by their own CPU time."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        vae_training.train_vae(data, size, vcfg, seed=0, channels_last=channels_last)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--repeats", type=int, help="repetitions (default 3; 1 with --tiny)")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (compute.threads)")
    ap.add_argument("--bf16", action="store_true", help="time bf16 on a CPU without bf16 units too (emulated)")
    ap.add_argument("--profile", action="store_true", help="print the operator profile of the fp32 step")
    args = ap.parse_args()
    if args.repeats is None:
        args.repeats = 1 if args.tiny else 3  # tiny (CI): that every loop runs, not a measurement
    torch.set_num_threads(args.threads)
    cfg = load_config("smoke" if args.tiny else "default")
    size, n = cfg.sim.image_size, (64 if args.tiny else 2500)
    epochs = 1 if args.tiny else args.epochs
    vcfg = cfg.vae.model_copy(update={"max_epochs": epochs, "min_epochs": epochs})
    smcfg = cfg.ace.sm.model_copy(update={"epochs": 1 if args.tiny else 5})
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (n, size, size, 3), dtype=np.uint8)
    act = np.arange(n) % 3 != 0
    aid = rng.integers(0, 48, n)
    data = vae_training.PairTensors.from_arrays(img, img[::-1].copy(), act)
    train_n = n - int(round(vcfg.val_fraction * n))
    images = 2 * (train_n // vcfg.batch_size) * vcfg.batch_size * epochs
    bf16 = args.bf16 or args.tiny or cpu_has_native_bf16()
    step32, step16, stepcl = ("project step, fp32 (train_vae: training + validation pass)", "project step, bf16",
                              "project step, fp32 channels-last")
    plain32, plain16, bare = ("plain PyTorch loop, fp32, same training + validation pass",
                              "plain PyTorch loop, bf16, same training + validation pass",
                              "plain PyTorch loop, fp32, training batches only")
    sm32, sm16, smcl = "SM training, fp32", "SM training, bf16", "SM training, fp32 channels-last"
    loops = {
        step32: lambda r: _timed(vae_training.train_vae, data, size, vcfg, seed=r, precision="fp32"),
        stepcl: lambda r: _timed(vae_training.train_vae, data, size, vcfg, seed=r, channels_last=True),
        step16: lambda r: _timed(vae_training.train_vae, data, size, vcfg, seed=r, precision="bf16"),
        plain32: lambda r: plain_loop(data, size, vcfg, r, epochs, validate=True),
        plain16: lambda r: plain_loop(data, size, vcfg, r, epochs, validate=True, precision="bf16"),
        bare: lambda r: plain_loop(data, size, vcfg, r, epochs, validate=False),
        sm32: lambda r: sm_seconds(img, img[::-1], act, aid, smcfg, r, "fp32"),
        smcl: lambda r: sm_seconds(img, img[::-1], act, aid, smcfg, r, "fp32", channels_last=True),
        sm16: lambda r: sm_seconds(img, img[::-1], act, aid, smcfg, r, "bf16"),
    }
    if not bf16:
        loops = {k: v for k, v in loops.items() if "bf16" not in k}
    for run in loops.values():  # warm-up: first calls pay for oneDNN's kernel selection
        run(0)
    times: dict[str, list[float]] = {k: [] for k in loops}
    for r in range(args.repeats):  # alternating, so a change in the machine's load hits all of them
        for name, run in loops.items():
            times[name].append(run(r))
    med = {k: statistics.median(v) for k, v in times.items()}

    def ratio(num: str, den: str) -> float:  # median of per-repeat ratios of throughput (den time / num time)
        return statistics.median(d / u for u, d in zip(times[num], times[den]))

    print(f"device {vae.device()}, torch threads {torch.get_num_threads()}, native bf16 "
          f"{cpu_has_native_bf16()}, image {size} px, {n} pairs, {epochs} MM epochs, {smcfg.epochs} SM epochs, "
          f"{args.repeats} repeats (medians)")
    print("| loop | median s | training images / s | s / epoch |")
    print("|---|---|---|---|")
    for name in med:
        if name.startswith("SM"):
            print(f"| {name} | {med[name]:.2f} | | {med[name] / smcfg.epochs:.2f} |")
        else:
            print(f"| {name} | {med[name]:.2f} | {images / med[name]:.0f} | {med[name] / epochs:.2f} |")
    print(f"MM throughput ratio fp32 channels-last / fp32 (project step) = {ratio(stepcl, step32):.3f}; "
          f"SM {ratio(smcl, sm32):.3f}")
    print(f"MM throughput ratio step / plain = {ratio(step32, plain32):.3f} fp32"
          + (f", {ratio(step16, plain16):.3f} bf16" if bf16 else "")
          + f" (target >= 0.95); the validation pass costs {100 * (med[plain32] - med[bare]) / med[bare]:.1f} % "
          f"of the fp32 training time")
    if bf16:
        print(f"MM throughput ratio bf16 / fp32 (project step) = {ratio(step16, step32):.3f} (target >= 1.8)")
        print(f"SM throughput ratio bf16 / fp32 = {ratio(sm16, sm32):.3f}")
    if args.profile:
        for cl in (False, True):
            print(f"\noperator profile of one fp32 {'channels-last ' if cl else ''}training (self CPU time)")
            print(profile_step(data, size, vcfg, cl))


def _timed(fn, *args, **kwargs) -> float:
    t0 = time.perf_counter()
    fn(*args, **kwargs)
    return time.perf_counter() - t0


if __name__ == "__main__":
    main()
