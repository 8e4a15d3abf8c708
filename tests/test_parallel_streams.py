"""B parallel streams, ``forward((B, T, I), is_init=(B, T))``: the averaged update rules,
their reduction to the single-stream layer at B = 1, the native loop against them, and
the stream bookkeeping (episode starts per stream, checkpoints, eval mode)."""

from __future__ import annotations

import pytest
import torch
from torch import Tensor

from torch_incsfa import (
    CIMCA,
    IncSFA,
    _native,
    backends,
    ccipca_batch_update,
    ccipca_update,
    cimca_batch_update,
    cimca_update,
)
from torch_incsfa.amnesic import Amnesia

IN, STREAMS, STEPS = 10, 4, 150
AMNESIA = Amnesia(n1=5.0, n2=30.0, c=2.0, r=40.0)

needs_native = pytest.mark.skipif(
    not _native.is_available(), reason="the native kernels could not be built here"
)


def _streams(dtype: torch.dtype = torch.float64, streams: int = STREAMS, seed: int = 0) -> Tensor:
    """(B, T, I): B independent random-walk mixtures sharing one mixing matrix."""
    g = torch.Generator().manual_seed(seed)
    mixing = torch.randn(5, IN, generator=g, dtype=torch.float64)
    sources = torch.randn(streams, STEPS, 5, generator=g, dtype=torch.float64).cumsum(1) * 0.3
    noise = 0.2 * torch.randn(streams, STEPS, IN, generator=g, dtype=torch.float64)
    x = 1.0 + sources @ mixing + noise
    x[:, 30:45] *= 20.0  # a young whitening meets large derivatives: the rate cap binds
    return x.to(dtype)


def _starts(streams: int = STREAMS) -> Tensor:
    flags = torch.zeros(streams, STEPS, dtype=torch.bool)
    flags[0, 0] = flags[-1, 100] = True
    if streams > 2:
        flags[1, 40] = flags[2, 41] = True
    return flags


RATE = CIMCA(lr=0.05)
RULES = {"eigen": {}, "cimca": {"rule": RATE}}


def _make(dtype: torch.dtype = torch.float64, **kwargs) -> IncSFA:
    """The layer of these tests. Which implementation it learns with is the setting of
    ``backends.native`` when it learns: tests parametrised by ``backend`` learn inside
    ``backends.native.using(backend)``."""
    torch.manual_seed(0)
    kwargs = {"whitening_dim": 5, "amnesia": AMNESIA, **kwargs}
    return IncSFA(IN, 3, dtype=dtype, **kwargs)


def _assert_states_close(a, b, rtol: float, atol: float) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert sa[key].shape == sb[key].shape, key
        if sa[key].is_floating_point():
            torch.testing.assert_close(sa[key], sb[key], rtol=rtol, atol=atol, msg=key)
        else:
            assert torch.equal(sa[key], sb[key]), key


# --- the pure batch rules ---------------------------------------------------------------
@pytest.mark.parametrize("count", [0, 3, 400])
def test_ccipca_batch_update_of_one_sample_is_ccipca_update(count) -> None:
    g = torch.Generator().manual_seed(count)
    vectors = torch.randn(4, 9, generator=g, dtype=torch.float64)
    counts = torch.full((4,), count, dtype=torch.long)
    if count == 0:
        vectors.zero_()
    sample = torch.randn(9, generator=g, dtype=torch.float64)
    expected = ccipca_update(vectors, counts, sample, AMNESIA)
    got = ccipca_batch_update(vectors, counts, sample[None], AMNESIA)
    torch.testing.assert_close(got[0], expected[0], rtol=1e-13, atol=1e-13)
    assert torch.equal(got[1], expected[1])


def test_ccipca_batch_update_averages_the_increments() -> None:
    # One component: v' = w_old v + w_new mean_b (u_b . v / |v|) u_b, by hand.
    g = torch.Generator().manual_seed(1)
    v = torch.randn(1, 6, generator=g, dtype=torch.float64)
    samples = torch.randn(5, 6, generator=g, dtype=torch.float64)
    counts = torch.tensor([9])
    new, new_counts = ccipca_batch_update(v, counts, samples, Amnesia(n1=100, n2=200))
    w_old, w_new = 9 / 10, 1 / 10
    expected = w_old * v[0] + w_new * ((samples @ v[0]) / v[0].norm()) @ samples / 5
    torch.testing.assert_close(new[0], expected, rtol=1e-13, atol=1e-13)
    assert new_counts.tolist() == [10]


def test_ccipca_batch_update_starts_from_the_first_fresh_residual() -> None:
    vectors = torch.zeros(3, 4, dtype=torch.float64)
    counts = torch.zeros(3, dtype=torch.long)
    samples = torch.tensor(
        [[0.0, 0.0, 0.0, 0.0], [3.0, 4.0, 0.0, 0.0], [0.0, 0.0, 2.0, 0.0]], dtype=torch.float64
    )
    new, new_counts = ccipca_batch_update(vectors, counts, samples, AMNESIA)
    # component 0 takes stream 1's sample (stream 0 is degenerate), component 1 the
    # residual of stream 2 (stream 1 is fully explained by component 0), component 2
    # finds nothing new
    assert torch.equal(new[0], samples[1]) and torch.equal(new[1], samples[2])
    assert torch.equal(new[2], vectors[2]) and new_counts.tolist() == [1, 1, 0]


