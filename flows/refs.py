"""What steps exchange: small, frozen values that name stored artifacts by content hash.

A step takes and returns these (and configs, numbers, strings), never tensors or models:
the cache key hashes them by value (flows/keys.py), and the large data they point to lives in
the artifact store (flows/artifacts.py).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from ace_tasks import datasets
from configs.schema import ComputeConfig, TaskConfig
from flows.artifacts import ArtifactRef, ArtifactStore


class Ref(BaseModel):
    """A value steps exchange: frozen, so a result handed out from the store cannot be changed."""

    model_config = ConfigDict(frozen=True)


class DatasetRefs(Ref):
    """The generated data: T_100, the holdout and the nested subsample indices."""

    pairs: ArtifactRef
    holdout: ArtifactRef
    subsamples: ArtifactRef
    redone_drops: int
    task: TaskConfig = TaskConfig()


class CardRefs(Ref):
    """The dataset card as JSON and Markdown, and a picture of sample pairs."""

    card: ArtifactRef
    markdown: ArtifactRef
    samples: ArtifactRef


class ExtraPairs(Ref):
    """Pairs added to a subsample (by Augment or Explore), and whether they hold action pairs."""

    pairs: ArtifactRef
    has_actions: bool


class TrainingSet(Ref):
    """A subsample of T_100 plus any added pairs, by reference (T_o, or the augmented T_o-bar)."""

    pairs: ArtifactRef
    subsamples: ArtifactRef
    subset: str  # "T50"
    extra: tuple[ExtraPairs, ...] = ()
    task: TaskConfig = TaskConfig()  # the task the pairs are of (sim.task.get_task builds it)

    def load(self, store: ArtifactStore) -> datasets.PairDataset:
        idx = datasets.load_npz(store.open(self.subsamples))[self.subset]
        base = datasets.load_pairs(store.open(self.pairs)).subset(idx)
        if not self.extra:
            return base
        return datasets.concat([base, *(datasets.load_pairs(store.open(e.pairs)) for e in self.extra)])

    def plus(self, pairs: ArtifactRef, has_actions: bool) -> TrainingSet:
        return self.model_copy(update={"extra": (*self.extra, ExtraPairs(pairs=pairs, has_actions=has_actions))})

    def action_part(self) -> TrainingSet:
        """The same set without added similar-only pairs: all the SM learns from (its records are
        the action pairs), so an SM "updated" on augmented data is the cached one, exactly."""
        return self.model_copy(update={"extra": tuple(e for e in self.extra if e.has_actions)})


class MMRefs(Ref):
    """A trained Mapping Module: weights, per-epoch history, how training ended.

    ``epochs`` counts the epochs this training ran; ``end_epoch`` and ``dm`` are where its
    schedules stopped, for :func:`update_mm` to continue from."""

    weights: ArtifactRef
    history: ArtifactRef
    epochs: int
    stop_reason: str
    seconds: float
    end_epoch: int
    dm: float


class GridRefs(Ref):
    """Scores of the roadmap at every w and the three choices of w (``log_lsr`` draws them)."""

    results: ArtifactRef
    roadmap: ArtifactRef | None = None  # the label-free w's roadmap (shortcuts included), for execution


class LPMRefs(Ref):
    """A trained Latent Prediction Model and its per-epoch training L1 error."""

    weights: ArtifactRef
    final_l1: float
    seconds: float


class SMRefs(Ref):
    """A trained Suggestion Module (network, clustered records, cluster action sets)."""

    weights: ArtifactRef
    stats: dict[str, float]
    seconds: float


class ConnectModels(Ref):
    """What Connect (Algorithm 2) needs: the MM to decode nodes, the SM and the LPM, and how
    they compute."""

    mm: MMRefs
    sm: SMRefs
    lpm: LPMRefs
    compute: ComputeConfig


class AugmentRefs(Ref):
    """New similar pairs (Algorithm 1 or A_b) and their scores."""

    pairs: ArtifactRef
    stats: dict[str, float]


class ExploreRefs(Ref):
    """New action pairs from exploration (Algorithm 3 or E_b) and what happened."""

    pairs: ArtifactRef
    stats: dict[str, float]
