"""Pictures people would rather look at than read: sample pairs, MM curves, the w grid, plans,
what Augment, Connect and Explore did, closed-loop success by the actions allowed, and the ratio figure.

Functions return PNG bytes or figures and never log anything; flows decide where they go.
matplotlib is imported lazily and always with the headless Agg backend.
"""

from __future__ import annotations

import io
from typing import Any

import numpy as np

from ace_tasks.datasets import PairDataset
from sim.task import Task


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def figure_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    _pyplot().close(fig)
    return buf.getvalue()


def pair_grid_png(pairs: PairDataset, task: Task, n_per_kind: int = 6, seed: int = 0) -> bytes:
    """Similar pairs (left) and action pairs (right), each pair side by side, with labels."""
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    similar = np.nonzero(~pairs.is_action)[0]
    action = np.nonzero(pairs.is_action)[0]
    picks: list[Any] = [
        rng.choice(similar, size=min(n_per_kind, len(similar)), replace=False) if len(similar) else [],
        rng.choice(action, size=min(n_per_kind, len(action)), replace=False) if len(action) else [],
    ]
    rows = max(1, max(len(p) for p in picks))
    fig, axes = plt.subplots(rows, 4, figsize=(8, 2.1 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for kind, idx in enumerate(picks):
        for r, i in enumerate(idx):
            a, b = axes[r, 2 * kind], axes[r, 2 * kind + 1]
            a.imshow(pairs.img1[i])
            b.imshow(pairs.img2[i])
            a.set_title(task.describe_state(int(pairs.state1[i])), fontsize=8)
            if pairs.is_action[i]:
                u = task.describe_action(int(pairs.action_id[i]))
                b.set_title(f"{task.describe_state(int(pairs.state2[i]))}  u={u}", fontsize=8)
            else:
                b.set_title(f"{task.describe_state(int(pairs.state2[i]))}  (similar)", fontsize=8)
    note = f"; {task.state_note}" if task.state_note else ""
    fig.suptitle(f"similar pairs (left)  |  action pairs (right){note}", fontsize=9)
    return figure_png(fig)


def training_curves_png(history: list[dict[str, float]], title: str = "", first_epoch: int = 0) -> bytes:
    """MM training: losses, beta and d_m, and the action/similar distance gap, per epoch (numbered
    from ``first_epoch``: where a continued MM's training went on from, as its MLflow steps)."""
    plt = _pyplot()
    epochs = np.arange(first_epoch, first_epoch + len(history))
    get = lambda k: np.array([h.get(k, np.nan) for h in history])  # noqa: E731
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    axes[0].plot(epochs, get("train_loss"), label="train total")
    axes[0].plot(epochs, get("val_loss"), label="validation total")
    axes[0].plot(epochs, get("train_rec"), label="train REC", alpha=0.7)
    axes[0].set_yscale("log")
    axes[0].set_title("loss")
    axes[1].plot(epochs, get("beta"), label="beta")
    axes[1].plot(epochs, get("dm"), label="d_m")
    axes[1].set_title("schedules")
    axes[2].plot(epochs, get("mean_action_dist"), label="mean action-pair distance")
    axes[2].plot(epochs, get("mean_similar_dist"), label="mean similar-pair distance")
    axes[2].plot(epochs, get("gap"), label="gap (min action - max similar)")
    axes[2].axhline(0, color="k", lw=0.5)
    axes[2].set_title("latent distances (L1, sampled)")
    for ax, ylabel in zip(axes, ("loss (log scale)", "value", "L1 distance")):
        ax.set_xlabel("epoch")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=7)
    fig.suptitle(f"MM training{': ' + title if title else ''}", fontsize=9)
    return figure_png(fig)


def w_grid_png(rows: list[dict], choices: dict, method: str = "epsilon", title: str = "") -> bytes:
    """Planning scores and graph size along the w grid, with the chosen w marked (legend outside the axes)."""
    plt = _pyplot()
    rows = [r for r in rows if "skipped" not in r]
    w = np.array([r["w"] for r in rows])
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    for key, label in (("test_pct_any", "% any"), ("test_pct_all", "% all"), ("test_pct_trans", "% trans.")):
        ax.plot(w, [r.get(key, np.nan) for r in rows], marker="o", ms=3, label=f"test {label}")
    if any("val_pct_any" in r for r in rows):
        ax.plot(w, [r.get("val_pct_any", np.nan) for r in rows], ls="--", label="validation % any")
    ax.set_xlabel("w  (epsilon = mu_0 + w sigma_0)" if method == "epsilon" else
                  "w  (average-linkage threshold t = mu_0 + w sigma_0)")
    ax.set_ylabel("%")
    ax.set_ylim(0, 100)
    ax2 = ax.twinx()
    ax2.plot(w, [r["n_nodes"] for r in rows], color="grey", lw=1, label="nodes")
    ax2.axhline(288, color="grey", ls=":", lw=0.8)
    ax2.set_ylabel("nodes (dotted: 288 states)")
    styles = {"label_free": ("k", "-"), "validation": ("tab:purple", "--"), "test_best": ("tab:red", ":")}
    for name, value in choices.items():
        if value is not None:
            colour, ls = styles[name]
            ax.axvline(value, color=colour, ls=ls, lw=1, label=f"w {name.replace('_', '-')} = {value:g}")
    lines, labels = ax.get_legend_handles_labels()
    more, more_labels = ax2.get_legend_handles_labels()
    ax.legend(lines + more, labels + more_labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.12, 1.0))
    ax.set_title(f"the roadmap along w ({method}){': ' + title if title else ''}", fontsize=9)
    return figure_png(fig)


