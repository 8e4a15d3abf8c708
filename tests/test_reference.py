"""The batch references against numpy and closed-form spectra."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from torch_incsfa import reference


# --- pca ------------------------------------------------------------------------------
def test_pca_matches_numpy_eigh() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(500, 7, generator=g, dtype=torch.float64) @ torch.randn(
        7, 7, generator=g, dtype=torch.float64
    ) + torch.arange(7, dtype=torch.float64)
    components, eigenvalues, mean = reference.pca(x, 4)

    data = x.numpy()
    covariance = np.cov(data, rowvar=False, bias=True)  # population covariance (1/T)
    values, vectors = np.linalg.eigh(covariance)  # ascending
    np.testing.assert_allclose(mean.numpy(), data.mean(axis=0), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(eigenvalues.numpy(), values[::-1][:4], rtol=1e-10)
    # Unit rows, equal to numpy's eigenvectors up to sign.
    np.testing.assert_allclose(
        np.abs(components.numpy() @ vectors[:, ::-1][:, :4]), np.eye(4), atol=1e-8
    )
    assert components.shape == (4, 7) and eigenvalues.shape == (4,)


# --- laplacian_eigenmap ---------------------------------------------------------------
def _path(n: int) -> torch.Tensor:
    a = torch.zeros(n, n, dtype=torch.float64)
    i = torch.arange(n - 1)
    a[i, i + 1] = a[i + 1, i] = 1
    return a


def _cycle(n: int) -> torch.Tensor:
    a = _path(n)
    a[0, n - 1] = a[n - 1, 0] = 1
    return a


@pytest.mark.parametrize("n", [7, 12])
def test_laplacian_eigenmap_path_graph(n) -> None:
    values, vectors = reference.laplacian_eigenmap(_path(n), n)
    k = torch.arange(n, dtype=torch.float64)
    torch.testing.assert_close(values, 2 - 2 * torch.cos(math.pi * k / n), rtol=0, atol=1e-12)
    torch.testing.assert_close(vectors[:, 0].abs(), torch.full((n,), n**-0.5, dtype=torch.float64))
    # Non-degenerate spectrum: each eigenvector is the closed-form cosine cos(pi k (j + 1/2) / n).
    j = torch.arange(n, dtype=torch.float64)
    for kk in range(1, n):
        expected = torch.cos(math.pi * kk * (j + 0.5) / n)
        cosine = (vectors[:, kk] @ expected).abs() / expected.norm()
        assert cosine == pytest.approx(1.0, abs=1e-10)


@pytest.mark.parametrize("n", [8, 11])
def test_laplacian_eigenmap_cycle_graph(n) -> None:
    values, vectors = reference.laplacian_eigenmap(_cycle(n), 5)
    k = torch.arange(n, dtype=torch.float64)
    expected = torch.sort(2 - 2 * torch.cos(2 * math.pi * k / n)).values[:5]
    torch.testing.assert_close(values, expected, rtol=0, atol=1e-12)
    torch.testing.assert_close(vectors[:, 0].abs(), torch.full((n,), n**-0.5, dtype=torch.float64))
    torch.testing.assert_close(vectors.T @ vectors, torch.eye(5, dtype=torch.float64))
    # The degenerate pair 1, 2 spans {cos(2 pi j / n), sin(2 pi j / n)}.
    j = torch.arange(n, dtype=torch.float64)
    fourier = torch.stack([torch.cos(2 * math.pi * j / n), torch.sin(2 * math.pi * j / n)], 1)
    similarity = reference.subspace_similarity(vectors[:, 1:3], fourier)
    torch.testing.assert_close(similarity, torch.ones(2, dtype=torch.float64))


def test_laplacian_eigenmap_rejects_bad_adjacency() -> None:
    with pytest.raises(ValueError, match=r"must be square, got \(3, 4\)"):
        reference.laplacian_eigenmap(torch.zeros(3, 4), 2)
    asymmetric = torch.zeros(3, 3)
    asymmetric[0, 1] = 1
    with pytest.raises(ValueError, match="must be symmetric"):
        reference.laplacian_eigenmap(asymmetric, 2)


# --- subspace_similarity --------------------------------------------------------------
def _orthonormal_zero_mean_columns(n: int, k: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    raw = torch.randn(n, k, generator=g, dtype=torch.float64)
    return torch.linalg.qr(raw - raw.mean(0))[0]  # (n, k), columns stay zero-mean


def test_subspace_similarity_invariances() -> None:
    a = _orthonormal_zero_mean_columns(200, 3, seed=0)
    g = torch.Generator().manual_seed(1)
    rotation = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))[0]
    signs_and_scales = torch.tensor([-2.0, 0.5, 7.0], dtype=torch.float64)
    b = a @ rotation * signs_and_scales + torch.tensor([1.0, -3.0, 10.0], dtype=torch.float64)
    torch.testing.assert_close(
        reference.subspace_similarity(a, b), torch.ones(3, dtype=torch.float64)
    )


@pytest.mark.parametrize("angle", [0.0, 0.3, 1.0, math.pi / 2])
def test_subspace_similarity_known_angle(angle) -> None:
    e1, e2, e3 = _orthonormal_zero_mean_columns(100, 3, seed=2).T
    a = torch.stack([e1, e2], 1)  # span{e1, e2}
    b = torch.stack([e1, math.cos(angle) * e2 + math.sin(angle) * e3], 1)
    expected = torch.tensor([1.0, abs(math.cos(angle))], dtype=torch.float64)
    torch.testing.assert_close(reference.subspace_similarity(a, b), expected, rtol=0, atol=1e-12)


def test_subspace_similarity_shapes_and_dtype() -> None:
    a = _orthonormal_zero_mean_columns(50, 3, seed=3)
    out = reference.subspace_similarity(a.float(), a[:, :2].float())
    assert out.shape == (2,) and out.dtype == torch.float32
    with pytest.raises(ValueError, match=r"expected \(n, p\) and \(n, q\)"):
        reference.subspace_similarity(a, a[:10])


# --- batch_sfa ------------------------------------------------------------------------
def test_batch_sfa_recovers_slowest_sources(sinusoid_mixture) -> None:
    weight, mean = reference.batch_sfa(sinusoid_mixture.x, 3, whitening_dim=8)
    y = (sinusoid_mixture.x - mean) @ weight.T  # (T, I) @ (I, 3) -> (T, 3)
    corr = torch.corrcoef(torch.cat([y, sinusoid_mixture.sources[:, :3]], 1).T)[:3, 3:]
    assert (corr.diagonal().abs() >= 0.99).all(), f"|corr| with sources:\n{corr}"
    # Unit variance and decorrelated (population covariance, exactly by construction).
    covariance = torch.cov(y.T, correction=0)
    torch.testing.assert_close(covariance, torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-8)
    # Slowness ordered and at its closed form: 2 (1 - cos w) for a unit-variance
    # sinusoid, plus 2 sigma^2 |w|^2 from the white input noise (sigma = 0.02).
    slowness = y.diff(dim=0).square().mean(0)
    assert (slowness[1:] > slowness[:-1]).all()
    expected = sinusoid_mixture.slowness[:3] + 2 * 0.02**2 * weight.square().sum(1)
    torch.testing.assert_close(slowness, expected, rtol=0.02, atol=0)


def test_batch_sfa_is_init_drops_the_jump(make_mixture) -> None:
    data = make_mixture(4000, 10, seed=3)
    x = data.x.clone()
    x[2000:] += 100.0  # a teleport: a huge offset between two episodes
    is_init = torch.zeros(len(x), dtype=torch.bool)
    is_init[2000] = True
    diffs = reference.temporal_differences(x, is_init)
    assert diffs.shape == (len(x) - 2, 10)
    torch.testing.assert_close(diffs[1999], x[2001] - x[2000])  # row 1999 skips the jump
    weight, mean = reference.batch_sfa(x, 1, whitening_dim=8, is_init=is_init)
    y = (x - mean) @ weight.T
    # The slowest feature is then the jump itself (the episode indicator), not a source.
    step = (torch.arange(len(x)) >= 2000).double()[:, None]
    assert reference.subspace_similarity(y, step)[0] > 0.99


def test_batch_references_reject_bad_input() -> None:
    with pytest.raises(ValueError, match=r"floating \(T, I\) tensor"):
        reference.pca(torch.zeros(5, 3, dtype=torch.long), 2)
    with pytest.raises(ValueError, match="at least 2 samples"):
        reference.batch_sfa(torch.zeros(1, 3), 1, 1)
    with pytest.raises(ValueError, match=r"is_init must have shape \(6,\)"):
        reference.batch_sfa(torch.randn(6, 3), 1, 2, is_init=torch.zeros(5, dtype=torch.bool))


# --- exact, rank-deficient inputs (issue 23) ------------------------------------------
def _exact_toy(dtype: torch.dtype, steps: int = 3_000) -> tuple[torch.Tensor, torch.Tensor]:
    """Three sines (slowest first) mixed exactly into 10 channels, one of them constant:
    rank 3, no noise. Returns ``(x (T, 10), sources (T, 3))``."""
    g = torch.Generator().manual_seed(7)
    t = torch.arange(steps, dtype=torch.float64)
    sources = torch.stack([torch.sin(t * w) for w in (0.004, 0.03, 0.2)], 1)
    mixing = torch.randn(3, 10, generator=g, dtype=torch.float64)
    mixing[:, 4] = 0.0  # a constant channel (a wall, a background pixel)
    x = sources @ mixing + torch.randn(10, generator=g, dtype=torch.float64)
    return x.to(dtype), sources


def _corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return abs(float(torch.corrcoef(torch.stack([a.double(), b.double()]))[0, 1]))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_pca_makes_up_no_direction_beyond_the_rank(dtype) -> None:
    x, _ = _exact_toy(dtype)
    components, eigenvalues, _ = reference.pca(x, 6)
    assert bool((eigenvalues[:3] > 0).all()) and eigenvalues[3:].tolist() == [0.0] * 3
    assert components[3:].abs().max() == 0  # zero rows, not arbitrary directions
    gram = components[:3].double() @ components[:3].double().T
    torch.testing.assert_close(gram, torch.eye(3, dtype=torch.float64), atol=1e-5, rtol=0)
    # the three directions are those of the full-rank answer
    _, values, _ = reference.pca(x, 3)
    torch.testing.assert_close(eigenvalues[:3], values)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("whitening_dim", range(3, 11))
def test_batch_sfa_whitens_only_the_directions_the_data_has(dtype, whitening_dim) -> None:
    # Without rank handling (the earlier reference) the slowest feature's |corr| with the
    # slowest source was 0.26 at K = 5 and 0.53 at K = 10: the whitening divided
    # directions of rounding-level variance up to unit variance, and they came out
    # "slowest". Now K > 3 gives the features of K = 3 and zero rows for the rest.
    x, sources = _exact_toy(dtype)
    weight, mean = reference.batch_sfa(x, 5, whitening_dim)
    y = (x - mean) @ weight.T
    assert bool(torch.isfinite(y).all())
    for j in range(3):
        assert _corr(y[:, j], sources[:, j]) >= 0.99, (j, _corr(y[:, j], sources[:, j]))
    torch.testing.assert_close(y[:, :3].double().var(0, correction=0),
                               torch.ones(3, dtype=torch.float64), rtol=1e-4, atol=0)  # fmt: skip
    assert weight[3:].abs().max() == 0  # features beyond the rank: zero
    at_rank, _ = reference.batch_sfa(x, 5, 3)
    signs = torch.sign((weight[:3] * at_rank[:3]).sum(1, keepdim=True))
    scale = float(at_rank.abs().max())
    torch.testing.assert_close(weight[:3] * signs / scale, at_rank[:3] / scale,
                               rtol=0, atol=1e-3 if dtype == torch.float32 else 1e-9)  # fmt: skip


def test_batch_sfa_on_full_rank_data_is_unchanged_by_the_rank_rule(sinusoid_mixture) -> None:
    # The computation without any rank rule, written out: noisy data have every
    # direction, so nothing is dropped and the features are those of plain batch SFA.
    x = sinusoid_mixture.x
    weight, _ = reference.batch_sfa(x, 3, whitening_dim=8)
    centred = x - x.mean(0)
    values, vectors = torch.linalg.eigh(centred.T @ centred / len(x))
    whitening = (vectors[:, -8:] / values[-8:].sqrt()).T  # (8, I)
    dz = reference.temporal_differences(x) @ whitening.T
    slow = torch.linalg.eigh(dz.T @ dz / len(dz))[1][:, :3].T @ whitening
    signs = torch.sign((weight * slow).sum(1, keepdim=True))
    torch.testing.assert_close(weight * signs, slow, rtol=1e-8, atol=1e-10)


def test_subspace_similarity_counts_no_direction_for_constant_features() -> None:
    # A QR of columns without variance invents unit directions and scores them as shared
    # (random 5 columns: 0.55 / 0.22 / 0.14; with 30 zero columns added: 0.997 / 0.95 /
    # 0.52). Such columns add nothing and their correlations are 0.
    g = torch.Generator().manual_seed(0)
    a = torch.randn(60, 5, generator=g, dtype=torch.float64)
    b = torch.randn(60, 3, generator=g, dtype=torch.float64)
    plain = reference.subspace_similarity(a, b)
    padded = reference.subspace_similarity(torch.cat([a, torch.zeros(60, 30, dtype=a.dtype)], 1), b)
    torch.testing.assert_close(padded, plain, rtol=0, atol=1e-12)
    constant = torch.cat([b[:, :2], torch.full((60, 1), 3.0, dtype=b.dtype)], 1)
    cc = reference.subspace_similarity(a, constant)
    assert cc.shape == (3,) and float(cc[2]) == 0.0
    torch.testing.assert_close(
        cc[:2], reference.subspace_similarity(a, b[:, :2]), rtol=0, atol=1e-12
    )
