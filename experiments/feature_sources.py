"""Feature sources that replace IncSFA in the IncSFA-TD protocol (``--features``).

Each source turns one observation into the ``J`` features of the value basis and gives
the features of every free cell (for the greedy look-ahead, the PVF similarity and the
figures). IncSFA itself (``--features incsfa``) is used directly by the experiment.

* ``ccipca``: the ``J`` leading principal components of the images, whitened, learned
  incrementally by :class:`torch_incsfa.CCIPCA` in every phase (like IncSFA).
* ``batch-sfa``: exact batch SFA (:func:`torch_incsfa.reference.batch_sfa`) on all the
  exploration images, computed once at the end of exploration, fixed afterwards.
* ``pvf``: the oracle. The first ``J`` non-constant proto-value functions (eigenvectors
  of the Laplacian of the *true* transition graph); the features of an observation are
  the PVF values of the agent's true cell, the image is ignored. Scaled by
  ``sqrt(n_cells)`` so that they have unit variance under the random walk's uniform
  stationary distribution, as the whitened learned features do.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from torch_incsfa import CCIPCA, reference

from .analysis import cell_features, pvfs
from .envs import VisualRoom

FEATURE_SOURCES = ("incsfa", "ccipca", "batch-sfa", "pvf")


class CCIPCAFeatures:
    """Whitened leading principal components, learned one image at a time."""

    def __init__(self, in_features: int, out_features: int, *, amnesia) -> None:
        self.pca = CCIPCA(
            in_features,
            out_features,
            whiten=True,
            amnesia=amnesia,
            orthonormalize_every=out_features,
        )

    @property
    def weight(self) -> Tensor:
        """``(J, I)``: ``y = (x - mean) @ weight.T``, largest component first."""
        _, order = self.pca._order()
        return self.pca.whitening_matrix()[order]

    @property
    def mean(self) -> Tensor:
        return self.pca.mean

    def __call__(self, x: Tensor, *, is_init: bool, cell: int) -> Tensor:
        return self.pca(x.to(self.pca.vectors.dtype))

    def cell_features(self, env: VisualRoom) -> Tensor:
        return cell_features(self.weight, self.mean, env)

    def end_exploration(self) -> None:
        pass

    def reset_stream(self) -> None:
        pass  # PCA has no temporal state

    def state_dict(self) -> dict:
        return self.pca.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.pca.load_state_dict(state)


class BatchSFAFeatures:
    """Stores the exploration images; batch SFA on them when exploration ends."""

    def __init__(self, in_features: int, out_features: int, whitening_dim: int, n: int) -> None:
        self.out_features = out_features
        self.whitening_dim = whitening_dim
        self.images = torch.zeros(n, in_features)  # float32: 40,000 x 900 is 144 MB
        self.is_init = torch.zeros(n, dtype=torch.bool)
        self.n = 0
        self.weight: Tensor | None = None
        self.mean: Tensor | None = None
        self._next_is_init = True

    def __call__(self, x: Tensor, *, is_init: bool, cell: int) -> Tensor:
        if self.weight is None:  # exploring: store, output nothing useful yet
            if self.n < len(self.images):
                self.images[self.n] = x
                self.is_init[self.n] = is_init or self._next_is_init
                self.n += 1
            self._next_is_init = False
            return torch.zeros(self.out_features, dtype=torch.float64)
        return (x.to(self.weight.dtype) - self.mean) @ self.weight.T  # (I,) @ (I, J) -> (J,)

    def end_exploration(self) -> None:
        if self.weight is not None:
            return
        weight, mean = reference.batch_sfa(
            self.images[: self.n], self.out_features, self.whitening_dim, self.is_init[: self.n]
        )
        self.weight, self.mean = weight.double(), mean.double()
        self.images = self.images[:0]  # the features are fixed from here on

    def cell_features(self, env: VisualRoom) -> Tensor:
        if self.weight is None:
            return torch.zeros(env.n_cells, self.out_features, dtype=torch.float64)
        return cell_features(self.weight, self.mean, env)

    def reset_stream(self) -> None:
        self._next_is_init = True

    def state_dict(self) -> dict:
        return {
            "images": self.images[: self.n].clone(),
            "is_init": self.is_init[: self.n].clone(),
            "n": self.n,
            "weight": self.weight,
            "mean": self.mean,
            "next_is_init": self._next_is_init,
        }

    def load_state_dict(self, state: dict) -> None:
        self.n = state["n"]
        self.weight, self.mean = state["weight"], state["mean"]
        self._next_is_init = state["next_is_init"]
        if self.weight is None:
            self.images[: self.n] = state["images"]
            self.is_init[: self.n] = state["is_init"]
        else:
            self.images = self.images[:0]


class PVFFeatures:
    """The oracle: PVF values of the agent's true cell (the observation is ignored)."""

    def __init__(self, out_features: int) -> None:
        env = VisualRoom(None)
        _, vectors = pvfs(env, out_features)  # (n_cells, J), unit columns
        self.table = vectors * math.sqrt(env.n_cells)

    def __call__(self, x: Tensor, *, is_init: bool, cell: int) -> Tensor:
        return self.table[cell]

    def cell_features(self, env: VisualRoom) -> Tensor:
        return self.table

    def end_exploration(self) -> None:
        pass

    def reset_stream(self) -> None:
        pass

    def state_dict(self) -> dict:
        return {"table": self.table.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.table = state["table"].clone()


def make_feature_source(kind: str, config) -> CCIPCAFeatures | BatchSFAFeatures | PVFFeatures:
    """A non-IncSFA source for an ``experiments.incsfa_td.Config``."""
    from .incsfa_td import parse_amnesia

    if kind == "ccipca":
        # Plain averages unless the run asks for amnesia (as IncSFA's default).
        amnesia = None if config.amnesia is None else parse_amnesia(config.amnesia)
        return CCIPCAFeatures(900, config.out_features, amnesia=amnesia)
    if kind == "batch-sfa":
        return BatchSFAFeatures(
            900, config.out_features, config.whitening_dim, config.explore_steps
        )
    if kind == "pvf":
        return PVFFeatures(config.out_features)
    raise ValueError(f"unknown feature source {kind!r}; choose one of {FEATURE_SOURCES}")
