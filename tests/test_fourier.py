"""RandomFourierFeatures against the closed-form Gaussian kernel it approximates, its
definition written out, seeding, its constructor's checks (the contract of a stateless
expansion: test_expansions.py)."""

from __future__ import annotations

import math

import pytest
import torch

from torch_incsfa import RandomFourierFeatures


def _pairs(n: int, dim: int, scale: float) -> tuple[torch.Tensor, torch.Tensor]:
    """``n`` pairs of points at distances from 0 to about 3 bandwidths."""
    g = torch.Generator().manual_seed(dim)
    x = torch.randn(n, dim, generator=g, dtype=torch.float64)
    step = torch.randn(n, dim, generator=g, dtype=torch.float64)
    step = step / step.norm(dim=1, keepdim=True) * torch.linspace(0, 3 * scale, n)[:, None]
    return x, x + step


@pytest.mark.parametrize(("dim", "bandwidth"), [(1, 1.0), (2, 0.05), (5, 3.0)])
def test_inner_products_approach_the_gaussian_kernel(dim: int, bandwidth: float) -> None:
    x, y = _pairs(64, dim, bandwidth)
    kernel = torch.exp(-(x - y).square().sum(1) / (2 * bandwidth**2))
    errors = {}
    for features in (200, 20_000):
        rff = RandomFourierFeatures(dim, features, bandwidth=bandwidth, seed=7, dtype=torch.float64)
        approx = (rff(x) * rff(y)).sum(1)
        # One feature's product has variance <= 1 (cos(w.(x-y)) + cos(w.(x+y) + 2b), the
        # second term's variance 1/2), so the estimate's standard deviation is <= 1/sqrt(D).
        error = (approx - kernel).abs()
        assert float(error.max()) < 5 / math.sqrt(features), (features, float(error.max()))
        errors[features] = float(error.square().mean().sqrt())
    assert errors[20_000] < errors[200] / 3  # the 1/sqrt(D) law: a factor 10 expected


def test_features_match_the_definition() -> None:
    rff = RandomFourierFeatures(3, 50, bandwidth=0.7, seed=3, dtype=torch.float64)
    x = torch.randn(4, 5, 3, dtype=torch.float64)
    y = rff(x)
    assert y.shape == (4, 5, 50)
    w, b = rff.frequencies, rff.phases
    expected = torch.tensor(
        [[math.sqrt(2 / 50) * math.cos(sum(w[i, k] * v[k] for k in range(3)) + b[i])
          for i in range(50)] for v in x.reshape(-1, 3).tolist()],
        dtype=torch.float64,
    ).reshape(y.shape)  # fmt: skip
    torch.testing.assert_close(y, expected, rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(rff(x[2, 1]), expected[2, 1])  # a 1-d input
    # The draw's law: N(0, 1 / s^2) frequencies, U[0, 2 pi) phases (a large draw's moments).
    big = RandomFourierFeatures(2, 100_000, bandwidth=0.25, seed=0, dtype=torch.float64)
    assert abs(float(big.frequencies.std()) - 4.0) < 0.03
    assert 0 <= float(big.phases.min()) and float(big.phases.max()) < 2 * math.pi
    assert abs(float(big.phases.mean()) - math.pi) < 0.03


def test_seeding_is_reproducible() -> None:
    a = RandomFourierFeatures(2, 16, seed=5)
    b = RandomFourierFeatures(2, 16, seed=5)
    assert torch.equal(a.frequencies, b.frequencies) and torch.equal(a.phases, b.phases)
    assert not torch.equal(a.frequencies, RandomFourierFeatures(2, 16, seed=6).frequencies)
    g = torch.Generator().manual_seed(5)
    c = RandomFourierFeatures(2, 16, generator=g)
    assert torch.equal(c.frequencies, a.frequencies) and torch.equal(c.phases, a.phases)
    assert not torch.equal(RandomFourierFeatures(2, 16, generator=g).phases, a.phases)  # advanced
    torch.manual_seed(5)
    d = RandomFourierFeatures(2, 16)  # the global generator
    assert torch.equal(d.frequencies, a.frequencies)


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [((0, 4), {}, ValueError, "in_features must be an int >= 1, got 0"),
     ((2, 0), {}, ValueError, "out_features must be an int >= 1, got 0"),
     ((2.0, 4), {}, ValueError, "in_features must be an int >= 1, got 2.0"),
     ((2, 4), {"bandwidth": 0.0}, ValueError, "bandwidth must be a finite number > 0, got 0.0"),
     ((2, 4), {"bandwidth": float("inf")}, ValueError, "bandwidth must be a finite number > 0"),
     ((2, 4), {"bandwidth": "1"}, ValueError, "bandwidth must be a finite number > 0, got '1'"),
     ((2, 4), {"seed": 1, "generator": torch.Generator()}, ValueError, "not both"),
     ((2, 4), {"seed": -1}, ValueError, "seed must be an int >= 0, got -1"),
     ((2, 4), {"generator": 3}, TypeError, "generator must be a CPU torch.Generator"),
     ((2, 4), {"seed": 1.5}, ValueError, "seed must be an int >= 0, got 1.5")],
)  # fmt: skip
def test_bad_constructor_arguments_are_refused(args, kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        RandomFourierFeatures(*args, **kwargs)


def test_repr() -> None:
    text = repr(RandomFourierFeatures(2, 8, bandwidth=0.5, seed=0))
    assert text == "RandomFourierFeatures(in_features=2, out_features=8, bandwidth=0.5)"
