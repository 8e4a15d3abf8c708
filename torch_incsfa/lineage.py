"""Which version of the layers below an output came from: how a stack trains all at once.

A stack such as ``nn.Sequential(ReceptiveFields(IncSFA, ...), QuadraticExpansion(n),
IncSFA(...))`` in training mode trains every layer at once, each on the training output
of the one below. While the lower layers are young their output maps move, and the
layer above would keep the statistics of maps that no longer exist for good (plain
averages; ``rule='eigen'`` then solves for all of it). Two mechanisms keep a layer from
learning from a map that is gone, both carried on the output tensors, both without a
schedule from the user:

* **Settling** (the default). A layer whose outputs another layer learns from (it is
  told so through its outputs, :func:`makers_of`) is *calm* at a check of its map where
  the drift since the previous check, per 1,000 samples, is below its
  ``settle_tolerance`` (:data:`SETTLE_TOLERANCE`), and *settles* at a calm check once it
  has learned ``settle_after`` samples (:data:`SETTLE_AFTER`, and at least
  :data:`SETTLE_AFTER_PER_INPUT` per input of its map), while its own input is fixed
  (raw data, or the outputs of settled or frozen layers). A settled layer from then on
  only maps, as in eval mode: its outputs no longer move. A layer whose input comes from
  layers that can still settle (:func:`waiting_of`) *waits* for them if a learning layer
  reads it in its turn: it maps with what it has and learns nothing until its input is
  fixed, so that it too learns from an input that stays and settles. A layer that
  nothing learning reads (a stack's top) waits only while its input is not calm
  (:func:`moving_of`); from then on it learns with forgetting while its input learns
  (below), following its versions. So the lower layers learn bottom up, each from an
  input that stays, as when a stack is trained layer by layer, and the top learns from
  calm maps of the layers below while they go on improving. A layer fed raw data and
  read by nothing that learns (a flat layer, the top of a stack) never settles and
  learns as it always did. Settling publishes no version of its own: a top that learned
  from the calm map keeps what it learned. ``settled`` is process state:
  ``reset_running_stats()`` or loading a checkpoint makes a layer learn again until it
  settles anew. Measured in ``docs/egocentric.md`` and ``docs/hierarchy.md``.
* **Versions and restarts**, for a top that learns from layers that still learn (calm
  maps before they settle, or ``settle_tolerance = None`` on the layer below: its
  consumers do not wait for it).
  A layer *publishes a version* of its output map, and a layer whose input's version
  changed *starts again* (``reset_running_stats``): it learns only from inputs of the
  map as it now is.

* **Publishing.** A layer bumps its version when its output map has moved by more than
  :data:`DEFAULT_TOLERANCE` (the layer's ``map_tolerance``) since the last bump, by
  :func:`subspace_drift`: one minus the mean squared canonical correlation between the
  outputs of the two maps over the layer's input distribution (held in its whitening's
  frame). A rotation, a sign flip or an offset of the outputs does not count: an affine
  change inside the output span loses no information, and the layers above centre their
  inputs and span the same space after a linear (or quadratic) expansion. Containers of
  several layers (:class:`~torch_incsfa.ReceptiveFields`) average the drift of their
  layers (and settle as one): one field of 25 turning moves a twenty-fifth of the input
  above. The check runs once every ``orthonormalize_every`` samples (when the eigen rule
  solves), so it costs ``O(I J K)`` per ``16 K`` samples; settling compares the map
  with the previous check's.
* **Carrying.** The version rides on the output tensor as an attribute
  (:func:`tag`, :func:`version_of`, with :func:`learning_of`, :func:`waiting_of`,
  :func:`moving_of` and :func:`makers_of`): ``nn.Sequential`` passes the tensor on as it is,
  :class:`~torch_incsfa.QuadraticExpansion` copies it to its output, and a layer's own
  version is combined with its input's, so a change anywhere below reaches the top.
  Other operations (``y * 2``, ``torch.cat``) make new tensors without it; their
  consumer then sees raw data: it never waits and never restarts.
* **Following.** A training call whose input carries a version other than the last one
  the layer saw restarts the layer before it learns from that input, inside the
  finiteness guard (a rejected call restarts nothing). The first version seen, and
  inputs with none, restart nothing.

* **Forgetting.** A layer that learns from layers that learn too (a top reading calm
  maps before they settle, or layers with ``settle_tolerance = None``) also meets their
  *transients*: a field that meets an
  input it has not seen (the agent entering it for the first time) answers through
  directions whose variance it has barely estimated, tens of times its usual output, for
  a few hundred samples. A plain average keeps such samples for good (their weight falls
  as ``1/n``): on the room, one such event at 2,000 samples leaves the top layer's
  largest eigenvalue 7 times its value before the event at 8,000 (a restart of the top just
  before the event gives its third feature 0.156, just after it 0.997). So an
  :class:`~torch_incsfa.IncSFA` left at ``amnesia=None`` averages plainly raw data and
  the outputs of frozen or settled layers; learning from the outputs of layers that learn
  while making them (:func:`learning_of`) it forgets as :data:`STACKED_AMNESIA` does,
  where a sample's weight falls as :math:`(n_0/n)^{1+l}`, ``l >= 2``. Once the layers
  below are frozen (``.eval()``) or settled it goes on forgetting until it holds twice
  the samples it held then (the old maps' samples then weigh at most
  :math:`2^{-(1+l)}`, an eighth), and is then back to plain averages and keeps what it
  learned: an agent's own visits later in a stream move it only by their share. Pass
  an explicit ``amnesia`` (``NO_AMNESIA`` for plain averages) to choose for yourself.

Versions are process state, not checkpoint state (the ``state_dict`` is unchanged): a
loaded layer takes its loaded map as the reference and its next input's version afresh,
so loading never restarts a layer.
Setting a layer's ``map_tolerance = None`` keeps its version fixed but for its settling
(its consumers never restart on its account).
"""

