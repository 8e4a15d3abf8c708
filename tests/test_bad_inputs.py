"""Rejected inputs raise a clear error and leave every buffer bit-identical."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from torch_incsfa import CCIPCA, CIMCA, IncSFA, ReceptiveFields, _native, backends, distributed

IN = 6  # in_features of the conftest layers


@pytest.fixture
def layer(trained_layer) -> nn.Module:
    """A small layer that has learned from 200 samples, in training mode."""
    return trained_layer


def _bad(x: Tensor, row: int, value: float) -> Tensor:
    x = x.clone()
    x[row, -1] = value
    return x


# (id, input builder, exception, message regex); the message names the layer.
BAD_INPUTS = [
    ("0-d", lambda s: torch.tensor(1.0), ValueError, r"0-d input of shape \(\)"),
    # (3-d input is B parallel streams for IncSFA; CCIPCA refuses it, see below.)
    (
        "4-d",
        lambda s: s[:12].reshape(1, 2, 6, IN),
        ValueError,
        r"4-d input of shape \(1, 2, 6, 6\)",
    ),
    (
        "trailing",
        lambda s: torch.randn(5, IN + 1),
        ValueError,
        r"expected trailing size in_features=6, got input of shape \(5, 7\)",
    ),
    (
        "trailing-1d",
        lambda s: torch.randn(IN - 1),
        ValueError,
        r"in_features=6, got input of shape \(5,\)",
    ),
    ("nan", lambda s: _bad(s[200:210], 3, float("nan")), ValueError, r"NaN or inf \(1 non"),
    ("inf", lambda s: _bad(s[200:210], 0, float("inf")), ValueError, r"NaN or inf \(1 non"),
    ("-inf", lambda s: _bad(s[200:210], 9, -float("inf")), ValueError, "NaN or inf"),
    ("nan-1d", lambda s: _bad(s[200:201], 0, float("nan"))[0], ValueError, "NaN or inf"),
    (
        "nan-last-row-of-long-chunk",
        lambda s: _bad(s[200:400], -1, float("nan")),
        ValueError,
        "no statistics were updated",
    ),
    # Finite in float64, inf in the layer's float32 statistics: checked after the cast.
    (
        "float64-beyond-float32",
        lambda s: _bad(s[200:210].double(), 2, 1e39),
        ValueError,
        r"values the statistics dtype torch.float32 cannot hold \(largest \|x\| = 1e\+39",
    ),
    # Finite in float32, but its fourth power is not: refused before it overflows.
    (
        "huge",
        lambda s: _bad(s[200:210], 5, 1e10),
        ValueError,
        r"input magnitude 1e\+10 exceeds .*float32 statistics of in_features=\d+ stay finite",
    ),
    (
        "huge-negative",
        lambda s: _bad(s[200:210], 5, -1e20),
        ValueError,
        r"input magnitude 1e\+20 .*build the layer with dtype=torch.float64",
    ),
    (
        "int64",
        lambda s: s[200:210].long(),
        TypeError,
        r"floating-point input, got dtype torch.int64",
    ),
    ("bool", lambda s: s[200:210] > 0, TypeError, r"got dtype torch.bool"),
    ("list", lambda s: s[200:210].tolist(), TypeError, "expected a torch.Tensor input, got list"),
    ("numpy", lambda s: s[200:210].numpy(), TypeError, "got ndarray"),
    ("none", lambda s: None, TypeError, "got NoneType"),
    (
        "meta-device",
        lambda s: s[200:210].to("meta"),
        RuntimeError,
        "input is on meta but the layer is on cpu",
    ),
]


@pytest.mark.parametrize(
    ("build", "error", "pattern"),
    [case[1:] for case in BAD_INPUTS],
    ids=[case[0] for case in BAD_INPUTS],
)
@pytest.mark.parametrize("call", ["forward", "update"])
def test_bad_input_is_rejected_before_any_update(
    layer, small_stream, unchanged, build, error, pattern, call
) -> None:
    x = build(small_stream)
    learn = layer if call == "forward" else layer.update
    with unchanged(layer), pytest.raises(error, match=pattern) as info:
        learn(x)
    assert str(info.value).startswith(f"{type(layer).__name__}: ")
    # the layer is still usable afterwards, and continues the stream
    layer(small_stream[200:205])
    assert int(_n_samples(layer)) == 205


# Eval mode maps any (..., in_features): 4-d input is fine there (tests/test_torchrl.py).
METADATA_CASES = [
    case
    for case in BAD_INPUTS
    if not case[0].startswith(("nan", "inf", "-inf", "4-d", "float64-beyond", "huge"))
]


@pytest.mark.parametrize(
    ("build", "error", "pattern"),
    [case[1:] for case in METADATA_CASES],
    ids=[case[0] for case in METADATA_CASES],
)
def test_bad_input_is_rejected_in_eval_mode(
    layer, small_stream, unchanged, build, error, pattern
) -> None:
    # Eval mode checks shape, dtype and device too (metadata only: safe under vmap).
    layer.eval()
    with unchanged(layer), pytest.raises(error, match=pattern):
        layer(build(small_stream))


def test_eval_mode_does_not_read_values(layer, small_stream, unchanged) -> None:
    # Value checks would break torch.vmap; a NaN only poisons its own output row.
    layer.eval()
    x = _bad(small_stream[200:210], 4, float("nan"))
    with unchanged(layer):
        y = layer(x)
    poisoned = torch.ones(y.shape[-1], dtype=torch.bool)
    if isinstance(layer, ReceptiveFields):  # only the fields that see the NaN pixel
        poisoned = (layer.index == IN - 1).any(1).repeat_interleave(layer.field_features)
        assert 0 < int(poisoned.sum()) < len(poisoned)
    assert torch.isnan(y[4, poisoned]).all()
    assert torch.isfinite(y[4, ~poisoned]).all()
    assert torch.isfinite(torch.cat([y[:4], y[5:]])).all()


@pytest.mark.parametrize("call", ["forward", "update"])
def test_ccipca_refuses_3d_input(small_stream, unchanged, call) -> None:
    # Learning needs one ordered stream; eval mode maps (..., in_features) row by row.
    pca = CCIPCA(IN, 3)
    pca(small_stream[:50])
    learn = pca.update if call == "update" else pca
    with unchanged(pca), pytest.raises(ValueError, match=r"3-d input of shape \(2, 6, 6\)"):
        learn(small_stream[:12].reshape(2, 6, IN))


def _n_samples(layer: nn.Module) -> Tensor:
    if isinstance(layer, ReceptiveFields):
        layer = layer.layers[-1]
    return layer.whitening.n_samples if isinstance(layer, IncSFA) else layer.n_samples


# --- is_init (IncSFA only) ------------------------------------------------------------
def _new_sfa() -> IncSFA:
    torch.manual_seed(0)
    return IncSFA(IN, 2, whitening_dim=4)


@pytest.fixture(scope="module")
def sfa_state(small_stream) -> dict[str, Tensor]:
    sfa = _new_sfa()
    sfa(small_stream[:100])
    return sfa.state_dict()


@pytest.fixture
def sfa(sfa_state) -> IncSFA:
    """An IncSFA that has learned ``small_stream[:100]``, in training mode."""
    sfa = _new_sfa()
    sfa.load_state_dict(sfa_state)
    return sfa


BAD_IS_INIT = [
    (
        "short",
        lambda n: torch.zeros(n - 1, dtype=torch.bool),
        ValueError,
        r"shape \(T,\) = \(10,\)",
    ),
    ("long", lambda n: torch.zeros(n + 1, dtype=torch.bool), ValueError, r"got shape \(11,\)"),
    ("2-d", lambda n: torch.zeros(n, 1, dtype=torch.bool), ValueError, r"got shape \(10, 1\)"),
    ("0-d", lambda n: torch.tensor(True), ValueError, r"got shape \(\)"),
    ("float", lambda n: torch.zeros(n), TypeError, "dtype torch.bool, got torch.float32"),
    ("int", lambda n: torch.zeros(n, dtype=torch.long), TypeError, "got torch.int64"),
    ("list", lambda n: [False] * n, TypeError, "is_init must be a bool tensor, got list"),
    ("numpy", lambda n: np.zeros(n, dtype=bool), TypeError, "got ndarray"),
]


@pytest.mark.parametrize(
    ("build", "error", "pattern"),
    [case[1:] for case in BAD_IS_INIT],
    ids=[case[0] for case in BAD_IS_INIT],
)
@pytest.mark.parametrize("mode", ["forward", "update", "eval"])
def test_bad_is_init_is_rejected(sfa, small_stream, unchanged, build, error, pattern, mode) -> None:
    x = small_stream[100:110]
    learn = sfa.update if mode == "update" else sfa
    if mode == "eval":
        sfa.eval()
    with unchanged(sfa), pytest.raises(error, match=pattern):
        learn(x, build(len(x)))


def test_bad_is_init_with_one_sample(sfa, small_stream, unchanged) -> None:
    with unchanged(sfa), pytest.raises(ValueError, match=r"\(T,\) = \(1,\)"):
        sfa(small_stream[100], torch.zeros(2, dtype=torch.bool))
    sfa(small_stream[100], torch.ones(1, dtype=torch.bool))  # the right shape works


def test_nan_in_last_row_with_is_init(sfa, small_stream, unchanged) -> None:
    x = _bad(small_stream[100:400], -1, float("nan"))
    is_init = torch.zeros(len(x), dtype=torch.bool)
    is_init[150] = True
    with unchanged(sfa), pytest.raises(ValueError, match="no statistics were updated"):
        sfa(x, is_init)


# --- constructor arguments ------------------------------------------------------------
BAD_CONSTRUCTORS = [
    (lambda: CCIPCA(0, 1), ValueError, "in_features must be an int >= 1, got 0"),
    # NaN passes a plain `lr <= 0` test; each of these gave NaN buffers after a few
    # hundred steps, or (amnesia) silently defaulted a missing value.
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(lr=float("nan"))),
        ValueError,
        "lr must be a finite number > 0, got nan",
    ),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(gamma_margin=float("nan"))),
        ValueError,
        "gamma_margin must be a finite number > 0",
    ),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(lr_feature_decay=float("nan"))),
        ValueError,
        "lr_feature_decay must be a finite number >= 0",
    ),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(lr_half_life=float("inf"))),
        ValueError,
        "lr_half_life must be a finite number > 0 or None",
    ),
    (lambda: IncSFA(6, 2, whitening_dim=4, eps=-1), ValueError, "eps must be a finite number > 0"),
    (lambda: IncSFA(6, 2, whitening_dim=4, eps=float("nan")), ValueError, "eps must be"),
    (lambda: CCIPCA(6, 2, eps=float("nan")), ValueError, "CCIPCA: eps must be"),
    (lambda: IncSFA(6, 2, whitening_dim=4, mca_start=1.5), ValueError, "mca_start must be an int"),
    (
        lambda: distributed.sync_every(IncSFA(6, 2, whitening_dim=4), 0),
        ValueError,
        "sync_every: every must be an int",
    ),
    (lambda: CCIPCA(6, 2, amnesia=(20, 500, 2)), ValueError, "amnesia needs 4 values"),
    (lambda: CCIPCA(6, 2, amnesia=(20, 500, float("nan"), 1000)), ValueError, "finite c >= 0"),
    (lambda: CCIPCA(6, 2, amnesia=(20, 500, 2, float("nan"))), ValueError, r"r > 0 \(inf"),
    (lambda: CCIPCA(6, 2, amnesia=(float("nan"), 500, 2, 1000)), ValueError, "n1 <= n2"),
    (lambda: CCIPCA(3, 4), ValueError, "n_components=4 exceeds in_features=3"),
    (lambda: CCIPCA(3, 2, orthonormalize_every=0), ValueError, "orthonormalize_every"),
    (lambda: CCIPCA(3, 2, dtype=torch.long), TypeError, "dtype must be floating"),
    (lambda: CCIPCA(3, 2, amnesia=(500, 20, 2, 1000)), ValueError, "n1 <= n2"),
    (lambda: CCIPCA(3, 2, amnesia=(20, 500, 2, 0)), ValueError, "r > 0"),
    (lambda: IncSFA(6, 5, whitening_dim=4), ValueError, "out_features <= whitening_dim"),
    (lambda: IncSFA(6, 2, whitening_dim=7), ValueError, "whitening_dim <= in_features"),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(lr=0)),
        ValueError,
        "lr must be a finite number > 0",
    ),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, mca_start=-1),
        ValueError,
        "mca_start must be an int >= 0, got -1",
    ),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, rule=CIMCA(gamma=0.0)),
        ValueError,
        "gamma must be a finite number > 0 or None",
    ),
    (lambda: IncSFA(6, 2, whitening_dim=4, rule=0.01), ValueError, "or a CIMCA record"),
    (lambda: IncSFA(6, 2, whitening_dim=4, rule="CIMCA"), ValueError, "rule must be one of"),
    (
        lambda: IncSFA(6, 2, whitening_dim=4, orthonormalize_every=None),
        ValueError,
        "rule='eigen' needs orthonormalize_every",
    ),
    (lambda: CCIPCA(3, 2, orthonormalize_every="x"), ValueError, "'auto' or None"),
    (lambda: IncSFA(6, 2, whitening_dim=4, orthonormalize_every="x"), ValueError, "'auto'"),
    (lambda: IncSFA(6, 2, whitening_dim=4, dtype=torch.int32), TypeError, "must be floating"),
]


@pytest.mark.parametrize(("build", "error", "pattern"), BAD_CONSTRUCTORS)
def test_bad_constructor_arguments(build, error, pattern) -> None:
    with pytest.raises(error, match=pattern):
        build()


# --- empty input and magnitudes --------------------------------------------------------
def test_an_empty_chunk_learns_nothing_and_changes_nothing(layer, small_stream, unchanged):
    # (0, I): no time step. The output has the layer's features and no row.
    with unchanged(layer):
        y = layer(small_stream[:0])
        layer.update(small_stream[:0])
    assert y.shape == (0, layer(small_stream[200:201]).shape[-1])


@pytest.mark.parametrize("call", ["forward", "update"])
def test_zero_streams_are_refused(small_stream, unchanged, call) -> None:
    # (0, T, I) used to reach the native loop, which averaged over no stream: NaN mean.
    for layer in (IncSFA(IN, 2, whitening_dim=4), ReceptiveFields(
            IncSFA, image_size=(2, 3), field_size=2, stride=1, out_features=2,
            whitening_dim=3)):  # fmt: skip
        layer(small_stream[:50])
        learn = layer.update if call == "update" else layer
        with unchanged(layer), pytest.raises(ValueError, match=r"has no streams \(B = 0\)"):
            learn(torch.empty(0, 4, IN))


@pytest.mark.parametrize("shared", [False, True])
def test_streams_without_time_steps_change_nothing(small_stream, unchanged, shared) -> None:
    # (B, 0, H, W): used to raise a reshape error after the shared layer's buffers changed.
    fields = ReceptiveFields(IncSFA, image_size=(2, 3), field_size=2, stride=1,
                             share_weights=shared, out_features=2, whitening_dim=3)  # fmt: skip
    fields(small_stream[:50])
    with unchanged(fields):
        y = fields(torch.empty(2, 0, 2, 3))
    assert y.shape == (2, 0, fields.out_features)
    sfa = IncSFA(IN, 2, whitening_dim=4)
    sfa(small_stream[:50])
    with unchanged(sfa):  # the stream count stays 1: no episode restarts either
        assert sfa(torch.empty(3, 0, IN)).shape == (3, 0, 2)


def test_a_huge_sample_is_refused_and_learning_goes_on(layer, small_stream, unchanged):
    # One sample of 1e20 among normal ones used to leave CCIPCA NaN for good.
    x = _bad(small_stream[200:201], 0, 1e20)
    with unchanged(layer), pytest.raises(ValueError, match="exceeds"):
        layer(x)
    layer(small_stream[200:400])
    assert all(bool(torch.isfinite(b).all()) for b in layer.buffers() if b.is_floating_point())


def test_the_magnitude_limit_leaves_room_below_overflow() -> None:
    # Just below the float32 limit the statistics of the room's size stay finite; the
    # limit itself sits two orders of magnitude below where they overflowed (1e10).
    from torch_incsfa._validation import magnitude_limit

    limit = magnitude_limit(torch.float32, 900)
    assert 5e7 < limit < 1e8
    g = torch.Generator().manual_seed(0)
    x = (torch.rand(600, 900, generator=g) * 2 - 1) * 0.99 * limit
    for layer in (IncSFA(900, 3, whitening_dim=8), CCIPCA(900, 8)):
        layer(x)
        assert all(bool(torch.isfinite(b).all()) for b in layer.buffers() if b.is_floating_point())
    assert magnitude_limit(torch.float64, 900) > 1e70


# --- clear messages (issue 12 item 11) ------------------------------------------------
@pytest.mark.parametrize("factory", [lambda: CCIPCA(IN, 3), lambda: IncSFA(IN, 2, whitening_dim=4)])
def test_learning_on_the_meta_device_says_what_to_do(factory) -> None:
    layer = factory().to("meta")
    x = torch.randn(5, IN, device="meta")
    with pytest.raises(RuntimeError, match=r"cannot learn on the meta device.*to_empty"):
        layer(x)
    assert layer.eval()(x).shape[0] == 5  # the eval map infers shapes on meta


def test_torchscript_is_refused_with_what_to_use_instead() -> None:
    sfa = IncSFA(IN, 2, whitening_dim=4)
    for module in (sfa, nn.Sequential(CCIPCA(IN, 3), nn.Linear(3, 1))):
        with pytest.raises(
            RuntimeError, match=r"torch\.jit\.script is not supported.*torch\.export"
        ):
            torch.jit.script(module)
    # What the message recommends works: the eval map exports and matches.
    sfa(torch.randn(50, IN))
    sfa.eval()
    x = torch.randn(5, IN)
    exported = torch.export.export(sfa, (x,))
    torch.testing.assert_close(exported.module()(x), sfa(x))


def test_an_empty_backend_variable_means_unset(monkeypatch, small_stream) -> None:
    from torch_incsfa import _native

    monkeypatch.setenv("TORCH_INCSFA_BACKEND", "")
    assert _native.select("IncSFA", "auto", torch.device("cpu")) is _native.select(
        "IncSFA", "native", torch.device("cpu")
    )
    monkeypatch.setenv("TORCH_INCSFA_BACKEND", "fast")
    with pytest.raises(ValueError, match="TORCH_INCSFA_BACKEND must be one of"):
        IncSFA(IN, 2, whitening_dim=4)(small_stream[:10])


def test_a_call_that_would_leave_a_non_finite_buffer_is_undone(unchanged) -> None:
    # Found by tests/test_properties.py: a 1e20 spike after unit samples is within float64's
    # magnitude limit, but the shared fields' residuals drown in rounding and the third
    # whitening vector ends NaN. The guard puts the state back and says why. (That is the
    # native loops' rounding: the PyTorch path stays finite on this input, so it is pinned.)
    if not _native.is_available():
        pytest.skip("native kernels not available")
    fields = ReceptiveFields(IncSFA, image_size=(2, 3), field_size=2, stride=1,
                             share_weights=True, out_features=2, whitening_dim=3,
                             dtype=torch.float64)  # fmt: skip
    g = torch.Generator().manual_seed(0)
    spike = torch.zeros(4, IN, dtype=torch.float64)
    spike[0, 0] = 1e20
    with backends.native.using("native"):
        fields(torch.randn(30, IN, generator=g, dtype=torch.float64))
        with unchanged(fields), pytest.raises(ValueError, match="made the statistics non-finite"):
            fields(spike)
        fields(torch.randn(30, IN, generator=g, dtype=torch.float64))  # and it goes on learning
    assert all(bool(torch.isfinite(b).all()) for b in fields.buffers() if b.is_floating_point())


def test_short_calls_within_the_range_seen_keep_no_copy(make_layer, small_stream) -> None:
    # The guard's copy costs ~40 % of a one-sample update: after a guarded call, short
    # calls within 10x of what was seen skip it, for nested layers too (IncSFA's own
    # CCIPCA layers learn through IncSFA and once kept the reference at 0).
    layer = make_layer()
    layer(small_stream[:300])  # >= 256 steps: guarded
    assert "_guard_copy" in layer.__dict__
    del layer.__dict__["_guard_copy"]
    layer(small_stream[300:310])
    assert "_guard_copy" not in layer.__dict__
    layer(small_stream[310:311] * 1e3)  # beyond 10x: guarded again
    assert "_guard_copy" in layer.__dict__
