"""How each layer of an egocentric online stack trains: every so many steps of its pass,
a record of every learning stage (:func:`layer_record`), drawn by
:mod:`experiments.egocentric.figures` and written to TensorBoard by
``python -m experiments.egocentric.hierarchy --online --figures DIR``.

A stage is a learning layer of the stack (:func:`~experiments.egocentric.stacks.
build_stack`): the receptive fields, then each IncSFA above a quadratic expansion. Per
stage a record holds

* ``samples``: how many samples its statistics hold (a drop is a restart: the map of its
  input moved, :mod:`torch_incsfa.lineage`);
* ``version``: the version of its own map it publishes (each one restarts the stages
  above);
* ``drift``: how far its outputs moved since the previous record
  (:func:`torch_incsfa.lineage.subspace_drift` over its own input, what the versions
  measure; the mean over the fields; ``None`` at the first record and before the stage
  has learned, 0 once it is frozen);
* ``pvf_readout``: the canonical correlations of the first 3 position PVFs with the
  stage's whole output over the states: what a linear read-out of the stage holds of
  them (the top's 3 outputs: its own first 3 features);
* ``slowness``: its first 3 slowness estimates (the mean over the fields).

Every number is of the eval-mode outputs of every (cell, heading) state's view; taking
a record changes nothing in the stack.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from experiments.common.modes import evaluating
from experiments.egocentric.measures import N_TARGETS
from torch_incsfa import lineage
from torch_incsfa.reference import subspace_similarity

__all__ = ["layer_record", "stage_names", "stage_outputs"]


def _stages(stack: nn.Sequential) -> list[nn.Module]:
    return [m for m in stack if hasattr(m, "reset_stream")]


def stage_names(stack: nn.Sequential) -> list[str]:
    """``fields``, ``stage 2`` ..., ``top``: the learning stages, bottom up."""
    n = len(_stages(stack))
    return ["fields", *(f"stage {i + 1}" for i in range(1, n - 1)), "top"][-n:]


@torch.no_grad()
def stage_outputs(stack: nn.Sequential, views: Tensor) -> list[tuple[Tensor, int]]:
    """Every learning stage's eval-mode output of ``views`` (``(n_states, I)``) as
    ``(n_states, out)`` float64, with the version of its map; the stack's training flags
    are restored."""
    found = []
    with evaluating(stack):
        x = views
        for module in stack:
            x = module(x)
            if hasattr(module, "reset_stream"):
                found.append((x.double(), (lineage.version_of(x) or (0,))[0]))
    return found


def _samples(stage: nn.Module) -> int:
    first = getattr(stage, "layers", [stage])[0]  # ReceptiveFields: every field alike
    return int(first.whitening.n_samples)


@torch.no_grad()
def layer_record(
    stack: nn.Sequential,
    outputs: list[tuple[Tensor, int]],
    pvfs: Tensor,
    step: int,
    previous: list[Tensor] | None,
) -> tuple[dict, list[Tensor]]:
    """One record of every learning stage at ``step`` (see the module docstring) and
    their ``(F, J, I)`` maps, the next call's ``previous`` (``None``: the first record,
    no drift).

    Args:
        stack: the online stack (:func:`~experiments.egocentric.stacks.build_stack`).
        outputs: its :func:`stage_outputs` of every state's view, now.
        pvfs: ``(n_states, 3)`` the position PVFs measured against.
        step: the walk's step.
        previous: the maps of the previous record.
    """
    stages = _stages(stack)
    rows, maps = [], []
    for i, (name, stage, (y, version)) in enumerate(
        zip(stage_names(stack), stages, outputs, strict=True)
    ):
        weight, basis, covariance = lineage.output_maps(stage)
        samples = _samples(stage)
        drift = None  # none at the first record, and for a stage that has not started
        if previous is not None and samples > 0:
            moved = lineage.subspace_drift(weight, previous[i], basis, covariance)
            drift = float(moved.mean())
        maps.append(weight)
        learned = samples > 0 and bool(y.isfinite().all()) and bool(y.std(0).gt(0).any())
        readout = subspace_similarity(pvfs, y) if learned else None
        slowness = torch.stack([f.slowness for f in getattr(stage, "layers", [stage])])
        rows.append({
            "stage": name,
            "samples": samples,
            "version": int(version),
            "drift": drift,
            "pvf_readout": None if readout is None else [round(float(v), 4) for v in readout],
            "slowness": [float(v) for v in slowness.double().mean(0)[:N_TARGETS]],
        })  # fmt: skip
    return {"step": step, "stages": rows}, maps
