"""The compiled loops (``backends.native.using("native")``) against the per-sample
reference (``using("torch")``).

Both run the same per-sample rules; the native loop reorders some arithmetic (closed-form
norms, fused passes, Cholesky-QR orthonormalisation), so they agree to float rounding,
not bit for bit. Each case below is built to exercise one branch of the rules on a short
random stream: components not started yet, episode starts, Gram-Schmidt steps, the
amnesic regimes, the rate cap, the warm-up and the rate schedule.
"""

from __future__ import annotations

import warnings

import pytest
import torch
from torch import Tensor

from torch_incsfa import CCIPCA, CIMCA, IncSFA, _native, backends
from torch_incsfa.amnesic import Amnesia

pytestmark = pytest.mark.skipif(
    not _native.is_available(), reason="the native kernels could not be built here"
)

IN, STEPS = 12, 320
# Reaches every regime of l(n) within the stream: n < n1, the ramp, and the tail.
FAST_AMNESIA = Amnesia(n1=5.0, n2=30.0, c=2.0, r=40.0)


def _stream(dtype: torch.dtype, seed: int = 0, steps: int = STEPS) -> Tensor:
    """Random-walk sources mixed into IN inputs plus noise. The first 15 samples vary
    along one direction only (one component starts, the others wait for a residual
    with a new direction), and samples 40..60 are 30 times larger (while the whitening
    is young the derivative is huge: IncSFA's rate cap binds)."""
    g = torch.Generator().manual_seed(seed)
    sources = torch.randn(steps, 5, generator=g, dtype=torch.float64).cumsum(0) * 0.3
    x = 2.0 + sources @ torch.randn(5, IN, generator=g, dtype=torch.float64)
    x[15:] += 0.2 * torch.randn(steps - 15, IN, generator=g, dtype=torch.float64)
    x[:15] = 2.0 + sources[:15, :1] * torch.randn(IN, generator=g, dtype=torch.float64)
    x[40:60] *= 30.0
    return x.to(dtype)


def _is_init(steps: int = STEPS) -> Tensor:
    flags = torch.zeros(steps, dtype=torch.bool)
    flags[[0, 60, 61, 200]] = True
    return flags


def _tolerance(dtype: torch.dtype) -> dict[str, float]:
    return {"rtol": 1e-9, "atol": 1e-9} if dtype == torch.float64 else {"rtol": 2e-4, "atol": 2e-4}


def _assert_same_state(a: torch.nn.Module, b: torch.nn.Module, dtype: torch.dtype) -> None:
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert sa[key].dtype == sb[key].dtype, key
        if sa[key].is_floating_point():
            scale = max(float(sa[key].abs().max()), 1.0)
            tol = _tolerance(dtype)
            torch.testing.assert_close(
                sa[key] / scale, sb[key] / scale, **tol, msg=lambda m, k=key: f"{k}: {m}"
            )
        else:
            assert torch.equal(sa[key], sb[key]), key


def _pair(factory, **kwargs):
    """Two identical layers: the first to learn on the PyTorch reference, the second on
    the native loops (each inside its own ``learn_with`` mode)."""
    layers = []
    for _ in range(2):
        torch.manual_seed(0)
        layers.append(factory(**kwargs))
    return layers


