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

    With ``groups = G`` the last dimension is ``G`` consecutive groups of ``n / G``
    inputs (e.g. the features of ``G`` receptive fields, field-major as
    :class:`~torch_incsfa.ReceptiveFields` outputs them) and each group is expanded on
    its own: the products within a field, not across fields, group after group. That
    is the per-field expansion of hierarchical SFA (Franzius et al. 2007), and it keeps
    the output at ``G q(n / G)`` values instead of ``q(n)``.

    Args:
        in_features: input size ``n``, if known (then checked and used by
            :attr:`out_features`); ``None`` accepts any size.
        groups: number of groups expanded apart (``n`` must be a multiple of it).

    Shape:
        - Input: :math:`(*, n)`, any leading dimensions.
        - Output: :math:`(*, n + n (n + 1) / 2)`; with groups, :math:`(*, G\\,q(n / G))`,
          :math:`q(m) = m + m (m + 1) / 2`.

    Examples::

        >>> expand = QuadraticExpansion()
        >>> expand(torch.tensor([1.0, 2.0, 3.0]))
        tensor([1., 2., 3., 1., 2., 3., 4., 6., 9.])
        >>> QuadraticExpansion.out_features_for(8)
        44
        >>> QuadraticExpansion(4, groups=2)(torch.tensor([1.0, 2.0, 3.0, 4.0]))
        tensor([ 1.,  2.,  1.,  2.,  4.,  3.,  4.,  9., 12., 16.])
    """

    def __init__(self, in_features: int | None = None, *, groups: int = 1) -> None:
        super().__init__()
        if in_features is not None and in_features < 1:
            raise ValueError(f"QuadraticExpansion: in_features must be >= 1, got {in_features}")
        if isinstance(groups, bool) or not isinstance(groups, int) or groups < 1:
            raise ValueError(f"QuadraticExpansion: groups must be an int >= 1, got {groups!r}")
        if in_features is not None and in_features % groups:
            raise ValueError(
                f"QuadraticExpansion: in_features={in_features} is not a multiple of "
                f"groups={groups}"
            )
        self.in_features = in_features
        self.groups = groups
        self._rows: Tensor | None = None  # cached upper-triangle indices (not state)
        self._cols: Tensor | None = None
        self._n = -1

    @staticmethod
    def out_features_for(n: int, groups: int = 1) -> int:
        """Output size for ``n`` inputs in ``groups`` groups: ``G q(n / G)``,
        ``q(m) = m + m (m + 1) / 2``."""
        return groups * quadratic_features(n // groups)

    @property
    def out_features(self) -> int:
        """Output size (needs ``in_features``)."""
        if self.in_features is None:
            raise ValueError(
                "QuadraticExpansion: out_features needs in_features; use "
                "QuadraticExpansion.out_features_for(n)"
            )
        return self.out_features_for(self.in_features, self.groups)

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
        if n % self.groups:
            raise ValueError(
                f"QuadraticExpansion: trailing size {n} is not a multiple of "
                f"groups={self.groups} (input of shape {tuple(x.shape)})"
            )
        grouped = x.reshape(*x.shape[:-1], self.groups, n // self.groups)
        rows, cols = self._indices(n // self.groups, x.device)
        products = grouped[..., rows] * grouped[..., cols]  # (*, G, m (m + 1) / 2)
        expanded = torch.cat([grouped, products], dim=-1).reshape(*x.shape[:-1], -1)
        # The expansion is fixed: its output stands for the same version of the layers
        # below as its input (torch_incsfa.lineage).
        return lineage.carry(expanded, x)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}" + (
            f", groups={self.groups}" if self.groups > 1 else ""
        )
