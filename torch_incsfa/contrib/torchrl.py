"""Learning the layers of a torchrl pipeline from collected batches.

In a torchrl pipeline the layers stay in eval mode: a pure map that value estimators may
call under ``torch.vmap`` on ``[B, T]`` rollouts. They learn from an explicit call on
each batch a collector yields, :func:`update_features`, which hands the observations to
``layer.update`` in time order with the batch's episode starts (see :doc:`torchrl`).

This module imports tensordict (a dependency of torchrl); nothing else in
``torch_incsfa`` does.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn

from ..ccipca import CCIPCA
from ..incsfa import IncSFA

__all__ = ["update_features"]


def update_features(
    module: IncSFA | CCIPCA | TensorDictModule,
    batch: TensorDictBase,
    *,
    in_key: NestedKey | None = None,
    init_key: NestedKey = "is_init",
) -> None:
    """Learn from one collected batch: ``layer.update(observations, is_init=starts)``.

    A collector batch of shape ``[T]`` (one environment) or ``[B, T]`` (``B`` batched
    environments, time last) is ``T`` consecutive steps of ``B`` streams, which is what
    :class:`~torch_incsfa.IncSFA` takes as ``(T, I)`` or ``(B, T, I)`` input. Only
    ``batch[in_key]`` is fed, never ``batch["next", in_key]``: within an episode
    ``next`` at step ``t`` is the observation at ``t + 1``, and the last ``next`` of a
    batch is the first observation of the next batch, which the layer's stream state
    (``previous_input``) joins to this one. Observations that only ever appear under
    ``next`` (the last frame of an episode, before the reset) are not learned from.

    Episode starts come from ``batch[init_key]``, which torchrl's
    :class:`~torchrl.envs.transforms.InitTracker` writes: ``True`` on the first step
    after every reset, so no temporal difference is taken across an episode boundary.

    Args:
        module: the layer, or the ``TensorDictModule`` that wraps it (its first in_key
            is then the default ``in_key``).
        batch: consecutive steps, time along the last batch dim (a collector's output,
            not a shuffled replay-buffer sample: IncSFA differences successive rows).
        in_key: key of the observations (default ``"observation"``); trailing dims
            beyond the batch dims are flattened to the layer's ``in_features``.
        init_key: key of the episode-start flags (IncSFA only; CCIPCA has no temporal
            state).

    Raises:
        ValueError: if the batch has more than two dims, or a ``"time"`` dim that is
            not the last one.
        KeyError: if an IncSFA batch lacks ``init_key`` (add ``InitTracker()`` to the
            environment).
    """
    layer: nn.Module = module.module if isinstance(module, TensorDictModule) else module
    if in_key is None:
        in_key = module.in_keys[0] if isinstance(module, TensorDictModule) else "observation"
    if not isinstance(layer, IncSFA | CCIPCA):
        raise TypeError(f"update_features: expected an IncSFA or CCIPCA layer, got {layer!r}")
    shape = batch.batch_size
    if len(shape) > 2:
        raise ValueError(
            f"update_features: expected a [T] or [B, T] batch, got batch_size {tuple(shape)}"
        )
    names = _names(batch)
    if "time" in names and names.index("time") != len(shape) - 1:
        raise ValueError(
            f"update_features: time must be the last batch dim, got dims named {names}"
        )
    x = batch.get(in_key)
    x = x.reshape(*shape, -1)  # (..., *obs_shape) -> (..., I)
    if isinstance(layer, CCIPCA):
        layer.update(x.reshape(-1, x.shape[-1]))  # (B, T, I) -> (B T, I)
        return
    if init_key not in batch.keys(include_nested=True):
        raise KeyError(
            f"update_features: the batch has no {init_key!r} entry; append "
            "torchrl.envs.InitTracker() to the environment so that episode starts are known"
        )
    is_init = batch.get(init_key).reshape(shape)  # InitTracker's (..., 1) -> (...)
    if not shape:
        is_init = is_init.reshape(1)  # one step: (I,) input, (1,) flags
    layer.update(x, is_init=is_init)


def _names(batch: TensorDictBase) -> list[str | None]:
    try:
        return list(batch.names)
    except (RuntimeError, ValueError):  # lazy stacks of differently named tensordicts
        return [None] * batch.batch_dims