RATE = CIMCA(lr=0.05)
INCSFA_CASES = {
    "default": {},
    "eigen-warm-up": {"mca_start": 150},
    "eigen-amnesic": {"amnesia": FAST_AMNESIA, "orthonormalize_every": 3},
    # l stays at c from n2 on (lineage.STACKED_AMNESIA's form): r = inf in both backends
    "eigen-amnesic-fixed-l": {"amnesia": Amnesia(5.0, 30.0, 2.0, float("inf"))},
    "cimca": {"rule": RATE},
    "cimca-fixed-gamma-warm-up": {"rule": CIMCA(lr=0.05, gamma=4.0), "mca_start": 150},
    "cimca-schedule": {"rule": CIMCA(lr=0.05, lr_half_life=50.0, lr_feature_decay=1.2)},
    "cimca-amnesic": {"rule": RATE, "amnesia": FAST_AMNESIA, "orthonormalize_every": 3},
    "cimca-plain-average-no-gram-schmidt": {
        "rule": RATE,
        "amnesia": None,
        "orthonormalize_every": None,
    },
}


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("case", sorted(INCSFA_CASES))
def test_incsfa_native_matches_reference(case, dtype, learn_with) -> None:
    kwargs = {"whitening_dim": 5, "dtype": dtype, **INCSFA_CASES[case]}
    reference, native = _pair(lambda **kw: IncSFA(IN, 3, **kw), **kwargs)
    x, is_init = _stream(dtype), _is_init()
    y_ref = learn_with("torch", reference, x, is_init)
    y_native = learn_with("native", native, x, is_init)
    _assert_same_state(reference, native, dtype)
    scale = float(y_ref.abs().max())
    torch.testing.assert_close(y_native / scale, y_ref / scale, **_tolerance(dtype))
    # every branch was exercised: all components started, the features moved
    assert int(native.whitening.counts.min()) > 0
    assert int(native.n_derivatives) == STEPS - 4


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_incsfa_native_update_and_eval(dtype, learn_with) -> None:
    reference, native = _pair(lambda **kw: IncSFA(IN, 2, whitening_dim=4, **kw))
    reference.to(dtype), native.to(dtype)
    x = _stream(dtype)
    learn_with("torch", reference.update, x)
    learn_with("native", native.update, x)  # no outputs collected: the loop's other path
    _assert_same_state(reference, native, dtype)
    reference.eval(), native.eval()
    torch.testing.assert_close(native(x), reference(x), **_tolerance(dtype))


