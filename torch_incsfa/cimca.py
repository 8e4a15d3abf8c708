"""Covariance-free incremental minor component analysis with sequential addition."""

from __future__ import annotations

import torch
from torch import Tensor

from .linalg import TINY as _TINY


def cimca_update(weights: Tensor, derivative: Tensor, lr: Tensor, gamma: Tensor) -> Tensor:
    """One CIMCA step: move the slow-feature vectors towards the minor components of
    the (whitened) temporal-difference covariance :math:`\\dot C = E[\\dot z \\dot z^\\top]`.

    For :math:`i = 1..J` in turn (pure: ``weights`` is not modified):

    .. math::

        w_i \\leftarrow (1-\\eta_i)\\, w_i - \\eta_i \\Big[ (\\dot z^\\top w_i)\\, \\dot z
            + \\gamma \\sum_{j<i} (w_j^\\top w_i)\\, w_j \\Big],
        \\qquad w_i \\leftarrow w_i / \\lVert w_i \\rVert

    The sum runs over the lower-order features *already updated* in this step
    (sequential addition): it lifts their directions by :math:`\\gamma` so that
    :math:`w_i` converges to the :math:`i`-th minor component. ``gamma`` must exceed
    the largest eigenvalue of :math:`\\dot C`. After normalisation this is power
    iteration on :math:`I - \\eta (\\dot C + \\gamma \\sum_{j<i} w_j w_j^\\top)`, stable
    while :math:`\\eta_i \\gamma \\lesssim 0.5`.

    Args:
        weights: ``(J, K)`` unit feature vectors, slowest first.
        derivative: ``(K,)`` whitened temporal difference :math:`\\dot z`.
        lr: ``(J,)`` learning rates :math:`\\eta_i`.
        gamma: scalar tensor, the lateral-inhibition strength :math:`\\gamma`.

    Returns:
        ``(J, K)`` updated unit vectors.
    """
    responses = weights @ derivative  # (J, K) @ (K,) -> (J,)
    return _sequential_addition(weights, responses[:, None] * derivative, lr, gamma)


def cimca_batch_update(weights: Tensor, derivatives: Tensor, lr: Tensor, gamma: Tensor) -> Tensor:
    """One CIMCA step on the ``B`` derivatives of one time step of ``B`` parallel
    streams (pure: ``weights`` is not modified).

    :func:`cimca_update` with the rank-one :math:`\\dot z \\dot z^\\top` replaced by the
    batch mean :math:`\\dot C_t = \\frac1B \\sum_b \\dot z_b \\dot z_b^\\top`, i.e. the mean
    of the ``B`` per-sample steps taken from the same state (then normalised):

    .. math::

        w_i \\leftarrow (1-\\eta_i)\\, w_i - \\eta_i \\Big[ \\dot C_t\\, w_i
            + \\gamma \\sum_{j<i} (w_j^\\top w_i)\\, w_j \\Big],
        \\qquad w_i \\leftarrow w_i / \\lVert w_i \\rVert

    With ``B = 1`` this is :func:`cimca_update`.

    Args:
        weights: ``(J, K)`` unit feature vectors, slowest first.
        derivatives: ``(B, K)`` whitened temporal differences, ``B >= 1``.
        lr: ``(J,)`` learning rates :math:`\\eta_i`.
        gamma: scalar tensor, the lateral-inhibition strength :math:`\\gamma`.

    Returns:
        ``(J, K)`` updated unit vectors.
    """
    responses = (weights @ derivatives.T) @ derivatives / derivatives.shape[0]  # (J, K)
    return _sequential_addition(weights, responses, lr, gamma)


def _sequential_addition(weights: Tensor, steps: Tensor, lr: Tensor, gamma: Tensor) -> Tensor:
    """CIMCA's step for each feature in turn, given the data term ``steps[i]`` (the
    derivative covariance times the old :math:`w_i`): the lateral term of the features
    already updated, the decay, the normalisation."""
    new_weights = torch.empty_like(weights)
    for i in range(weights.shape[0]):
        w = weights[i]
        step = steps[i]
        if i > 0:
            done = new_weights[:i]  # (i, K), already updated this step
            step = step + gamma * ((done @ w) @ done)  # (i,) @ (i, K) -> (K,)
        w = (1 - lr[i]) * w - lr[i] * step
        new_weights[i] = w / w.norm().clamp_min(_TINY)
    return new_weights
