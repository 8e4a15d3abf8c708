"""IncSFA against closed-form sinusoid sources and batch SFA, plus its stream semantics."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from torch_incsfa import CIMCA, Amnesia, IncSFA, cimca_update, reference

N_FEATURES = 3


CLOSE = "close-slow-frequencies"
SEPARATED = "separated-frequencies"
FREQUENCIES = {
    CLOSE: (0.03, 0.07, 0.13, 0.9, 1.3, 1.7, 2.1, 2.6),
    SEPARATED: (0.05, 0.15, 0.3, 0.9, 1.3, 1.7, 2.1, 2.6),
}
SEEDS = range(10)
# rule -> the layer's keyword arguments: the defaults, and the paper's rule with the
# amnesic averages of CCIPCA (Weng et al.) at a rate that converges in 20,000 samples
# where the slow frequencies are well separated (lr * gap * T = 0.02 * 0.02 * 20,000 = 8
# e-folds for the slowest pair).
RULES = {"eigen": {}, "cimca": {"rule": CIMCA(lr=0.02), "amnesia": Amnesia()}}


def _per_feature_claim(rule: str, scenario: str) -> bool:
    """Whether each feature matches its own source (not only the span) in this setting.

    Measured on seeds 0-9: the eigen rule matches every source to |corr| >= 0.999
    everywhere. CIMCA separates the three slowest sources when their frequencies are
    well apart (>= 0.997), but not the close ones (0.03, 0.07, 0.13): there its
    smallest |corr| is 0.22-0.997 over the seeds (CIMCA converges at about lr x gap per
    step), although the span is right on every seed (>= 0.9999).
    """
    return rule == "eigen" or scenario == SEPARATED


@pytest.fixture(
    scope="module",
    params=[(r, s, seed) for r in RULES for s in FREQUENCIES for seed in SEEDS],
    ids=lambda p: f"{p[0]}-{p[1]}-seed{p[2]}",
)
def benchmark(request, make_mixture) -> tuple[str, str, Any, IncSFA]:
    """``IncSFA(24, 3, whitening_dim=8)`` after 20,000 samples of 8 sinusoid sources
    mixed into 24 inputs, in one call, for both rules, both frequency sets and 10 seeds
    (the data and the layer's random start)."""
    rule, scenario, seed = request.param
    data = make_mixture(20_000, 24, frequencies=FREQUENCIES[scenario], seed=seed)
    torch.manual_seed(seed)
    sfa = IncSFA(24, N_FEATURES, whitening_dim=8, **RULES[rule])
    sfa(data.x.float())
    return rule, scenario, data, sfa.eval()


@pytest.fixture(scope="module")
def features(benchmark) -> Tensor:
    """(T, 3) eval-mode outputs on the training stream, float64."""
    *_, data, sfa = benchmark
    return sfa(data.x.float()).double()


def _correlations(a: Tensor, b: Tensor) -> Tensor:
    """(p, q) Pearson correlations between the columns of ``a`` and ``b``."""
    full = torch.corrcoef(torch.cat([a, b], dim=1).T)
    return full[: a.shape[1], a.shape[1] :]


# --- convergence on the sinusoid mixtures ---------------------------------------------
def test_features_match_slowest_sources_in_order(benchmark, features) -> None:
    rule, scenario, data, sfa = benchmark
    assert sfa.n_derivatives == len(data.x) - 1
    if not _per_feature_claim(rule, scenario):
        pytest.skip("not claimed: CIMCA on close frequencies (see _per_feature_claim)")
    corr = _correlations(features, data.sources[:, :N_FEATURES]).abs()
    assert (corr.diagonal() >= 0.98).all(), f"|corr| with sources:\n{corr}"


def test_span_matches_slowest_sources(benchmark, features) -> None:
    # Rotation-invariant: the three features span the three slowest sources.
    *_, data, _ = benchmark
    canonical = reference.subspace_similarity(features, data.sources[:, :N_FEATURES])
    assert (canonical >= 0.99).all(), f"canonical correlations {canonical.tolist()}"


def test_directions_match_batch_sfa(benchmark, cosines) -> None:
    rule, scenario, data, sfa = benchmark
    if not _per_feature_claim(rule, scenario):
        pytest.skip("not claimed: CIMCA on close frequencies (see _per_feature_claim)")
    weight, _ = reference.batch_sfa(data.x, N_FEATURES, whitening_dim=8)
    cos = cosines(sfa.weight, weight)
    assert (cos >= 0.98).all(), f"direction cosines with batch SFA {cos.tolist()}"


def test_features_have_unit_variance(features) -> None:
    std = features.std(0)
    assert ((std - 1).abs() <= 0.1).all(), f"std {std.tolist()}"


def test_slowness_matches_the_closed_form(benchmark, features) -> None:
    rule, scenario, data, sfa = benchmark
    if not _per_feature_claim(rule, scenario):
        pytest.skip("not claimed: CIMCA on close frequencies (see _per_feature_claim)")
    # The eval features' mean squared difference is the closed form 2 (1 - cos w) plus
    # 2 sigma^2 |weight_i|^2 from the input noise.
    measured = features.diff(dim=0).square().mean(0)
    closed_form = data.slowness[:N_FEATURES] + 2 * 0.02**2 * sfa.weight.double().square().sum(1)
    torch.testing.assert_close(measured, closed_form, rtol=0.1, atol=0)


def test_slowness_estimate(benchmark, features) -> None:
    rule, _, _, sfa = benchmark
    slowness = sfa.slowness.double()
    measured = features.diff(dim=0).square().mean(0)
    assert (slowness > 0).all()
    if rule == "eigen":
        # The generalised eigenvalues of the running statistics: ordered, and the
        # measured slowness of the final features (even the slowest, 2(1 - cos 0.03) =
        # 0.0009, within 3% on seeds 0-9).
        assert (slowness[1:] > slowness[:-1]).all(), f"slowness {slowness.tolist()}"
        ratio = slowness / measured
        assert ((ratio > 0.95) & (ratio < 1.05)).all(), f"estimate / measured {ratio.tolist()}"


def test_features_are_white(benchmark, features) -> None:
    rule, *_ = benchmark
    deviation = torch.cov(features.T) - torch.eye(N_FEATURES, dtype=torch.float64)
    tolerance = 0.02 if rule == "eigen" else 0.1
    assert deviation.abs().max() <= tolerance, f"feature covariance - I:\n{deviation}"


def test_whitening_stage_is_nearly_white(benchmark) -> None:
    # CCIPCA's own estimates (no Rayleigh-Ritz inside IncSFA) with CIMCA's
    # re-orthonormalisation every K samples: white up to the rotation of its vectors
    # between the close eigenvalues 8.9 and 8.6 (0.108 on seed 6). The eigen rule does
    # not use them (its statistics hold the metric) and re-orthonormalises every 4 K.
    rule, _, data, sfa = benchmark
    if rule != "cimca":
        pytest.skip("the eigen rule does not whiten with CCIPCA's estimates")
    z = (data.x.float() - sfa.mean) @ sfa.whitening.whitening_matrix().T
    deviation = torch.cov(z.double().T) - torch.eye(8, dtype=torch.float64)
    assert deviation.abs().max() <= 0.15, f"whitened covariance - I:\n{deviation}"


def test_gamma_exceeds_derivative_spectrum(benchmark) -> None:
    # gamma must exceed the largest eigenvalue of E[dz dz^T]; measure it in batch.
    rule, _, data, sfa = benchmark
    if rule != "cimca":
        assert sfa.current_gamma is None  # the eigen rule has no gamma
        return
    s = sfa.whitening.whitening_matrix().double()
    dz = data.x.diff(dim=0) @ s.T  # (T-1, I) @ (I, K) -> (T-1, K)
    largest = torch.linalg.eigvalsh(dz.T @ dz / len(dz))[-1]
    gamma = sfa.current_gamma.double()
    assert gamma > largest
    torch.testing.assert_close(gamma / sfa.gamma_margin, largest, rtol=0.1, atol=0)


def test_eval_is_the_affine_map(benchmark) -> None:
    *_, data, sfa = benchmark
    x = data.x[:50].float()
    expected = (x - sfa.mean) @ sfa.weight.T
    torch.testing.assert_close(sfa(x), expected, rtol=0, atol=0)


# --- the pure CIMCA rule ---------------------------------------------------------------
def _cimca_formula(w: np.ndarray, dz: np.ndarray, lr: np.ndarray, gamma: float) -> np.ndarray:
    """The algorithm notes' step 6, written out with numpy (sum over updated j < i)."""
    new = np.empty_like(w)
    for i in range(len(w)):
        lateral = sum(((new[j] @ w[i]) * new[j] for j in range(i)), np.zeros_like(w[i]))
        step = (1 - lr[i]) * w[i] - lr[i] * ((dz @ w[i]) * dz + gamma * lateral)
        new[i] = step / np.linalg.norm(step)
    return new


def test_cimca_update_matches_formula() -> None:
    g = torch.Generator().manual_seed(0)
    w = torch.linalg.qr(torch.randn(5, 3, generator=g, dtype=torch.float64))[0].T  # (3, 5)
    dz = torch.randn(5, generator=g, dtype=torch.float64)
    lr = torch.tensor([0.1, 0.05, 0.02], dtype=torch.float64)
    before = w.clone()
    new = cimca_update(w, dz, lr, torch.tensor(3.0, dtype=torch.float64))
    expected = _cimca_formula(w.numpy(), dz.numpy(), lr.numpy(), 3.0)
    np.testing.assert_allclose(new.numpy(), expected, rtol=1e-12, atol=1e-12)
    assert torch.equal(w, before)  # pure


def test_cimca_converges_to_minor_components_of_eigh() -> None:
    g = torch.Generator().manual_seed(1)
    spectrum = torch.tensor([0.05, 0.3, 1.0, 2.0, 3.0], dtype=torch.float64)
    rotation = torch.linalg.qr(torch.randn(5, 5, generator=g, dtype=torch.float64))[0]
    covariance = rotation @ torch.diag(spectrum) @ rotation.T
    _, vectors = torch.linalg.eigh(covariance)  # ascending: minor components first
    samples = torch.randn(12_000, 5, generator=g, dtype=torch.float64) * spectrum.sqrt()
    samples = samples @ rotation.T  # (T, 5) ~ N(0, covariance)
    w = torch.linalg.qr(torch.randn(5, 3, generator=g, dtype=torch.float64))[0].T
    # eta * (smallest gap) * T = 0.003 * 0.25 * 12,000 = 9 e-folds for the slowest one.
    lr = torch.full((3,), 0.003, dtype=torch.float64)
    gamma = torch.tensor(4.0, dtype=torch.float64)  # > largest eigenvalue 3
    for dz in samples:
        w = cimca_update(w, dz, lr, gamma)
    cos = (w @ vectors[:, :3]).diagonal().abs()
    assert (cos >= 0.99).all(), f"cosines with the 3 minor eigenvectors {cos.tolist()}"
    torch.testing.assert_close(w.norm(dim=1), torch.ones(3, dtype=torch.float64))


# --- stream semantics ------------------------------------------------------------------
@pytest.fixture(params=sorted(RULES))
def rule(request) -> str:
    return request.param


def _make(rule: str, gamma: float | None = None, **kwargs) -> IncSFA:
    """``RULES[rule]``'s layer; ``gamma``: a fixed gamma for the CIMCA rule."""
    torch.manual_seed(0)  # same random start of the slow features every time
    if rule == "cimca":
        kwargs = {**RULES["cimca"], "rule": CIMCA(lr=0.02, gamma=gamma), **kwargs}
    return IncSFA(6, 2, whitening_dim=4, **kwargs)


@pytest.mark.parametrize("extra", [{}, {"mca_start": 150}, {"mca_start": 150, "gamma": 4.0}])
def test_chunk_invariance(small_stream, rule, extra, assert_states_close, random_chunks) -> None:
    if "gamma" in extra and rule != "cimca":
        pytest.skip("gamma belongs to rule='cimca'")
    x = small_stream
    is_init = torch.zeros(len(x), dtype=torch.bool)
    is_init[[0, 137, 250]] = True  # episode starts, some inside chunks
    whole_layer, chunk_layer, single_layer = (_make(rule, **extra) for _ in range(3))
    whole = whole_layer(x, is_init)
    chunked = torch.cat(
        [chunk_layer(x[a:b], is_init[a:b]) for a, b in random_chunks(len(x), seed=1)]
    )
    single = torch.stack([single_layer(x[t], is_init[t : t + 1]) for t in range(len(x))])
    for layer, y in [(chunk_layer, chunked), (single_layer, single)]:
        assert_states_close(whole_layer, layer)
        torch.testing.assert_close(y, whole, rtol=1e-6, atol=1e-6)
    assert whole_layer.n_derivatives == len(x) - 3
    # and the features did learn: the weights moved from their random start
    start = _make(rule, **extra).mca_weights
    assert not torch.allclose(whole_layer.mca_weights, start, atol=1e-3)


def test_update_in_eval_mode_equals_training_forward(
    small_stream, rule, assert_states_close
) -> None:
    trained, updated = _make(rule), _make(rule).eval()
    trained(small_stream)
    updated.update(small_stream)
    assert not updated.training
    assert_states_close(trained, updated, rtol=0, atol=0)


@pytest.fixture(scope="module")
def jump_segments(make_mixture) -> tuple[Tensor, Tensor]:
    """Two segments of a slow signal, the second shifted by a large offset (50 in every
    input, against a signal spread of a few units)."""
    x = make_mixture(1600, 6, frequencies=(0.02, 0.1, 0.7, 1.9), noise=0.1, seed=1).x.float()
    return x[:1200], x[1200:] + 50.0


def test_is_init_equals_reset_stream(jump_segments, rule, assert_states_close) -> None:
    first, second = jump_segments
    marked = _make(rule)
    is_init = torch.zeros(len(first) + len(second), dtype=torch.bool)
    is_init[len(first)] = True
    y_marked = marked(torch.cat([first, second]), is_init)

    reset = _make(rule)
    y_first = reset(first)
    reset.reset_stream()
    y_reset = torch.cat([y_first, reset(second)])
    assert_states_close(marked, reset)
    torch.testing.assert_close(y_marked, y_reset, rtol=1e-6, atol=1e-6)
    assert marked.n_derivatives == len(first) + len(second) - 2  # no derivative across the jump

    # reset_stream() then forward == forward with is_init[0] = True
    flagged = _make(rule)
    flagged(first)
    starts = torch.zeros(len(second), dtype=torch.bool)
    starts[0] = True
    y_flagged = flagged(second, starts)
    assert_states_close(flagged, reset)
    torch.testing.assert_close(y_flagged, y_reset[len(first) :], rtol=1e-6, atol=1e-6)


def test_without_is_init_the_jump_is_learned(jump_segments, rule) -> None:
    first, second = jump_segments
    x = torch.cat([first, second])
    is_init = torch.zeros(len(x), dtype=torch.bool)
    is_init[len(first)] = True
    marked, unmarked = _make(rule), _make(rule)
    marked(x, is_init)
    unmarked(x)
    assert unmarked.n_derivatives == marked.n_derivatives + 1
    if rule == "cimca":
        # The one derivative across the jump still dominates the gamma estimate 400
        # samples later, and it moved the slow features (the rate cap limits, but cannot
        # undo, that).
        jump_eigenvalue = unmarked.derivative_pca.eigenvalues[0]
        assert jump_eigenvalue > 1.5 * marked.derivative_pca.eigenvalues[0]
    else:
        # It stays in the plain average of the derivative covariance: |d|^2 is about
        # 50^2 x 6 = 15,000, one of 1,599 derivatives, so the largest eigenvalue grows by
        # about 9 (measured 35.2 -> 45.1).
        largest = torch.linalg.eigvalsh(unmarked.derivative_covariance)[-1]
        assert largest > torch.linalg.eigvalsh(marked.derivative_covariance)[-1] + 5
    assert (unmarked.mca_weights - marked.mca_weights).abs().max() > 0.1


def test_training_output_uses_the_state_after_each_sample(small_stream, rule) -> None:
    sfa = _make(rule)
    y = sfa(small_stream[:120])
    sfa.eval()
    torch.testing.assert_close(y[-1], sfa(small_stream[119]), rtol=1e-5, atol=1e-6)


def test_mca_start_delays_the_slow_features(small_stream, rule) -> None:
    sfa = _make(rule, mca_start=100)
    start = sfa.mca_weights.clone()
    sfa(small_stream[:100])
    assert torch.equal(sfa.mca_weights, start)
    assert sfa.whitening.n_samples == 100 and sfa.n_derivatives == 99
    # cimca steps at every sample, eigen solves at the next re-orthonormalisation (every
    # 16 whitening_dim = 64 samples: at sample 128).
    every = sfa.whitening.orthonormalize_every
    solve = every * (100 // every + 1)
    sfa(small_stream[100 : solve - 1])
    assert torch.equal(sfa.mca_weights, start) == (rule == "eigen")
    sfa(small_stream[solve - 1 : solve])
    assert not torch.equal(sfa.mca_weights, start)


def test_fixed_gamma(small_stream) -> None:
    sfa = _make("cimca", gamma=3.5)
    sfa(small_stream[:50])
    assert sfa.current_gamma.item() == 3.5
    assert sfa.current_gamma.dtype == torch.float32


def test_bad_rules_are_refused() -> None:
    # (The deprecated knob arguments under the eigen rule: test_deprecated_arguments.)
    with pytest.raises(ValueError, match="rule must be one of"):
        IncSFA(6, 2, whitening_dim=4, rule="oja")
    with pytest.raises(ValueError, match="needs orthonormalize_every"):
        IncSFA(6, 2, whitening_dim=4, orthonormalize_every=None)


def test_reset_running_stats(small_stream, rule) -> None:
    sfa = _make(rule)
    sfa(small_stream[:100])
    vectors = sfa.whitening.vectors
    sfa.reset_running_stats()
    assert sfa.whitening.vectors is vectors  # in place: references stay valid
    assert int(sfa.whitening.n_samples) == 0 and int(sfa.n_derivatives) == 0
    assert not bool(sfa.has_previous)
    assert torch.count_nonzero(sfa.whitening.vectors) == 0
    assert torch.count_nonzero(sfa.running_slowness) == 0
    for name in ("frame", "frame_covariance", "frame_count"):
        assert torch.count_nonzero(getattr(sfa.whitening, name)) == 0
    assert torch.count_nonzero(sfa.derivative_covariance) == 0
    assert int(sfa.derivative_count) == 0
    gram = sfa.mca_weights @ sfa.mca_weights.T
    torch.testing.assert_close(gram, torch.eye(2), rtol=0, atol=1e-6)


# --- exact, rank-deficient inputs (issue 23) ------------------------------------------
@pytest.mark.parametrize("backend", ["native", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_eigen_rule_learns_exact_rank_deficient_data_at_every_whitening_dim(
    backend, dtype, learn_with
) -> None:
    # Three sines mixed exactly into 10 channels, one constant (rank 3). Before the
    # solve stayed in the span of the frame covariance the slowest feature's |corr| with
    # the slowest source was 0.20-0.33 at whitening_dim = 5 and 0.65 at 10 (issue 23).
    from test_reference import _corr, _exact_toy

    if backend == "native":
        from torch_incsfa import _native

        if not _native.is_available():
            pytest.skip("native kernels not available")
    x, sources = _exact_toy(dtype)
    at_rank = None
    for k in range(3, 11):
        torch.manual_seed(0)
        sfa = IncSFA(10, 2, whitening_dim=k, dtype=dtype)
        learn_with(backend, sfa, x)
        sfa.eval()
        y = sfa(x)
        assert bool(torch.isfinite(y).all()) and float(y.abs().max()) < 10.0
        for j in range(2):
            assert _corr(y[:, j], sources[:, j]) >= 0.99, (k, j, _corr(y[:, j], sources[:, j]))
        if at_rank is None:
            at_rank = y
        else:  # whitening_dim above the rank: the features of whitening_dim = rank, up
            # to the learner's own spread (measured: |corr| >= 0.99995, scale within 3e-2)
            for j in range(2):
                assert _corr(y[:, j], at_rank[:, j]) >= 0.9999, (k, j)


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_solve_now_gives_batch_sfa_of_every_sample_seen(backend, one_hot_walk_sfa) -> None:
    # The eigen rule solves at re-orthonormalisations (every 16 K = 1,376 samples here,
    # the last at 2,752 of 3,000), so the features lag; solve_() re-orthonormalises and
    # solves from the statistics of all samples, which on exact data are batch SFA's
    # (measured: |corr| 0.95-0.98 before, 1.0 to 10 digits after).
    sfa, x, starts = one_hot_walk_sfa(backend, 3000, torch.float64)
    weight, mean = reference.batch_sfa(x, 3, sfa.whitening_dim, starts)
    batch = (x - mean) @ weight.T

    def agreement() -> torch.Tensor:
        ours = (x - sfa.mean) @ sfa.weight.T
        return torch.stack([torch.corrcoef(torch.stack([ours[:, i], batch[:, i]]))[0, 1].abs()
                            for i in range(3)])  # fmt: skip

    assert float(agreement().min()) < 0.99  # the lag
    assert sfa.solve_() is sfa
    assert float(agreement().min()) > 1 - 1e-9


def test_solve_now_is_for_the_eigen_rule() -> None:
    fresh = IncSFA(4, 2, whitening_dim=3)
    before = {k: v.clone() for k, v in fresh.state_dict().items()}
    fresh.solve_()  # nothing to solve yet: nothing changes
    assert all(torch.equal(v, before[k]) for k, v in fresh.state_dict().items())
    with pytest.raises(ValueError, match="rule='cimca' keeps no subspace statistics"):
        IncSFA(4, 2, whitening_dim=3, rule=CIMCA()).solve_()


def _sprite_entering_noise(seed: int, n: int = 130, onset: int = 112) -> tuple[Tensor, Tensor]:
    """``(n, 1000)`` pixel noise (sigma 0.05) with an 8-pixel sprite that appears at
    ``onset``, 16 samples before the frame of a ``whitening_dim=4`` layer moves (at a
    frame count of 128), and its unit direction."""
    g = torch.Generator().manual_seed(seed)
    x = 0.05 * torch.randn(n, 1000, generator=g)
    sprite = torch.zeros(1000)
    sprite[:8] = 1.0
    brightness = torch.zeros(n)
    brightness[onset:] = 1 + torch.sin(0.05 * torch.arange(n - onset, dtype=torch.float32))
    return x + brightness[:, None] * sprite, sprite / sprite.norm()


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_a_direction_that_enters_between_frames_is_held_at_its_variance(
    backend, learn_with
) -> None:
    # Seeds 15 and 17 of the room's online hierarchy stopped at 190-200 samples: a field's
    # CCIPCA vectors had swung to the agent between two moves of the frame, the carried
    # statistics held 5e-5 of the variance along it (CCIPCA measured 11), and whitening
    # by that scaled the field's outputs to thousands. subspace.rescale_unrecorded fills
    # the unrecorded part from CCIPCA's estimate; without it the frame here holds 0.2-0.3
    # of the sprite's variance (measured), with it 0.9-1.0.
    if backend == "native":
        from torch_incsfa import _native

        if not _native.is_available():
            pytest.skip("native kernels not available")
    for seed in range(4):
        x, sprite = _sprite_entering_noise(seed)
        torch.manual_seed(seed)
        sfa = IncSFA(1000, 2, whitening_dim=4)
        learn_with(backend, sfa, x)
        frame = sfa.whitening.frame.double() @ sprite.double()  # the sprite in the frame
        held = float(frame @ sfa.whitening.frame_covariance @ frame / (frame @ frame))
        true = float(((x - x.mean(0)).double() @ sprite.double()).var(unbiased=False))
        assert 0.85 < held / true < 1.1, (seed, held / true)


def _scaled_one_hot_walk() -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``(exact, starts, scale, batch)``: the one-hot codes (float64) of a 3,000-step
    GridMaze-17 walk with every other cell's code 1,000 times larger, its episode starts,
    the per-cell scale and batch SFA's first 3 features on it."""
    from experiments.envs.gridworld import load_layout, observe, random_walk

    layout = load_layout("GridMaze-17")
    cells, starts = random_walk(layout, 3000, generator=torch.Generator().manual_seed(0))
    scale = torch.where(torch.arange(layout.n_cells) % 2 == 0, 1000.0, 1.0).double()
    exact = observe(layout, cells, "onehot", dtype=torch.float64) * scale
    weight, mean = reference.batch_sfa(exact, 3, layout.n_cells - 1, starts)
    return exact, starts, scale, (exact - mean) @ weight.T


def _agreements(sfa: IncSFA, exact: Tensor, batch: Tensor) -> list[float]:
    """|corr| of each of ``sfa``'s 3 features on ``exact`` with batch SFA's."""
    ours = ((exact.to(sfa.mean.dtype) - sfa.mean) @ sfa.weight.T).double()
    return [float(torch.corrcoef(torch.stack([ours[:, i], batch[:, i]]))[0, 1].abs())
            for i in range(3)]  # fmt: skip


def test_float32_solve_keeps_the_small_directions_exact_data_has() -> None:
    # One-hot codes of a GridMaze-17 walk with every other cell's code 1,000 times larger:
    # an invertible map of the one-hot code, so batch SFA's features are the same, but
    # the small cells' directions have variance 4e-8 to 1e-6 of the largest. A float32
    # layer holding a float64 layer's statistics (its moments stay float64) solves as
    # the float64 one does. With the float32 moments' rank tolerance (largest * K * eps32
    # = 1e-5 of it) the solve dropped the small directions: agreement 0.25 / 0.13 / 0.13.
    # They are the data's, far above its rounding (K eps32^2 E|x|^2, 1e-10 of it here).
    exact, starts, _, batch = _scaled_one_hot_walk()
    n_cells = exact.shape[1]
    torch.manual_seed(0)
    f64 = IncSFA(n_cells, 3, whitening_dim=n_cells - 1, dtype=torch.float64)
    f64(exact, is_init=starts)
    f32 = IncSFA(n_cells, 3, whitening_dim=n_cells - 1)
    f32.load_state_dict(f64.state_dict())
    assert f32.whitening.frame_covariance.dtype == torch.float64
    f32.solve_()
    agreements = _agreements(f32, exact, batch)
    assert min(agreements) > 0.9999, agreements


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_float32_layer_learns_badly_scaled_exact_data_as_batch_sfa(backend, learn_with) -> None:
    # The stream of the test above, learned by a float32 layer itself. Between two
    # re-orthonormalisations the small cells' components swing into the span of the large
    # ones (new fractions 1e-7 to 1e-4); Gram-Schmidt made their frame rows from float32
    # rounding, up to 0.99 of a frame row lay in the direction no centred sample has (the
    # codes' affine constraint) and a direction of the data was missing: agreement
    # 0.88 / 0.68 / 0.72 (native) with the frame covariance's smallest eigenvalue 1/70 of
    # the truth. subspace.keep_shown_directions puts the old frame's row in their place.
    if backend == "native":
        from torch_incsfa import _native

        if not _native.is_available():
            pytest.skip("native kernels not available")
    exact, starts, scale, batch = _scaled_one_hot_walk()
    n_cells = exact.shape[1]
    torch.manual_seed(0)
    sfa = IncSFA(n_cells, 3, whitening_dim=n_cells - 1)
    learn_with(backend, sfa, exact.float(), is_init=starts)
    frame = sfa.whitening.frame.double()
    centred = exact - exact.mean(0)
    codes = 1 / scale  # every centred code is orthogonal to it (the codes sum to 1 in it)
    assert float(centred.abs().max()) > 0 and float((centred @ codes).abs().max()) < 1e-9
    outside = float((frame @ (codes / codes.norm())).norm())
    assert outside < 0.1, outside  # 0.87 (torch) and 0.82 (native) before
    held = torch.linalg.eigvalsh(sfa.whitening.frame_covariance)
    true = torch.linalg.eigvalsh(frame @ torch.cov(exact.T, correction=0) @ frame.T)
    assert float(held[0] / true[0]) > 0.9, float(held[0] / true[0])  # 0.03 / 0.02 before
    sfa.solve_()
    agreements = _agreements(sfa, exact, batch)
    assert min(agreements) > 0.999, agreements