def test_cimca_batch_update_of_one_derivative_is_cimca_update() -> None:
    g = torch.Generator().manual_seed(2)
    w = torch.linalg.qr(torch.randn(6, 3, generator=g, dtype=torch.float64))[0].T
    dz = torch.randn(6, generator=g, dtype=torch.float64)
    lr = torch.tensor([0.1, 0.05, 0.02], dtype=torch.float64)
    gamma = torch.tensor(3.0, dtype=torch.float64)
    expected = cimca_update(w, dz, lr, gamma)
    torch.testing.assert_close(cimca_batch_update(w, dz[None], lr, gamma), expected)


def test_cimca_batch_update_uses_the_batch_covariance() -> None:
    # Equal to cimca_update with the rank-one term replaced by C w: check with C = I.
    g = torch.Generator().manual_seed(3)
    w = torch.linalg.qr(torch.randn(4, 2, generator=g, dtype=torch.float64))[0].T
    derivatives = torch.eye(4, dtype=torch.float64) * 2.0  # C = (1/4) sum dz dz^T = I
    lr = torch.tensor([0.1, 0.1], dtype=torch.float64)
    new = cimca_batch_update(w, derivatives, lr, torch.tensor(0.0, dtype=torch.float64))
    torch.testing.assert_close(new, w)  # (1 - lr) w - lr w, normalised: unchanged


# --- the layer --------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("rule", sorted(RULES))
def test_one_stream_of_three_d_input_is_the_single_stream_layer(backend, rule) -> None:
    with backends.native.using(backend):
        x, starts = _streams(streams=1), _starts(streams=1)
        batched, plain = _make(**RULES[rule]), _make(**RULES[rule])
        y_batched = batched(x, starts)
        y_plain = plain(x[0], starts[0])
        assert y_batched.shape == (1, STEPS, 3)
        assert torch.equal(y_batched[0], y_plain)
        _assert_states_close(batched, plain, rtol=0, atol=0)
        assert batched.n_streams == 1 and batched.previous_input.shape == (IN,)


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("rule", sorted(RULES))
def test_streams_never_difference_across_each_other(backend, rule) -> None:
    with backends.native.using(backend):
        # Every stream is constant: no temporal difference is ever non-zero, whatever the
        # values of the other streams.
        x = torch.randn(STREAMS, 1, IN, dtype=torch.float64).expand(STREAMS, 60, IN).contiguous()
        sfa = _make(**RULES[rule])
        sfa(x)
        assert int(sfa.n_derivatives) == 59
        assert float(sfa.derivative_pca.vectors.abs().max()) == 0.0
        assert float(sfa.derivative_covariance.abs().max()) == 0.0
        assert float(sfa.running_slowness.abs().max()) == 0.0


def test_is_init_is_per_stream() -> None:
    with backends.native.using("torch"):
        x, starts = _streams(), _starts()
        sfa = _make()
        sfa(x, starts)
        # one derivative per time step after the first; no stream learns when it starts
        assert int(sfa.n_derivatives) == STEPS - 1
        everyone_restarts = torch.zeros_like(starts)
        everyone_restarts[:, 70] = True
        other = _make()
        other(x, everyone_restarts)
        assert int(other.n_derivatives) == STEPS - 2


@needs_native
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"mca_start": 60},
        {"rule": RATE},
        {"rule": CIMCA(lr=0.05, gamma=4.0, lr_half_life=30.0), "mca_start": 60},
        {"rule": RATE, "orthonormalize_every": None},
    ],
    ids=["default", "warm-up", "cimca", "cimca-warm-up-schedule", "cimca-no-gram-schmidt"],
)
def test_native_streams_match_reference(dtype, kwargs, learn_with) -> None:
    x, starts = _streams(dtype), _starts()
    reference, native = _make(dtype, **kwargs), _make(dtype, **kwargs)
    y_ref = learn_with("torch", reference, x, starts)
    y_native = learn_with("native", native, x, starts)
    tol = 1e-9 if dtype == torch.float64 else 2e-4
    scale = float(y_ref.abs().max())
    torch.testing.assert_close(y_native / scale, y_ref / scale, rtol=tol, atol=tol)
    for key, value in reference.state_dict().items():
        other = native.state_dict()[key]
        if value.is_floating_point():
            big = max(float(value.abs().max()), 1.0)
            torch.testing.assert_close(other / big, value / big, rtol=tol, atol=tol, msg=key)
        else:
            assert torch.equal(other, value), key
    # B = 4 centred samples span 3 directions: 3 components start at once, 2 next step
    assert native.whitening.counts.tolist() == [STEPS] * 3 + [STEPS - 1] * 2


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("rule", sorted(RULES))
def test_streams_are_chunk_invariant(backend, random_chunks, rule) -> None:
    with backends.native.using(backend):
        x, starts = _streams(), _starts()
        whole, chunked = _make(**RULES[rule]), _make(**RULES[rule])
        y_whole = whole(x, starts)
        y_chunked = torch.cat(
            [chunked(x[:, a:b], starts[:, a:b]) for a, b in random_chunks(STEPS, 3)], dim=1
        )
        assert torch.equal(y_chunked, y_whole)
        _assert_states_close(whole, chunked, rtol=0, atol=0)


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("rule", sorted(RULES))
def test_update_equals_training_forward_for_streams(backend, rule) -> None:
    with backends.native.using(backend):
        x, starts = _streams(), _starts()
        trained, updated = _make(**RULES[rule]), _make(**RULES[rule]).eval()
        trained(x, starts)
        assert updated.update(x, starts) is None
        _assert_states_close(trained, updated, rtol=0, atol=0)


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
def test_changing_the_number_of_streams_starts_new_episodes(backend) -> None:
    with backends.native.using(backend):
        x = _streams()
        sfa = _make()
        sfa(x[:, :50])
        assert sfa.n_streams == STREAMS and sfa.has_previous.tolist() == [True] * STREAMS
        n = int(sfa.n_derivatives)
        sfa(x[:2, 50:60])  # two streams now: no difference to the old streams' samples
        assert sfa.n_streams == 2 and int(sfa.n_derivatives) == n + 9
        sfa(x[0, 60:70])  # one stream, the usual (T, I) input
        assert sfa.n_streams == 1 and sfa.previous_input.shape == (IN,)
        assert int(sfa.n_derivatives) == n + 9 + 9


