"""The CCIPCA rules (Weng, Zhang & Hwang 2003): one step on one sample, or on the ``B``
samples of one time step of ``B`` parallel streams. Pure functions of tensors."""

from __future__ import annotations

import torch
from torch import Tensor

from .amnesic import Amnesia, amnesic_weights
from .hyper import INIT_TOLERANCE
from .linalg import TINY as _TINY
from .linalg import new_part


def ccipca_update(
    vectors: Tensor,
    counts: Tensor,
    sample: Tensor,
    amnesia: Amnesia,
    *,
    init_tolerance: float = INIT_TOLERANCE,
    all_started: bool = False,
    basis: Tensor | None = None,
    rounding: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """One CCIPCA step on one centred sample (pure: the inputs are not modified).

    For each component :math:`j = 1..K` in turn, on the residual :math:`u` (which
    starts as the centred sample):

    .. math::

        v_j \\leftarrow w_1\\, v_j + w_2 \\,\\frac{u^\\top v_j}{\\lVert v_j \\rVert}\\, u,
        \\qquad u \\leftarrow u - (u^\\top \\hat v_j)\\, \\hat v_j

    with the amnesic weights :math:`w_1 = (n-1-l)/n`, :math:`w_2 = (1+l)/n` of the
    component's own update count :math:`n`. A component that has not started yet is
    initialised with the residual itself, but only when that residual is not
    degenerate (at least ``init_tolerance`` of the sample's norm): the first centred
    sample is zero, and a residual fully explained by earlier components carries no
    new direction.

    Args:
        vectors: ``(K, I)`` unnormalised eigenvector estimates, :math:`\\lVert v_j\\rVert
            \\approx \\lambda_j`; rows of components not started yet are zero.
        counts: ``(K,)`` int64 number of updates each component has had.
        sample: ``(I,)`` centred sample.
        amnesia: amnesic averaging parameters.
        init_tolerance: relative residual norm below which a component is not started.
        all_started: promise that every count is positive (skips the start-up logic;
            the results are identical).
        basis: optional ``(K, I)`` orthonormal rows spanning the started components
            (zero rows for the others: the frame of :class:`~torch_incsfa.CCIPCA`'s
            subspace statistics). With it a component starts only from what of the
            sample is new against that span (:func:`new_direction`), not from the
            residual of the sequential deflation, see :func:`start_from_basis`.
        rounding: with ``basis``, the norm of the rounding a centred sample carries (the
            layers pass ``ROUNDING_ULPS`` eps times the running mean's norm): a new part
            no larger is no direction of the data (a constant input centred by a
            running mean is not exactly zero).

    Returns:
        The new ``(vectors, counts)``.
    """
    if basis is not None and not all_started:
        return start_from_basis(
            vectors, counts, sample[None], amnesia, init_tolerance, basis, rounding
        )
    new_vectors = torch.empty_like(vectors)
    norms = vectors.norm(dim=1).clamp_min(_TINY)  # (K,) row j is untouched until its turn
    n = (counts + 1).to(vectors.dtype)
    w_old, w_new = amnesic_weights(n, amnesia)  # (K,), (K,)
    residual = sample
    if all_started:
        # Fast path once every component has begun: ~5 tensor ops per component.
        for j in range(vectors.shape[0]):
            v = vectors[j]
            coef = w_new[j] * (residual @ v) / norms[j]
            v_new = torch.add(w_old[j] * v, residual * coef)
            new_vectors[j] = v_new
            unit = v_new / v_new.norm().clamp_min(_TINY)
            residual = residual - (residual @ unit) * unit
        return new_vectors, counts + 1
    started = counts > 0
    floor = init_tolerance**2 * (sample @ sample)
    begins = torch.zeros_like(started)
    for j in range(vectors.shape[0]):
        v = vectors[j]
        updated = w_old[j] * v + w_new[j] * ((residual @ v) / norms[j]) * residual
        fresh = (residual @ residual) > floor
        begins[j] = fresh & ~started[j]
        v_new = torch.where(started[j], updated, torch.where(fresh, residual, v))
        new_vectors[j] = v_new
        unit = v_new / v_new.norm().clamp_min(_TINY)
        residual = residual - (residual @ unit) * unit
    return new_vectors, counts + (started | begins).long()


def ccipca_batch_update(
    vectors: Tensor,
    counts: Tensor,
    samples: Tensor,
    amnesia: Amnesia,
    *,
    init_tolerance: float = INIT_TOLERANCE,
    basis: Tensor | None = None,
    rounding: float = 0.0,
) -> tuple[Tensor, Tensor]:
    """One CCIPCA step on the ``B`` centred samples of one time step of ``B`` parallel
    streams (pure: the inputs are not modified).

    Each component takes *one* step with the mean of the ``B`` per-sample increments,
    and every sample is then deflated by the updated component. For component
    :math:`j = 1..K` in turn, on the residuals :math:`u_b` (which start as the samples):

    .. math::

        v_j \\leftarrow w_1\\, v_j + \\frac{w_2}{B} \\sum_b
            \\frac{u_b^\\top v_j}{\\lVert v_j \\rVert}\\, u_b,
        \\qquad u_b \\leftarrow u_b - (u_b^\\top \\hat v_j)\\, \\hat v_j

    with the amnesic weights of the component's count :math:`n`, which grows by one per
    time step. A component that has not started takes the residual of the first
    stream (lowest ``b``) whose residual is not degenerate, as :func:`ccipca_update`
    does for its one sample. With ``B = 1`` this is :func:`ccipca_update`.

    Args:
        vectors: ``(K, I)`` unnormalised eigenvector estimates.
        counts: ``(K,)`` int64 number of updates each component has had.
        samples: ``(B, I)`` centred samples, ``B >= 1``.
        amnesia: amnesic averaging parameters.
        init_tolerance: relative residual norm below which a component is not started.
        basis: as for :func:`ccipca_update`; the streams' samples in turn (lowest ``b``
            first) start the components not started yet (:func:`start_from_basis`).
        rounding: as for :func:`ccipca_update`.

    Returns:
        The new ``(vectors, counts)``.
    """
    if basis is not None and not bool(counts.min() > 0):
        return start_from_basis(vectors, counts, samples, amnesia, init_tolerance, basis, rounding)
    new_vectors = torch.empty_like(vectors)
    norms = vectors.norm(dim=1).clamp_min(_TINY)  # (K,)
    n = (counts + 1).to(vectors.dtype)
    w_old, w_new = amnesic_weights(n, amnesia)  # (K,), (K,)
    started = counts > 0
    residual = samples  # (B, I)
    floor = init_tolerance**2 * (samples * samples).sum(1)  # (B,)
    begins = torch.zeros_like(started)
    for j in range(vectors.shape[0]):
        v = vectors[j]
        coef = w_new[j] * (residual @ v) / norms[j]  # (B, I) @ (I,) -> (B,)
        updated = w_old[j] * v + (coef @ residual) / residual.shape[0]  # (B,) @ (B, I)
        fresh = (residual * residual).sum(1) > floor  # (B,)
        first_fresh = residual[torch.argmax(fresh.to(torch.uint8))]  # (I,) lowest fresh b
        begins[j] = fresh.any() & ~started[j]
        v_new = torch.where(started[j], updated, torch.where(begins[j], first_fresh, v))
        new_vectors[j] = v_new
        unit = v_new / v_new.norm().clamp_min(_TINY)
        residual = residual - (residual @ unit)[:, None] * unit  # (B, 1) * (I,) -> (B, I)
    return new_vectors, counts + (started | begins).long()


def new_direction(
    sample: Tensor, basis: Tensor, init_tolerance: float, rounding: float = 0.0
) -> Tensor | None:
    """What of ``sample`` (``(I,)``) is new against the span of ``basis`` (``(K, I)``
    orthonormal rows, zero rows allowed): the residual of its projection on that span,
    orthogonalised twice (once is not enough in floating point, twice is: Giraud et al.
    2005); ``None`` if that residual is no more than ``init_tolerance`` of the sample's
    norm, as for data the span already holds, or no more than ``rounding``."""
    residual = new_part(sample, basis)
    floor = max(init_tolerance**2 * float(sample @ sample), rounding**2)
    return residual if float(residual @ residual) > floor else None


def start_from_basis(
    vectors: Tensor, counts: Tensor, samples: Tensor, amnesia: Amnesia,
    init_tolerance: float, basis: Tensor, rounding: float = 0.0,
) -> tuple[Tensor, Tensor]:  # fmt: skip
    """A start-up step of CCIPCA with a basis of the started components (pure).

    The started components (a prefix: components start in order) take the ordinary step
    on the ``(B, I)`` ``samples``; then each sample in turn whose part new against the
    basis (grown by the components started before it) is more than ``init_tolerance``
    of its norm (and more than ``rounding``) starts the next component with that part
    (:func:`new_direction`).

    Why not the residual of the sequential deflation, as Weng's rule and
    :func:`ccipca_update` without a basis do: CCIPCA's estimates are not orthogonal, so
    that residual keeps part of the span it was deflated by. On data with fewer
    directions than components (one-hot codes, rendered frames, exact mixtures, constant
    pixels) later components would start as copies of directions the others hold, and
    the first re-orthonormalisation would complete them with directions the data does
    not have. Started from the new part, every component holds a direction the data has
    shown, and components beyond the data's rank never start. (On full-rank data the
    two starts differ too; measured on the production-size mixture of the tests, six
    seeds, the principal subspace is captured as well or better: 0.976-0.992 of it
    against 0.972-0.997.)
    """
    started = int((counts > 0).sum())
    new_vectors, new_counts = vectors.clone(), counts.clone()
    if started:
        head, head_counts = vectors[:started], counts[:started]
        if samples.shape[0] == 1:
            stepped = ccipca_update(head, head_counts, samples[0], amnesia,
                                    init_tolerance=init_tolerance, all_started=True)  # fmt: skip
        else:
            stepped = ccipca_batch_update(head, head_counts, samples, amnesia,
                                          init_tolerance=init_tolerance)  # fmt: skip
        new_vectors[:started], new_counts[:started] = stepped
    grown = basis.clone()
    for sample in samples:
        if started == len(vectors):
            break
        fresh = new_direction(sample, grown, init_tolerance, rounding)
        if fresh is not None:
            new_vectors[started], new_counts[started] = fresh, 1
            grown[started] = fresh / fresh.norm()
            started += 1
    return new_vectors, new_counts