from __future__ import annotations

import weakref
from typing import Any

import torch
from torch import Tensor, nn

from .amnesic import Amnesia

__all__ = [
    "DEFAULT_TOLERANCE",
    "SETTLE_AFTER",
    "SETTLE_AFTER_PER_INPUT",
    "SETTLE_TOLERANCE",
    "STACKED_AMNESIA",
    "carry",
    "learning_of",
    "makers_of",
    "moving_of",
    "output_maps",
    "solve_stack_",
    "subspace_drift",
    "tag",
    "version_of",
    "waiting_of",
]

DEFAULT_TOLERANCE = 0.1
"""A layer's version moves once its outputs' span has drifted this far
(:func:`subspace_drift`). On the room's stack (``docs/hierarchy.md``) the fields cross
it a few times in their first few thousand samples and then not again; at 0.02 they
still do late in the stream, and every late restart of the top costs it all it learned."""

STACKED_AMNESIA = Amnesia()
"""How an :class:`~torch_incsfa.IncSFA` with ``amnesia=None`` averages the outputs of
layers that learn too: CCIPCA's default, ``l(n)`` rising to 2 over the first 500 samples
and growing by one per 10,000 after (an old sample's weight falls as
:math:`(n_0/n)^{1+l}`). Measured in ``docs/hierarchy.md``: on the room's online stack,
the smallest of the first three canonical correlations with the PVFs went from 0.21 at
worst (12 of 20 seeds at 0.95 or more) to 0.986 at worst on the 18 of 20 seeds that
ran, every reward at 91.6 % of the optimal or more (the other two stopped on a young
field's magnitude, fixed by :func:`~torch_incsfa.subspace.rescale_unrecorded`: since, 20
of 20 at 0.989 or more, every reward at 90.6 % or more). ``l`` held at 2 (``r = inf``) kept
the features (0.961 at worst) but lost seed 9's inner room (0.573). It applies to a
stack's top while the layers below it learn (calm, before they settle, or with
``settle_tolerance = None``) and until it holds twice the samples it held when they
stopped; a layer read by a learning layer learns from settled maps only, with plain
averages."""

