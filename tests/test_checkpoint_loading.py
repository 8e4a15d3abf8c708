"""How a checkpoint is loaded: one check per ``load_state_dict`` call, at the top-most
stateful layer, with the caller's ``strict``, also inside a plain module; the format
versions and their migrations (torch_incsfa/_checkpoint.py). The refusals themselves
(shapes, NaN, counts, ...) are in test_module_contract.py."""

from __future__ import annotations

import collections
import re
from collections import OrderedDict
from pathlib import Path

import pytest
import torch
from torch import nn

from torch_incsfa import CCIPCA, IncSFA, ReceptiveFields, _checkpoint
from torch_incsfa._layer import StatefulLayer

DATA = Path(__file__).parent / "data"


def _fields(layer_cls: type[nn.Module] = IncSFA) -> ReceptiveFields:
    kwargs = {"n_components": 2} if layer_cls is CCIPCA else {"out_features": 2, "whitening_dim": 3}
    rf = ReceptiveFields(layer_cls, image_size=(1, 16), field_size=(1, 3), stride=(1, 1), **kwargs)
    assert len(rf.layers) == 14
    return rf


MAKERS = {
    "CCIPCA": lambda: CCIPCA(6, 3, whiten=True),
    "IncSFA": lambda: IncSFA(6, 2, whitening_dim=4),
    "IncSFA-cimca": lambda: IncSFA(6, 2, whitening_dim=4, rule="cimca"),
    "ReceptiveFields-14-IncSFA": _fields,
    "ReceptiveFields-14-CCIPCA": lambda: _fields(CCIPCA),
    "Sequential(IncSFA, Linear)": lambda: nn.Sequential(
        IncSFA(6, 2, whitening_dim=4), nn.Linear(2, 2)
    ),
    "Sequential(Linear, ReceptiveFields)": lambda: nn.Sequential(nn.Linear(16, 16), _fields()),
    "Sequential(CCIPCA, IncSFA)": lambda: nn.Sequential(
        CCIPCA(6, 6), IncSFA(6, 2, whitening_dim=4)
    ),
}
# top-most stateful layers of each: one check each
TOPMOST = {"Sequential(CCIPCA, IncSFA)": 2}


def _train(module: nn.Module) -> None:
    if isinstance(module, StatefulLayer):
        module(torch.randn(40, module.in_features))
        return
    for child in module.children():
        _train(child)


def _trained(name: str) -> nn.Module:
    torch.manual_seed(0)
    module = MAKERS[name]()
    _train(module)
    return module


@pytest.fixture
def count_checks(monkeypatch):
    """Counts of the calls of the checkpoint check, of its scan of the subtree's buffers
    and of the migration pass (each of a whole subtree)."""
    counts: collections.Counter[str] = collections.Counter()
    for name in ("_check_checkpoint", "_persistent_buffers", "_upgrade_checkpoint"):
        original = getattr(StatefulLayer, name)

        def counted(self, *args, _original=original, _name=name, **kwargs):
            counts[_name] += 1
            return _original(self, *args, **kwargs)

        monkeypatch.setattr(StatefulLayer, name, counted)
    return counts


@pytest.mark.parametrize("strict", [True, False])
@pytest.mark.parametrize("name", list(MAKERS))
def test_one_check_per_load(name, strict, count_checks) -> None:
    source = _trained(name)
    checkpoint = source.state_dict()
    torch.manual_seed(1)
    target = MAKERS[name]()
    count_checks.clear()
    result = target.load_state_dict(checkpoint, strict=strict)
    assert not result.missing_keys and not result.unexpected_keys
    expected = TOPMOST.get(name, 1)
    assert dict(count_checks) == {
        "_check_checkpoint": expected,
        "_persistent_buffers": expected,
        "_upgrade_checkpoint": expected,
    }
    for key, value in checkpoint.items():
        assert torch.equal(target.state_dict()[key], value), key


