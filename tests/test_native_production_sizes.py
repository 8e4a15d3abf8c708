"""The compiled loops (backends.native "native") against the reference ("torch") at the
sizes the layers are used at: I = 900 inputs, K = 40 whitening components, J = 8 slow
features (the room images of the paper), and an I that is not a multiple of 64.

tests/test_native_backend.py checks every branch of the rules at 12 inputs and K <= 5,
where the native kernels' column blocks (64 bytes: 8 float64 or 16 float32 lanes, four
blocks per sweep) and row tiles never fill up; here each stream runs long enough for
several re-orthonormalisations (IncSFA's eigen rule: every 16 K samples, at doubling
counts before), so a kernel that only handles part of the columns or rows diverges.

The stream: a few slow sinusoids with the largest variances and many white Gaussian
sources of geometrically decreasing variances, mixed by orthonormal directions into
the I inputs, plus small isotropic noise. Each of the K components has its own
eigenvalue (no degenerate subspace in which CCIPCA's vectors would rotate freely and
turn rounding into O(1) differences), and the first K samples span K directions well,
so both backends follow the same trajectory and their float rounding stays small.
(With the slow sinusoids alone, or a spectrum that continues past the K-th component,
float32 rounding grew to O(1) differences in the last components, in the float32
reference against the float64 one just as much as in native against reference.)
Measured on this stream (seeds fixed), native against reference, relative to the
largest entry of each buffer: IncSFA, its parallel streams and ReceptiveFields <= 1.4e-12
in float64 and <= 1.9e-4 in float32; CCIPCA (Rayleigh-Ritz, rows up to sign) <= 4.6e-10
in float64 and, at I = 130, <= 1.1e-4 in float32 (at I = 900 see FLOAT32_K40_TOLERANCE).
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import Tensor

from torch_incsfa import CCIPCA, CIMCA, IncSFA, ReceptiveFields, _native, backends

pytestmark = pytest.mark.skipif(
    not _native.is_available(), reason="the native kernels could not be built here"
)

# (in_features, whitening_dim, out_features, time steps): K = 40 at 900 inputs, and an I
# that leaves a partial column block (130 = 2 x 64 + 2) in every dtype.
PRODUCTION = (900, 40, 8, 1400)
ODD = (130, 12, 4, 1500)
SIZES = {"I900-K40": PRODUCTION, "I130-K12": ODD}
DTYPES = [torch.float64, torch.float32]
# Relative to the largest entry of each buffer, 20 and 10 times what was measured (the
# module docstring): a rounding difference grows over the stream, a bug is O(1).
TOLERANCE = {torch.float64: 1e-8, torch.float32: 2e-3}
CIMCA_RULE = {"rule": CIMCA(lr=0.002)}
RULES = {"eigen": {}, "cimca": CIMCA_RULE}


def _mixture(steps: int, in_features: int, *, streams: int | None = None, seed: int = 0) -> Tensor:
    """``(T, I)`` (or ``(B, T, I)``) float64: 6 slow sinusoids (variances 4 .. 1.44) and
    48 white sources (standard deviations 1 .. 0.05, geometric) along orthonormal
    directions, an offset, and noise of standard deviation 0.01 in every input."""
    g = torch.Generator().manual_seed(seed)
    lead = () if streams is None else (streams,)
    n_slow, n_white = 6, 48
    t = torch.arange(steps, dtype=torch.float64)
    frequencies = torch.linspace(0.01, 0.08, n_slow, dtype=torch.float64)
    phase = 2 * math.pi * torch.rand(*lead, 1, n_slow, generator=g, dtype=torch.float64)
    amplitude = math.sqrt(2) * torch.linspace(2.0, 1.2, n_slow, dtype=torch.float64)
    slow = torch.sin(t[:, None] * frequencies + phase) * amplitude  # (..., T, 6)
    scale = torch.logspace(0.0, math.log10(0.05), n_white, dtype=torch.float64)
    white = torch.randn(*lead, steps, n_white, generator=g, dtype=torch.float64) * scale
    directions = torch.randn(in_features, n_slow + n_white, generator=g, dtype=torch.float64)
    mixing = torch.linalg.qr(directions)[0].T  # (54, I), orthonormal rows
    offset = torch.randn(in_features, generator=g, dtype=torch.float64)
    noise = 0.01 * torch.randn(*lead, steps, in_features, generator=g, dtype=torch.float64)
    return torch.cat([slow, white], -1) @ mixing + offset + noise  # (..., T, 54) @ (54, I)


def _pair(factory, **kwargs):
    """Two layers built alike from one seed: the first learns with the PyTorch reference,
    the second with the native loops (:func:`_learn_pair`)."""
    layers = []
    for _ in range(2):
        torch.manual_seed(0)
        layers.append(factory(**kwargs))
    return layers


def _learn_pair(reference, native, *args):
    """Each layer's outputs on ``args``, learned with its implementation."""
    with backends.native.using("torch"):
        y_reference = reference(*args)
    with backends.native.using("native"):
        y_native = native(*args)
    return y_reference, y_native


