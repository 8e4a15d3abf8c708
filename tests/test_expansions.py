"""The contract of the stateless expansions (RadialBasisGrid, RandomFourierFeatures), one
generic suite: buffers saved and moved, no parameters, dtypes, leading dimensions,
gradients, refused inputs. Their mathematics: test_rbf.py and test_fourier.py."""

from __future__ import annotations

import io
from collections.abc import Callable

import pytest
import torch
from torch import nn

from torch_incsfa import RadialBasisGrid, RandomFourierFeatures

# name -> (factory of a 2-input layer with keyword arguments, a twin built otherwise,
# the names of its buffers)
EXPANSIONS: dict[str, tuple[Callable[..., nn.Module], Callable[[], nn.Module], set[str]]] = {
    "RadialBasisGrid": (
        lambda **kw: RadialBasisGrid((0.0, -1.0), (1.0, 1.0), (3, 5), width=0.8, **kw),
        lambda: RadialBasisGrid((0.0, -1.0), (1.0, 1.0), (3, 5), width=0.3),
        {"centres", "sigma"},
    ),
    "RandomFourierFeatures": (
        lambda **kw: RandomFourierFeatures(2, 15, bandwidth=0.5, seed=0, **kw),
        lambda: RandomFourierFeatures(2, 15, bandwidth=0.5, seed=1),
        {"frequencies", "phases"},
    ),
}


@pytest.fixture(params=sorted(EXPANSIONS))
def expansion(request: pytest.FixtureRequest):
    return EXPANSIONS[request.param]


def test_state_dict_round_trip_gives_the_same_features(expansion) -> None:
    make, make_twin, names = expansion
    layer, twin = make(), make_twin()
    assert list(layer.parameters()) == [] and set(layer.state_dict()) == names
    x = torch.rand(6, 2)
    assert not torch.equal(twin(x), layer(x))
    buffer = io.BytesIO()
    torch.save(layer.state_dict(), buffer)
    buffer.seek(0)
    twin.load_state_dict(torch.load(buffer, weights_only=True))
    assert torch.equal(twin(x), layer(x))


def test_dtypes_and_devices_follow_the_buffers(expansion) -> None:
    make, _, names = expansion
    layer = make()
    assert all(getattr(layer, n).dtype == torch.float32 for n in names)
    x = torch.rand(4, 2, dtype=torch.float64)
    native = make(dtype=torch.float64)
    wide = layer.double()
    assert all(getattr(wide, n).dtype == torch.float64 for n in names)
    # Built in float64 and cast once: the float32 layer holds the float64 one, rounded.
    assert all(torch.equal(getattr(native, n).float(), getattr(make(), n)) for n in names)
    torch.testing.assert_close(wide(x), native(x), rtol=1e-6, atol=1e-7)
    assert wide(x).dtype == torch.float64 and layer.float()(x.float()).dtype == torch.float32
    meta = make(device="meta")
    assert all(getattr(meta, n).device.type == "meta" for n in names)
    with pytest.raises(ValueError, match="input on cpu, the buffers on meta"):
        meta(torch.zeros(2))
    with pytest.raises(TypeError, match=r"dtype must be floating point, got torch\.int32"):
        make(dtype=torch.int32)


def test_any_leading_dims_gradients_and_modes(expansion) -> None:
    layer = expansion[0](dtype=torch.float64)
    x = torch.rand(3, 4, 2, dtype=torch.float64)
    y = layer(x)
    assert y.shape == (3, 4, layer.out_features)
    # One row or many go through different BLAS kernels (gemv, gemm), which may round
    # differently on another CPU: equal to rounding, not bit for bit.
    torch.testing.assert_close(layer(x[1, 2]), y[1, 2], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(layer(x.reshape(12, 2)), y.reshape(12, -1), rtol=1e-12, atol=1e-12)
    leaf = x[0].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(layer, (leaf,))
    layer.eval()
    assert torch.equal(layer(x), y)


def test_bad_inputs_are_refused_with_the_problem_named(expansion) -> None:
    layer = expansion[0]()
    name = type(layer).__name__
    with pytest.raises(
        ValueError,
        match=rf"{name}: expected trailing size in_features=2, got input of shape \(4, 3\)",
    ):
        layer(torch.zeros(4, 3))
    with pytest.raises(ValueError, match=r"got input of shape \(\)"):
        layer(torch.tensor(0.0))
    for bad in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match=f"{name}: the input holds NaN or infinite values"):
            layer(torch.tensor([[0.0, 0.0], [bad, 0.5]]))
    with pytest.raises(TypeError, match=r"floating-point input, got torch\.int64"):
        layer(torch.zeros(2, 2, dtype=torch.long))
    with pytest.raises(TypeError, match="expected a tensor, got list"):
        layer([0.0, 0.0])
