"""Amnesic averaging (Weng, Zhang & Hwang 2003), shared by every running statistic here."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor


class Amnesia(NamedTuple):
    """Parameters of the amnesic function :math:`l(n)`.

    .. math::

        l(n) = \\begin{cases} 0 & n < n_1 \\\\
        c\\,(n - n_1)/(n_2 - n_1) & n_1 \\le n < n_2 \\\\
        c + (n - n_2)/r & n \\ge n_2 \\end{cases}

    A running average then weighs the old estimate by :math:`(n-1-l)/n` and the new
    sample by :math:`(1+l)/n`. ``l = 0`` is the plain arithmetic mean; a growing ``l``
    lets the estimate track a drifting input at the price of more noise (the new
    sample's weight tends to ``1/r``). ``r = inf`` keeps ``l = c`` from ``n_2`` on: an
    old sample's weight then falls as :math:`(n_0/n)^{1+c}`, and the average keeps a
    fixed share of the samples' worth.

    The default ``(20, 500, 2, 10_000)`` forgets more slowly than the values often
    seen in public code (``r = 1000`` to ``2000``): the whitening stage of IncSFA is
    where quality is won or lost, and slow forgetting keeps its basis steady.
    """

    n1: float = 20.0
    n2: float = 500.0
    c: float = 2.0
    r: float = 10_000.0


NO_AMNESIA = Amnesia(n1=float("inf"), n2=float("inf"), c=0.0, r=1.0)
"""Plain arithmetic averaging (``l(n) = 0`` for every ``n``)."""


def as_amnesia(value: Amnesia | tuple[float, float, float, float] | None) -> Amnesia:
    """Normalise a user value (tuple, list from JSON, ``None``) to :class:`Amnesia`."""
    if value is None:
        return NO_AMNESIA
    values = tuple(value)
    if len(values) != 4:
        # Amnesia(*3 values) would default r silently.
        raise ValueError(
            f"amnesia needs 4 values (n1, n2, c, r) or None, got {len(values)}: {values!r}"
        )
    params = Amnesia(*(float(v) for v in values))
    # NaN fails every comparison: written so that it fails these too. n1, n2 may be inf
    # (never forget, as NO_AMNESIA), r too (l stays at c, as lineage.STACKED_AMNESIA);
    # c must be finite.
    if not (params.n1 <= params.n2 and math.isfinite(params.c) and params.c >= 0 and params.r > 0):
        raise ValueError(
            f"amnesia needs n1 <= n2, finite c >= 0 and r > 0 (inf: l stays at c), "
            f"got {tuple(params)}"
        )
    return params


def amnesic_weights(n: Tensor, amnesia: Amnesia) -> tuple[Tensor, Tensor]:
    """Weights ``(w_old, w_new)`` of the n-th sample of an amnesic average.

    Args:
        n: number of samples including the new one (``n >= 1``), any shape, floating.
        amnesia: the parameters of :math:`l(n)`.

    Returns:
        ``w_old = (n - 1 - l) / n`` and ``w_new = (1 + l) / n``, shaped like ``n``.
    """
    n1, n2, c, r = amnesia
    if n2 > n1:
        ramp = c * (n - n1) / (n2 - n1)
    else:
        ramp = torch.full_like(n, c)
    tail = c + (n - n2) / r
    zero = torch.zeros_like(n)
    ell = torch.where(n < n1, zero, torch.where(n < n2, ramp, tail))  # l(n)
    # l must stay below n - 1 so the old estimate keeps a non-negative weight.
    ell = torch.minimum(ell, (n - 1).clamp_min(0))
    return (n - 1 - ell) / n, (1 + ell) / n
