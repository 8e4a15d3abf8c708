"""The nn.Module contract, one generic suite over CCIPCA, IncSFA and ReceptiveFields (cf.
test_modules.py)."""

from __future__ import annotations

import io
import re
from pathlib import Path

import pytest
import torch
from torch import Tensor, nn

from torch_incsfa import CCIPCA, CIMCA, IncSFA, ReceptiveFields

N_TRAIN = 200


def _linear_map(layer: nn.Module) -> Tensor:
    """The matrix ``M`` of the eval-mode map ``y = x @ M.T + b``, from public API."""
    return _affine_map(layer)[0]


def _affine_map(layer: nn.Module) -> tuple[Tensor, Tensor]:
    """``(M, b)`` of the eval-mode map ``y = x @ M.T + b``, from public API; for
    receptive fields, each field's map placed at the field's pixels (``layer.index``)."""
    if isinstance(layer, ReceptiveFields):
        blocks, offsets = [], []
        for f, pixels in enumerate(layer.index):
            sub = layer.layers[0 if layer.share_weights else f]
            matrix, offset = _affine_map(sub)  # (J, d), (J,)
            block = matrix.new_zeros(len(matrix), layer.in_features)
            block[:, pixels] = matrix
            blocks.append(block)
            offsets.append(offset)
        return torch.cat(blocks), torch.cat(offsets)  # field-major (F J, I), (F J,)
    if isinstance(layer, IncSFA):
        matrix = layer.weight
    elif layer.whiten:
        matrix = layer.components / layer.eigenvalues.sqrt()[:, None]
    else:
        matrix = layer.components
    return matrix, -layer.mean @ matrix.T


def _n_samples(layer: nn.Module) -> int:
    if isinstance(layer, ReceptiveFields):
        layer = layer.layers[-1]
    return int((layer.whitening if isinstance(layer, IncSFA) else layer).n_samples)


def _moment_names(layer: nn.Module) -> set[str]:
    """The K x K subspace statistics, float64 whatever the layer's dtype."""
    return {f"{path}.{name}" if path else name for path, module in layer.named_modules()
            for name in getattr(module, "_moment_buffers", ())}  # fmt: skip


def _float_buffers(layer: nn.Module) -> dict[str, Tensor]:
    """The floating buffers in the layer's dtype (all but the moments)."""
    moments = _moment_names(layer)
    return {k: v for k, v in layer.named_buffers() if v.is_floating_point() and k not in moments}


@pytest.fixture
def trained(trained_layer) -> nn.Module:
    """The layer after ``small_stream[:N_TRAIN]``, in training mode."""
    assert _n_samples(trained_layer) == N_TRAIN
    return trained_layer


# --- factory kwargs and dtype conversions ---------------------------------------------
def test_buffers_follow_dtype_factory_kwarg(make_layer) -> None:
    layer = make_layer(dtype=torch.float64)
    dtypes = {name: buf.dtype for name, buf in layer.named_buffers()}
    for name, dtype in dtypes.items():
        assert dtype in (torch.float64, torch.int64, torch.bool), (name, dtype)
    assert any(d == torch.float64 for d in dtypes.values())
    assert all(dtypes[k] == torch.int64 for k in dtypes if k.endswith(("counts", "n_samples")))


def test_buffers_follow_device_factory_kwarg(make_layer) -> None:
    layer = make_layer(device="meta")
    assert {buf.device.type for buf in layer.buffers()} == {"meta"}
    cpu = make_layer(device="cpu")
    assert {buf.device.type for buf in cpu.buffers()} == {"cpu"}


def test_float64_end_to_end(make_layer, small_stream) -> None:
    layer = make_layer(dtype=torch.float64)
    y = layer(small_stream[:N_TRAIN].double())
    assert y.dtype == torch.float64 and torch.isfinite(y).all()
    assert all(b.dtype == torch.float64 for b in _float_buffers(layer).values())
    layer.eval()
    probe = small_stream[N_TRAIN:].double()
    out = layer(probe)
    assert out.dtype == torch.float64
    matrix, offset = _affine_map(layer)
    torch.testing.assert_close(out, probe @ matrix.T + offset)
    assert _linear_map(layer).dtype == torch.float64


# The first outputs come from whitening components that started from the residual of
# one or two samples: float32 and float64 differ there by more than their rounding
# (measured: 2.2e-3 at step 2 of ReceptiveFields on the portable build, below 1e-3 on
# -march=native). Compared from the step where every component has had a few samples.
WARM_UP = 10


