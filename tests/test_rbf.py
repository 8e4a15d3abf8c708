"""RadialBasisGrid against the formula written out per centre, its conditioning against
the numbers its docstring states, its constructor's checks (the contract of a stateless
expansion: test_expansions.py)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from torch_incsfa import RadialBasisGrid


def _loop(x: list[float], low, high, counts, width) -> list[float]:
    """Every centre's Gaussian of one point, from the definition, in plain Python."""
    axes = [
        [lo + i * (h - lo) / (c - 1) for i in range(c)]
        for lo, h, c in zip(low, high, counts, strict=True)
    ]
    sigmas = [width * (h - lo) / (c - 1) for lo, h, c in zip(low, high, counts, strict=True)]
    return [
        math.exp(
            -sum((xd - cd) ** 2 / (2 * s**2) for xd, cd, s in zip(x, centre, sigmas, strict=True))
        )
        for centre in itertools.product(*axes)
    ]


@pytest.mark.parametrize(
    ("low", "high", "counts", "width"),
    [
        ((0.0,), (1.0,), (5,), 0.5),
        ((-0.5, -0.5), (0.4, 0.3), (7, 9), 0.7),
        ((0.0, 1.0, -2.0), (1.0, 3.0, 2.0), (2, 3, 4), 1.3),
    ],
)
def test_features_match_the_formula_centre_by_centre(low, high, counts, width) -> None:
    g = torch.Generator().manual_seed(len(counts))
    lo, hi = torch.tensor(low, dtype=torch.float64), torch.tensor(high, dtype=torch.float64)
    x = lo + (hi - lo) * (1.4 * torch.rand(3, 4, len(low), generator=g, dtype=torch.float64) - 0.2)
    rbf = RadialBasisGrid(low, high, counts, width=width, dtype=torch.float64)
    y = rbf(x)
    assert y.shape == (3, 4, math.prod(counts)) == (3, 4, rbf.out_features)
    points = x.reshape(-1, len(low)).tolist()
    expected = torch.tensor(
        [_loop(v, low, high, counts, width) for v in points], dtype=torch.float64
    )
    expected = expected.reshape(y.shape)
    torch.testing.assert_close(y, expected, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(rbf(x[1, 2]), expected[1, 2])  # a 1-d input


def test_at_a_centre_one_and_the_neighbours_decay_with_the_width() -> None:
    for width in (0.5, 1.0):
        rbf = RadialBasisGrid((0.0, 0.0), (4.0, 6.0), (5, 4), width=width, dtype=torch.float64)
        y = rbf(torch.tensor([2.0, 4.0], dtype=torch.float64)).reshape(5, 4)  # centre (2, 2)
        assert y[2, 2] == 1.0
        neighbour = math.exp(-1 / (2 * width**2))  # one spacing away on either axis
        torch.testing.assert_close(y[[1, 3, 2, 2], [2, 2, 1, 3]], torch.full((4,), neighbour,
                                   dtype=torch.float64), rtol=1e-14, atol=0)  # fmt: skip


@pytest.mark.parametrize(("width", "low", "high"), [(0.5, 2.9, 3.2), (1.0, 4e3, 5e3)])
def test_conditioning_is_what_the_docstring_says(width, low, high) -> None:
    n = 40
    rbf = RadialBasisGrid((0.0, 0.0), (n - 1.0, n - 1.0), (n, n), width=width, dtype=torch.float64)
    singular = torch.linalg.svdvals(rbf(rbf.centres))  # the code of the grid's own points
    assert low < float(singular[0] / singular[-1]) < high


def test_centres_and_widths_are_the_grid_asked_for() -> None:
    native = RadialBasisGrid((0.0, -1.0), (0.3, 1.0), (3, 7), dtype=torch.float64)
    expected = torch.tensor([[i * 0.15, -1.0 + j / 3] for i in range(3) for j in range(7)],
                            dtype=torch.float64)  # fmt: skip
    torch.testing.assert_close(native.centres, expected, rtol=0, atol=1e-15)
    torch.testing.assert_close(native.sigma, torch.tensor([0.075, 1 / 6], dtype=torch.float64))


def test_repr() -> None:
    text = repr(RadialBasisGrid((0.0, 0.0), (1.0, 1.0), (7, 9), width=0.5))
    assert text == "RadialBasisGrid(in_features=2, counts=(7, 9), width=0.5)"


@pytest.mark.parametrize(
    ("args", "kwargs", "error", "match"),
    [(((0.0,), (1.0,), (1,)), {}, ValueError, r"counts must be ints >= 2, got \(1,\)"),
     (((0.0,), (1.0,), (2.5,)), {}, ValueError, "counts must be ints >= 2"),
     (((0.0,), (1.0,), (True,)), {}, ValueError, "counts must be ints >= 2"),
     (((0.0, 0.0), (1.0, 0.0), (2, 2)), {}, ValueError, "high must be above low"),
     (((0.0,), (1.0, 2.0), (2, 2)), {}, ValueError, "one entry per input dimension"),
     (((), (), ()), {}, ValueError, "at least one"),
     (((0.0,), (float("inf"),), (2,)), {}, ValueError, "high must hold finite numbers"),
     ((0.0, (1.0,), (2,)), {}, TypeError, "low must be a sequence of numbers, got float"),
     (((0.0,), (1.0,), 2), {}, TypeError, "counts must be a sequence of ints, got int"),
     (((0.0,), (1.0,), (2,)), {"width": 0.0}, ValueError, r"width must be .* > 0, got 0\.0"),
     (((0.0,), (1.0,), (2,)), {"width": float("nan")}, ValueError, "width must be a finite number"),
     (((0.0,), (1.0,), (2,)), {"width": float("inf")}, ValueError, "width must be a finite number"),
     (((0.0,), (1.0,), (2,)), {"width": True}, ValueError, "width must be a finite number")],
)  # fmt: skip
def test_bad_constructor_arguments_are_refused(args, kwargs, error, match) -> None:
    with pytest.raises(error, match=match):
        RadialBasisGrid(*args, **kwargs)
