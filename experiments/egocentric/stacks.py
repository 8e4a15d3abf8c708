"""The hierarchies of the egocentric study: an :class:`Architecture` (receptive fields over
the view image, then quadratic expansions and SFA stages), its exact batch solution
layer by layer (:func:`hierarchy_features`) and its online stack of the library's layers
(:func:`build_stack`, trained in one pass by :func:`online_features`). The commands
:mod:`~experiments.egocentric.hierarchy` and :mod:`~experiments.egocentric.td` use them.

An :class:`Architecture` is receptive fields over the view image (``field_px`` square,
``stride`` apart, :func:`torch_incsfa.field_index`), exact batch SFA of each field to
``field_features`` outputs (:func:`torch_incsfa.reference.fields_sfa_from_moments`, every
field whitened with all its directions), then for each entry ``(out, whitening)`` of
``stages``: a :class:`~torch_incsfa.QuadraticExpansion` (the first one field by field,
later ones of the whole vector) and exact batch SFA to ``out`` features with
``whitening`` principal components (``None``: all of them). Every stage's statistics are
exact moment sums over the states (the views are a function of the state), weighted by
the walk's visit and transition counts, in float64.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from experiments.egocentric.measures import N_TARGETS, slow_features
from experiments.envs.egocentric import EgoWorld
from experiments.laplacian.methods import table_moments
from torch_incsfa import IncSFA, QuadraticExpansion, ReceptiveFields, field_index, lineage
from torch_incsfa.reference import apply_fields, fields_sfa_from_moments

__all__ = [
    "ARCHITECTURES",
    "SWEEP",
    "TRAININGS",
    "UPPER_DTYPES",
    "Architecture",
    "build_stack",
    "first_stage",
    "hierarchy_features",
    "online_features",
]


@dataclass(frozen=True)
class Architecture:
    """A layerwise hierarchy (see the module docstring)."""

    name: str
    field_px: int = 8
    """Side of a square receptive field in pixels."""
    stride: int = 4
    """Pixels between the corners of neighbouring fields."""
    field_features: int = 8
    """Slow features of each field."""
    stages: tuple[tuple[int, int | None], ...] = ((60, None), (N_TARGETS, 400))
    """``(out_features, whitening_dim)`` of each (quadratic expansion, SFA) stage above
    the fields; ``None``: whiten with every direction."""

    def describe(self) -> str:
        """A one-line description: ``fields 8/4 x 8 -> q -> SFA 60 -> q -> SFA 3 (K 400)``."""
        parts = [f"fields {self.field_px}/{self.stride} x {self.field_features}"]
        for out, whitening in self.stages:
            parts.append(f"q -> SFA {out}" + ("" if whitening is None else f" (K {whitening})"))
        return " -> ".join(parts)


ARCHITECTURES: dict[str, Architecture] = {
    a.name: a
    for a in (
        Architecture("issue"),  # the issue's: fields 8/4, 8 each, SFA 60, quadratic, K 400
        Architecture("mid-K400", stages=((60, 400), (N_TARGETS, 400))),
        Architecture("mid-K200", stages=((60, 200), (N_TARGETS, 400))),
        Architecture(
            "cell-fields-K400", field_px=4, stride=4, stages=((60, 400), (N_TARGETS, 400))
        ),
        Architecture("narrow-fields", field_features=4),  # 36 x 14 = 504 < states - 1
        Architecture("three-quadratic-K200", stages=((60, 200), (60, 200), (N_TARGETS, 400))),
        # No stage can be tabular (input rank 504, then whitening 400 < states - 1):
        Architecture(
            "narrow-three-quadratic-K400",
            field_features=4,
            stages=((60, None), (60, 400), (N_TARGETS, 400)),
        ),
    )
}
"""The architectures tried (``--archs``, all of them by default)."""

SWEEP: dict[str, Architecture] = {
    f"mid-K{k}": Architecture(f"mid-K{k}", stages=((60, k), (N_TARGETS, 400)))
    for k in (800, 1200, 1400, 1500)
}
"""The issue's architecture with its second stage whitened with ``K`` directions, ``K``
towards the 1,551 that make it tabular on GridMaze-26 (``--archs mid-K800,...``)."""


def _index(world: EgoWorld, arch: Architecture) -> Tensor:
    side = world.k * world.tile_px
    return field_index((side, side), (arch.field_px,) * 2, (arch.stride,) * 2)


def first_stage(world: EgoWorld, states: Tensor, is_init: Tensor,
                arch: Architecture) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """The fields' exact batch SFA from the walk ``states``: ``(weight (F, J, P), mean
    (F, P), index (F, P))`` (:func:`torch_incsfa.reference.fields_sfa_from_moments` of the
    view table's moments)."""
    index = _index(world, arch)
    views = world.views.reshape(world.n_states, -1)
    weight, mean = fields_sfa_from_moments(*table_moments(views, states, is_init), index,
                                           arch.field_features, index.shape[1])  # fmt: skip
    return weight, mean, index


def hierarchy_features(world: EgoWorld, states: Tensor, is_init: Tensor,
                       arch: Architecture) -> tuple[Tensor, list[dict]]:  # fmt: skip
    """The top stage's features on every state, ``(n_states, out)`` float64, and per
    stage its input size and the seconds it took to train."""
    start = time.perf_counter()
    weight, mean, index = first_stage(world, states, is_init, arch)
    y = apply_fields(world.views.reshape(world.n_states, -1).double(), weight, mean, index)
    cost = [{"stage": "fields", "fields": index.shape[0], "inputs": index.shape[1],
             "seconds": round(time.perf_counter() - start, 2)}]  # fmt: skip
    expand = QuadraticExpansion()
    for i, (out, whitening) in enumerate(arch.stages):
        start = time.perf_counter()
        per_field = y.reshape(world.n_states, index.shape[0], -1) if i == 0 else y
        expanded = expand(per_field).reshape(world.n_states, -1)
        dim = expanded.shape[1] if whitening is None else whitening
        y = slow_features(expanded, states, is_init, dim, out)
        seconds = round(time.perf_counter() - start, 2)
        # Whether the stage could be tabular: the rank of its input over the states
        # against n_states - 1 (not part of the training cost).
        rank = int(torch.linalg.matrix_rank(expanded - expanded.mean(0)))
        cost.append({"stage": f"quadratic + SFA {i + 1}", "inputs": expanded.shape[1],
                     "rank": rank, "whitening": dim, "seconds": seconds})  # fmt: skip
    return y, cost


def build_stack(world: EgoWorld, arch: Architecture,
                dtype: torch.dtype | None = None) -> nn.Sequential:  # fmt: skip
    """The architecture as layers: every field whitened with all its pixels, every
    stage's IncSFA with ``whitening_dim`` the stage's (all of its input for ``None``);
    ``dtype``: the factory dtype of the stages above the fields (``None``: the library's
    float32 statistics).

    Every layer is at the library's defaults but for its sizes (and ``dtype``). Trained
    all at once, the layers settle bottom up (:mod:`torch_incsfa.lineage`); layer by
    layer, each stage learns from frozen ones. Either way a stage above the fields
    learns only from layers that no longer learn, and keeps plain averages
    (``amnesia=None``). Before settling, this function passed ``amnesia=NO_AMNESIA``:
    the upper stages then learnt from layers that learnt for the whole walk and would
    have forgotten all along (the first feature fell from 0.974 to 0.767 on GridMaze-7,
    seed 0, docs/egocentric.md)."""
    side = world.k * world.tile_px
    pixels = arch.field_px**2
    fields = ReceptiveFields(IncSFA, image_size=side, field_size=arch.field_px,
                             stride=arch.stride, out_features=arch.field_features,
                             whitening_dim=pixels)  # fmt: skip
    layers: list[nn.Module] = [fields]
    size = fields.out_features
    for i, (out, whitening) in enumerate(arch.stages):
        groups = fields.n_fields if i == 0 else 1  # the first expansion field by field
        expand = QuadraticExpansion(size, groups=groups)
        size = expand.out_features
        layers += [expand, IncSFA(size, out, whitening_dim=whitening or size, dtype=dtype)]
        size = out
    return nn.Sequential(*layers)


def _forward(stack: nn.Sequential, x: Tensor, is_init: Tensor) -> Tensor:
    for module in stack:  # nn.Sequential has no is_init: the temporal layers get it
        x = module(x, is_init=is_init) if hasattr(module, "reset_stream") else module(x)
    return x


UPPER_DTYPES: dict[str, torch.dtype | None] = {"float32": None, "float64": torch.float64}
"""The ``dtype`` of :func:`build_stack` by name (``float32``: the library's statistics)."""

TRAININGS = ("all-at-once", "layer-by-layer")
"""How ``--online`` trains the stack in its one pass over the walk: every layer on every
step (at the end, the layers no learning layer has read ``solve_()``: the top,
:func:`torch_incsfa.lineage.solve_stack_`), or the walk split into
one equal part per learning stage, each stage learning in its part from the frozen
stages below (``solve_()``, then ``eval()``; the stages above not run yet): greedy
training without a second pass."""


def _end_part(below: nn.Sequential, stages: list[int]) -> None:
    """The end of a part of the pass (``below``: the stack up to the part's stage): the
    layers that no learning layer has read solve for all their statistics
    (:func:`torch_incsfa.lineage.solve_stack_`), and the part's ``stages`` (indices into
    ``below``) stop learning. Layer by layer that is the part's stage; all at once, the
    top (the lower stages have settled: a settled layer's map is that of its last
    solve). Without it the top's features would be those of its last periodic solve, up
    to ``16 K`` samples before the end (GridMaze-26 seed 1, the top's ``K = 400``: third
    feature 0.963, with it 0.968; docs/egocentric.md)."""
    lineage.solve_stack_(below)
    for i in stages:
        below[i].eval()


@torch.no_grad()
def online_features(world: EgoWorld, states: Tensor, is_init: Tensor, arch: Architecture,
                    chunk: int = 500, training: str = "all-at-once",
                    dtype: torch.dtype | None = None,
                    on_record: Callable[[nn.Sequential, int], None] | None = None,
                    record_every: int = 0, seed: int = 0) -> tuple[Tensor, float]:  # fmt: skip
    """One pass of the walk through the online stack (``training``: one of
    :data:`TRAININGS`; ``dtype``: that of :func:`build_stack`); the eval-mode features of
    every state ``(n_states, out)`` float64 and the seconds the pass took.

    ``seed`` seeds the layers' random starts (each IncSFA's first slow directions and those
    it restarts from, drawn from torch's global RNG, which is left as it was): the same
    walk and seed give the same stack. Before the eigen rule's first solve, and after each
    restart, a stage's outputs are those of its random start, and the stages above learn
    from them: unseeded, two runs of the same walk differed by 0.3 in the top's first
    feature after 6,000 steps of GridMaze-7.

    ``on_record(stack, step)`` is called once the pass has crossed every multiple of
    ``record_every`` steps (at a chunk's end) and at its end; its time is not counted in
    the seconds (the training curves of :mod:`~experiments.egocentric.layer_curves`)."""
    if training not in TRAININGS:
        raise ValueError(f"training must be one of {', '.join(TRAININGS)}, got {training!r}")
    if on_record is not None and record_every < 1:
        raise ValueError(f"record_every must be >= 1 with on_record, got {record_every}")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _one_pass(world, states, is_init, arch, chunk, training, dtype, on_record,
                         record_every)  # fmt: skip


def _one_pass(world: EgoWorld, states: Tensor, is_init: Tensor, arch: Architecture, chunk: int,
              training: str, dtype: torch.dtype | None,
              on_record: Callable[[nn.Sequential, int], None] | None,
              record_every: int) -> tuple[Tensor, float]:  # fmt: skip
    stack = build_stack(world, arch, dtype)
    views = world.views.reshape(world.n_states, -1)
    learning = [i for i, m in enumerate(stack) if hasattr(m, "reset_stream")]
    # all at once: one part, the whole stack; layer by layer: part j runs the stack up to
    # its j-th learning stage, the stages below it frozen.
    parts = [len(stack)] if training == "all-at-once" else [i + 1 for i in learning]
    bounds = torch.linspace(0, len(states), len(parts) + 1).long().tolist()
    recording = 0.0  # seconds spent in on_record, left out of the pass's

    def record(step: int) -> None:
        nonlocal recording
        began = time.perf_counter()
        on_record(stack, step)
        recording += time.perf_counter() - began

    start = time.perf_counter()
    for j, end in enumerate(parts):
        below = stack[:end]
        for begin in range(bounds[j], bounds[j + 1], chunk):
            stop = min(begin + chunk, bounds[j + 1])
            _forward(below, views[states[begin:stop]], is_init[begin:stop])
            if stop == bounds[j + 1]:  # the part's end, recorded as it leaves the stack
                _end_part(below, learning if training == "all-at-once" else [end - 1])
            if on_record is not None and stop // record_every > begin // record_every:
                record(stop)
    if on_record is not None and len(states) % record_every:
        record(len(states))
    seconds = time.perf_counter() - start - recording
    stack.eval()
    return stack(views).double(), seconds