@pytest.mark.parametrize("backend", ["torch", pytest.param("native", marks=needs_native)])
@pytest.mark.parametrize("rule", sorted(RULES))
def test_stream_state_round_trips_through_a_checkpoint(tmp_path, backend, rule) -> None:
    with backends.native.using(backend):
        x, starts = _streams(), _starts()
        straight = _make(**RULES[rule])
        straight(x, starts)
        first = _make(**RULES[rule])
        first(x[:, :80], starts[:, :80])
        torch.save(first.state_dict(), tmp_path / "sfa.pt")
        resumed = _make(**RULES[rule])  # a fresh layer: single-stream buffers
        resumed.load_state_dict(torch.load(tmp_path / "sfa.pt", weights_only=True))
        assert resumed.n_streams == STREAMS
        resumed(x[:, 80:], starts[:, 80:])
        _assert_states_close(straight, resumed, rtol=0, atol=0)


def test_inconsistent_stream_buffers_are_refused(unchanged) -> None:
    with backends.native.using("torch"):
        sfa = _make()
        sfa(_streams()[:, :20])
        checkpoint = dict(sfa.state_dict())
        checkpoint["has_previous"] = torch.ones(STREAMS + 1, dtype=torch.bool)
        fresh = _make()
        with unchanged(fresh), pytest.raises(RuntimeError, match="'has_previous' has shape"):
            fresh.load_state_dict(checkpoint)
        checkpoint = dict(sfa.state_dict())
        checkpoint["previous_input"] = torch.zeros(STREAMS, IN + 1, dtype=torch.float64)
        with unchanged(fresh), pytest.raises(RuntimeError, match="'previous_input' has shape"):
            fresh.load_state_dict(checkpoint)


def test_eval_mode_maps_every_stream() -> None:
    with backends.native.using("torch"):
        x = _streams()
        sfa = _make()
        sfa(x)
        sfa.eval()
        y = sfa(x)
        assert y.shape == (STREAMS, STEPS, 3)
        torch.testing.assert_close(y, (x - sfa.mean) @ sfa.weight.T, rtol=0, atol=0)


BAD_STREAM_IS_INIT = [
    (lambda: torch.zeros(STEPS, dtype=torch.bool), r"\(B, T\) = \(4, 20\)"),
    (lambda: torch.zeros(STREAMS, 21, dtype=torch.bool), r"got shape \(4, 21\)"),
    (lambda: torch.zeros(STREAMS + 1, 20, dtype=torch.bool), r"got shape \(5, 20\)"),
]


@pytest.mark.parametrize("mode", ["forward", "update", "eval"])
@pytest.mark.parametrize("build", [case[0] for case in BAD_STREAM_IS_INIT])
def test_bad_stream_is_init_is_rejected(mode, build, unchanged) -> None:
    with backends.native.using("torch"):
        pattern = next(p for b, p in BAD_STREAM_IS_INIT if b is build)
        sfa = _make()
        sfa(_streams()[:, :30])
        learn = sfa.update if mode == "update" else sfa
        if mode == "eval":
            sfa.eval()
        with unchanged(sfa), pytest.raises(ValueError, match=pattern):
            learn(_streams()[:, 30:50], build())


def test_nan_in_one_stream_is_rejected_before_any_update(unchanged) -> None:
    with backends.native.using("torch"):
        sfa = _make()
        sfa(_streams()[:, :30])
        x = _streams()[:, 30:50].clone()
        x[2, 7, 3] = float("nan")
        with unchanged(sfa), pytest.raises(ValueError, match="NaN or inf"):
            sfa(x)