SETTLE_TOLERANCE = 0.02
"""A layer read by a learning layer settles (stops learning; see the module docstring)
once its output span drifts by less than this per 1,000 samples between two checks of
its map (:func:`subspace_drift` between consecutive checks, both after a solve, times
``1000 / samples`` between them). On the egocentric narrow-fields stack (60,000 steps,
seeds 0-2, ``docs/egocentric.md``) the fields settle after 10,500 (GridMaze-7, the
:data:`SETTLE_AFTER` minimum) to 16,500 (GridRoom-4) samples, the middle stage at its
second check (16,500 samples), and the top learns from the remaining 27,000-33,000
steps: 0.997 or more on the first three canonical correlations with the PVFs, within
0.002 of the batch hierarchy (0.97 / 0.69 / 0.28 and 0.19 / 0.18 / 0.09 on seed 0 with
restarts alone)."""

SETTLE_AFTER = 10_000
"""Samples a layer learns before it may settle, whatever its drift. A map that moves little
between two checks may still be young: on the room's stack (``docs/hierarchy.md``, noisy
images) seed 1's fields settled after about 3,000 samples with no minimum, and the top,
learning from them, ended at 0.898 for its third canonical correlation with the PVFs
(0.999 with 10,000). 20,000 leaves the egocentric GridRoom-4 stack's top, 60,000 steps,
fewer samples (0.952 for its third feature against 0.998 with 10,000); the room's fields
need more, through :data:`SETTLE_AFTER_PER_INPUT`."""

SETTLE_AFTER_PER_INPUT = 12.5
"""Samples a layer learns before it may settle, per input of its map (a field's pixels
for a :class:`~torch_incsfa.ReceptiveFields`), when that is more than
:data:`SETTLE_AFTER`. A map estimated from ``n`` samples of ``I`` noisy inputs errs by
about ``I / n``, and the drift between two checks does not show it: on the room's noisy
fields and the egocentric stacks' exact ones alike it falls like ``1 / n``
(``docs/hierarchy.md``). The room's fields (1,600 pixels each) settled after 10,000
samples leave seed 7's top at 0.954 for its third canonical correlation with the PVFs
and 0.221 of the optimal reward; after 20,000 = 12.5 x 1,600, 0.9924. Every egocentric
layer stays at :data:`SETTLE_AFTER` (64-pixel fields: 800; middle stages of 504 and
1,584 inputs: 6,300 and 19,800, before their second checks of 16,128 and 50,688)."""

_ATTRIBUTE = "_incsfa_version"
_LEARNING = "_incsfa_learning"
_WAITING = "_incsfa_waiting"
_MOVING = "_incsfa_moving"
_MAKERS: dict[int, tuple[weakref.ref, tuple]] = {}
"""Who made a tensor, beside it rather than on it: ``id(y) -> (weakref to y, weak
references to its makers)``, the entry dropped with ``y``. On the tensor, weak references
would make it unpicklable (``torch.save`` of a layer's output, a worker process returning
features); the other tags are plain values and pickle with it."""


def version_of(x: object) -> Any:
    """The version an input carries (``None`` for raw data)."""
    return getattr(x, _ATTRIBUTE, None)


def learning_of(x: object) -> bool:
    """Whether a layer that made ``x`` learned while making it (``False`` for raw data)."""
    return getattr(x, _LEARNING, False)


def waiting_of(x: object) -> bool:
    """Whether a layer that made ``x`` learned while making it and may still settle: a
    layer learning from ``x`` waits (``False`` for raw data)."""
    return getattr(x, _WAITING, False)


