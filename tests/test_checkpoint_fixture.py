"""Checkpoints saved by an earlier version keep loading: tests/data/checkpoint_v2.pt holds
state dicts of format version 2 (written by tests/data/make_checkpoint_fixture.py at
commit 5232a44) with the eval-mode outputs they gave then.

If a refactor moves constructor arguments, adapt ``_build`` (the stored arguments are
the few that fix the buffers' shapes and the rule), never the fixture. If the format
changes, the version-2 checkpoints must load through a migration
(torch_incsfa/_checkpoint.py) and give the same outputs.
"""

from __future__ import annotations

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


@pytest.mark.parametrize("name", list(LAYERS))
def test_version_2_checkpoint_gives_the_same_outputs(name) -> None:
    layer = _loaded(name)
    for key, value in DATA["checkpoints"][name].items():
        assert torch.equal(layer.state_dict()[key], value), key
    layer.eval()
    with torch.no_grad():
        assert torch.equal(layer(DATA["probes"][name]), DATA["outputs"][name])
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
