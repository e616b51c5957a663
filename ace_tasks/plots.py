"""Pictures people would rather look at than read: sample pairs (more to come per step).

Functions return PNG bytes or figures and never log anything; flows decide where they go.
matplotlib is imported lazily and always with the headless Agg backend.
"""

from __future__ import annotations

import io

import numpy as np

from ace_tasks.datasets import PairDataset
from sim.state import ACTIONS, STATES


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


def pair_grid_png(pairs: PairDataset, n_per_kind: int = 6, seed: int = 0) -> bytes:
    """Similar pairs (left) and action pairs (right), each pair side by side, with labels."""
    plt = _pyplot()
    rng = np.random.default_rng(seed)
    similar = np.nonzero(~pairs.is_action)[0]
    action = np.nonzero(pairs.is_action)[0]
    picks = [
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
            a.set_title(f"{STATES[pairs.state1[i]]}", fontsize=8)
            if pairs.is_action[i]:
                pc, pl, qc, ql = ACTIONS[pairs.action_id[i]]
                b.set_title(f"{STATES[pairs.state2[i]]}  u=({pc},{pl})->({qc},{ql})", fontsize=8)
            else:
                b.set_title(f"{STATES[pairs.state2[i]]}  (similar)", fontsize=8)
    fig.suptitle("similar pairs (left)  |  action pairs (right); state = columns bottom-up", fontsize=9)
    return figure_png(fig)
