"""Exact batch counterparts of the incremental layers, for tests and comparisons.

These build covariance matrices and call ``torch.linalg.eigh``: ``O(I^2)`` memory and
``O(I^3)`` time, which is what the incremental layers avoid.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .linalg import rank_tolerance

__all__ = [
    "apply_fields",
    "batch_sfa",
    "batch_sfa_fields",
    "fields_sfa_from_moments",
    "laplacian_eigenmap",
    "pca",
    "principal_components",
    "rank_tolerance",
    "sfa_from_moments",
    "subspace_similarity",
    "temporal_differences",
]


def _check_samples(name: str, x: Tensor, is_init: Tensor | None = None) -> None:
    if not isinstance(x, Tensor) or x.dim() != 2 or not x.is_floating_point():
        raise ValueError(f"{name}: expected a floating (T, I) tensor, got {getattr(x, 'shape', x)}")
    if x.shape[0] < 2:
        raise ValueError(f"{name}: need at least 2 samples, got {x.shape[0]}")
    if is_init is not None and tuple(is_init.shape) != (x.shape[0],):
        raise ValueError(
            f"{name}: is_init must have shape ({x.shape[0]},), got {tuple(is_init.shape)}"
        )


def principal_components(covariance: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """The ``k`` principal components of a ``(I, I)`` covariance, largest first:
    ``(components (k, I), eigenvalues (k,))``. Components beyond the effective rank
    (:func:`rank_tolerance`) are zero rows with eigenvalue zero: directions the data
    does not have are not made up."""
    values, vectors = torch.linalg.eigh(covariance)  # ascending
    components, eigenvalues = vectors[:, -k:].flip(1).T, values[-k:].flip(0)
    present = eigenvalues > rank_tolerance(values, covariance.shape[0])
    return components * present[:, None], eigenvalues * present


def pca(x: Tensor, k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Principal components of the rows of ``x`` (population covariance, ``1/T``).

    Args:
        x: ``(T, I)`` samples.
        k: number of components.

    Returns:
        ``(components, eigenvalues, mean)``: ``(k, I)`` unit rows, largest
        eigenvalue first; ``(k,)``; ``(I,)``. Where the samples span fewer than ``k``
        directions (:func:`rank_tolerance`), the rows beyond them are zero and their
        eigenvalues zero.

    Examples::

        >>> _ = torch.manual_seed(0)
        >>> x = torch.randn(10_000, 3) * torch.tensor([3.0, 2.0, 1.0])
        >>> components, eigenvalues, mean = pca(x, 2)
        >>> components.abs().round()  # the two axes of largest variance
        tensor([[1., 0., 0.],
                [0., 1., 0.]])
        >>> [round(v, 0) for v in eigenvalues.tolist()]
        [9.0, 4.0]
    """
    _check_samples("pca", x)
    mean = x.mean(0)
    centred = x - mean
    covariance = centred.T @ centred / x.shape[0]  # (I, T) @ (T, I) -> (I, I)
    return (*principal_components(covariance, k), mean)


def temporal_differences(x: Tensor, is_init: Tensor | None = None) -> Tensor:
    """``x[t] - x[t-1]`` for every ``t`` that does not start an episode."""
    diffs = x[1:] - x[:-1]
    if is_init is not None:
        diffs = diffs[~is_init[1:].to(torch.bool)]
    return diffs


def sfa_from_moments(
    mean: Tensor,
    covariance: Tensor,
    derivative_covariance: Tensor,
    out_features: int,
    whitening_dim: int,
) -> tuple[Tensor, Tensor]:
    """Batch SFA from its sufficient statistics: whiten with the top ``whitening_dim``
    principal components of ``covariance`` (``(I, I)``), then the ``out_features``
    directions of least variance of ``derivative_covariance`` (``(I, I)``, the mean
    outer product of the temporal differences) in the whitened space.

    Only the directions the data has are whitened (:func:`principal_components`): with
    fewer than ``whitening_dim`` of them the whitening has fewer rows, and features
    beyond the whitened dimensions are zero rows of ``weight`` (scikit-learn-sfa's
    ``fill_mode="zero"``). Returns ``(weight (J, I), mean)``, ``y = (x - mean) @ weight.T``.
    """
    components, eigenvalues = principal_components(covariance, whitening_dim)
    kept = eigenvalues > 0
    whitening = components[kept] / eigenvalues[kept].sqrt()[:, None]  # (r, I)
    whitened = whitening @ derivative_covariance @ whitening.T  # (r, r)
    _, slow = torch.linalg.eigh(whitened)  # ascending
    weight = covariance.new_zeros(out_features, covariance.shape[0])
    found = min(out_features, whitening.shape[0])
    weight[:found] = slow[:, :found].T @ whitening  # (J', r) @ (r, I) -> (J', I)
    return weight, mean