def moving_of(x: object) -> bool:
    """Whether a layer that made ``x`` may still settle and was not calm when it made
    ``x`` (its last check of its map moved more than its ``settle_tolerance``, or it has
    not learned yet): a stack's top waits for a calm input (``False`` for raw data)."""
    return getattr(x, _MOVING, False)


def makers_of(x: object) -> tuple:
    """Weak references to the layers that made ``x`` (``()`` for raw data, and for a
    tensor that was pickled and loaded: its makers are of another process or time)."""
    entry = _MAKERS.get(id(x))
    return entry[1] if entry is not None and entry[0]() is x else ()


def tag(y: Tensor, version: Any, learning: bool = False, waiting: bool = False,
        makers: tuple = (), moving: bool = False) -> Tensor:  # fmt: skip
    """``y`` carrying ``version`` (``None``: nothing to carry), whether a layer learned
    in making it, whether it may still settle (:func:`waiting_of`), who made it
    (:func:`makers_of`) and whether its map was not calm (:func:`moving_of`); returns
    ``y`` itself."""
    if version is not None:
        setattr(y, _ATTRIBUTE, version)
        setattr(y, _LEARNING, learning)
        setattr(y, _WAITING, waiting)
        setattr(y, _MOVING, moving)
        key = id(y)
        if makers:
            _MAKERS[key] = (weakref.ref(y, lambda _, key=key: _MAKERS.pop(key, None)), makers)
        else:
            _MAKERS.pop(key, None)
    return y


def carry(y: Tensor, x: object) -> Tensor:
    """``y`` carrying what ``x`` carries: a fixed map's output stands for its input."""
    return tag(y, version_of(x), learning_of(x), waiting_of(x), makers_of(x), moving_of(x))


def output_maps(layer: Any) -> tuple[Tensor, Tensor, Tensor] | None:
    """What a stateful layer's versions compare: ``(weight (F, J, I), basis (F, K, I),
    covariance (F, K, K))``, its output map and its input's covariance in a basis of the
    input's principal subspace, one row per layer whose map makes its output (``F = 1``
    for an :class:`~torch_incsfa.IncSFA` or :class:`~torch_incsfa.CCIPCA`, the fields of
    a :class:`~torch_incsfa.ReceptiveFields`); ``None`` for a layer without a linear map.

    ``subspace_drift(*output_maps(layer))`` with an earlier ``weight`` in place of the
    reference is how far the layer's outputs moved since (the experiments' training
    curves of a stack's layers)."""
    maps = [part._map_geometry() for part in layer._map_layers()]
    if not maps or any(m is None for m in maps):
        return None
    weight, basis, covariance = (torch.stack(part) for part in zip(*maps, strict=True))
    return weight, basis, covariance


