"""Checkpoints saved by an earlier version keep loading: tests/data/checkpoint_v2.pt holds
state dicts of format version 2 (written by tests/data/make_checkpoint_fixture.py at
commit 5232a44) with the eval-mode outputs they gave then.

If a refactor moves constructor arguments, adapt ``_build`` (the stored arguments are
the few that fix the buffers' shapes and the rule), never the fixture. If the format
changes, the version-2 checkpoints must load through a migration
(torch_incsfa/_checkpoint.py) and give the same outputs: the same buffers bit for bit,
the same eval outputs to the rounding of a dot product (the machine that wrote them had
another instruction set, and so another BLAS kernel, than the one reading them).
"""

from __future__ import annotations

import copy
import json
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

import torch_incsfa
from torch_incsfa._layer import StatefulLayer

FIXTURE = Path(__file__).parent / "data" / "checkpoint_v2.pt"
DATA = torch.load(FIXTURE, weights_only=True)
LAYERS: dict[str, dict] = json.loads(DATA["layers"])


def _build(spec: dict) -> nn.Module:
    # Not the writer's ``build``: that one stays in the constructor of the version that
    # wrote the file, this one follows the library's constructor as it changes.
    kwargs = dict(spec["kwargs"])
    cls = getattr(torch_incsfa, spec["class"])
    if spec["class"] == "ReceptiveFields":
        for key in ("image_size", "field_size", "stride"):
            kwargs[key] = tuple(kwargs[key])
        return cls(getattr(torch_incsfa, spec["layer_cls"]), **kwargs)
    if "lr" in kwargs:  # stored flat as 0.2.0.dev0 took it; the CIMCA knobs are a record now
        kwargs["rule"] = torch_incsfa.CIMCA(lr=kwargs.pop("lr"))
    return cls(**kwargs)


def _loaded(name: str, checkpoint: OrderedDict | None = None) -> nn.Module:
    torch.manual_seed(12345)  # the start the checkpoint overwrites
    layer = _build(LAYERS[name])
    layer.load_state_dict(DATA["checkpoints"][name] if checkpoint is None else checkpoint)
    return layer


def _finite(layer: nn.Module) -> bool:
    return all(bool(torch.isfinite(b).all()) for b in layer.buffers() if b.is_floating_point())


def _continue_training(name: str, layer: nn.Module) -> None:
    """One further update on a fixed input (the probe; one per stream for the layer that
    learned parallel streams) leaves finite buffers and counts the samples."""
    probe: Tensor = DATA["probes"][name]
    streams = LAYERS[name].get("streams")
    x = torch.stack([probe, probe.flip(0), 0.5 * probe + 1.0])[:streams] if streams else probe
    before = {  # the samples each whitening saw (rule 'eigen' leaves derivative_pca unused)
        k: int(v)
        for k, v in layer.state_dict().items()
        if k.endswith("n_samples") and "derivative_pca" not in k
    }
    layer.train()
    y = layer(x)
    assert bool(torch.isfinite(y).all())
    assert _finite(layer)
    for key, n in before.items():
        assert int(layer.state_dict()[key]) == n + probe.shape[0], key


def test_the_fixture_is_what_it_says() -> None:
    assert FIXTURE.stat().st_size < 200_000
    assert set(LAYERS) == set(DATA["checkpoints"]) == set(DATA["probes"]) == set(DATA["outputs"])
    for name, checkpoint in DATA["checkpoints"].items():
        # (the torch containers in them, e.g. nn.ModuleList, record their own version, 1)
        modules = _build(LAYERS[name]).named_modules()
        layers = [path for path, module in modules if isinstance(module, StatefulLayer)]
        assert {checkpoint._metadata[path]["version"] for path in layers} == {2}, name


def _affine_reference(layer: nn.Module, x: Tensor) -> tuple[Tensor, Tensor, int]:
    """The loaded eval map ``y = (x - mean) @ weight.T`` (per field for ReceptiveFields)
    evaluated in float64 from a float64 copy of the layer's buffers, the scale
    ``|x - mean| @ |weight|.T`` of each output's dot product, and its length."""
    ref = copy.deepcopy(layer).double().eval()
    x = x.double()
    with torch.no_grad():
        if isinstance(ref, torch_incsfa.ReceptiveFields):
            means, weights = ref._affine_maps()  # (F, d), (F, J, d)
            centred = ref.fields(x) - means  # (N, F, d)
            y = torch.einsum("nfd,fjd->nfj", centred, weights).reshape(len(x), -1)
            scale = torch.einsum("nfd,fjd->nfj", centred.abs(), weights.abs())
            return y, scale.reshape(len(x), -1), ref.field_dim
        centred = x - ref.mean
        return centred @ ref.weight.T, centred.abs() @ ref.weight.abs().T, ref.in_features


@pytest.mark.parametrize("name", list(LAYERS))
def test_version_2_checkpoint_gives_the_same_outputs(name) -> None:
    layer = _loaded(name)
    for key, value in DATA["checkpoints"][name].items():  # loading copies: bit-identical
        assert torch.equal(layer.state_dict()[key], value), key
    layer.eval()
    probe, stored = DATA["probes"][name], DATA["outputs"][name]
    with torch.no_grad():
        y = layer(probe)
    assert y.shape == stored.shape and y.dtype == stored.dtype
    # Not bit for bit: the stored outputs came from another CPU, whose BLAS orders the
    # products of (x - mean) @ weight.T its own way. Both they and today's outputs must
    # be the float64 evaluation of the loaded map up to the forward error of a d-term
    # dot product, gamma_d <= d u (u = eps / 2) in units of |x - mean| @ |weight|.T: twice
    # that, plus 8 ulps for the rounding of the weight itself (measured: at most 2.6).
    reference, scale, d = _affine_reference(layer, probe)
    tolerance = (d + 8) * torch.finfo(stored.dtype).eps * scale
    for outputs in (y, stored):
        error = (outputs.double() - reference).abs()
        assert bool((error <= tolerance).all()), float((error / tolerance).max())
    _continue_training(name, layer)


def _as_version_1(name: str) -> tuple[OrderedDict, list[str]]:
    """The fixture's checkpoint as version 1 wrote it: without the version-2 buffers,
    every module's metadata saying version 1."""
    checkpoint = OrderedDict(DATA["checkpoints"][name])
    removed = []
    for path, module in _build(LAYERS[name]).named_modules():
        if isinstance(module, StatefulLayer):
            for buffer in module._added_in_version_2:
                key = f"{path}.{buffer}" if path else buffer
                del checkpoint[key]
                removed.append(key)
    checkpoint._metadata = OrderedDict(  # type: ignore[attr-defined]
        (key, {**entry, "version": 1}) for key, entry in DATA["checkpoints"][name]._metadata.items()
    )
    return checkpoint, removed


@pytest.mark.parametrize("name", list(LAYERS))
def test_version_1_variant_loads_through_the_migration(name) -> None:
    checkpoint, removed = _as_version_1(name)
    assert removed
    layer = _loaded(name, checkpoint)
    state = layer.state_dict()
    for key, value in checkpoint.items():
        assert torch.equal(state[key], value), key
    for key in removed:  # the version-2 statistics start empty
        assert torch.count_nonzero(state[key]) == 0, key
    _continue_training(name, layer)
