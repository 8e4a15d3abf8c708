"""Property-based tests: whatever the input, a learning call either succeeds and leaves
every buffer finite, or raises and leaves every buffer bit-identical.

Random shapes, dtypes, magnitudes (tiny to beyond the float32 range), NaN / inf, constant
streams, episode starts and hyperparameters, over CCIPCA, IncSFA (both rules) and
ReceptiveFields (independent and shared weights) on both backends. The number of
examples comes from the Hypothesis profile: ``ci`` (the default, a bounded budget) or
``HYPOTHESIS_PROFILE=thorough`` for a long local run.
"""

from __future__ import annotations

import os

import pytest
import torch
from torch import Tensor, nn

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, example, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from torch_incsfa import CCIPCA, CIMCA, IncSFA, ReceptiveFields, backends  # noqa: E402

# CI runs a fixed set of examples (derandomized): a failure there reproduces.
settings.register_profile(
    "ci",
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile(
    "thorough", max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow]
)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

IN = 6  # a 2 x 3 image for the receptive fields
KINDS = ("CCIPCA", "IncSFA", "IncSFA-cimca", "ReceptiveFields", "ReceptiveFields-shared")
SCALES = (0.0, 1e-30, 1e-12, 1e-3, 1.0, 1e3, 1e7, 1e8, 1e9, 1e10, 1e20, 1e39)
SPECIALS = (None, float("nan"), float("inf"), -float("inf"), 3e38, 1e300)


def _layer(kind: str, dtype: torch.dtype, amnesia, every) -> nn.Module:
    torch.manual_seed(0)
    common = {"dtype": dtype, "amnesia": amnesia}
    if kind == "CCIPCA":
        return CCIPCA(IN, 3, orthonormalize_every=every, **common)
    if kind.startswith("IncSFA"):
        rule = {"rule": CIMCA(lr=0.02)} if kind.endswith("cimca") else {}
        return IncSFA(IN, 2, whitening_dim=4, orthonormalize_every=every, **rule, **common)
    return ReceptiveFields(
        IncSFA, image_size=(2, 3), field_size=2, stride=1, share_weights=kind.endswith("shared"),
        out_features=2, whitening_dim=3, **common,
    )  # fmt: skip


def _state(module: nn.Module) -> dict[str, Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _finite(module: nn.Module) -> list[str]:
    return [k for k, v in module.state_dict().items()
            if v.is_floating_point() and not bool(torch.isfinite(v).all())]  # fmt: skip


@st.composite
def cases(draw):
    kind = draw(st.sampled_from(KINDS))
    backend = draw(st.sampled_from(("native", "torch")))
    stats = draw(st.sampled_from((torch.float32, torch.float64)))
    amnesia = draw(st.sampled_from((None, (20.0, 200.0, 2.0, 1000.0))))
    every = draw(st.sampled_from(("auto", 3, 17)))
    streams = kind != "CCIPCA" and kind != "ReceptiveFields-shared" and draw(st.booleans())
    lead = (draw(st.integers(0, 3)),) if streams else ()
    steps = draw(st.integers(0, 40))
    dtype = draw(st.sampled_from((torch.float32, torch.float64, torch.float16)))
    scale = draw(st.sampled_from(SCALES))
    constant = draw(st.booleans())
    special = draw(st.sampled_from(SPECIALS))
    warm = draw(st.sampled_from((0, 30, 200)))
    seed = draw(st.integers(0, 2**16))
    starts = draw(st.booleans()) and kind.startswith(("IncSFA", "ReceptiveFields"))
    return kind, backend, stats, amnesia, every, lead, steps, dtype, scale, constant, special, \
        warm, seed, starts  # fmt: skip


@given(cases())
# Found by a CI run: two streams of the independent fields, one spike of 3e38 in float64,
# where a later field refused after the earlier fields had learned.
@example(("ReceptiveFields", "native", torch.float64, None, "auto", (2,), 30, torch.float32,
          0.0, False, 3e38, 200, 1, False))  # fmt: skip
def test_a_call_succeeds_with_finite_buffers_or_raises_and_changes_nothing(case) -> None:
    kind, backend, stats, amnesia, every, lead, steps, dtype, scale, constant, special, warm, \
        seed, starts = case  # fmt: skip
    layer = _layer(kind, stats, amnesia, every)
    # The implementation is the process-wide setting, applied when the layer learns.
    with backends.native.using(backend):
        g = torch.Generator().manual_seed(seed)
        if warm:
            layer(torch.randn(warm, IN, generator=g, dtype=torch.float64).to(stats))
        shape = (*lead, steps, IN)
        base = torch.ones(shape, dtype=torch.float64) if constant else torch.randn(
            shape, generator=g, dtype=torch.float64)  # fmt: skip
        x = base * scale
        if special is not None and x.numel():
            x.view(-1)[int(torch.randint(x.numel(), (1,), generator=g))] = special
        x = x.to(dtype)  # float16: large values become inf, tiny ones 0
        is_init = None
        if starts:
            is_init = torch.rand((*lead, steps), generator=g) < 0.2
        before = _state(layer)
        try:
            y = layer(x, is_init) if is_init is not None else layer(x)
        except (ValueError, RuntimeError, TypeError):
            after = layer.state_dict()
            changed = [k for k in before if not torch.equal(after[k], before[k])]
            assert not changed, f"a refused call changed {changed}"
            return
        assert not _finite(layer), f"non-finite buffers {_finite(layer)} after a successful call"
        assert y.shape[:-1] == x.shape[:-1]
        assert bool(torch.isfinite(y).all()), "non-finite outputs of a successful call"