def deviation(native: Tensor, reference: Tensor) -> float:
    """Largest absolute difference relative to the largest entry of the reference."""
    native, reference = native.double(), reference.double()
    scale = float(reference.abs().max())
    if scale == 0.0:
        return float(native.abs().max())  # must stay exactly zero
    return float((native - reference).abs().max()) / scale


# The sign of a slow feature is fixed once, at the first solves (each later solve keeps
# the sign that agrees with the previous features). Those come after 2 K samples or
# fewer, where the K x K problem can be ill-conditioned: measured, the portable build
# (no -march=native, so no fused multiply-adds) against the reference, float32,
# ReceptiveFields field 2: its 4th feature at step 50 differs by 0.54 (relative), and
# the well-determined feature it became by step 700 has the opposite sign (deviation
# 1.95, the rest within 1e-4). Which sign a feature starts with is rounding; that it
# keeps it is tested with exact references in tests/test_subspace.py. So slow features
# (rows of mca_weights) and the outputs (columns) are compared up to their signs, and the
# outputs from step 4 K on (measured there: 9.8e-2 in the first 50 steps, then <= 3.4e-4
# and from step 100 on <= 1e-5; tests/test_native_backend.py compares every step of
# shorter streams).
def _row_signs(native: Tensor, reference: Tensor) -> Tensor:
    """``(K,)`` +-1 turning each row of ``native`` towards the same row of ``reference``."""
    return torch.where((native.double() * reference.double()).sum(1) < 0, -1.0, 1.0)


def _column_signs(native: Tensor, reference: Tensor) -> Tensor:
    """``(J,)`` +-1 turning each column (the last axis) of ``native`` towards the same
    column of ``reference``."""
    columns = native.shape[-1]
    return _row_signs(native.reshape(-1, columns).T, reference.reshape(-1, columns).T)


def state_deviations(native: torch.nn.Module, reference: torch.nn.Module) -> dict[str, float]:
    """``deviation`` of every floating buffer, slow features up to their signs; integer
    and bool buffers must be equal."""
    sn, sr = native.state_dict(), reference.state_dict()
    assert sn.keys() == sr.keys()
    out = {}
    for key, value in sr.items():
        assert sn[key].dtype == value.dtype and sn[key].shape == value.shape, key
        if value.is_floating_point():
            mine = sn[key]
            if key.endswith("mca_weights"):
                mine = _row_signs(mine, value)[:, None] * mine.double()
            out[key] = deviation(mine, value)
        else:
            assert torch.equal(sn[key], value), (key, sn[key], value)
    return out


