"""The execution policy out of the layers: ``torch_incsfa.backends.native`` (a
process-wide switch read when a layer learns) and the constructor it leaves behind."""

from __future__ import annotations

import inspect

import pytest
import torch

from torch_incsfa import CCIPCA, IncSFA, _native, backends

ENV = "TORCH_INCSFA_BACKEND"
native = backends.native


@pytest.fixture(autouse=True)
def _isolated_switch(monkeypatch):
    """Every test starts from the unset switch and an unset environment variable, and
    leaves the switch as it found it."""
    monkeypatch.delenv(ENV, raising=False)
    saved = native._enabled, native._strict
    native._enabled = native._strict = None
    yield
    native._enabled, native._strict = saved


def _flags() -> tuple[bool, bool, str]:
    return native.enabled, native.strict, native.mode


def test_defaults_are_auto() -> None:
    assert _flags() == (True, False, "auto")
    assert backends.MODES == ("auto", "native", "torch")
    assert repr(native) == "NativeBackend(enabled=True, strict=False)"
    assert isinstance(native.is_available(), bool)
    assert native.is_available() == _native.is_available()


@pytest.mark.parametrize(
    ("value", "expected"),
    [("", (True, False, "auto")), ("  ", (True, False, "auto")),
     ("auto", (True, False, "auto")), ("native", (True, True, "native")),
     ("torch", (False, False, "torch")), (" torch ", (False, False, "torch"))],
)  # fmt: skip
def test_environment_variable_is_honoured_while_unset(monkeypatch, value, expected) -> None:
    monkeypatch.setenv(ENV, value)
    assert _flags() == expected


def test_bad_environment_variable_raises_when_read(monkeypatch) -> None:
    monkeypatch.setenv(ENV, "fastest")
    with pytest.raises(ValueError, match="TORCH_INCSFA_BACKEND must be one of"):
        _ = native.enabled
    with pytest.raises(ValueError, match="TORCH_INCSFA_BACKEND must be one of"):
        _ = native.mode
    native.enabled, native.strict = True, False  # once set, the variable is not read
    assert _flags() == (True, False, "auto")


def test_a_set_flag_overrides_the_environment_variable(monkeypatch) -> None:
    monkeypatch.setenv(ENV, "torch")
    native.enabled = True
    assert native.enabled and not native.strict  # strict unset: "torch" is not strict
    monkeypatch.setenv(ENV, "native")
    assert native.enabled and native.strict  # strict still from the variable
    native.strict = False
    assert _flags() == (True, False, "auto")
    native._enabled = native._strict = None  # unset: the variable decides again
    assert _flags() == (True, True, "native")


def test_flags_set_and_restore() -> None:
    with native.flags(enabled=False):
        assert _flags() == (False, False, "torch")
        with native.flags(enabled=True, strict=True):
            assert _flags() == (True, True, "native")
        assert _flags() == (False, False, "torch")
    assert (native._enabled, native._strict) == (None, None)  # unset again, not False
    with native.flags():  # nothing given: nothing changes
        assert _flags() == (True, False, "auto")


def test_flags_restore_the_previous_values_on_an_exception() -> None:
    native.enabled, native.strict = True, True
    with pytest.raises(KeyError), native.flags(enabled=False, strict=False):
        assert _flags() == (False, False, "torch")
        raise KeyError("inside the block")
    assert (native._enabled, native._strict) == (True, True)


@pytest.mark.parametrize(
    ("mode", "expected"),
    [("auto", (True, False)), ("native", (True, True)), ("torch", (False, False))],
)
def test_using_each_mode(mode, expected) -> None:
    with native.flags(enabled=False, strict=True):
        with native.using(mode):
            assert (native.enabled, native.strict) == expected
            assert native.mode == mode
        assert _flags() == (False, True, "torch")  # the outer block's values


def test_using_restores_the_previous_values_on_an_exception(monkeypatch) -> None:
    monkeypatch.setenv(ENV, "native")
    with pytest.raises(RuntimeError, match="inside"), native.using("torch"):
        assert native.mode == "torch"
        raise RuntimeError("inside the block")
    assert (native._enabled, native._strict) == (None, None)
    assert native.mode == "native"  # from the environment again


@pytest.mark.parametrize("mode", ["fast", "cuda", "", None, "Torch"])
def test_a_bad_mode_raises_and_changes_nothing(mode) -> None:
    native.enabled = False
    with pytest.raises(ValueError, match="backend mode must be one of"):
        with native.using(mode):
            pass  # pragma: no cover
    assert (native._enabled, native._strict) == (False, None)


@pytest.mark.parametrize("flag", ["enabled", "strict"])
@pytest.mark.parametrize("value", [1, 0, "yes", None, torch.tensor(True)])
def test_a_bad_flag_raises_and_changes_nothing(flag, value) -> None:
    with pytest.raises(TypeError, match=f"native.{flag} must be a bool"):
        setattr(native, flag, value)
    if value is not None:  # (flags() takes None as "not given")
        with pytest.raises(TypeError, match=f"native.{flag} must be a bool"):
            with native.flags(**{flag: value}):
                pass  # pragma: no cover
    assert (native._enabled, native._strict) == (None, None)


def test_the_setting_applies_when_a_layer_learns_not_when_it_is_built(monkeypatch) -> None:
    seen = []
    select = _native.select

    def recording(layer, backend, device):
        seen.append((layer, native.mode))
        return select(layer, backend, device)

    monkeypatch.setattr(_native, "select", recording)
    x = torch.randn(40, 6)
    with native.using("torch"):
        sfa, pca = IncSFA(6, 2, whitening_dim=4), CCIPCA(6, 2)
    sfa(x), pca.update(x)  # learns outside the block: the setting then
    with native.using("torch"):
        sfa(x), pca(x)
        sfa.eval()(x)  # eval mode learns nothing: no implementation is chosen
    assert seen == [
        ("IncSFA", "auto"),
        ("CCIPCA", "auto"),
        ("IncSFA", "torch"),
        ("CCIPCA", "torch"),
    ]


def test_strict_raises_only_when_learning_where_native_cannot_run(monkeypatch) -> None:
    monkeypatch.setattr(_native, "_module", None)
    monkeypatch.setattr(_native, "_error", "no compiler (simulated)")
    monkeypatch.setattr(_native, "_warned", {"build"})  # the fallback's warning: seen
    x = torch.randn(30, 6)
    with native.using("native"):
        sfa = IncSFA(6, 2, whitening_dim=4)  # building is fine
        with pytest.raises(RuntimeError, match="native backend could not be built"):
            sfa(x)
        sfa.eval()(x)  # and so is mapping
    sfa.train()(x)  # auto: the PyTorch path
    assert int(sfa.whitening.n_samples) == 30


def test_incsfa_constructor_has_at_most_ten_parameters() -> None:
    parameters = list(inspect.signature(IncSFA.__init__).parameters.values())[1:]  # no self
    named = [p.name for p in parameters if p.kind is not inspect.Parameter.VAR_KEYWORD]
    assert [p.name for p in parameters if p.kind is inspect.Parameter.VAR_KEYWORD] == ["deprecated"]
    assert len(named) <= 10, named
    moved = {"backend", "sync_every", "sync_group", "lr", "gamma", "gamma_margin"}
    moved |= {"lr_feature_decay", "lr_half_life"}
    for layer in (IncSFA, CCIPCA):
        assert not moved & set(inspect.signature(layer.__init__).parameters), layer
