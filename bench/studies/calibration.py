"""Calibrate the task's difficulty: train eps-LSR on an exported dataset, print the w grid.

Runs the same ``ace_tasks`` functions as the flow, without Prefect or MLflow, so a
setting can be tried in one command (see docs/calibration.md for what was tried):

    ace dataset default --out /tmp/ds64
    python bench/studies/calibration.py --data /tmp/ds64 --ratio 1.0 --seed 0 [--set vae.max_epochs=40]
    python bench/studies/calibration.py --ratio 1.0      # without --data: builds the profile's data first
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ace_tasks import datasets, generation, grid, scoring, vae, vae_training
from ace_tasks.roadmap import points_of, similar_pair_stats
from configs.loader import load_config
from sim.task import get_task


def knn_state_purity(z1: np.ndarray, z2: np.ndarray, s1: np.ndarray, s2: np.ndarray) -> float:
    """Share of latent points whose nearest other point (L1, not its own pair partner) has its state."""
    from scipy.spatial.distance import cdist

    pts = points_of(z1, z2)
    states = scoring.point_states(s1, s2)
    d = cdist(pts, pts, "cityblock")
    np.fill_diagonal(d, np.inf)
    idx = np.arange(len(pts))
    d[idx, idx ^ 1] = np.inf  # ignore the pair partner
    return float((states[d.argmin(1)] == states).mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", help="folder written by `ace dataset` (default: build the profile's data)")
    ap.add_argument("--profile", default="default")
    ap.add_argument("--tiny", action="store_true", help="the smoke profile (seconds, for CI)")
    ap.add_argument("--ratio", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--latents", help="save the latents (and their true states) to this .npz")
    args = ap.parse_args()
    if args.tiny:
        args.profile, args.ratio = "smoke", 0.5
    cfg = load_config(args.profile, [f"ratio={args.ratio}", f"seed={args.seed}", *args.set])
    if args.data:
        data = Path(args.data)
        pairs = datasets.load_pairs(data / "train.npz")
        holdout = datasets.load_holdout(data / "holdout.npz")
        subsamples = datasets.load_npz(data / "subsamples.npz")
    else:
        built = generation.build_dataset(cfg.sim, cfg.dataset, get_task(cfg.task, cfg.sim), progress=True)
        pairs, holdout, subsamples = built.pairs, built.holdout, built.subsamples
    subset = pairs.subset(subsamples[datasets.subsample_name(args.ratio)])
    print(f"{len(subset)} pairs, image {pairs.img1.shape[1]} px, torch threads {torch.get_num_threads()}")

    t0 = time.time()
    result = vae_training.train_vae(vae_training.PairTensors.from_arrays(subset.img1, subset.img2, subset.is_action),
                           pairs.img1.shape[1], cfg.vae, args.seed, progress=True)
    train_s = time.time() - t0
    last = result.history[-1]
    print(f"MM: {len(result.history)} epochs in {train_s:.0f} s ({train_s / len(result.history):.1f} s/epoch), "
          f"stop: {result.stop_reason}, d_m {last['dm']:.2f}, gap {last['gap']:.3f}, "
          f"action/similar dist {last['mean_action_dist']:.2f}/{last['mean_similar_dist']:.2f}")

    z1, z2 = vae.encode_images(result.model, subset.img1), vae.encode_images(result.model, subset.img2)
    hz = vae.encode_images(result.model, holdout.images)
    mu0, sigma0 = similar_pair_stats(z1, z2, subset.is_action)
    print(f"latent nearest-neighbour state purity: {knn_state_purity(z1, z2, subset.state1, subset.state2):.3f}")
    point_states = scoring.point_states(subset.state1, subset.state2)
    ev = cfg.eval
    drawn = scoring.sample_eval_pairs(len(holdout), ev.n_test_pairs, ev.n_val_pairs, ev.seed)
    # A tuning tool reads validation pairs only: the test pairs are not even scored here.
    none = np.zeros(0, dtype=np.int64)
    eval_pairs = scoring.EvalPairs(none, none, drawn.val_start, drawn.val_goal)
    t1 = time.time()
    res = grid.evaluate_grid(points_of(z1, z2), point_states, subset.is_action, subset.action, mu0, sigma0, hz,
                             holdout.states, eval_pairs, cfg.roadmap, ev.max_paths,
                             task=get_task(cfg.task, None))
    res["choices"].pop("test_best")
    print(f"mu0 {mu0:.3f} sigma0 {sigma0:.3f}; grid evaluated in {time.time() - t1:.1f} s")
    print("   w   nodes  edges comps purity states | val any  all trans")
    for r in res["rows"]:
        if "skipped" in r:
            continue
        print(f"{r['w']:5.2f} {r['n_nodes']:6d} {r['n_edges']:6d} {r['n_graph_components']:5d} "
              f"{r['node_purity']:.3f} {r['states_covered']:6d} | {r['val_pct_any']:6.1f} {r['val_pct_all']:5.1f} "
              f"{r['val_pct_trans']:5.1f}")
    print("choices:", res["choices"])
    if args.latents:
        np.savez(args.latents, z1=z1, z2=z2, holdout=hz, state1=subset.state1, state2=subset.state2,
                 holdout_states=holdout.states, is_action=subset.is_action, action=subset.action)
    if args.json:
        Path(args.json).write_text(json.dumps({"train_s": train_s, "epochs": len(result.history),
                                               "history": result.history, **res}, indent=1, default=float))


if __name__ == "__main__":
    main()