def test_torch_passes_strict_true_to_load_from_state_dict() -> None:
    # Why the layers read the caller's flag from the load_state_dict call: if this
    # changes in a later torch, the lookup still gives the caller's flag.
    seen = []

    class Probe(nn.Module):
        def _load_from_state_dict(self, state_dict, prefix, metadata, strict, *args):
            seen.append(strict)
            super()._load_from_state_dict(state_dict, prefix, metadata, strict, *args)

    nn.Sequential(Probe()).load_state_dict({}, strict=False)
    assert seen == [True]


# --- a layer inside a plain module ------------------------------------------------------
def _sequential() -> nn.Sequential:
    torch.manual_seed(0)
    return nn.Sequential(IncSFA(6, 2, whitening_dim=4), nn.Linear(2, 2))


def test_non_strict_load_inside_a_plain_module() -> None:
    source = _sequential()
    source[0](torch.randn(50, 6))
    checkpoint = dict(source.state_dict())
    del checkpoint["0.whitening.vectors"]
    checkpoint["0.extra"] = torch.zeros(2)
    target = _sequential()
    before = target[0].whitening.vectors.clone()
    result = target.load_state_dict(checkpoint, strict=False)
    assert result.missing_keys == ["0.whitening.vectors"]
    assert result.unexpected_keys == ["0.extra"]
    assert torch.equal(target[0].whitening.vectors, before)
    for key, value in checkpoint.items():
        if key != "0.extra":
            assert torch.equal(target.state_dict()[key], value), key


@pytest.mark.parametrize("case", ["missing", "unexpected", "nan"])
def test_strict_load_inside_a_plain_module_refuses_first(case, unchanged) -> None:
    source = _sequential()
    source[0](torch.randn(50, 6))
    checkpoint = {
        k: v.clone() + 1 if v.is_floating_point() else v for k, v in source.state_dict().items()
    }
    if case == "missing":
        del checkpoint["0.derivative_pca.vectors"]
        pattern = r"missing buffer '0\.derivative_pca\.vectors'"
    elif case == "unexpected":
        checkpoint["0.whitening.extra"] = torch.zeros(2)
        pattern = r"unexpected key\(s\) \['0\.whitening\.extra'\]"
    else:
        checkpoint["0.derivative_pca.vectors"][0, 0] = float("nan")
        pattern = r"'0\.derivative_pca\.vectors' holds NaN"
    target = _sequential()
    with unchanged(target), pytest.raises(RuntimeError, match=pattern):
        target.load_state_dict(checkpoint)


def test_load_from_state_dict_called_directly_still_checks() -> None:
    # Outside nn.Module.load_state_dict (a custom loader): each layer checks itself with
    # the strict flag it is given.
    sfa = IncSFA(6, 2, whitening_dim=4)
    checkpoint = dict(sfa.state_dict())
    del checkpoint["whitening.vectors"]
    missing: list[str] = []
    with pytest.raises(RuntimeError, match=r"missing buffer 'whitening\.vectors'"):
        sfa._load_from_state_dict(checkpoint, "", {}, True, missing, [], [])
    sfa._load_from_state_dict(checkpoint, "", {}, False, missing, [], [])
    assert missing == []  # IncSFA's own buffers are all there


# --- format versions and migrations -------------------------------------------------------
def test_every_layer_records_the_current_version() -> None:
    assert _checkpoint.VERSION == StatefulLayer._version == 2
    assert sorted(_checkpoint.MIGRATIONS) == list(range(1, _checkpoint.VERSION))
    state = _fields().state_dict()
    versions = {key: entry["version"] for key, entry in state._metadata.items()}
    assert versions[""] == versions["layers.13.whitening"] == _checkpoint.VERSION


def _version_1_incsfa() -> OrderedDict:
    old = torch.load(DATA / "incsfa_v1.pt", weights_only=True)
    assert old._metadata[""]["version"] == 1 and "derivative_covariance" not in old
    return old