def batch_sfa(
    x: Tensor,
    out_features: int,
    whitening_dim: int,
    is_init: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Batch linear slow feature analysis (Wiskott & Sejnowski 2002).

    Whitens with the top ``whitening_dim`` principal components, then takes the
    eigenvectors of the derivative second-moment matrix :math:`E[\\dot z \\dot z^\\top]`
    with the smallest eigenvalues, the same objective IncSFA learns incrementally
    (:func:`sfa_from_moments` of the samples' statistics).

    Args:
        x: ``(T, I)`` consecutive samples.
        out_features: number of slow features :math:`J`.
        whitening_dim: principal components kept by the whitening.
        is_init: optional ``(T,)`` bool, no derivative is taken into an episode start.

    Returns:
        ``(weight, mean)`` with ``y = (x - mean) @ weight.T``, slowest feature first,
        unit variance on ``x``. Signs are arbitrary. Where the samples span fewer than
        ``whitening_dim`` directions only those are whitened, and features beyond them
        are zero.

    Examples::

        >>> t = torch.arange(5_000.0)
        >>> sources = torch.stack([torch.sin(t / 500), torch.sin(t / 5)], 1)  # slow, fast
        >>> x = sources @ torch.tensor([[1.0, 2.0], [2.0, -1.0]])  # mixed
        >>> weight, mean = batch_sfa(x, 1, whitening_dim=2)
        >>> y = (x - mean) @ weight.T
        >>> round(abs(torch.corrcoef(torch.stack([y[:, 0], sources[:, 0]]))[0, 1].item()), 3)
        1.0
    """
    _check_samples("batch_sfa", x, is_init)
    mean = x.mean(0)
    centred = x - mean
    covariance = centred.T @ centred / x.shape[0]  # (I, T) @ (T, I) -> (I, I)
    dx = temporal_differences(x, is_init)  # (m, I)
    return sfa_from_moments(mean, covariance, dx.T @ dx / dx.shape[0], out_features, whitening_dim)


def fields_sfa_from_moments(
    mean: Tensor,
    covariance: Tensor,
    derivative_covariance: Tensor,
    index: Tensor,
    out_features: int,
    whitening_dim: int,
) -> tuple[Tensor, Tensor]:
    """Batch SFA of every receptive field from the statistics of the whole input: a
    field's statistics are the rows and columns of its pixels, so one ``(I, I)``
    covariance serves every field (:func:`sfa_from_moments` of each block).

    Args:
        mean: ``(I,)`` mean of the input.
        covariance: ``(I, I)`` its covariance.
        derivative_covariance: ``(I, I)`` the mean outer product of its temporal
            differences.
        index: ``(F, P)`` long, the input indices of every field
            (:func:`torch_incsfa.field_index`).
        out_features: slow features per field :math:`J`.
        whitening_dim: principal components kept by each field's whitening.

    Returns:
        ``(weight (F, J, P), mean (F, P))``: field ``f``'s features are ``(x[..., index[f]]
        - mean[f]) @ weight[f].T`` (see :func:`apply_fields`).
    """
    weights, means = [], []
    for pixels in index:
        block = (pixels[:, None], pixels[None, :])
        weight, field_mean = sfa_from_moments(mean[pixels], covariance[block],
                                              derivative_covariance[block], out_features,
                                              whitening_dim)  # fmt: skip
        weights.append(weight)
        means.append(field_mean)
    return torch.stack(weights), torch.stack(means)


def batch_sfa_fields(
    x: Tensor,
    index: Tensor,
    out_features: int,
    whitening_dim: int,
    is_init: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Batch SFA (:func:`batch_sfa`) of every receptive field of a stream, each field on
    its own pixels: the first stage of a hierarchy trained layer by layer.

    Args:
        x: ``(T, I)`` consecutive samples (images flattened row-major).
        index: ``(F, P)`` long, the input indices of every field.
        out_features: slow features per field :math:`J`.
        whitening_dim: principal components kept by each field's whitening.
        is_init: optional ``(T,)`` bool, no derivative is taken into an episode start.

    Returns:
        ``(weight (F, J, P), mean (F, P))`` as :func:`fields_sfa_from_moments`.

    Examples::

        >>> t = torch.arange(2_000.0)
        >>> slow, fast = torch.sin(t / 300), torch.sin(t / 3)
        >>> x = torch.stack([slow + fast, slow - fast, fast, slow + 2 * fast], 1)
        >>> weight, mean = batch_sfa_fields(x, torch.tensor([[0, 1], [2, 3]]), 1, 2)
        >>> y = apply_fields(x, weight, mean, torch.tensor([[0, 1], [2, 3]]))
        >>> y.shape, round(abs(torch.corrcoef(torch.stack([y[:, 1], slow]))[0, 1].item()), 3)
        (torch.Size([2000, 2]), 1.0)
    """
    _check_samples("batch_sfa_fields", x, is_init)
    weights, means = [], []
    for pixels in index:
        weight, field_mean = batch_sfa(x[:, pixels], out_features, whitening_dim, is_init)
        weights.append(weight)
        means.append(field_mean)
    return torch.stack(weights), torch.stack(means)


def apply_fields(x: Tensor, weight: Tensor, mean: Tensor, index: Tensor) -> Tensor:
    """The features of every field, concatenated field-major (the order of
    :class:`~torch_incsfa.ReceptiveFields`): ``(..., I)`` to ``(..., F J)``."""
    fields = x[..., index] - mean  # (..., F, P)
    return torch.einsum("...fp,fjp->...fj", fields, weight).flatten(-2)


def laplacian_eigenmap(adjacency: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """Eigenvectors of the combinatorial graph Laplacian :math:`L = D - A`.

    These are the proto-value functions (Mahadevan 2005) of a graph; the first is
    constant (eigenvalue 0 on a connected graph).

    Args:
        adjacency: ``(n, n)`` symmetric non-negative weights.
        k: number of eigenvectors.

    Returns:
        ``(eigenvalues, eigenvectors)``: ``(k,)`` smallest first and ``(n, k)`` unit
        columns.

    Examples::

        >>> path = torch.diag(torch.ones(3), 1) + torch.diag(torch.ones(3), -1)  # 4 nodes
        >>> values, vectors = laplacian_eigenmap(path, 2)
        >>> [round(abs(v), 4) for v in values.tolist()]  # 0 and 2 - 2 cos(pi / 4)
        [0.0, 0.5858]
        >>> vectors[:, 0].abs()  # the constant PVF
        tensor([0.5000, 0.5000, 0.5000, 0.5000])
    """
    if adjacency.dim() != 2 or adjacency.shape[0] != adjacency.shape[1]:
        raise ValueError(
            f"laplacian_eigenmap: adjacency must be square, got {tuple(adjacency.shape)}"
        )
    a = adjacency.to(torch.promote_types(adjacency.dtype, torch.float32))
    if not torch.allclose(a, a.T):
        raise ValueError("laplacian_eigenmap: adjacency must be symmetric")
    laplacian = torch.diag(a.sum(1)) - a
    values, vectors = torch.linalg.eigh(laplacian)
    return values[:k], vectors[:, :k]


def subspace_similarity(a: Tensor, b: Tensor) -> Tensor:
    """Canonical correlations between two sets of features of the same samples.

    Sign-, scale- and rotation-invariant: 1.0 means the two spans (after removing
    the means) coincide in that direction.

    Args:
        a: ``(n, p)`` feature values, one column a feature.
        b: ``(n, q)``.

    Returns:
        ``(min(p, q),)`` canonical correlations, largest first.

    Examples::

        >>> _ = torch.manual_seed(0)
        >>> a = torch.randn(100, 2)
        >>> b = torch.cat([a @ torch.randn(2, 2), torch.randn(100, 1)], 1)  # spans a + noise
        >>> subspace_similarity(a, b).round(decimals=4)
        tensor([1., 1.])
    """
    if a.dim() != 2 or b.dim() != 2 or a.shape[0] != b.shape[0]:
        raise ValueError(
            "subspace_similarity: expected (n, p) and (n, q), got "
            f"{tuple(a.shape)} and {tuple(b.shape)}"
        )
    # The spans from the SVD, directions of no variance left out: a QR would give a
    # constant (or all-zero) feature an arbitrary unit direction and count it as shared.
    found = torch.linalg.svdvals(_span(a).T @ _span(b)).clamp(0, 1)
    out = found.new_zeros(min(a.shape[1], b.shape[1]))
    out[: len(found)] = found
    return out.to(a.dtype)


def _span(x: Tensor) -> Tensor:
    """``(n, r)`` orthonormal basis of the span of ``x``'s centred columns, ``r`` its
    numerical rank."""
    centred = x.to(torch.float64) - x.to(torch.float64).mean(0)
    u, s, _ = torch.linalg.svd(centred, full_matrices=False)
    if not len(s) or float(s[0]) == 0.0:
        return u[:, :0]
    keep = s > s[0] * max(centred.shape) * torch.finfo(torch.float64).eps
    return u[:, keep]
