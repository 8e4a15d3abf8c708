"""Data-parallel learning: merging the layers' statistics across a process group.

Every rank runs its own copy of a layer on its own stream and, every ``sync_every``
local updates (or on :meth:`~torch_incsfa.CCIPCA.sync_`), the ranks replace their
statistics by one merged state, identical on every rank:

* **averages** (running mean, slowness estimate) are merged exactly: a count-weighted
  average of running averages is the running average of the pooled data;
* **CCIPCA vectors** :math:`v_j = \\lambda_j \\hat u_j` are running averages of
  :math:`(u^\\top \\hat v_j / \\lVert v_j\\rVert)\\, u` too, so they get the same
  count-weighted average (after aligning their signs with the first rank's), then the
  directions are re-orthonormalised in component order and the norms (eigenvalue
  estimates) set to the count-weighted average of the ranks' norms;
* **CIMCA weights** have no sufficient statistic: they are averaged (model averaging,
  as in local SGD) after sign alignment, then each row is normalised, as CIMCA does
  after every step;
* **counters** become the per-rank mean (rounded up), i.e. they keep counting time
  steps of one rank, so amnesic weights and learning-rate schedules see what a single
  stream of the same length would: with equal counts, averaging after equal local
  steps is exactly the amnesic average of the rank-averaged stream, the rule the
  ``(B, T, I)`` parallel-stream mode uses.

Collectives: one broadcast (the first rank's directions, for the signs) and one
``all_reduce`` per dtype of one flat tensor (the float sums and the int64 counts),
all on the buffers' device, so gloo (CPU) and NCCL (CUDA) both work. Nothing is
written until every collective has returned: a failed or timed-out collective leaves
the rank's local state. See ``docs/distributed.md``.

Everything here is a no-op when :mod:`torch.distributed` is unavailable, not
initialised, or the group has a single rank.
"""

from __future__ import annotations

import itertools
from typing import Any

import torch
from torch import Tensor

try:  # builds without distributed support have the module but not its functions
    import torch.distributed as dist
except ImportError:  # pragma: no cover
    dist = None  # type: ignore[assignment]

_TINY = 1e-30


def is_active(group: Any = None) -> bool:
    """Whether a merge over ``group`` (``None``: the default group) would do anything."""
    if dist is None or not dist.is_available() or not dist.is_initialized():
        return False
    return dist.get_world_size(group) > 1


def sync_segments(done: int, steps: int, every: int) -> list[tuple[int, int, bool]]:
    """Split ``steps`` updates, after ``done`` so far, at every multiple of ``every``.

    Returns ``(start, stop, sync_after)`` triples covering ``range(steps)`` in order;
    ``sync_after`` is true where ``done + stop`` is a multiple of ``every``.
    """
    bounds = [0]
    stop = every - done % every
    while stop < steps:
        bounds.append(stop)
        stop += every
    bounds.append(steps)
    return [(a, b, (done + b) % every == 0 and b > a) for a, b in itertools.pairwise(bounds)]


# --- collectives ---------------------------------------------------------------------
def _flat_by_dtype(tensors: list[Tensor]) -> dict[torch.dtype, Tensor]:
    groups: dict[torch.dtype, list[Tensor]] = {}
    for t in tensors:
        groups.setdefault(t.dtype, []).append(t.reshape(-1))
    return {dtype: torch.cat(parts) for dtype, parts in groups.items()}


def _unflatten(tensors: list[Tensor], flat: dict[torch.dtype, Tensor]) -> list[Tensor]:
    offsets = dict.fromkeys(flat, 0)
    out = []
    for t in tensors:
        start = offsets[t.dtype]
        offsets[t.dtype] = start + t.numel()
        out.append(flat[t.dtype][start : start + t.numel()].reshape(t.shape))
    return out


def all_reduce_sum(tensors: list[Tensor], group: Any = None) -> list[Tensor]:
    """The sums over ``group`` of ``tensors`` (not modified): one ``all_reduce`` per
    dtype, of one flat tensor, all issued before any is waited for."""
    flat = _flat_by_dtype(tensors)
    works = [dist.all_reduce(t, group=group, async_op=True) for t in flat.values()]
    for work in works:
        work.wait()
    return _unflatten(tensors, flat)


def broadcast_first(tensors: list[Tensor], group: Any = None) -> list[Tensor]:
    """The values of ``tensors`` on the group's first rank (one broadcast per dtype)."""
    src = dist.get_global_rank(group, 0) if group is not None else 0
    flat = _flat_by_dtype([t.clone() for t in tensors])
    for t in flat.values():
        dist.broadcast(t, src=src, group=group)
    return _unflatten(tensors, flat)


# --- pure merge rules ----------------------------------------------------------------
def agreeing_signs(rows: Tensor, reference: Tensor) -> Tensor:
    """``(R,)`` signs ``s`` such that ``s[:, None] * rows`` points like ``reference``
    row by row (``+1`` where a row is orthogonal to its reference, e.g. zero)."""
    return torch.where((rows * reference).sum(-1) < 0, -1.0, 1.0).to(rows.dtype)


def weighted_average(weighted_sum: Tensor, weight_sum: Tensor) -> Tensor:
    """``sum_r c_r x_r / sum_r c_r``; zero where every weight is zero (nothing learned)."""
    weights = weight_sum.to(weighted_sum.dtype)
    return weighted_sum / weights.clamp_min(1)


def mean_count(count_sum: Tensor, world_size: int) -> Tensor:
    """Per-rank mean of an integer counter, rounded up (a positive count stays positive:
    a component started on any rank counts as started)."""
    return (count_sum + world_size - 1) // world_size