def test_version_1_checkpoint_migrates_inside_a_plain_module() -> None:
    old = _version_1_incsfa()
    checkpoint = OrderedDict(("0." + k, v) for k, v in old.items())
    target = _sequential()
    checkpoint.update((k, v) for k, v in target.state_dict().items() if k.startswith("1."))
    checkpoint._metadata = OrderedDict([("", {"version": 1})])  # type: ignore[attr-defined]
    for key, entry in old._metadata.items():
        checkpoint._metadata["0." + key if key else "0"] = entry  # type: ignore[attr-defined]
    target.load_state_dict(checkpoint)
    for key, value in old.items():
        assert torch.equal(target[0].state_dict()[key], value), key
    assert int(target[0].derivative_count) == 0
    # the migration works on the load's own copy: the caller's checkpoint is as it was
    assert "0.derivative_covariance" not in checkpoint


def test_migrations_run_in_order_from_the_recorded_version(monkeypatch) -> None:
    # A made-up version 3 (IncSFA's running_slowness doubled): a version-1 checkpoint
    # goes through 1 -> 2 -> 3, a version-2 one through 2 -> 3 only.
    steps: list[tuple[int, str, str]] = []

    def v1_to_v2(layer, state_dict, prefix):
        steps.append((1, type(layer).__name__, prefix))
        _checkpoint._v1_to_v2(layer, state_dict, prefix)

    def v2_to_v3(layer, state_dict, prefix):
        steps.append((2, type(layer).__name__, prefix))
        if isinstance(layer, IncSFA):
            state_dict[prefix + "running_slowness"] = 2 * state_dict[prefix + "running_slowness"]

    monkeypatch.setattr(_checkpoint, "MIGRATIONS", {1: v1_to_v2, 2: v2_to_v3})
    monkeypatch.setattr(_checkpoint, "VERSION", 3)
    old = _version_1_incsfa()
    sfa = IncSFA(6, 2, whitening_dim=4)
    sfa.load_state_dict(old)
    assert steps == [
        (1, "IncSFA", ""), (2, "IncSFA", ""),
        (1, "CCIPCA", "whitening."), (2, "CCIPCA", "whitening."),
        (1, "CCIPCA", "derivative_pca."), (2, "CCIPCA", "derivative_pca."),
    ]  # fmt: skip
    assert torch.equal(sfa.running_slowness, 2 * old["running_slowness"])
    steps.clear()
    current = sfa.state_dict()  # records version 2 (the class attribute)
    IncSFA(6, 2, whitening_dim=4).load_state_dict(current)
    assert [s[0] for s in steps] == [2, 2, 2]


@pytest.mark.parametrize("where", ["", "whitening"])
def test_a_newer_version_is_refused(where, unchanged) -> None:
    source = IncSFA(6, 2, whitening_dim=4)
    source(torch.randn(30, 6))
    checkpoint = source.state_dict()
    checkpoint._metadata[where] = {"version": _checkpoint.VERSION + 1}
    target = IncSFA(6, 2, whitening_dim=4)
    pattern = rf"'{where}' has format version 3, newer than this torch-incsfa reads \(version 2\)"
    with unchanged(target), pytest.raises(RuntimeError, match=pattern):
        target.load_state_dict(checkpoint)


@pytest.mark.parametrize("version", [0, "2", None, True])
def test_a_version_that_is_not_one_is_refused(version, unchanged) -> None:
    checkpoint = CCIPCA(6, 3).state_dict()
    checkpoint._metadata[""] = {"version": version}
    target = CCIPCA(6, 3)
    with unchanged(target), pytest.raises(RuntimeError, match=re.escape(f"version {version!r}")):
        target.load_state_dict(checkpoint)


def test_a_checkpoint_without_metadata_is_judged_current(unchanged) -> None:
    checkpoint = dict(_version_1_incsfa())  # a plain dict: no _metadata
    target = IncSFA(6, 2, whitening_dim=4)
    with unchanged(target), pytest.raises(RuntimeError, match="missing buffer 'derivative_cov"):
        target.load_state_dict(checkpoint)
