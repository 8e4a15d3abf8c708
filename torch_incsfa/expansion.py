"""Quadratic expansion: every monomial of degree 1 and 2, the non-linearity of hierarchical SFA."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from . import lineage


def quadratic_features(n: int) -> int:
    """Output size of :class:`QuadraticExpansion` for ``n`` inputs: ``n + n (n + 1) / 2``."""
    if n < 0:
        raise ValueError(f"quadratic_features: n must be >= 0, got {n}")
    return n + n * (n + 1) // 2


class QuadraticExpansion(nn.Module):
    """All monomials of degree <= 2 of the last dimension: :math:`x_i` and
    :math:`x_i x_j` for :math:`i \\le j`.

    Linear SFA on the expanded signal is quadratic SFA on the input (Wiskott & Sejnowski
    2002). In a hierarchy, it lets the next linear layer combine the features of
    neighbouring receptive fields non-linearly. The layer has no state and no
    parameters; it is differentiable and works the same in training and eval mode.

    Output order: the ``n`` inputs first, then the products in row-major order of the
    upper triangle, :math:`x_0 x_0, x_0 x_1, \\dots, x_0 x_{n-1}, x_1 x_1, \\dots,
    x_{n-1} x_{n-1}` (the order of ``itertools.combinations_with_replacement``).

    Args:
        in_features: input size ``n``, if known (then checked and used by
            :attr:`out_features`); ``None`` accepts any size.

    Shape:
        - Input: :math:`(*, n)`, any leading dimensions.
        - Output: :math:`(*, n + n (n + 1) / 2)`.

    Examples::

        >>> expand = QuadraticExpansion()
        >>> expand(torch.tensor([1.0, 2.0, 3.0]))
        tensor([1., 2., 3., 1., 2., 3., 4., 6., 9.])
        >>> QuadraticExpansion.out_features_for(8)
        44
    """

    def __init__(self, in_features: int | None = None) -> None:
        super().__init__()
        if in_features is not None and in_features < 1:
            raise ValueError(f"QuadraticExpansion: in_features must be >= 1, got {in_features}")
        self.in_features = in_features
        self._rows: Tensor | None = None  # cached upper-triangle indices (not state)
        self._cols: Tensor | None = None
        self._n = -1

    @staticmethod
    def out_features_for(n: int) -> int:
        """Output size for ``n`` inputs: ``n + n (n + 1) / 2``."""
        return quadratic_features(n)

    @property
    def out_features(self) -> int:
        """Output size (needs ``in_features``)."""
        if self.in_features is None:
            raise ValueError(
                "QuadraticExpansion: out_features needs in_features; use "
                "QuadraticExpansion.out_features_for(n)"
            )
        return quadratic_features(self.in_features)

    def _indices(self, n: int, device: torch.device) -> tuple[Tensor, Tensor]:
        rows = self._rows
        if rows is None or rows.device != device or self._n != n:
            self._rows, self._cols = torch.triu_indices(n, n, device=device)  # row-major
            self._n = n
        assert self._rows is not None and self._cols is not None
        return self._rows, self._cols

    def forward(self, x: Tensor) -> Tensor:
        if not isinstance(x, Tensor):
            raise TypeError(f"QuadraticExpansion: expected a tensor, got {type(x).__name__}")
        if x.dim() == 0:
            raise ValueError("QuadraticExpansion: expected at least 1-d input, got a scalar")
        n = x.shape[-1]
        if self.in_features is not None and n != self.in_features:
            raise ValueError(
                f"QuadraticExpansion: expected trailing size in_features={self.in_features}, "
                f"got input of shape {tuple(x.shape)}"
            )
        rows, cols = self._indices(n, x.device)
        products = x[..., rows] * x[..., cols]  # (*, n (n + 1) / 2)
        # The expansion is fixed: its output stands for the same version of the layers
        # below as its input (torch_incsfa.lineage).
        expanded = torch.cat([x, products], dim=-1)  # (*, n + n (n + 1) / 2)
        return lineage.tag(expanded, lineage.version_of(x))

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}"
