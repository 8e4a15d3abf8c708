"""The CCIPCA rules (Weng, Zhang & Hwang 2003): one step on one sample, or on the ``B``
samples of one time step of ``B`` parallel streams. Pure functions of tensors."""

from __future__ import annotations

import torch
from torch import Tensor

from .amnesic import Amnesia, amnesic_weights
from .hyper import INIT_TOLERANCE
from .linalg import TINY as _TINY


def ccipca_update(
    vectors: Tensor,
    counts: Tensor,
    sample: Tensor,
    amnesia: Amnesia,
    *,
    init_tolerance: float = INIT_TOLERANCE,
    all_started: bool = False,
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

    Returns:
        The new ``(vectors, counts)``.
    """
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

    Returns:
        The new ``(vectors, counts)``.
    """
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