def assert_agree(native, reference, y_native, y_reference, dtype) -> dict[str, float]:
    """Every buffer and the outputs (from step 4 K on) within the dtype's tolerance, slow
    features and output columns up to their signs (see above)."""
    deviations = state_deviations(native, reference)
    k = max(int(layer.whitening.vectors.shape[0]) for layer in _incsfa_layers(native))
    assert bool(torch.isfinite(y_native).all())
    y_native, y_reference = y_native[..., 4 * k :, :], y_reference[..., 4 * k :, :]
    y_native = _column_signs(y_native, y_reference) * y_native.double()
    deviations["output"] = deviation(y_native, y_reference)
    too_far = {k: f"{v:.2e}" for k, v in deviations.items() if not v <= TOLERANCE[dtype]}
    assert not too_far, f"{dtype}: native differs from the reference by {too_far}"
    return deviations


def _incsfa_layers(module: torch.nn.Module) -> list[IncSFA]:
    return [m for m in module.modules() if isinstance(m, IncSFA)]


def _assert_sign_invariant_rows_close(a: Tensor, b: Tensor, dtype: torch.dtype) -> None:
    # A weaker, sign-invariant view of the same rows: the directions agree whatever the
    # sign convention (it fails when a row is a different vector, not only flipped).
    a, b = a.double(), b.double()
    a = a / a.norm(dim=1, keepdim=True)
    b = b / b.norm(dim=1, keepdim=True)
    cosines = (a * b).sum(1).abs()
    assert float((1 - cosines).max()) <= TOLERANCE[dtype], cosines.min()


# --- IncSFA, one stream -----------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES, ids=["float64", "float32"])
@pytest.mark.parametrize("rule", sorted(RULES))
@pytest.mark.parametrize("size", sorted(SIZES))
def test_incsfa_native_matches_reference_at_production_size(size, rule, dtype) -> None:
    torch.set_num_threads(1)
    in_features, k, j, steps = SIZES[size]
    assert steps >= 2 * 16 * k  # passes the doubling re-orthonormalisations and 16 K ones
    x = _mixture(steps, in_features).to(dtype)
    reference, native = _pair(
        lambda **kw: IncSFA(in_features, j, whitening_dim=k, dtype=dtype, **RULES[rule], **kw)
    )
    y_reference, y_native = _learn_pair(reference, native, x)
    assert_agree(native, reference, y_native, y_reference, dtype)
    for key in ("whitening.vectors", "mca_weights"):
        _assert_sign_invariant_rows_close(
            native.state_dict()[key], reference.state_dict()[key], dtype
        )
    # the stream did what it is meant to: every component started, and the slowest
    # feature found the slow sinusoids (their slowness 2 (1 - cos w) is below 0.01; a
    # random whitened direction's is about 1.8) or, under CIMCA's small rate, moves there
    assert int(native.whitening.counts.min()) >= steps - k
    assert float(native.running_slowness[0]) < (0.01 if rule == "eigen" else 0.5)
    if rule == "eigen":
        assert int(native.whitening.frame_count) > 16 * k  # a frame set early, carried on


# --- IncSFA, B parallel streams ---------------------------------------------------------
STREAM_SIZES = {"I900-K40": (900, 40, 8, 660), "I130-K12": (130, 12, 4, 500)}


