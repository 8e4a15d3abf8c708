"""Linear-algebra helpers every stage shares (a leaf module: it imports no other part of
the library)."""

from __future__ import annotations

import torch
from torch import Tensor

TINY = 1e-30
"""Floor of a norm before dividing by it (a zero vector stays zero, never NaN)."""


def rank_tolerance(eigenvalues: Tensor, size: int, dtype: torch.dtype | None = None) -> float:
    """The eigenvalue below which a direction of a ``(size, size)`` covariance is taken
    as one the data does not have: ``largest * size * eps``, with the ``eps`` of
    ``dtype`` (the dtype the covariance was accumulated in; default the eigenvalues'),
    the rounding of a covariance's eigenvalues (the convention of
    ``numpy.linalg.matrix_rank``)."""
    largest = float(eigenvalues.abs().max()) if eigenvalues.numel() else 0.0
    return largest * size * torch.finfo(dtype or eigenvalues.dtype).eps


def sample_rank_tolerance(eigenvalues: Tensor, size: int, moments_dtype: torch.dtype,
                          sample_dtype: torch.dtype, raw_square: float) -> float:  # fmt: skip
    r""":func:`rank_tolerance` of a ``(size, size)`` covariance whose moments were summed in
    ``moments_dtype`` from samples rounded in ``sample_dtype`` (float32 samples, float64
    moments: the layers' statistics): the larger of the moments' own rounding
    (``rank_tolerance`` in ``moments_dtype``) and the samples', ``size * eps_s^2 *
    raw_square``, with ``raw_square`` the samples' mean squared norm :math:`E|x|^2`.

    Why the square: a direction the data does not have gets variance only from the
    samples' rounding, of order :math:`\epsilon_s^2 E|x|^2` (rounding is relative to the
    raw values, mean included); ``size`` is the same margin as in ``rank_tolerance``. A
    direction above it is one the data has, however small against the largest. The
    tolerance of ``sample_dtype`` moments (``largest * size * eps_s``) is a far coarser
    one: on float32 samples it dropped directions of variance 1e-9 to 6e-5 of the largest
    that the data had, the later slow features of an egocentric stack's top stage
    (``docs/exact_inputs.md``). With ``sample_dtype == moments_dtype`` it is
    ``rank_tolerance`` (the second term is below the first unless ``raw_square`` exceeds
    the largest eigenvalue ``1 / eps`` times)."""
    eps = torch.finfo(sample_dtype).eps
    return max(rank_tolerance(eigenvalues, size, moments_dtype), size * eps * eps * raw_square)


def unit_rows(vectors: Tensor) -> Tensor:
    """``vectors`` with each row divided by its norm (zero rows stay zero)."""
    return vectors / vectors.norm(dim=1, keepdim=True).clamp_min(TINY)


def new_part(vector: Tensor, rows: Tensor) -> Tensor:
    """What of ``vector`` (``(I,)``) is orthogonal to the orthonormal ``rows`` (``(j, I)``,
    zero rows allowed): classical Gram-Schmidt, twice (once is not enough in floating
    point, twice is: Giraud et al. 2005)."""
    for _ in range(2):
        vector = vector - (rows @ vector) @ rows  # (j,) @ (j, I) -> (I,)
    return vector


def whitening_scale(norms: Tensor, eps: float) -> Tensor:
    r"""Factors :math:`1 / (\lambda_j \sqrt{\max(\lambda_j, \epsilon)})` that turn raw
    projections onto CCIPCA's unnormalised vectors (norm :math:`\lambda_j`) into whitened
    coordinates: ``S = whitening_scale(vectors.norm(dim=1), eps)[:, None] * vectors``."""
    return 1.0 / (norms.clamp_min(TINY) * norms.clamp_min(eps).sqrt())


def orthonormal_rows(vectors: Tensor) -> tuple[Tensor, Tensor]:
    """Gram-Schmidt of the directions of ``vectors`` in row order: ``(units, fractions)``,
    the orthonormal rows (row ``j`` combines rows ``<= j``, with a positive weight on row
    ``j``) and, per row, the share of its unit vector that is new against the rows
    before it (``1`` for a row orthogonal to them, ``0`` for one in their span).

    The rows are normalised before the QR: Householder QR's error is relative to the
    largest column, so rows whose norms (CCIPCA's eigenvalue estimates) span eight orders
    of magnitude, as on badly scaled exact data, would otherwise lose the smallest rows'
    directions to rounding. A small ``fraction`` says the row's direction is mostly the
    rounding of its part in the earlier rows' span (see
    :func:`~torch_incsfa.subspace.keep_shown_directions`).

    Args:
        vectors: ``(K, I)`` with ``K <= I`` and non-zero rows.
    """
    q, r = torch.linalg.qr(unit_rows(vectors).T)  # (I, K), (K, K)
    diagonal = torch.diagonal(r)
    signs = torch.where(diagonal < 0, -1.0, 1.0).to(vectors.dtype)  # (K,)
    return (q * signs).T, diagonal.abs()


def orthonormalize(vectors: Tensor) -> Tensor:
    """Gram-Schmidt the directions of ``vectors`` in row order, keeping their norms
    (:func:`orthonormal_rows`, each row scaled back to its length).

    CCIPCA's estimates lose orthogonality where eigenvalues are close; whitening
    with a non-orthogonal basis gives a signal that is not white. Row ``j`` keeps its
    length (the eigenvalue estimate) and sign, and becomes orthogonal to rows ``< j``.

    Args:
        vectors: ``(K, I)`` with ``K <= I`` and non-zero rows.

    Returns:
        ``(K, I)`` with orthogonal rows of the same norms.

    Examples::

        >>> v = orthonormalize(torch.tensor([[2.0, 0.0], [1.0, 1.0]]))
        >>> [round(n, 4) for n in v.norm(dim=1).tolist()]  # the norms are kept
        [2.0, 1.4142]
        >>> v[1].abs()  # row 1 is now orthogonal to row 0
        tensor([0.0000, 1.4142])
    """
    return orthonormal_rows(vectors)[0] * vectors.norm(dim=1, keepdim=True)