@pytest.mark.parametrize("rayleigh_ritz", [False, True])
@pytest.mark.parametrize("orthonormalize_every", [None, 2])
@pytest.mark.parametrize("whiten", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_ccipca_native_matches_reference(
    orthonormalize_every, whiten, dtype, rayleigh_ritz, learn_with
) -> None:
    kwargs = {
        "whiten": whiten,
        "orthonormalize_every": orthonormalize_every,
        "rayleigh_ritz": rayleigh_ritz,
        "amnesia": FAST_AMNESIA,
        "dtype": dtype,
    }
    reference, native = _pair(lambda **kw: CCIPCA(IN, 4, **kw), **kwargs)
    x = _stream(dtype)
    y_ref, y_native = learn_with("torch", reference, x), learn_with("native", native, x)
    _assert_same_state(reference, native, dtype)
    scale = float(y_ref.abs().max())
    torch.testing.assert_close(y_native / scale, y_ref / scale, **_tolerance(dtype))


def test_uncentred_ccipca_native_matches_reference(learn_with) -> None:
    # Without re-orthonormalisation: on this stream the third component starts from a
    # residual just above the start tolerance, nearly dependent on the first two, and
    # Gram-Schmidt in the native loop (Cholesky QR) and in PyTorch (Householder QR)
    # round that row differently; the centred cases above cover re-orthonormalisation.
    reference, native = _pair(
        lambda **kw: CCIPCA(IN, 3, center=False, orthonormalize_every=None, **kw)
    )
    x = _stream(torch.float64)
    reference.double(), native.double()
    y_native, y_ref = learn_with("native", native, x), learn_with("torch", reference, x)
    torch.testing.assert_close(y_native, y_ref, rtol=1e-9, atol=1e-9)
    _assert_same_state(reference, native, torch.float64)


RULES = {"eigen": {}, "cimca": {"rule": RATE}}


@pytest.mark.parametrize("rule", sorted(RULES))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_is_chunk_invariant_bit_for_bit(dtype, rule, random_chunks) -> None:
    # The loop tracks row norms between samples; they are carried from one call to the
    # next, so splitting the stream changes nothing, not even rounding. Guaranteed by
    # construction within one build on one machine: every sum runs in fixed lanes and a
    # fixed order whatever the sample's address (in one call sample t sits at byte
    # t * I * itemsize, in one-sample calls at a fresh allocation; the input shifted by one
    # element misaligns every row). Across builds and machines the results differ by
    # rounding (docs/reliability.md, "Bit-identical, and where not").
    x, is_init = _stream(dtype), _is_init()
    shifted = torch.empty(x.numel() + 1, dtype=dtype)[1:].view_as(x).copy_(x)
    assert shifted.is_contiguous() and shifted.data_ptr() % 16 != 0
    layers = []
    for _ in range(4):
        torch.manual_seed(0)
        layers.append(IncSFA(IN, 3, whitening_dim=5, dtype=dtype, **RULES[rule]))
    with backends.native.using("native"):
        whole = layers[0](x, is_init)
        chunks = random_chunks(STEPS, 2)
        chunked = torch.cat([layers[1](x[a:b], is_init[a:b]) for a, b in chunks])
        single = torch.stack([layers[2](x[t], is_init[t : t + 1]) for t in range(STEPS)])
        misaligned = layers[3](shifted, is_init)
    for other, y in [(layers[1], chunked), (layers[2], single), (layers[3], misaligned)]:
        assert torch.equal(y, whole)
        for key, value in layers[0].state_dict().items():
            assert torch.equal(value, other.state_dict()[key]), key


@pytest.mark.parametrize("rule", sorted(RULES))
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_native_continues_after_a_checkpoint(tmp_path, rule, dtype) -> None:
    # A restored layer recomputes the tracked norms from its vectors with the lanes and
    # order the loop carries them in (sumsq is dot): bit-identical, as chunking is.
    x = _stream(dtype)
    kwargs = {"dtype": dtype, **RULES[rule]}
    with backends.native.using("native"):
        torch.manual_seed(0)
        straight = IncSFA(IN, 2, whitening_dim=4, **kwargs)
        straight(x)
        torch.manual_seed(0)
        first = IncSFA(IN, 2, whitening_dim=4, **kwargs)
        first(x[:150])
        torch.save(first.state_dict(), tmp_path / "sfa.pt")
        torch.manual_seed(1)
        resumed = IncSFA(IN, 2, whitening_dim=4, **kwargs)
        resumed.load_state_dict(torch.load(tmp_path / "sfa.pt", weights_only=True))
        resumed(x[150:])
    for key, value in straight.state_dict().items():
        assert torch.equal(value, resumed.state_dict()[key]), key


@pytest.mark.parametrize("rule", sorted(RULES))
def test_switching_backends_mid_stream(rule, learn_with) -> None:
    x = _stream(torch.float64)
    reference, mixed = _pair(lambda **kw: IncSFA(IN, 2, whitening_dim=4, **RULES[rule], **kw))
    reference.double(), mixed.double()
    learn_with("torch", reference, x)
    learn_with("native", mixed, x[:100])
    learn_with("torch", mixed, x[100:200])
    learn_with("native", mixed, x[200:])
    _assert_same_state(reference, mixed, torch.float64)


# --- backend selection ------------------------------------------------------------------
def test_environment_variable_sets_the_auto_backend(monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(_native, "native_module", lambda: calls.append(1))
    monkeypatch.setenv("TORCH_INCSFA_BACKEND", "torch")
    IncSFA(IN, 2, whitening_dim=4)(_stream(torch.float32)[:20])
    assert calls == []  # the native module was never asked for
    monkeypatch.setenv("TORCH_INCSFA_BACKEND", "fastest")
    with pytest.raises(ValueError, match="TORCH_INCSFA_BACKEND must be one of"):
        IncSFA(IN, 2, whitening_dim=4)(_stream(torch.float32)[:20])


def test_unavailable_native_backend_falls_back_with_one_warning(monkeypatch) -> None:
    monkeypatch.setattr(_native, "_module", None)
    monkeypatch.setattr(_native, "_error", "no compiler (simulated)")
    monkeypatch.setattr(_native, "_warned", set())
    x = _stream(torch.float32)[:30]
    with backends.native.using("auto"):  # the default, whatever TORCH_INCSFA_BACKEND says
        with pytest.warns(RuntimeWarning, match="could not be built.*no compiler"):
            IncSFA(IN, 2, whitening_dim=4)(x)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            CCIPCA(IN, 2)(x)  # only once per process
    with backends.native.using("native"):
        with pytest.raises(RuntimeError, match="native backend could not be built"):
            IncSFA(IN, 2, whitening_dim=4)(x)


def test_edited_layer_runs_the_reference_path(monkeypatch) -> None:
    # The compiled loop assumes one amnesic function for all statistics.
    sfa = IncSFA(IN, 2, whitening_dim=4)
    sfa.derivative_pca.amnesia = FAST_AMNESIA
    assert not sfa.hyper.as_constructed
    monkeypatch.setattr(_native, "run_incsfa", None)  # would raise if called
    with backends.native.using("native"):
        sfa(_stream(torch.float32)[:30])


@pytest.mark.parametrize("backend", ["native", "torch"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_frame_stays_orthonormal_when_the_input_spans_fewer_dims_than_components(
    backend, dtype, learn_with
) -> None:
    # One-hot samples of 4 of 12 cells span 3 centred dimensions, fewer than the 8
    # components: 3 components start, each from a direction new against the frame, and
    # the frame is an orthonormal basis of exactly the data's span (rows of the others
    # zero). Before, the other 5 started from rounding-level residuals and QR completed
    # the frame with directions the data does not have (the constant one among them).
    cells = torch.tensor([0, 1, 2, 3, 2, 1] * 40)
    x = torch.nn.functional.one_hot(cells, 12).to(dtype)
    torch.manual_seed(0)
    pca = CCIPCA(12, 8, whiten=True, orthonormalize_every=16, rayleigh_ritz=False,
                 track_subspace=True, dtype=dtype)  # fmt: skip
    # The centred data's span: zero-sum vectors on cells 0..3.
    seen = torch.eye(12, dtype=torch.float64)[:, :4]  # (12, 4) columns e_0 .. e_3
    zero_sum = seen - seen.sum(1, keepdim=True) / 4  # e_c - (e_0 + ... + e_3) / 4
    span = torch.linalg.qr(zero_sum)[0][:, :3].T  # (3, 12)
    worst = outside = 0.0
    for t in range(x.shape[0]):
        learn_with(backend, pca.update, x[t : t + 1])
        started = int((pca.counts > 0).sum())
        frame = pca.frame.double()
        assert frame[started:].abs().sum() == 0
        gram = frame[:started] @ frame[:started].T
        error = (gram - torch.eye(started, dtype=torch.float64)).abs()
        worst = max(worst, float(error.max()) if started else 0.0)
        outside = max(outside, float((frame - frame @ span.T @ span).abs().max()))
    assert pca.counts.tolist()[3:] == [0] * 5 and min(pca.counts.tolist()[:3]) > 0
    assert pca.vectors[3:].abs().max() == 0
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert worst < tol, worst
    assert outside < tol, outside


# --- the records the loops take by name ---------------------------------------------------
def test_native_state_tables_are_the_records_names() -> None:
    # The order the loops take the state in is the extension's names table: names of
    # the state records (state_dict keys), every one the layer has.
    native = _native.native_module()
    sfa = IncSFA(IN, 2, whitening_dim=4)
    keys = tuple(sfa.state.named())
    assert set(keys) <= set(sfa.state_dict())
    # All of them but derivative_pca's unused ones (uncentred, no frame).
    unused = {f"derivative_pca.{k}" for k in ("running_mean", "frame", "frame_covariance")}
    assert set(keys) - set(native.INCSFA_STATE) == unused | {"derivative_pca.frame_count"}
    ccipca = CCIPCA(IN, 3)
    assert tuple(native.CCIPCA_STATE) == tuple(ccipca.state.named())


def test_records_are_the_layers_buffers() -> None:
    sfa = IncSFA(IN, 2, whitening_dim=4)
    for key, tensor in sfa.state.named().items():
        assert tensor is sfa.get_buffer(key), key
    ccipca = CCIPCA(IN, 3)
    for key, tensor in ccipca.state.named().items():
        assert tensor is ccipca.get_buffer(key), key


@pytest.mark.parametrize("rule", ["eigen", "cimca"])
def test_native_hyperparameters_are_read_by_name(rule) -> None:
    native = _native.native_module()
    sfa = IncSFA(IN, 2, whitening_dim=4, rule=rule)
    x = _stream(torch.float32)[:5]
    named = sfa.state.named()
    state = [named[name] for name in native.INCSFA_STATE]  # the list, by name
    table = sfa.hyper.native()
    lrs, out, starts = sfa.learning_rates(), x.new_empty(0), torch.empty(0, dtype=torch.bool)
    before = {k: v.clone() for k, v in sfa.state_dict().items()}
    with pytest.raises(RuntimeError, match="'eps' is missing"):
        native.incsfa_hyper({k: v for k, v in table.items() if k != "eps"})
    with pytest.raises(RuntimeError, match="unknown IncSFA hyperparameter 'epsilon'"):
        native.incsfa_hyper({**table, "epsilon": 1e-4})
    with pytest.raises(RuntimeError, match="'center' must be 0 or 1"):
        native.incsfa_hyper({**table, "center": 0.5})
    if rule == "eigen":  # a CIMCA entry under the eigen rule is refused, not ignored
        with pytest.raises(RuntimeError, match="rule 'eigen' takes no CIMCA"):
            native.incsfa_hyper({**table, "gamma": 2.0})
    else:
        assert "gamma" not in table and "lr_half_life" not in table  # None: left out
        with pytest.raises(RuntimeError, match="'gamma_margin' is missing"):
            del table["gamma_margin"]
            native.incsfa_hyper(table)
    hyper = native.incsfa_hyper(table if rule == "eigen" else sfa.hyper.native())
    with pytest.raises(RuntimeError, match="expected 17 tensors"):
        native.incsfa_loop(x, starts, state[:-1], lrs, hyper, out)
    wrong = list(state)
    counts = list(native.INCSFA_STATE).index("whitening.counts")
    wrong[counts] = wrong[counts].to(torch.int32)
    with pytest.raises(RuntimeError, match=r"'whitening\.counts' must be Long"):
        native.incsfa_loop(x, starts, wrong, lrs, hyper, out)
    for key, value in sfa.state_dict().items():  # refused before any change
        assert torch.equal(value, before[key]), key
    ccipca = CCIPCA(IN, 3)
    table = ccipca.hyper.native()
    with pytest.raises(RuntimeError, match="unknown CCIPCA hyperparameter 'eigen'"):
        native.ccipca_hyper({**table, "eigen": 1.0})


def test_an_off_setting_is_an_absent_entry() -> None:
    # None (off) is left out of the table; there is no "<= 0 means off" in the loops.
    plain = CCIPCA(IN, 3, orthonormalize_every=None).hyper.native()
    assert "orthonormalize_every" not in plain
    native = _native.native_module()
    ccipca = CCIPCA(IN, 3, dtype=torch.float64)
    table = {**ccipca.hyper.native(), "orthonormalize_every": 0.0}
    with pytest.raises(RuntimeError, match="'orthonormalize_every' must be a whole number >= 1"):
        native.ccipca_hyper(table)
