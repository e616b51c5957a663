"""What steps exchange: small, frozen values that name stored artifacts by content hash.

A step takes and returns these (and configs, numbers, strings), never tensors or models:
the cache key hashes them by value (flows/keys.py), and the large data they point to lives in
the artifact store (flows/artifacts.py).
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict

from ace_tasks import datasets
from configs.schema import ComputeConfig
from flows.artifacts import ArtifactRef, ArtifactStore


class DatasetRefs(BaseModel):
    """The generated data: T_100, the holdout and the nested subsample indices."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    holdout: ArtifactRef
    subsamples: ArtifactRef
    redone_drops: int


class CardRefs(BaseModel):
    """The dataset card as JSON and Markdown, and a picture of sample pairs."""

    model_config = ConfigDict(frozen=True)

    card: ArtifactRef
    markdown: ArtifactRef
    samples: ArtifactRef


class ExtraPairs(BaseModel):
    """Pairs added to a subsample (by Augment or Explore), and whether they hold action pairs."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    has_actions: bool


class TrainingSet(BaseModel):
    """A subsample of T_100 plus any added pairs, by reference (T_o, or the augmented T_o-bar)."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    subsamples: ArtifactRef
    subset: str  # "T50"
    extra: tuple[ExtraPairs, ...] = ()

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


class MMRefs(BaseModel):
    """A trained Mapping Module: weights, per-epoch history, how training ended.

    ``epochs`` counts the epochs this training ran; ``end_epoch`` and ``dm`` are where its
    schedules stopped, for :func:`update_mm` to continue from."""

    model_config = ConfigDict(frozen=True)

    weights: ArtifactRef
    history: ArtifactRef
    epochs: int
    stop_reason: str
    seconds: float
    end_epoch: int
    dm: float


class GridRefs(BaseModel):
    """Scores of the roadmap at every w, the three choices of w, and their picture."""

    model_config = ConfigDict(frozen=True)

    results: ArtifactRef
    plot: ArtifactRef


class LPMRefs(BaseModel):
    """A trained Latent Prediction Model and its per-epoch training L1 error."""

    model_config = ConfigDict(frozen=True)

    weights: ArtifactRef
    final_l1: float
    seconds: float


class SMRefs(BaseModel):
    """A trained Suggestion Module (network, clustered records, cluster action sets)."""

    model_config = ConfigDict(frozen=True)

    weights: ArtifactRef
    stats: dict[str, float]
    seconds: float


class ConnectModels(BaseModel):
    """What Connect (Algorithm 2) needs: the MM to decode nodes, the SM and the LPM, and how
    they compute."""

    model_config = ConfigDict(frozen=True)

    mm: MMRefs
    sm: SMRefs
    lpm: LPMRefs
    compute: ComputeConfig


class AugmentRefs(BaseModel):
    """New similar pairs (Algorithm 1 or A_b) and their scores."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    stats: dict[str, float]


class ExploreRefs(BaseModel):
    """New action pairs from exploration (Algorithm 3 or E_b) and what happened."""

    model_config = ConfigDict(frozen=True)

    pairs: ArtifactRef
    stats: dict[str, float]
