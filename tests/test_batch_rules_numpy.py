"""The parallel-stream rules ``cimca_batch_update`` and ``ccipca_batch_update`` against
independent numpy implementations of their documented formulas (K > 1 components,
B > 1 streams), one step exactly and a long run converging to numpy.linalg.eigh's
answer on a non-isotropic covariance.

tests/test_parallel_streams.py checks these rules at B = 1 (where they are the
single-sample rules) and on hand-made cases (one component, C = I); a rule that forgot
to divide the batch covariance by B, flipped the lateral-inhibition sign or deflated by
the old component instead of the updated one passes those but not the tests below.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_incsfa import ccipca_batch_update, cimca_batch_update
from torch_incsfa.amnesic import Amnesia, amnesic_weights

# Spans every regime of l(n) (n < n1, the ramp, the tail) within the counts used below.
AMNESIA = Amnesia(n1=20.0, n2=500.0, c=2.0, r=1000.0)
EXACT = {"rtol": 1e-12, "atol": 1e-12}


# --- the numpy references ---------------------------------------------------------------
def np_amnesic_weights(n: np.ndarray, amnesia: Amnesia) -> tuple[np.ndarray, np.ndarray]:
    """Weng et al.'s amnesic average, from the formula of :class:`Amnesia`: l(n) is 0
    below n1, c (n - n1) / (n2 - n1) up to n2, c + (n - n2) / r after, capped at n - 1;
    the old estimate weighs (n - 1 - l) / n and the new sample (1 + l) / n."""
    n1, n2, c, r = amnesia
    ell = np.where(n < n1, 0.0, np.where(n < n2, c * (n - n1) / (n2 - n1), c + (n - n2) / r))
    ell = np.minimum(ell, np.maximum(n - 1, 0))
    return (n - 1 - ell) / n, (1 + ell) / n


def np_ccipca_batch(vectors, counts, samples, amnesia, init_tolerance=1e-3):
    """One CCIPCA step on B samples: each component j in turn moves by the mean of the B
    increments w2 (u_b . v_j / |v_j|) u_b from the same state, then every residual u_b
    is deflated by the *updated* unit vector. A component not started yet takes the
    residual of the first stream whose residual is not degenerate."""
    vectors = np.array(vectors, dtype=np.float64)
    counts = np.array(counts, dtype=np.int64)
    residuals = np.array(samples, dtype=np.float64)  # (B, I)
    batch = residuals.shape[0]
    floors = init_tolerance**2 * np.einsum("bi,bi->b", residuals, residuals)
    new_vectors = vectors.copy()
    new_counts = counts.copy()
    w_old, w_new = np_amnesic_weights((counts + 1).astype(np.float64), amnesia)
    for j in range(vectors.shape[0]):
        v = vectors[j]
        if counts[j] > 0:
            increments = [
                w_new[j] * (residuals[b] @ v) / np.linalg.norm(v) * residuals[b]
                for b in range(batch)
            ]
            v_new = w_old[j] * v + sum(increments) / batch
            new_counts[j] += 1
        else:
            fresh = [b for b in range(batch) if residuals[b] @ residuals[b] > floors[b]]
            if not fresh:
                continue  # stays zero, and deflates nothing
            v_new = residuals[fresh[0]].copy()
            new_counts[j] += 1
        new_vectors[j] = v_new
        unit = v_new / np.linalg.norm(v_new)
        residuals = residuals - np.outer(residuals @ unit, unit)
    return new_vectors, new_counts


def np_cimca_batch(weights, derivatives, lr, gamma):
    """One CIMCA step on B derivatives: with the batch covariance C = (1/B) sum_b
    dz_b dz_b^T, for i in turn w_i <- (1 - lr_i) w_i - lr_i [C w_i + gamma sum_{j<i}
    (w_j' . w_i) w_j'] over the features w_j' already updated, then w_i <- w_i / |w_i|."""
    weights = np.array(weights, dtype=np.float64)
    derivatives = np.array(derivatives, dtype=np.float64)
    covariance = sum(np.outer(d, d) for d in derivatives) / len(derivatives)
    new = np.empty_like(weights)
    for i, w in enumerate(weights):
        step = covariance @ w
        for j in range(i):
            step = step + gamma * (new[j] @ w) * new[j]
        w = (1 - lr[i]) * w - lr[i] * step
        new[i] = w / np.linalg.norm(w)
    return new


def rotated_covariance(eigenvalues, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``Q diag(eigenvalues) Q^T`` for a random orthogonal Q, and its square root."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.standard_normal((len(eigenvalues), len(eigenvalues))))
    values = np.asarray(eigenvalues, dtype=np.float64)
    return q @ np.diag(values) @ q.T, q @ np.diag(np.sqrt(values)) @ q.T


def sign_invariant_cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return np.abs(np.einsum("ki,ki->k", a, b))


def test_numpy_amnesic_weights_are_the_librarys() -> None:
    n = np.array([1.0, 2.0, 19.0, 20.0, 21.0, 260.0, 499.0, 500.0, 501.0, 5000.0])
    expected = amnesic_weights(torch.from_numpy(n), AMNESIA)
    for ours, theirs in zip(np_amnesic_weights(n, AMNESIA), expected, strict=True):
        np.testing.assert_allclose(ours, theirs.numpy(), rtol=1e-15, atol=1e-15)


# --- CCIPCA -----------------------------------------------------------------------------
EIGENVALUES = (9.0, 4.0, 1.0, 0.25, 0.0625, 0.015625)  # distinct, 576 : 1


def test_ccipca_batch_update_one_step_is_the_formula() -> None:
    _, root = rotated_covariance(EIGENVALUES, seed=0)
    rng = np.random.default_rng(1)
    samples = rng.standard_normal((5, 6)) @ root  # (B, I) = (5, 6)
    vectors = rng.standard_normal((4, 6)) * np.array([[3.0], [2.0], [1.0], [0.0]])
    # counts in every amnesic regime; the last component has not started yet
    counts = np.array([7, 260, 1200, 0])
    expected_vectors, expected_counts = np_ccipca_batch(vectors, counts, samples, AMNESIA)
    vectors_t, counts_t = ccipca_batch_update(
        torch.from_numpy(vectors), torch.from_numpy(counts), torch.from_numpy(samples), AMNESIA
    )
    np.testing.assert_allclose(vectors_t.numpy(), expected_vectors, **EXACT)
    assert counts_t.tolist() == expected_counts.tolist() == [8, 261, 1201, 1]
    # the last component started with stream 0's residual, deflated last by the updated
    # (not the old) third component: orthogonal to its new direction
    third = expected_vectors[2] / np.linalg.norm(expected_vectors[2])
    assert abs(third @ vectors_t.numpy()[3]) < 1e-12
    assert abs(vectors[2] @ vectors_t.numpy()[3]) > 1e-3


def test_ccipca_batch_update_converges_to_the_eigenvectors() -> None:
    cov, root = rotated_covariance(EIGENVALUES, seed=2)
    rng = np.random.default_rng(3)
    k, batch, steps = 3, 8, 600
    vectors = np.zeros((k, 6))
    counts = np.zeros(k, dtype=np.int64)
    vectors_t, counts_t = torch.from_numpy(vectors), torch.from_numpy(counts)
    for _ in range(steps):
        samples = rng.standard_normal((batch, 6)) @ root
        vectors, counts = np_ccipca_batch(vectors, counts, samples, AMNESIA)
        vectors_t, counts_t = ccipca_batch_update(
            vectors_t, counts_t, torch.from_numpy(samples), AMNESIA
        )
    # the library follows the formula along the whole run ...
    np.testing.assert_allclose(vectors_t.numpy(), vectors, rtol=1e-10, atol=1e-10)
    assert counts_t.tolist() == counts.tolist() == [steps] * k
    # ... and the formula converges to the leading eigenvectors, |v_j| to the eigenvalues
    values, eigenvectors = np.linalg.eigh(cov)  # ascending
    top = eigenvectors[:, ::-1][:, :k].T  # (k, I)
    cosines = sign_invariant_cosines(vectors_t.numpy(), top)
    assert cosines.min() > 0.995, cosines
    norms = np.linalg.norm(vectors_t.numpy(), axis=1)
    np.testing.assert_allclose(norms, values[::-1][:k], rtol=0.05)


# --- CIMCA ------------------------------------------------------------------------------
# Minor components 0.0625, 0.25, 0.5: gaps of 0.19 and more; gamma must exceed 4.
MCA_EIGENVALUES = (4.0, 2.0, 1.0, 0.5, 0.25, 0.0625)


def test_cimca_batch_update_one_step_is_the_formula() -> None:
    _, root = rotated_covariance(MCA_EIGENVALUES, seed=4)
    rng = np.random.default_rng(5)
    weights = np.linalg.qr(rng.standard_normal((6, 3)))[0].T  # (J, K) = (3, 6), unit rows
    weights = weights + 0.3 * rng.standard_normal((3, 6))  # not orthogonal: gamma matters
    weights /= np.linalg.norm(weights, axis=1, keepdims=True)
    derivatives = rng.standard_normal((5, 6)) @ root  # (B, K) = (5, 6)
    lr = np.array([0.1, 0.05, 0.02])
    gamma = 5.0
    expected = np_cimca_batch(weights, derivatives, lr, gamma)
    got = cimca_batch_update(
        torch.from_numpy(weights),
        torch.from_numpy(derivatives),
        torch.from_numpy(lr),
        torch.tensor(gamma, dtype=torch.float64),
    )
    np.testing.assert_allclose(got.numpy(), expected, **EXACT)
    np.testing.assert_allclose(np.linalg.norm(got.numpy(), axis=1), 1.0, rtol=1e-14)


def test_cimca_batch_update_converges_to_the_minor_components() -> None:
    cov, root = rotated_covariance(MCA_EIGENVALUES, seed=6)
    rng = np.random.default_rng(7)
    j, batch, steps = 3, 16, 800
    lr = np.full(j, 0.05)
    gamma = 5.0  # > the largest eigenvalue 4; lr * gamma = 0.25 keeps the steps stable
    weights = np.linalg.qr(rng.standard_normal((6, j)))[0].T
    weights_t = torch.from_numpy(weights)
    lr_t, gamma_t = torch.from_numpy(lr), torch.tensor(gamma, dtype=torch.float64)
    for _ in range(steps):
        derivatives = rng.standard_normal((batch, 6)) @ root
        weights = np_cimca_batch(weights, derivatives, lr, gamma)
        weights_t = cimca_batch_update(weights_t, torch.from_numpy(derivatives), lr_t, gamma_t)
    np.testing.assert_allclose(weights_t.numpy(), weights, rtol=1e-10, atol=1e-10)
    _, eigenvectors = np.linalg.eigh(cov)  # ascending: the minor components first
    cosines = sign_invariant_cosines(weights_t.numpy(), eigenvectors[:, :j].T)
    assert cosines.min() > 0.99, cosines


@pytest.mark.parametrize("batch", [2, 7])
def test_cimca_batch_update_is_the_mean_of_the_per_sample_steps(batch) -> None:
    # For one feature (no lateral term) the batch step before normalisation is the mean
    # of the B single-derivative steps from the same state: the batch covariance is
    # divided by B, whatever B is.
    rng = np.random.default_rng(batch)
    w = rng.standard_normal((1, 6))
    w /= np.linalg.norm(w)
    derivatives = rng.standard_normal((batch, 6))
    lr = np.array([0.03])
    steps = [(1 - lr[0]) * w[0] - lr[0] * (d @ w[0]) * d for d in derivatives]
    mean_step = np.mean(steps, axis=0)
    got = cimca_batch_update(
        torch.from_numpy(w),
        torch.from_numpy(derivatives),
        torch.from_numpy(lr),
        torch.tensor(1.0, dtype=torch.float64),
    )
    np.testing.assert_allclose(got.numpy()[0], mean_step / np.linalg.norm(mean_step), **EXACT)