def merge_ccipca_vectors(vector_sum: Tensor, norm_sum: Tensor, count_sum: Tensor) -> Tensor:
    """Merged CCIPCA estimates from the count-weighted sums of the (sign-aligned)
    vectors ``sum_r c_rj v_rj`` and of their norms ``sum_r c_rj |v_rj|``.

    Directions: the weighted average, Gram-Schmidt in component order over the
    components started somewhere (deflation made each rank's :math:`v_j` orthogonal to
    its earlier ones; the average is so only approximately). Norms: the weighted
    average of the ranks' eigenvalue estimates (averaging vectors that differ in
    direction would shrink them).
    """
    from .ccipca import orthonormalize  # ccipca imports this module

    average = weighted_average(vector_sum, count_sum[:, None])  # (K, I)
    norms = weighted_average(norm_sum, count_sum)  # (K,)
    started = (count_sum > 0) & (average.norm(dim=1) > 0)
    merged = torch.zeros_like(average)
    if bool(started.any()):
        directions = orthonormalize(average[started] / average[started].norm(dim=1, keepdim=True))
        merged[started] = directions * norms[started, None]
    return merged


def merge_unit_rows(row_sum: Tensor) -> Tensor:
    """Averaged unit vectors (CIMCA's weights), each row normalised again."""
    return row_sum / row_sum.norm(dim=1, keepdim=True).clamp_min(_TINY)


# --- layer states --------------------------------------------------------------------
class _CCIPCAState:
    """The float and int64 contributions of one CCIPCA layer to a merge."""

    def __init__(self, layer: Any, signs: Tensor) -> None:
        self.layer = layer
        dtype = layer.vectors.dtype
        n, counts = layer.n_samples, layer.counts
        vectors = signs[:, None] * layer.vectors  # (K, I) aligned with the first rank
        c = counts.to(dtype)
        self.floats = [layer.running_mean * n.to(dtype), vectors * c[:, None]]
        self.floats.append(layer.vectors.norm(dim=1) * c)
        self.ints = [n.reshape(1), counts]

    def merged(self, floats: list[Tensor], ints: list[Tensor], world: int) -> list[Tensor]:
        mean_sum, vector_sum, norm_sum = floats
        n_sum, count_sum = ints
        return [
            weighted_average(mean_sum, n_sum),
            merge_ccipca_vectors(vector_sum, norm_sum, count_sum),
            mean_count(count_sum, world),
            mean_count(n_sum, world).reshape(()),
        ]

    def write(self, values: list[Tensor]) -> None:
        mean, vectors, counts, n = values
        self.layer.running_mean.copy_(mean)
        self.layer.vectors.copy_(vectors)
        self.layer.counts.copy_(counts)
        self.layer.n_samples.copy_(n)


@torch.no_grad()
def sync_ccipca(layer: Any, group: Any = None) -> None:
    """Merge a :class:`~torch_incsfa.CCIPCA` layer's statistics over ``group``."""
    if not is_active(group):
        return
    (reference,) = broadcast_first([layer.vectors], group)
    state = _CCIPCAState(layer, agreeing_signs(layer.vectors, reference))
    sums = all_reduce_sum([*state.floats, *state.ints], group)
    floats, ints = sums[: len(state.floats)], sums[len(state.floats) :]
    state.write(state.merged(floats, ints, dist.get_world_size(group)))


@torch.no_grad()
def sync_incsfa(layer: Any, group: Any = None) -> None:
    """Merge an :class:`~torch_incsfa.IncSFA` layer's statistics over ``group``: its
    whitening CCIPCA, the gamma estimator, the CIMCA weights, the slowness estimate
    and the counters. The previous sample of each stream stays local."""
    if not is_active(group):
        return
    w, d = layer.whitening, layer.derivative_pca
    first = broadcast_first([w.vectors, d.vectors, layer.mca_weights], group)
    # A flipped whitening row flips that whitened coordinate: the derivative PCA and
    # the CIMCA weights (which live in whitened coordinates) follow it, so every rank's
    # layer computes the same function before the averaging.
    w_signs = agreeing_signs(w.vectors, first[0])  # (K,)
    d_signs = agreeing_signs(d.vectors * w_signs, first[1])  # (1,)
    mca = layer.mca_weights * w_signs  # (J, K)
    mca = mca * agreeing_signs(mca, first[2])[:, None]
    whitening = _CCIPCAState(w, w_signs)
    derivative = _CCIPCAState(d, d_signs)
    derivative.floats[1] = derivative.floats[1] * w_signs  # (1, K) coordinates
    n_derivatives = layer.n_derivatives
    slowness = layer.running_slowness * n_derivatives.to(mca.dtype)
    floats = [*whitening.floats, *derivative.floats, mca, slowness]
    ints = [*whitening.ints, *derivative.ints, n_derivatives.reshape(1)]
    sums = all_reduce_sum([*floats, *ints], group)  # one all_reduce per dtype
    floats, ints = sums[: len(floats)], sums[len(floats) :]
    world = dist.get_world_size(group)
    merged_w = whitening.merged(floats[:3], ints[:2], world)
    merged_d = derivative.merged(floats[3:6], ints[2:4], world)
    merged_mca = merge_unit_rows(floats[6])
    merged_slowness = weighted_average(floats[7], ints[4])
    # Only now, with every collective done, is any buffer written.
    whitening.write(merged_w)
    derivative.write(merged_d)
    layer.mca_weights.copy_(merged_mca)
    layer.running_slowness.copy_(merged_slowness)
    layer.n_derivatives.copy_(mean_count(ints[4], world).reshape(()))
