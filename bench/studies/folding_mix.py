"""Folding v2's data mix, and how deep its states can go: the probes behind docs/folding-v2.md's
"How the mix was fixed" rows of 2026-12-21 and its deeper-enumeration probe (issue 33, item 3).

``mix`` scores a :class:`~sim.folding.episodes.Collection` (its fields as JSON) on the acceptance
targets that need no training, per data seed and on average: binned actions, pick bins, states,
transitions, goal-edge coverage, how many goal states F_50 shows, and the closed-loop success of
a roadmap on ground-truth labels at F_50, F_100 and F_50 with an oracle Connect.
``depth`` enumerates the nominal states to a depth and map resolution and calibrates the label
rule on noisy sequences of up to that many folds, as bench/folding_task.py does at depth 3.

    python bench/studies/folding_mix.py mix --trials 40                           # the defaults
    python bench/studies/folding_mix.py mix --trials 40 --collection '{"strategy_weight": 1.0}'
    python bench/studies/folding_mix.py depth --depth 4 --resolution 32           # minutes
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from sim.folding import audit  # noqa: E402
from sim.folding.cloth import count_map  # noqa: E402
from sim.folding.episodes import Collection, collect  # noqa: E402
from sim.folding.lines import Noise  # noqa: E402
from sim.folding.nominal import DEPTH, MERGE, RESOLUTION, THRESHOLD, enumerate_nominal, label_many  # noqa: E402

N_PAIRS, ACTION_FRACTION, PIXELS, BINS = 1150, 0.65, 64, 7


def mix(cfg: Collection, seeds: range, trials: int) -> dict:
    states = enumerate_nominal(DEPTH, MERGE, RESOLUTION)
    goals, edges = audit.goal_states(states), audit.goal_edges(states)
    rows = []
    for seed in seeds:
        pairs = audit.label_pairs(collect(seed, N_PAIRS, ACTION_FRACTION, cfg, PIXELS), states, THRESHOLD)
        half = pairs.subset(np.random.default_rng([seed, 3]).permutation(N_PAIRS)[: N_PAIRS // 2])
        row = audit.data_stats(pairs, PIXELS, BINS)
        t100, t50 = pairs.transitions(), half.transitions()
        shown = set(half.first.tolist()) | set(half.second.tolist())
        row.update(cover_f100=len(edges & t100) / len(edges), cover_f50=len(edges & t50) / len(edges),
                   goals_in_f50=sum(g in shown for g in goals))
        for name, subset, oracle in (("gt_f50", half, None), ("gt_f100", pairs, None), ("gt_oc", half, states)):
            roadmap = audit.label_roadmap(subset, oracle, PIXELS)
            row[name] = float(np.mean([audit.run_trials(audit.roadmap_planner(roadmap, states, g, PIXELS), g, states,
                                                        THRESHOLD, Noise(), trials, seed) for g in goals]))
        print(seed, json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in row.items()}), flush=True)
        rows.append(row)
    return {k: round(float(np.mean([r[k] for r in rows])), 3) for k in rows[0]}


def depth(d: int, resolution: int, merge: float, n: int) -> dict:
    t = time.perf_counter()
    states = enumerate_nominal(d, merge, resolution)
    out = {"states": states.n_states, "by_depth": np.bincount(states.depth).tolist(),
           "transitions": states.n_transitions(), "enumerate_s": round(time.perf_counter() - t, 1)}
    noise = Noise(slip=0.0)
    configs, target = audit.noisy_sequences(states, n, 1000, noise, depth=d)
    own = states.iou(np.stack([count_map(c, resolution) for c in configs]))[np.arange(len(configs)), target]
    threshold = float(np.percentile(own, 1))
    held, truth = audit.noisy_sequences(states, n, 2000, noise, depth=d)
    wrong = np.array([lab.state != t for lab, t in zip(label_many(held, states, threshold), truth)])
    at = states.depth[truth]
    out.update(own_iou_p1=round(threshold, 3), own_iou_median=round(float(np.median(own)), 3),
               pct_mislabelled=round(100 * float(wrong.mean()), 2),
               pct_mislabelled_by_depth={k: round(100 * float(wrong[at == k].mean()), 2) for k in range(1, d + 1)})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    m = sub.add_parser("mix", help="score a data mix on seeds 0..N-1")
    m.add_argument("--collection", default="{}", help="Collection fields as JSON (default: the defaults)")
    m.add_argument("--seeds", type=int, default=5)
    m.add_argument("--trials", type=int, default=40, help="closed-loop trials a goal")
    d = sub.add_parser("depth", help="enumerate deeper and calibrate the label rule there")
    d.add_argument("--depth", type=int, default=4)
    d.add_argument("--resolution", type=int, default=RESOLUTION)
    d.add_argument("--merge", type=float, default=MERGE)
    d.add_argument("--sequences", type=int, default=600, help="noisy sequences per calibration set")
    args = ap.parse_args()
    if args.what == "mix":
        print("mean", json.dumps(mix(Collection(**json.loads(args.collection)), range(args.seeds), args.trials)))
    else:
        print(json.dumps(depth(args.depth, args.resolution, args.merge, args.sequences)))


if __name__ == "__main__":
    main()
