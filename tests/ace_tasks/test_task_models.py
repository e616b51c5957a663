"""The models on the folding task: they read its actions through the task interface."""

import numpy as np
import pytest

from ace_tasks import generation, lpm, suggestion
from configs.schema import DatasetConfig, FoldingConfig, LPMConfig, SimConfig, SMConfig
from sim.folding import make_task


@pytest.fixture(scope="module")
def task():
    """Built when a test needs it, not at collection: its state enumeration takes seconds, in
    every xdist worker that collects this module."""
    return make_task(FoldingConfig(), SimConfig(image_size=16))


@pytest.fixture(scope="module")
def pairs(task):
    return generation.build_dataset(task.sim, DatasetConfig(n_pairs=80, n_holdout=4, ratios=(1.0,)), task=task).pairs


def test_the_lpm_reads_the_folding_action_features_and_keeps_them(task, tmp_path):
    assert task.action_features().shape == (8, 4 * 7)
    rng = np.random.default_rng(0)
    z1 = rng.normal(size=(40, 3))
    u = rng.integers(0, task.n_actions, 40)
    shift = task.action_features()[u][:, :3]  # a dynamics that depends on the fold
    result = lpm.train_lpm(z1, z1 + shift, u, LPMConfig(epochs=150, use_reverse=True), seed=0, task=task)
    assert result.history[-1] < 0.5 * result.history[0]
    lpm.save_lpm(result.model, tmp_path / "lpm.pt")
    back = lpm.load_lpm(tmp_path / "lpm.pt")
    np.testing.assert_array_equal(back.features, task.action_features())
    np.testing.assert_allclose(lpm.predict(back, z1[:5], u[:5]), lpm.predict(result.model, z1[:5], u[:5]))


def test_reverse_transitions_only_where_the_task_has_a_reverse(task):
    z = np.zeros((3, 2))
    _, u, _ = lpm.transitions(z, z, np.array([2, 0, 3]), True, task.reverse_ids())
    assert u.tolist() == [2, 0, 3, 3, 2]  # folds 2 and 3 undo each other; fold 0 has no reverse


def test_the_sm_groups_by_pick_and_suggests_over_the_task_s_actions(task, pairs):
    from sim.task import get_task, pick_groups

    box = get_task("box_stacking", None)
    groups = pick_groups(box)  # 48 actions, picked from 9 cells
    assert len(set(groups.tolist())) == 9 and (groups == groups[np.argsort(box.codes()[:, 0])][0]).any()
    ids = np.random.default_rng(0).integers(0, 48, 60)
    first, second, similar = suggestion.sample_pairs(groups[ids], 60, seed=0)
    assert ((groups[ids[first]] == groups[ids[second]]) == similar.astype(bool)).all()
    assert (similar.astype(bool) & (ids[first] != ids[second])).any()  # same pick, other action: similar
    # the 8 folds each have their own pick bin: on this vocabulary, grouping by pick is by action
    assert len(set(pick_groups(task).tolist())) == task.n_actions
    sm = suggestion.train_sm(pairs.img1, pairs.img2, pairs.is_action, pairs.action_id,
                             SMConfig(epochs=2, max_pairs=40, min_cluster_size=3, group_by="pick"), seed=0, task=task)
    assert sm.cluster_actions.shape[1] == task.n_actions
    assert sm.suggest(pairs.img1[:3]).shape == (3, task.n_actions)
