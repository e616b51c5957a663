"""Benchmark and acceptance report of folding v2's task, before any model is trained (issue 33, item 4).

Prints, for the task at its defaults (sim/folding/, docs/folding-v2.md):

1. the nominal states (count, transitions, by depth) and the time to enumerate them;
2. the label rule's calibration on the robot's noise: the count IoU of noisy fold sequences
   (jitter and grasp offsets, no slip) with the state their folds make without noise, on
   calibration seeds, its 1st percentile (the label threshold) and median; then, on other
   seeds, the share of noisy configurations labelled other than that state, and the margins;
3. speed: a noisy fold, an F_100 collection with its labels, and rendering F_100 plus a holdout;
4. per data seed: binned actions, pick bins, states and transitions of F_100, the share of its
   transitions in F_50, goal-edge coverage at F_100 and F_50, and the closed-loop success of a
   roadmap on ground-truth labels at F_50, F_100 and F_50 with an oracle Connect;
5. the oracle and the random planner, per goal.

    python bench/folding_task.py                 # data seeds 0-4, 100 trials a goal (minutes)
    python bench/folding_task.py --tiny          # one seed, 4 trials a goal (CI)
    python bench/folding_task.py --out report.json
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from configs.schema import FoldingConfig, SimConfig
from sim.folding import audit
from sim.folding.cloth import Cloth, count_map
from sim.folding.episodes import Collection, collect
from sim.folding.lines import FOLD_LINES, Noise, execute, sample_grasp
from sim.folding.lines_task import compute_nominal_actions
from sim.folding.nominal import DEPTH, MERGE, RESOLUTION, THRESHOLD, enumerate_states, label_many
from sim.folding.task import render_cloth

N_PAIRS, ACTION_FRACTION, N_HOLDOUT, PIXELS, BINS = 1150, 0.65, 1000, 64, 7


def calibration(states, n: int) -> dict:
    noise = Noise(slip=0.0)
    configs, target = audit.noisy_sequences(states, n, 1000, noise)
    labels = label_many(configs, states, 0.0)
    maps = np.stack([count_map(c, states.resolution) for c in configs])
    own = states.iou(maps)[np.arange(len(configs)), target]
    test_configs, test_target = audit.noisy_sequences(states, n, 2000, noise)
    test = label_many(test_configs, states, THRESHOLD)
    wrong = np.array([lab.state != t for lab, t in zip(test, test_target)])
    margins = np.array([lab.margin for lab in test])
    return {"n_calibration": len(configs), "own_iou_p1": float(np.percentile(own, 1)),
            "own_iou_median": float(np.median(own)),
            "nearest_is_own": float(np.mean([lab.nearest == t for lab, t in zip(labels, target)])),
            "n_test": len(test_configs), "threshold": THRESHOLD, "pct_mislabelled": 100.0 * float(wrong.mean()),
            "pct_no_state": 100.0 * float(np.mean([lab.state < 0 for lab in test])),
            "margin_p5": float(np.percentile(margins, 5)), "margin_median": float(np.median(margins))}


def speed(states, tiny: bool) -> dict:
    rng = np.random.default_rng(5)
    cloth, n, t = Cloth.flat(), 0, time.perf_counter()
    for i in range(60 if tiny else 600):
        k = int(rng.integers(len(FOLD_LINES)))
        grasp = sample_grasp(cloth, FOLD_LINES[k], rng)
        result = None if grasp is None else execute(cloth, grasp[0], grasp[1], Noise(), rng)[0]
        n += 1
        cloth = Cloth.flat() if result is None or i % 3 == 2 else result
    fold_ms = 1e3 * (time.perf_counter() - t) / n
    t = time.perf_counter()
    plan = collect(0, N_PAIRS, ACTION_FRACTION, Collection(), PIXELS)
    audit.label_pairs(plan, states, THRESHOLD)
    collect_s = time.perf_counter() - t
    sim, cfg = SimConfig(), FoldingConfig()
    images = 2 * N_PAIRS + N_HOLDOUT
    shown = [plan.configurations[i] for i in np.concatenate([plan.first, plan.second])]
    shown += [plan.configurations[i] for i in plan.first[:N_HOLDOUT]]
    if tiny:
        shown = shown[:100]
    t = time.perf_counter()
    for i, c in enumerate(shown):
        render_cloth(c, np.random.default_rng([0, i]), sim, cfg)
    render_s = (time.perf_counter() - t) * images / len(shown)
    return {"fold_ms": fold_ms, "collect_and_label_s": collect_s, "render_s": render_s,
            "rendered_images": images, "render_measured_on": len(shown)}


def per_seed(states, seed: int, trials: int) -> dict:
    goals, edges = audit.goal_states(states), audit.goal_edges(states)
    pairs = audit.label_pairs(collect(seed, N_PAIRS, ACTION_FRACTION, Collection(), PIXELS), states, THRESHOLD)
    half = pairs.subset(np.random.default_rng([seed, 3]).permutation(N_PAIRS)[: N_PAIRS // 2])
    row = audit.data_stats(pairs, PIXELS, BINS)
    t100, t50 = pairs.transitions(), half.transitions()
    row.update(in_f50=len(t100 & t50) / len(t100), cover_f100=len(edges & t100) / len(edges),
               cover_f50=len(edges & t50) / len(edges))
    for name, subset, oracle_connect in (("gt_f50", half, False), ("gt_f100", pairs, False),
                                         ("gt_f50_oracle_connect", half, True)):
        roadmap = audit.label_roadmap(subset, states if oracle_connect else None, PIXELS)
        row[name] = [audit.run_trials(audit.roadmap_planner(roadmap, states, g, PIXELS), g, states, THRESHOLD,
                                      Noise(), trials, seed) for g in goals]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=5, help="data seeds 0..N-1 (default 5)")
    parser.add_argument("--trials", type=int, default=100, help="closed-loop trials a goal (default 100)")
    parser.add_argument("--tiny", action="store_true", help="one seed, 4 trials, fewer samples (seconds)")
    parser.add_argument("--out", help="write the report as JSON here")
    args = parser.parse_args()
    seeds, trials = (1, 4) if args.tiny else (args.seeds, args.trials)
    t = time.perf_counter()
    states = enumerate_states(DEPTH, MERGE, RESOLUTION)  # computed, whatever the disk cache holds
    report: dict = {"states": {"n": states.n_states, "transitions": states.n_transitions(),
                               "by_depth": np.bincount(states.depth).tolist(),
                               "enumerate_s": time.perf_counter() - t}}
    t = time.perf_counter()
    table, given = compute_nominal_actions(7)
    report["states"]["id_table_s"] = time.perf_counter() - t
    report["states"]["id_table_entries"] = int((table >= 0).sum())
    report["states"]["ids_given"] = int(given.sum())
    print(f"nominal states: {states.n_states} ({report['states']['by_depth']} by depth), "
          f"{states.n_transitions()} transitions; enumerated in {report['states']['enumerate_s']:.1f} s; "
          f"the Task's table over binned ids: {report['states']['id_table_entries']} entries, "
          f"{report['states']['ids_given']} ids, {report['states']['id_table_s']:.1f} s")
    report["calibration"] = c = calibration(states, 60 if args.tiny else 800)
    print(f"label rule: noisy own IoU 1st percentile {c['own_iou_p1']:.3f}, median {c['own_iou_median']:.3f} "
          f"({c['n_calibration']} configurations); threshold {c['threshold']}: "
          f"{c['pct_mislabelled']:.2f} % mislabelled, {c['pct_no_state']:.2f} % no state of {c['n_test']} others; "
          f"margin p5 {c['margin_p5']:.3f}, median {c['margin_median']:.3f}")
    report["speed"] = s = speed(states, args.tiny)
    print(f"speed: {s['fold_ms']:.2f} ms a fold; F_100 collected and labelled in {s['collect_and_label_s']:.1f} s; "
          f"F_100 + holdout ({s['rendered_images']} images) rendered in {s['render_s']:.1f} s")
    goals = audit.goal_states(states)
    report["oracle"] = [audit.run_trials(audit.oracle_planner(states, g), g, states, THRESHOLD, Noise(), trials, 7)
                        for g in goals]
    report["random"] = [audit.run_trials(audit.random_planner(), g, states, THRESHOLD, Noise(), trials, 7)
                        for g in goals]
    print(f"oracle planner per goal: {report['oracle']}; random planner: {report['random']}")
    report["seeds"] = rows = [per_seed(states, seed, trials) for seed in range(seeds)]
    keys = ["binned_actions", "pick_bins", "states", "transitions", "in_f50", "cover_f100", "cover_f50"]
    runs = ["gt_f50", "gt_f100", "gt_f50_oracle_connect"]
    print("| seed | " + " | ".join(keys + runs) + " |")
    print("|---" * (len(keys) + len(runs) + 1) + "|")
    for seed, row in enumerate(rows):
        cells = [f"{row[k]:.2f}" if isinstance(row[k], float) else str(row[k]) for k in keys]
        cells += [f"{100 * np.mean(row[r]):.1f}" for r in runs]
        print(f"| {seed} | " + " | ".join(cells) + " |")
    means = [f"{np.mean([r[k] for r in rows]):.2f}" for k in keys] + [f"{100 * np.mean([r[k] for r in rows]):.1f}"
                                                                      for k in runs]
    print("| mean | " + " | ".join(means) + " |")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