def subspace_drift(weight: Tensor, reference: Tensor, basis: Tensor, covariance: Tensor) -> Tensor:
    """How far the outputs of ``y = weight x`` have left the span of ``reference x``.

    ``1 - (1/J) sum_i rho_i^2``, where :math:`\\rho_i` are the canonical correlations
    between the ``J`` outputs of the two maps when ``x`` has the covariance
    ``basis.T @ covariance @ basis`` (a ``(K, I)`` orthonormal basis and the ``(K, K)``
    covariance of the input in it): 0 when ``weight = A reference`` for an invertible
    ``A``, 1 when the outputs are uncorrelated with the old ones. A map with degenerate
    outputs (all zero before a layer has learned) is 1 away from everything. Outputs
    that are zero in both maps (the directions a rank-deficient input lacks) do not
    count: the sum is over the larger of the two maps' ranks, not ``J``.

    Args:
        weight: ``(*, J, I)`` the map now.
        reference: ``(*, J, I)`` the map it is compared with.
        basis: ``(*, K, I)`` rows spanning the input's principal subspace.
        covariance: ``(*, K, K)`` the input's covariance in ``basis`` coordinates.

    Returns:
        ``(*)`` the drift, in the covariance's dtype (one batched computation for the
        fields of a :class:`~torch_incsfa.ReceptiveFields`).
    """
    precise = covariance.dtype
    frame = basis.to(precise).transpose(-1, -2)
    now = weight.to(precise) @ frame  # (*, J, K)
    then = reference.to(precise) @ frame
    spread = now @ covariance
    gram_now = spread @ now.transpose(-1, -2)
    gram_then = then @ covariance @ then.transpose(-1, -2)
    cross = spread @ then.transpose(-1, -2)
    # Canonical correlations through pseudo-inverses: a zero or rank-deficient map has
    # fewer than J non-zero ones, and counts as moved by what it lacks.
    inverse_now = torch.linalg.pinv(gram_now, hermitian=True, rtol=1e-10)
    inverse_then = torch.linalg.pinv(gram_then, hermitian=True, rtol=1e-10)
    product = inverse_now @ cross @ inverse_then @ cross.transpose(-1, -2)
    shared = product.diagonal(dim1=-2, dim2=-1).sum(-1)
    rank = torch.maximum(
        torch.linalg.matrix_rank(gram_now, hermitian=True, rtol=1e-10),
        torch.linalg.matrix_rank(gram_then, hermitian=True, rtol=1e-10),
    )
    rank = rank.to(precise)
    moved = 1.0 - shared.clamp(min=0.0).minimum(rank) / rank.clamp(min=1)
    # Two zero maps are equal, and so are two identical ones: exactly 0, not the
    # rounding of the pseudo-inverses (about 1e-16; a frozen layer's drift).
    same = (weight == reference).flatten(-2).all(-1).to(moved.device)
    return torch.where((rank > 0) & ~same, moved, torch.zeros_like(moved))


@torch.no_grad()
def solve_stack_(stack: nn.Module) -> nn.Module:
    """The end of a stream trained all at once: every layer of ``stack`` (a layer, an
    ``nn.Sequential``, any module tree) that learns, that no learning layer has read and
    that solves (the eigen rule: :class:`~torch_incsfa.IncSFA`, a
    :class:`~torch_incsfa.ReceptiveFields` of them) solves for all its statistics
    (``solve_()``); returns ``stack``.

    Between two periodic solves a layer's features lag its statistics by up to
    ``orthonormalize_every`` samples (``16 K``), and a stack's top is the layer whose map
    nothing has learned from yet. The others are left as they are: a settled layer's map
    is the one its readers learned from (that of its last solve); a layer read while it
    learned (``settle_tolerance = None``) would move under what its readers hold; frozen
    layers (eval mode) are fixed maps; a layer that learns step by step
    (:class:`~torch_incsfa.CCIPCA`, ``rule='cimca'``) has nothing to solve. On the
    egocentric GridMaze-26 stack (seed 1, 200,000 steps; ``docs/egocentric.md``) the
    top's third canonical correlation with the PVFs is 0.963 after its last periodic
    solve and 0.968 after this.

    >>> from torch_incsfa import IncSFA, QuadraticExpansion, ReceptiveFields
    >>> stack = nn.Sequential(ReceptiveFields(IncSFA, image_size=8, field_size=4, stride=4,
    ...                                       out_features=2, whitening_dim=4),
    ...                       QuadraticExpansion(8), IncSFA(44, 3, whitening_dim=10))
    >>> for chunk in torch.randn(3_000, 8, 8).split(500):
    ...     _ = stack(chunk)
    >>> _ = solve_stack_(stack)  # the top now has the features of all 3,000 samples
    """
    layers = [stack] if hasattr(stack, "settled") else []
    pending = [] if layers else list(stack.children())
    while pending:  # the stateful layers, not what is inside them (the fields of a
        module = pending.pop()  # ReceptiveFields are its own: it settles as one)
        if hasattr(module, "settled"):
            layers.append(module)
        else:
            pending.extend(module.children())
    for layer in layers:
        read = layer.__dict__.get("_consumed", False)
        if layer.training and layer._solves and not layer.settled and not read:
            layer.solve_()
    return stack