@pytest.mark.parametrize("dtype", DTYPES, ids=["float64", "float32"])
@pytest.mark.parametrize("rule", sorted(RULES))
@pytest.mark.parametrize("size", sorted(STREAM_SIZES))
def test_parallel_streams_native_match_reference_at_production_size(size, rule, dtype) -> None:
    torch.set_num_threads(1)
    in_features, k, j, steps = STREAM_SIZES[size]
    assert steps >= 16 * k  # at least one regular re-orthonormalisation after the doubling
    x = _mixture(steps, in_features, streams=4, seed=1).to(dtype)  # (B, T, I)
    starts = torch.zeros(4, steps, dtype=torch.bool)
    starts[1, steps // 3] = starts[3, steps // 2] = True  # episodes end in two streams
    reference, native = _pair(
        lambda **kw: IncSFA(in_features, j, whitening_dim=k, dtype=dtype, **RULES[rule], **kw)
    )
    y_reference, y_native = _learn_pair(reference, native, x, starts)
    assert y_native.shape == (4, steps, j)
    assert_agree(native, reference, y_native, y_reference, dtype)
    assert native.n_streams == 4 and int(native.n_derivatives) == steps - 1


# --- CCIPCA alone -----------------------------------------------------------------------
# float32 at I = 900, K = 40 is compared against the float64 reference instead of the
# float32 one: there the frame's last rows (eigenvalue 8.6e-3 of 4.3) are determined by
# the stream only to ~1e-2 in float32, and which implementation lands closer is rounding
# luck that changes with the CPU and the build. Measured, deviation from the float64
# reference of the frame (plain / whiten the same) and of the sorted outputs (plain,
# whiten): on an AVX-512 machine the reference 2.8e-4, 1.2e-3 and the native loop
# 1.1e-2, 1.7e-2 (the strict xfail of issue 13, "native ~40x less accurate"); on an AVX2
# machine the reference 1.2e-2, 1.9e-2 / 6.3e-3 and the native loop 1.2e-2, 1.8e-2 /
# 7.7e-3, the portable build 1.4e-2, 2.0e-2 / 6.6e-3; native against the float32
# reference there 5.2e-4 (native build) and 2.6e-2 (portable). So both float32
# implementations must be within FLOAT32_K40_TOLERANCE of float64, 1.5 x the worst of
# these; the vectors and the frame covariance (the eigenvalues) within the usual 2e-3.
# Since components start from what of a sample is new against the frame (issue 23),
# this stream's 40th component lands elsewhere in the cluster of small eigenvalues it
# sits in (true 0.0115 - 0.0208; its estimate 0.0020 at 1,400 samples, 0.0086 before):
# rows 1 - 39 of the frame still agree with float64 to a cosine of 1 - 3e-4, the 40th to
# 0.990 (native) and 0.997 (PyTorch), which makes the frame deviate by 1.1e-1 / 6.3e-2
# and the sorted outputs by 1.7e-1 / 1.2e-1 (plain; whiten the same or less). Over six
# seeds of this mixture the new start captures the principal subspace as well or
# better (0.976 - 0.992 of it against 0.972 - 0.997, float64).
# The vectors then deviate by 2.0e-3 (native), just over the usual 2e-3.
FLOAT32_K40_TOLERANCE = {"frame": 0.15, "output": 0.25, "vectors": 3e-3}
CCIPCA_CASES = [(size, dtype) for size in sorted(SIZES) for dtype in DTYPES]


@pytest.mark.parametrize(("size", "dtype"), CCIPCA_CASES, ids=[f"{s}-{d}" for s, d in CCIPCA_CASES])
@pytest.mark.parametrize("whiten", [False, True], ids=["plain", "whiten"])
def test_ccipca_native_matches_reference_at_production_size(size, whiten, dtype) -> None:
    torch.set_num_threads(1)
    in_features, k, _, steps = SIZES[size]
    x = _mixture(steps, in_features, seed=2)
    # The defaults: re-orthonormalise every K samples, Rayleigh-Ritz on the subspace.
    # The Ritz vectors are eigenvectors of a K x K eigh whose sign LAPACK picks, and
    # neither backend fixes it: a perturbation at the rounding level can flip a row of
    # the frame (measured: the native loop fed one sample per call and in one chunk
    # flip different rows at I = 900). Rows are compared up to their sign, the frame
    # covariance in the sign-aligned frame, the outputs up to sign and order.
    reference, native = _pair(lambda **kw: CCIPCA(in_features, k, whiten=whiten, dtype=dtype, **kw))
    y_reference, y_native = _learn_pair(reference, native, x.to(dtype))
    if (size, dtype) != ("I900-K40", torch.float32):
        # Whitened, float64, K = 40: the 40th component's eigenvalue estimate (0.0020, in
        # a cluster of 0.0115 - 0.0208, see FLOAT32_K40_TOLERANCE) scales its output by
        # 22, and the two implementations' rounding there by as much: measured 4.1e-8.
        loose = {"output": 1e-7} if size == "I900-K40" and whiten else {}
        _assert_ccipca_close(native, reference, y_native, y_reference, loose)
    else:  # both float32 implementations against float64 (see FLOAT32_K40_TOLERANCE)
        torch.manual_seed(0)
        exact = CCIPCA(in_features, k, whiten=whiten, dtype=torch.float64)
        with backends.native.using("torch"):
            y_exact = exact(x)
        for layer, y in ((native, y_native), (reference, y_reference)):
            _assert_ccipca_close(layer, exact, y, y_exact, FLOAT32_K40_TOLERANCE)
    assert int(native.frame_count) > 0 and int(native.counts.min()) >= steps - k


def _assert_ccipca_close(layer, reference, y, y_reference, tolerances: dict[str, float]) -> None:
    """:func:`ccipca_deviations` within ``tolerances`` (by buffer; the rest within the
    layer's dtype's TOLERANCE)."""
    deviations = ccipca_deviations(layer, reference, y, y_reference)
    default = TOLERANCE[layer.vectors.dtype]
    too_far = {
        key: f"{v:.2e}" for key, v in deviations.items() if not v <= tolerances.get(key, default)
    }
    assert not too_far, f"{layer.vectors.dtype}: differs from the reference by {too_far}"


def ccipca_deviations(native, reference, y_native, y_reference) -> dict[str, float]:
    """``deviation`` of every floating buffer of a CCIPCA, rows up to their sign (see
    above); integer buffers must be equal."""
    sn, sr = native.state_dict(), reference.state_dict()
    signs = _row_signs(sn["vectors"], sr["vectors"])
    frame_signs = _row_signs(sn["frame"], sr["frame"])
    # the streams end on a re-orthonormalisation: the vectors are the frame's rows times
    # their norms, so a flip is one sign per component, shared by both
    assert torch.equal(signs, frame_signs)
    aligned = {
        "vectors": signs[:, None] * sn["vectors"].double(),
        "frame": frame_signs[:, None] * sn["frame"].double(),
        "frame_covariance": frame_signs[:, None] * sn["frame_covariance"].double() * frame_signs,
    }
    deviations = {key: deviation(value, sr[key]) for key, value in aligned.items()}
    deviations["running_mean"] = deviation(sn["running_mean"], sr["running_mean"])
    # Each row of the output is sorted by eigenvalue: where two estimates are within
    # rounding of each other their columns may swap; sorting |y| forgives that and signs.
    sort = lambda y: y.abs().sort(dim=1).values  # noqa: E731
    deviations["output"] = deviation(sort(y_native), sort(y_reference))
    for key in ("counts", "n_samples", "frame_count"):
        assert torch.equal(sn[key], sr[key]), key
    assert deviations.keys() | {"counts", "n_samples", "frame_count", "output"} >= sr.keys()
    return deviations


# --- ReceptiveFields of IncSFA layers ---------------------------------------------------
FIELDS = {"image_size": 20, "field_size": 10, "stride": 10}  # 2 x 2 fields of 100 pixels


@pytest.mark.parametrize("dtype", DTYPES, ids=["float64", "float32"])
@pytest.mark.parametrize("share_weights", [False, True], ids=["independent", "shared"])
def test_receptive_fields_native_match_reference(share_weights, dtype) -> None:
    torch.set_num_threads(1)
    k, steps = 20, 700
    images = _mixture(steps, 400, seed=3).reshape(steps, 20, 20).to(dtype)
    reference, native = _pair(
        lambda **kw: ReceptiveFields(
            IncSFA, share_weights=share_weights, out_features=4, whitening_dim=k, dtype=dtype,
            **FIELDS, **kw,
        )
    )  # fmt: skip
    assert native.n_fields == 4 and len(native.layers) == (1 if share_weights else 4)
    y_reference, y_native = _learn_pair(reference, native, images)
    assert y_native.shape == (steps, 16)
    assert_agree(native, reference, y_native, y_reference, dtype)
    for layer in native.layers:
        assert int(layer.whitening.frame_count) > 16 * k
