"""Gaussian radial basis functions centred on a regular grid: a soft tabular code of
low-dimensional inputs."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from . import lineage
from ._validation import check_expansion_input, check_number


def _floats(name: str, values: Sequence[float]) -> tuple[float, ...]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise TypeError(
            f"RadialBasisGrid: {name} must be a sequence of numbers, got {type(values).__name__}"
        )
    out = []
    for v in values:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"RadialBasisGrid: {name} must hold finite numbers, got {values!r}")
        out.append(float(v))
    return tuple(out)


class RadialBasisGrid(nn.Module):
    r"""One Gaussian bump per point of a regular grid over a box of the input space.

    For centres :math:`c` on the grid (``counts[d]`` evenly spaced from ``low[d]`` to
    ``high[d]`` on axis :math:`d`, spacing :math:`h_d`), the output is

    .. math::

        \phi_c(x) = \exp\Big(-\sum_d \frac{(x_d - c_d)^2}{2 \sigma_d^2}\Big),
        \qquad \sigma_d = \text{width} \cdot h_d .

    Linear SFA cannot find non-linear functions of a few coordinates; on this code it can
    find any smooth enough function of them. Where the inputs take only the values of the
    grid (the cells of a grid world), the code is a blurred one-hot code: with a centre at
    every value it has full rank on them, and SFA, invariant to invertible linear maps of
    its input, then finds what it finds on the one-hot code. ``width`` sets how far the
    bumps overlap: at ``0.5`` a centre's feature is :math:`e^{-2} \approx 0.135` at the
    next grid point, and the code of the grid's points is well conditioned (condition
    number :math:`\approx 3` in two dimensions, :math:`\approx 9` for its covariance);
    at ``1`` the overlap is :math:`e^{-1/2}` and the condition numbers are
    :math:`\approx 5 \cdot 10^3` and :math:`2 \cdot 10^7`, beyond what float32
    statistics resolve. The layer has no parameters and no state that changes;
    the centres and widths are buffers (they follow ``.to()`` and are saved). It is
    differentiable and works the same in training and eval mode.

    Output order: the grid's points in row-major order (the last axis fastest, the order
    of ``itertools.product``). A call holds the differences to every centre, a
    ``(*, M, in_features)`` tensor for ``M`` centres: expand a long stream in chunks.

    Args:
        low: the first centre on each axis (``in_features`` numbers).
        high: the last centre on each axis, each above ``low``.
        counts: centres per axis, each ``>= 2``.
        width: :math:`\sigma` in units of each axis's spacing (``> 0``).
        device: device of the buffers.
        dtype: floating dtype of the buffers (default: ``torch.get_default_dtype()``).

    Shape:
        - Input: :math:`(*, \text{in\_features})`, any leading dimensions, floating point
          and finite.
        - Output: :math:`(*, \prod_d \text{counts}_d)`, in the input's dtype.

    Examples::

        >>> rbf = RadialBasisGrid(low=(0.0,), high=(2.0,), counts=(3,), width=0.5)
        >>> rbf(torch.tensor([[1.0]]))  # at the middle centre; e^-2 at the others
        tensor([[0.1353, 1.0000, 0.1353]])
        >>> RadialBasisGrid((0.0, 0.0), (1.0, 1.0), (4, 5)).out_features
        20
    """

    def __init__(
        self,
        low: Sequence[float],
        high: Sequence[float],
        counts: Sequence[int],
        *,
        width: float = 0.5,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        lows, highs = _floats("low", low), _floats("high", high)
        if isinstance(counts, (str, bytes)) or not isinstance(counts, Sequence):
            raise TypeError(
                f"RadialBasisGrid: counts must be a sequence of ints, got {type(counts).__name__}"
            )
        if not lows or not (len(lows) == len(highs) == len(counts)):
            raise ValueError(
                "RadialBasisGrid: low, high and counts must have one entry per input "
                f"dimension (at least one), got {len(lows)}, {len(highs)} and {len(counts)}"
            )
        bad = [c for c in counts if isinstance(c, bool) or not isinstance(c, int) or c < 2]
        if bad:
            raise ValueError(f"RadialBasisGrid: counts must be ints >= 2, got {tuple(counts)}")
        if any(h <= lo for lo, h in zip(lows, highs, strict=True)):
            raise ValueError(
                f"RadialBasisGrid: high must be above low on every axis, got low={lows}, "
                f"high={highs}"
            )
        check_number("RadialBasisGrid", "width", width, above=0)
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if not dtype.is_floating_point:
            raise TypeError(f"RadialBasisGrid: dtype must be floating point, got {dtype}")
        self.in_features = len(lows)
        self.counts = tuple(counts)
        self.width = float(width)
        # Built in float64 so that every dtype holds the same grid, rounded once.
        axes = [
            torch.linspace(lo, h, c, dtype=torch.float64)
            for lo, h, c in zip(lows, highs, counts, strict=True)
        ]
        centres = torch.cartesian_prod(*axes).reshape(-1, self.in_features)  # (M, d)
        spacing = torch.tensor(
            [(h - lo) / (c - 1) for lo, h, c in zip(lows, highs, counts, strict=True)],
            dtype=torch.float64,
        )
        self.register_buffer("centres", centres.to(device=device, dtype=dtype))
        self.register_buffer("sigma", (self.width * spacing).to(device=device, dtype=dtype))
        self.centres: Tensor
        self.sigma: Tensor

    @property
    def out_features(self) -> int:
        """Output size: the number of centres, :math:`\\prod_d \\text{counts}_d`."""
        return math.prod(self.counts)

    def forward(self, x: Tensor) -> Tensor:
        check_expansion_input("RadialBasisGrid", x, self.in_features, self.centres.device)
        # The differences, not |x|^2 - 2 x.c + |c|^2: no cancellation near a centre.
        z = (x.unsqueeze(-2) - self.centres.to(x.dtype)) / self.sigma.to(x.dtype)  # (*, M, d)
        # Fixed, like QuadraticExpansion: the output stands for its input's version.
        return lineage.carry(torch.exp(-0.5 * z.square().sum(-1)), x)  # (*, M)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, counts={self.counts}, width={self.width}"