def test_float32_and_float64_learn_the_same(request, make_layer, small_stream) -> None:
    single, double = make_layer(), make_layer(dtype=torch.float64)
    y32 = single(small_stream[:N_TRAIN])
    y64 = double(small_stream[:N_TRAIN].double())
    assert bool(torch.isfinite(y32).all())
    torch.testing.assert_close(y64[WARM_UP:].float(), y32[WARM_UP:], rtol=1e-3, atol=1e-3)
    single.eval(), double.eval()
    probe = small_stream[N_TRAIN:]
    torch.testing.assert_close(double(probe.double()).float(), single(probe), rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("convert", ["float", "double", "half", "to_bfloat16"])
def test_the_subspace_moments_stay_float64(trained, snapshot, convert) -> None:
    before = snapshot(trained)
    moments = _moment_names(trained)
    if not moments:
        pytest.skip("no subspace statistics")
    trained.to(torch.bfloat16) if convert == "to_bfloat16" else getattr(trained, convert)()
    state = trained.state_dict()
    for name in moments:
        assert state[name].dtype == torch.float64, name
        assert torch.equal(state[name], before[name]), f"{name} was rounded"


@pytest.mark.parametrize("convert", ["to_float64", "double"])
def test_to_float64_converts_the_statistics(trained, small_stream, snapshot, convert) -> None:
    before = snapshot(trained)
    trained.to(torch.float64) if convert == "to_float64" else trained.double()
    for name, value in trained.state_dict().items():
        if before[name].is_floating_point():
            assert value.dtype == torch.float64, name
            assert torch.equal(value, before[name].double()), name  # exact up-cast
        else:
            assert torch.equal(value, before[name]), name
    probe = small_stream[N_TRAIN:]
    assert trained(probe.double()).dtype == torch.float64
    assert trained(probe).dtype == torch.float32  # the output follows the input dtype


@pytest.mark.parametrize("convert", ["half", "to_bfloat16"])
def test_half_keeps_statistics_in_float32(trained, snapshot, convert) -> None:
    before = snapshot(trained)
    trained.half() if convert == "half" else trained.to(torch.bfloat16)
    for name, value in trained.state_dict().items():
        assert value.dtype == before[name].dtype, name
        assert torch.equal(value, before[name]), f"{name} was rounded through half precision"


def test_half_of_a_float64_layer_gives_float32(make_layer) -> None:
    layer = make_layer(dtype=torch.float64).half()
    assert {b.dtype for b in _float_buffers(layer).values()} == {torch.float32}


def test_half_keeps_large_statistics_finite(make_layer, small_stream) -> None:
    # float16 overflows above 65504: statistics of large inputs must survive .half().
    layer = make_layer()
    layer(small_stream[:N_TRAIN] * 1e5)
    before = {k: v.clone() for k, v in _float_buffers(layer).items()}
    layer.half()
    for name, value in _float_buffers(layer).items():
        assert torch.isfinite(value).all(), name
        assert torch.equal(value, before[name]), name


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_reduced_precision_inputs(trained, small_stream, dtype, mode) -> None:
    trained.half()
    trained.train(mode == "train")
    x = small_stream[N_TRAIN : N_TRAIN + 20].to(dtype)
    y = trained(x)
    assert y.dtype == dtype
    assert all(b.dtype == torch.float32 for b in _float_buffers(trained).values())
    # Row by row in training mode, at once in eval mode: the float32 map of the upcast
    # input, rounded once to the input dtype.
    trained.eval()
    matrix, offset = _affine_map(trained)
    exact = x.float() @ matrix.T + offset
    tolerance = 2e-2 if dtype == torch.bfloat16 else 2e-3
    torch.testing.assert_close(y[-1].float(), exact[-1], rtol=tolerance, atol=tolerance)
    if mode == "eval":
        torch.testing.assert_close(y.float(), exact, rtol=tolerance, atol=tolerance)


# --- state_dict, save / load ----------------------------------------------------------
def test_state_dict_round_trip(trained, make_layer, small_stream) -> None:
    fresh = make_layer()
    fresh.load_state_dict(trained.state_dict())
    trained.eval(), fresh.eval()
    probe = small_stream[N_TRAIN:]
    assert torch.equal(fresh(probe), trained(probe))


def test_torch_save_load_round_trip(trained, make_layer, small_stream) -> None:
    buffer = io.BytesIO()
    torch.save(trained.state_dict(), buffer)
    buffer.seek(0)
    loaded = torch.load(buffer, weights_only=True)
    fresh = make_layer()
    fresh.load_state_dict(loaded)
    for name, value in trained.state_dict().items():
        assert torch.equal(fresh.state_dict()[name], value), name
    trained.eval(), fresh.eval()
    probe = small_stream[N_TRAIN:]
    assert torch.equal(fresh(probe), trained(probe))
    # and training continues identically from the restored state
    trained.train(), fresh.train()
    assert torch.equal(fresh(probe), trained(probe))


# --- train / eval ---------------------------------------------------------------------
def test_train_mode_changes_buffers_eval_mode_does_not(trained, small_stream, snapshot) -> None:
    probe = small_stream[N_TRAIN : N_TRAIN + 10]
    before = snapshot(trained)
    trained.eval()
    trained(probe)
    assert all(torch.equal(v, before[k]) for k, v in trained.state_dict().items())
    trained.train()
    trained(probe)
    after = trained.state_dict()
    changed = {k for k in before if not torch.equal(after[k], before[k])}
    assert any(k.endswith("n_samples") for k in changed)
    assert any(k.endswith("vectors") for k in changed)
    if isinstance(trained, IncSFA) and trained.rule == "cimca":
        assert {"mca_weights", "running_slowness", "n_derivatives"} <= changed
    elif isinstance(trained, IncSFA):  # the eigen rule solves only every 16 K samples
        expected = {"derivative_covariance", "n_derivatives", "whitening.frame_covariance"}
        assert expected <= changed


def test_update_learns_in_eval_mode(make_layer, small_stream, assert_states_close) -> None:
    by_forward, by_update = make_layer(), make_layer().eval()
    by_forward(small_stream[:N_TRAIN])
    assert by_update.update(small_stream[:N_TRAIN]) is None
    assert not by_update.training
    assert_states_close(by_forward, by_update, rtol=0, atol=0)


def test_no_buffer_requires_grad(make_layer, small_stream) -> None:
    layer = make_layer()
    layer(small_stream[:N_TRAIN].clone().requires_grad_())
    layer.update(small_stream[:10].clone().requires_grad_())
    assert not any(b.requires_grad for b in layer.buffers())
    assert list(layer.parameters()) == []


def _check_gradient(layer: nn.Module, small_stream: Tensor) -> None:
    layer.eval()
    x = small_stream[N_TRAIN].clone().requires_grad_()
    jacobian = torch.autograd.functional.jacobian(layer, x)  # (out, in)
    torch.testing.assert_close(jacobian, _linear_map(layer), rtol=1e-5, atol=1e-6)
    batch = small_stream[N_TRAIN:].clone().requires_grad_()
    layer(batch).sum().backward()
    expected = _linear_map(layer).sum(0).expand_as(batch)
    torch.testing.assert_close(batch.grad, expected, rtol=1e-5, atol=1e-6)
    assert not any(b.requires_grad for b in layer.buffers())


def test_eval_output_is_differentiable(trained, small_stream) -> None:
    _check_gradient(trained, small_stream)


def test_whitened_ccipca_output_is_differentiable(small_stream) -> None:
    layer = CCIPCA(6, 3, whiten=True)
    layer(small_stream[:N_TRAIN])
    _check_gradient(layer, small_stream)


def test_eval_output_is_the_affine_map(trained, small_stream) -> None:
    trained.eval()
    x = small_stream[N_TRAIN:]
    matrix, offset = _affine_map(trained)
    expected = x @ matrix.T + offset  # (T, I) @ (I, out) -> (T, out)
    torch.testing.assert_close(trained(x), expected, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(trained(x[0]), expected[0], rtol=1e-5, atol=1e-5)
    if isinstance(trained, IncSFA):
        assert torch.equal(trained(x), (x - trained.mean) @ trained.weight.T)


def test_eval_forward_works_under_vmap(trained, small_stream) -> None:
    # torchrl's value estimators call value networks under torch.vmap.
    trained.eval()
    x = small_stream[N_TRAIN:]
    torch.testing.assert_close(torch.vmap(trained)(x), trained(x), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("shape", [(3, 4), (2, 3, 4), (2, 1, 3, 2)])
def test_eval_maps_any_leading_dims(trained, small_stream, unchanged, shape) -> None:
    # torchrl hands [B, T] batches (and more dims) to the eval map, with or without vmap.
    trained.eval()
    rows = small_stream[N_TRAIN : N_TRAIN + int(torch.tensor(shape).prod())]  # (N, I)
    with unchanged(trained):
        y = trained(rows.reshape(*shape, -1))
        nested = torch.vmap(torch.vmap(trained))(rows.reshape(*shape, -1))
    matrix, offset = _affine_map(trained)
    expected = rows @ matrix.T + offset  # (N, I) @ (I, J) -> (N, J)
    torch.testing.assert_close(y, expected.reshape(*shape, -1), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(nested, y, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("call", ["forward", "update"])
def test_learning_under_vmap_raises_clearly(trained, small_stream, unchanged, call) -> None:
    learn = trained if call == "forward" else trained.update
    x = small_stream[N_TRAIN : N_TRAIN + 12].reshape(2, 6, -1)
    name = type(trained).__name__
    with unchanged(trained), pytest.raises(RuntimeError, match=rf"^{name}: cannot learn under"):
        torch.vmap(learn)(x)


def test_reset_running_stats_in_place(trained) -> None:
    buffers = dict(trained.named_buffers())
    trained.reset_running_stats()
    for name, buf in trained.named_buffers():
        assert buf is buffers[name], name
    assert all(int(b) == 0 for k, b in buffers.items() if k.endswith("n_samples"))


def test_repr_shows_hyperparameters(make_layer) -> None:
    text = repr(make_layer())
    assert "in_features=6" in text
    plain = "amnesia=(inf, inf, 0.0, 1.0)"  # IncSFA's default: plain running averages
    if make_layer.__name__ == "CCIPCA":
        expected = ["CCIPCA(", "n_components=3", "whiten=False", "orthonormalize_every=3"]
        expected += ["rayleigh_ritz=True", "amnesia=(20.0, 500.0, 2.0, 10000.0)"]
    elif make_layer.__name__.startswith("ReceptiveFields"):
        shared = make_layer.__name__.endswith("shared")
        expected = ["ReceptiveFields(", "out_features=4", "layer=IncSFA", "image_size=(2, 3)"]
        expected += ["field_size=(2, 2)", "n_fields=2", f"share_weights={shared}", "IncSFA("]
        expected += ["rule='eigen'", plain]
    elif make_layer.__name__ == "IncSFA":
        expected = ["IncSFA(", "out_features=2", "whitening_dim=4", "rule='eigen'", plain]
        assert "lr=" not in text and "gamma=" not in text  # no CIMCA knobs under eigen
    else:
        expected = ["IncSFA(", "out_features=2", "whitening_dim=4", "rule='cimca'", "lr=0.02"]
        expected += ["gamma=auto", plain]
    for part in expected:
        assert part in text, (part, text)


# --- mismatched checkpoints -----------------------------------------------------------
def _fields(**kwargs) -> ReceptiveFields:
    settings = {"image_size": (2, 3), "field_size": 2, "stride": 1, "out_features": 2}
    settings |= {"whitening_dim": 3} | kwargs
    return ReceptiveFields(IncSFA, **settings)


MISMATCHED = {
    "ReceptiveFields": {
        "field_size": lambda: _fields(field_size=(1, 3)),  # also 2 fields, of 3 pixels
        "out_features": lambda: _fields(out_features=1),
    },
    "ReceptiveFields-shared": {
        "field_size": lambda: _fields(field_size=(1, 3), share_weights=True),
        "whitening_dim": lambda: _fields(whitening_dim=2, out_features=1, share_weights=True),
    },
    "CCIPCA": {
        "in_features": lambda: CCIPCA(7, 3),
        "n_components": lambda: CCIPCA(6, 2),
    },
    "IncSFA": {
        "in_features": lambda: IncSFA(7, 2, whitening_dim=4),
        "out_features": lambda: IncSFA(6, 3, whitening_dim=4),
        "whitening_dim": lambda: IncSFA(6, 2, whitening_dim=5),
    },
}
MISMATCHED["IncSFA-cimca"] = MISMATCHED["IncSFA"]


def test_mismatched_shapes_are_refused(trained, make_layer, small_stream, unchanged) -> None:
    for what, make_source in MISMATCHED[make_layer.__name__].items():
        source = make_source()
        source(torch.randn(30, source.in_features))
        checkpoint = source.state_dict()
        differing = {k for k, v in trained.state_dict().items() if checkpoint[k].shape != v.shape}
        with unchanged(trained), pytest.raises(RuntimeError) as info:
            trained.load_state_dict(checkpoint)
        message = str(info.value)
        named = re.search(r"buffer '([\w.]+)' has shape", message)
        assert named, message
        assert named.group(1) in differing, (what, message)
        assert "(layer: in_features=6" in message
    trained(small_stream[N_TRAIN:])  # the refused layer still works


@pytest.mark.parametrize(
    "case", ["missing", "nan", "inf", "unexpected", "not_a_tensor", "negative", "float_count"]
)
def test_bad_checkpoints_are_refused(trained, case, unchanged) -> None:
    checkpoint = {k: v.clone() for k, v in trained.state_dict().items()}
    key = "whitening.vectors" if isinstance(trained, IncSFA) else "vectors"
    if isinstance(trained, ReceptiveFields):  # the last layer: no earlier one may load
        key = f"layers.{len(trained.layers) - 1}.whitening.vectors"
    if case in ("negative", "float_count"):
        key = key.replace("vectors", "counts")
    if case == "negative":
        checkpoint[key][-1] = -3
        pattern = rf"checkpoint buffer '{re.escape(key)}' holds a negative count \(-3\)"
    elif case == "float_count":
        checkpoint[key] = checkpoint[key].double()
        pattern = rf"checkpoint buffer '{re.escape(key)}' has dtype torch.float64, expected"
    elif case == "missing":
        del checkpoint[key]
        pattern = rf"missing buffer '{re.escape(key)}'"
    elif case in ("nan", "inf"):
        checkpoint[key][-1, -1] = float(case)
        pattern = rf"checkpoint buffer '{re.escape(key)}' holds NaN or inf"
    elif case == "unexpected":
        checkpoint["extra_statistic"] = torch.zeros(3)
        pattern = r"unexpected key\(s\) \['extra_statistic'\]"
    else:
        checkpoint[key] = checkpoint[key].tolist()
        pattern = rf"checkpoint entry '{re.escape(key)}' is a list"
    # every other buffer of the checkpoint differs from the target's, to catch partial loads
    for name, value in checkpoint.items():
        if isinstance(value, Tensor) and value.is_floating_point() and name != key:
            value.add_(1.0)
    with unchanged(trained), pytest.raises(RuntimeError, match=pattern):
        trained.load_state_dict(checkpoint)


def test_non_strict_load_skips_missing_keys(trained, make_layer) -> None:
    checkpoint = dict(trained.state_dict())
    key = next(iter(checkpoint))
    del checkpoint[key]
    fresh = make_layer()
    before = fresh.state_dict()[key].clone()
    result = fresh.load_state_dict(checkpoint, strict=False)
    assert result.missing_keys == [key]
    assert torch.equal(fresh.state_dict()[key], before)
    for name in checkpoint:
        assert torch.equal(fresh.state_dict()[name], checkpoint[name]), name


# --- checkpoints of the previous format ----------------------------------------------
DATA = Path(__file__).parent / "data"


@pytest.mark.parametrize("rule", ["eigen", "cimca"])
def test_version_1_incsfa_checkpoint_loads(rule) -> None:
    # tests/data/incsfa_v1.pt: IncSFA(6, 2, whitening_dim=4, lr=0.02) of torch-incsfa
    # 0.1.0 (commit f1248f1) after 300 samples, before the subspace statistics existed.
    old = torch.load(DATA / "incsfa_v1.pt", weights_only=True)
    assert old._metadata[""]["version"] == 1 and "derivative_covariance" not in old
    kwargs = {"rule": CIMCA(lr=0.02)} if rule == "cimca" else {}
    sfa = IncSFA(6, 2, whitening_dim=4, **kwargs)
    sfa.load_state_dict(old)
    for key, value in old.items():
        assert torch.equal(sfa.state_dict()[key], value), key
    # The new statistics start empty: no frame yet, nothing averaged.
    assert int(sfa.whitening.frame_count) == 0 and int(sfa.derivative_count) == 0
    assert torch.count_nonzero(sfa.whitening.frame) == 0
    # and the layer goes on learning from there, with finite buffers
    sfa(torch.randn(200, 6, generator=torch.Generator().manual_seed(0)))
    assert all(torch.isfinite(b).all() for b in sfa.buffers() if b.is_floating_point())
    if rule == "eigen":
        assert int(sfa.derivative_count) > 0


def test_version_1_ccipca_checkpoint_loads() -> None:
    old = torch.load(DATA / "ccipca_v1.pt", weights_only=True)
    pca = CCIPCA(6, 3)
    pca.load_state_dict(old)
    torch.testing.assert_close(pca.vectors, old["vectors"], rtol=0, atol=0)
    assert int(pca.frame_count) == 0


def test_current_checkpoint_missing_a_buffer_is_refused(unchanged) -> None:
    # Only a checkpoint that says it is of version 1 gets the defaults filled in.
    sfa = IncSFA(6, 2, whitening_dim=4)
    checkpoint = sfa.state_dict()
    del checkpoint["derivative_covariance"]
    with unchanged(sfa), pytest.raises(RuntimeError, match="missing buffer 'derivative_cov"):
        sfa.load_state_dict(checkpoint)