def pairs_png(img1: np.ndarray, img2: np.ndarray, captions: list[str], title: str, arrow: str = "~") -> bytes:
    """Pairs of observations side by side (``arrow`` between them), one caption per pair."""
    plt = _pyplot()
    n = len(captions)
    cols = 2
    rows = max(1, (n + cols - 1) // cols)
    fig, axes = plt.subplots(rows, 2 * cols, figsize=(7, 1.9 * rows + 0.4), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for k in range(n):
        r, c = divmod(k, cols)
        axes[r, 2 * c].imshow(img1[k])
        axes[r, 2 * c + 1].imshow(img2[k])
        axes[r, 2 * c].set_title(f"{arrow} {captions[k]}", fontsize=7, loc="left")
    if n == 0:
        axes[0, 0].text(0, 0.5, "none", fontsize=9)
    fig.suptitle(title, fontsize=9)
    return figure_png(fig)


def roadmap_projection_png(xy: np.ndarray, edges: list[tuple[int, int]], shortcuts: list[tuple[int, int]],
                           title: str) -> bytes:
    """The roadmap's nodes on a 2-D projection of the latent space (principal components of the
    node centroids): data edges in grey, Connect's shortcut edges in red."""
    plt = _pyplot()
    xy = np.asarray(xy, float).reshape(-1, 2)
    fig, ax = plt.subplots(figsize=(6, 5))
    for group, colour, lw, label in ((edges, "0.6", 0.5, "edges from action pairs"),
                                     (shortcuts, "tab:red", 0.9, "Connect's shortcut edges")):
        for k, (a, b) in enumerate(group):
            ax.plot(xy[[a, b], 0], xy[[a, b], 1], color=colour, lw=lw, label=label if k == 0 else None, zorder=1)
    ax.scatter(xy[:, 0], xy[:, 1], s=6, color="k", zorder=2, label=f"nodes ({len(xy)})")
    ax.set_xlabel("principal component 1 of the node centroids")
    ax.set_ylabel("principal component 2")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.set_title(title, fontsize=9)
    return figure_png(fig)


def plans_png(cases: list[dict], task: Task, title: str = "") -> bytes:
    """Visual plans: start image, decoded nodes with the actions between them, goal image.

    Each case: {"start": img, "goal": img, "nodes": [img, ...], "actions": [action code, ...],
    "correct": bool | None}. Actions are captioned by the task (box: the grid cells, folding: the
    fold's name); ``correct`` may also be a string, shown as it is.
    """
    plt = _pyplot()
    rows = max(1, len(cases))
    cols = max([len(c["nodes"]) for c in cases] + [1]) + 2
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols, 1.9 * rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for r, case in enumerate(cases):
        axes[r, 0].imshow(case["start"])
        axes[r, 0].set_title("start", fontsize=8)
        for j, img in enumerate(case["nodes"]):
            axes[r, j + 1].imshow(img)
            if j > 0:
                act = case["actions"][j - 1]
                txt = "?" if act is None else task.describe_code(tuple(act))
                axes[r, j + 1].set_title(txt, fontsize=7)
        axes[r, cols - 1].imshow(case["goal"])
        verdict = case.get("correct")
        verdict = verdict if isinstance(verdict, str) else {True: "correct", False: "wrong", None: "no plan"}[verdict]
        axes[r, cols - 1].set_title(f"goal ({verdict})", fontsize=8)
    legend = task.action_legend
    fig.suptitle(f"visual action plans{': ' + title if title else ''}\ndecoded roadmap nodes, edge actions "
                 f"{legend}", fontsize=9)
    return figure_png(fig)


def budget_curve_png(curves: dict[str, list[float]], title: str = "") -> bytes:
    """Closed-loop success (%) against the actions a trial may take, one line a planner
    (``curves``: name -> success with 0, 1, ... actions; ``optimal`` drawn dashed)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.5))
    for name, values in curves.items():
        ax.plot(range(len(values)), values, "--" if name == "optimal" else "-o", ms=3,
                label="shortest true plan" if name == "optimal" else name)
    ax.set_xlabel("actions allowed")
    ax.set_ylabel("% success")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title(title, fontsize=9)
    return figure_png(fig)


def ratio_figure_png(series: dict[str, list[tuple[float, float, float]]], published: dict[str, dict],
                     read_off: dict[str, dict] | None = None) -> bytes:
    """% any against the data ratio: our mean over seeds with +-1 std error bars, the paper's
    points beside them (values the text states as circles; values read off its figure, +-2 pp,
    as circles with bars).

    ``series``: framework -> [(ratio, mean, std)]; ``published`` and ``read_off``: framework ->
    {ratio: value}.
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4))
    for i, (fw, pts) in enumerate(sorted(series.items())):
        pts = sorted(pts)
        r = np.array([p[0] for p in pts]) * 100
        m = np.array([p[1] for p in pts])
        s = np.nan_to_num(np.array([p[2] for p in pts]))
        colour = f"C{i}"
        ax.errorbar(r, m, yerr=s, marker="x", color=colour, capsize=3, label=f"{fw} (ours, mean +- std)")
        paper = {float(k): v for k, v in {**(read_off or {}).get(fw, {}), **published.get(fw, {})}.items()}
        if paper:
            pr = sorted(paper.items())
            ax.plot([100 * k for k, _ in pr], [v for _, v in pr], ":", color=colour, alpha=0.6)
            ax.plot([100 * float(k) for k in published.get(fw, {})], list(published.get(fw, {}).values()), "o",
                    mfc="none", color=colour, label=f"{fw} (paper)")
            extra = (read_off or {}).get(fw, {})
            if extra:
                ax.errorbar([100 * float(k) for k in extra], list(extra.values()), yerr=2.0, fmt="o", mfc="none",
                            color=colour, alpha=0.6, capsize=2, label=f"{fw} (paper, read off its figure)")
    ax.set_xlabel("training data (% of T_100)")
    ax.set_ylabel("% any (label-free w)")
    ax.set_ylim(0, 100)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("planning success against data: ours beside the paper's Fig. 5", fontsize=9)
    return figure_png(fig)
