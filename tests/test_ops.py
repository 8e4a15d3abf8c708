"""The registered operators (torch_incsfa.ops): schema checked by torch.library.opcheck,
argument names from the named records, kernels that agree with the layers."""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from torch_incsfa import CCIPCA, CIMCA, CCIPCAState, IncSFA, IncSFAState, backends, ops

MODES = ["native", "torch"]


def _copied(arguments: dict) -> dict:
    """The operator's arguments with the state tensors copied (opcheck runs it several
    times; the layer must not be the one it mutates)."""
    return {k: v.clone() if isinstance(v, torch.Tensor) else v for k, v in arguments.items()}


def _incsfa(rule, streams: int) -> tuple[IncSFA, torch.Tensor]:
    torch.manual_seed(0)
    sfa = IncSFA(12, 2, whitening_dim=4, rule=rule)
    x = torch.randn(streams, 80, 12).cumsum(1) * 0.1 + torch.randn(streams, 80, 12)
    sfa.update(x[:, :40] if streams > 1 else x[0, :40])
    return sfa, x[:, 40:].contiguous()


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("collect", [True, False])
@pytest.mark.parametrize("streams", [1, 3])
@pytest.mark.parametrize("rule", ["eigen", CIMCA(lr=0.02)], ids=["eigen", "cimca"])
def test_incsfa_op_passes_opcheck(rule, streams, collect, mode) -> None:
    sfa, x = _incsfa(rule, streams)
    starts = torch.zeros(x.shape[:2], dtype=torch.bool)
    starts[:, 7] = True
    arguments = _copied(ops._incsfa_arguments(sfa.state, sfa.hyper))
    with backends.native.using(mode):
        torch.library.opcheck(
            torch.ops.torch_incsfa.incsfa_learn.default,
            (x, starts, sfa.learning_rates()),
            {**arguments, "collect": collect},
        )


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("whiten", [True, False])
def test_ccipca_op_passes_opcheck(whiten, mode) -> None:
    torch.manual_seed(0)
    pca = CCIPCA(12, 3, whiten=whiten)
    x = torch.randn(120, 12) * torch.linspace(0.5, 3.0, 12)
    pca.update(x[:60])
    arguments = _copied(ops._ccipca_arguments(pca.state, pca.hyper))
    with backends.native.using(mode):
        torch.library.opcheck(
            torch.ops.torch_incsfa.ccipca_learn.default,
            (x[60:].contiguous(),),
            {**arguments, "whiten": whiten, "collect": True},
        )


def test_the_schemas_name_every_buffer_and_mutate_exactly_those() -> None:
    def mutated(op) -> set[str]:
        return {a.name for a in op.default._schema.arguments if a.alias_info is not None
                and a.alias_info.is_write}  # fmt: skip

    incsfa = IncSFA(6, 2, whitening_dim=3)
    expected = {key.replace(".", "_") for key in incsfa.state.named()}
    assert mutated(torch.ops.torch_incsfa.incsfa_learn) == expected
    assert expected == {k.replace(".", "_") for k, _ in incsfa.state_dict().items()}
    assert mutated(torch.ops.torch_incsfa.ccipca_learn) == set(CCIPCAState._fields)
    assert set(IncSFAState._fields[2:]) <= expected


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("streams", [1, 3])
@pytest.mark.parametrize("rule", ["eigen", CIMCA(lr=0.02)], ids=["eigen", "cimca"])
def test_the_op_is_what_the_layer_runs(rule, streams, mode) -> None:
    # The op called through the dispatcher on a copy of the state gives the layer's own
    # outputs and buffers (the layer calls the CPU kernel on the records directly).
    sfa, x = _incsfa(rule, streams)
    starts = torch.zeros(x.shape[:2], dtype=torch.bool)
    starts[:, 5] = True
    arguments = _copied(ops._incsfa_arguments(sfa.state, sfa.hyper))
    with backends.native.using(mode):
        y_op = torch.ops.torch_incsfa.incsfa_learn(x, starts, sfa.learning_rates(),
                                                   **arguments, collect=True)  # fmt: skip
        y_layer = sfa(x if streams > 1 else x[0], is_init=starts if streams > 1 else starts[0])
    torch.testing.assert_close(y_op if streams > 1 else y_op[0], y_layer, rtol=0, atol=0)
    for key, value in sfa.state.named().items():
        torch.testing.assert_close(arguments[key.replace(".", "_")], value, rtol=0, atol=0)


class _OpLog(TorchDispatchMode):
    """The operators dispatched inside the block."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.seen.append(str(func))
        return func(*args, **(kwargs or {}))


def test_a_dispatch_mode_sees_the_layers_operators() -> None:
    # The direct CPU call is for plain eager tensors only: under a TorchDispatchMode the
    # layers go through the registered operators, with the same results.
    sfa, x = _incsfa("eigen", 1)
    pca = CCIPCA(12, 3)
    twin, pca_twin = copy.deepcopy(sfa), copy.deepcopy(pca)
    with _OpLog() as log:
        y = sfa(x[0])
        z = pca(x[0])
    assert "torch_incsfa.incsfa_learn.default" in log.seen
    assert "torch_incsfa.ccipca_learn.default" in log.seen
    torch.testing.assert_close(twin(x[0]), y, rtol=0, atol=0)
    torch.testing.assert_close(pca_twin(x[0]), z, rtol=0, atol=0)
    for a, b in ((sfa, twin), (pca, pca_twin)):
        for (key, u), v in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
            assert torch.equal(u, v), key


def test_the_cpu_kernel_and_the_reference_agree_through_the_op() -> None:
    sfa, x = _incsfa("eigen", 1)
    outputs = {}
    for mode in MODES:
        arguments = _copied(ops._incsfa_arguments(sfa.state, sfa.hyper))
        with backends.native.using(mode):
            outputs[mode] = torch.ops.torch_incsfa.incsfa_learn(
                x, x.new_empty(0, dtype=torch.bool), sfa.learning_rates(), **arguments,
                collect=True,
            )  # fmt: skip
    torch.testing.assert_close(outputs["native"], outputs["torch"], rtol=1e-4, atol=1e-5)
