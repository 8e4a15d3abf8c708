"""Shared fixtures: synthetic streams with closed-form answers, small layers, state guards.

Data are built in float64 from seeded ``torch.Generator`` objects, so every test sees the
same numbers whatever ran before it; tests that construct an :class:`IncSFA` seed the
global RNG themselves (its slow features start from ``torch.randn``).
"""

from __future__ import annotations

import contextlib
import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import torch
from torch import Tensor, nn

from torch_incsfa import CCIPCA, CIMCA, IncSFA, ReceptiveFields, backends

# Angular frequencies of the sinusoid sources, slowest first (per sample step).
SOURCE_FREQUENCIES = (0.03, 0.07, 0.13, 0.9, 1.3, 1.7, 2.1, 2.6)


@dataclass(frozen=True)
class SinusoidMixture:
    """``x = sources @ mixing + noise + offset`` with unit-variance sinusoid sources."""

    x: Tensor  # (T, I) float64
    sources: Tensor  # (T, S) float64, column k is sqrt(2) sin(w_k t + phase_k)
    frequencies: Tensor  # (S,) ascending

    @property
    def slowness(self) -> Tensor:
        """Closed-form E[(s_t - s_{t-1})^2] of each source: 2 (1 - cos w)."""
        return 2 * (1 - torch.cos(self.frequencies))


def make_sinusoid_mixture(
    n_samples: int,
    in_features: int,
    *,
    frequencies: tuple[float, ...] = SOURCE_FREQUENCIES,
    noise: float = 0.02,
    seed: int = 0,
) -> SinusoidMixture:
    g = torch.Generator().manual_seed(seed)
    w = torch.tensor(frequencies, dtype=torch.float64)  # (S,)
    t = torch.arange(n_samples, dtype=torch.float64)  # (T,)
    phase = 2 * math.pi * torch.rand(len(frequencies), generator=g, dtype=torch.float64)
    sources = math.sqrt(2) * torch.sin(t[:, None] * w + phase)  # (T, S)
    mixing = torch.randn(len(frequencies), in_features, generator=g, dtype=torch.float64)
    offset = 3 * torch.randn(in_features, generator=g, dtype=torch.float64)
    jitter = noise * torch.randn(n_samples, in_features, generator=g, dtype=torch.float64)
    x = sources @ mixing + jitter + offset  # (T, S) @ (S, I) -> (T, I)
    return SinusoidMixture(x=x, sources=sources, frequencies=w)


@pytest.fixture(scope="session")
def make_mixture() -> Callable[..., SinusoidMixture]:
    """``make_mixture(n_samples, in_features, *, frequencies, noise, seed)``."""
    return make_sinusoid_mixture


@pytest.fixture(scope="session")
def sinusoid_mixture() -> SinusoidMixture:
    """The issue's IncSFA benchmark: 8 sources mixed into 24 inputs, 20,000 samples."""
    return make_sinusoid_mixture(20_000, 24)


@pytest.fixture(scope="session")
def small_stream() -> Tensor:
    """(400, 6) float32: 4 slow-to-fast sinusoids mixed into 6 inputs, plus noise."""
    data = make_sinusoid_mixture(400, 6, frequencies=(0.02, 0.1, 0.7, 1.9), noise=0.1, seed=1)
    return data.x.float()


# --- small layers for the generic contract tests --------------------------------------
SMALL_IN = 6


def small_ccipca(**kwargs) -> CCIPCA:
    return CCIPCA(SMALL_IN, 3, **kwargs)


def small_incsfa(**kwargs) -> IncSFA:
    return IncSFA(SMALL_IN, 2, whitening_dim=4, **kwargs)


def small_incsfa_cimca(**kwargs) -> IncSFA:
    """The paper's rule (CIMCA), with a rate that moves visibly in 200 samples."""
    return IncSFA(SMALL_IN, 2, whitening_dim=4, rule=CIMCA(lr=0.02), **kwargs)


def small_fields(share_weights: bool = False, **kwargs) -> ReceptiveFields:
    # The 6 inputs as a 2x3 image: two overlapping 2x2 fields of 4 pixels each.
    return ReceptiveFields(
        IncSFA,
        image_size=(2, 3),
        field_size=2,
        stride=1,
        share_weights=share_weights,
        out_features=2,
        whitening_dim=3,
        **kwargs,
    )


LAYER_FACTORIES: dict[str, Callable[..., nn.Module]] = {
    "CCIPCA": small_ccipca,
    "IncSFA": small_incsfa,
    "IncSFA-cimca": small_incsfa_cimca,
    "ReceptiveFields": small_fields,
    "ReceptiveFields-shared": lambda **kwargs: small_fields(share_weights=True, **kwargs),
}


@pytest.fixture(params=sorted(LAYER_FACTORIES))
def make_layer(request: pytest.FixtureRequest) -> Callable[..., nn.Module]:
    """Factory of a small layer (6 inputs), parametrised over CCIPCA, IncSFA and
    ReceptiveFields of IncSFA (independent and shared weights).

    Each call seeds the global RNG first, so two calls give identical layers.
    """
    factory = LAYER_FACTORIES[request.param]

    def make(**kwargs) -> nn.Module:
        torch.manual_seed(0)
        return factory(**kwargs)

    make.__name__ = request.param
    return make


N_TRAINED = 200


@pytest.fixture(scope="session")
def _trained_states() -> dict[str, dict[str, Tensor]]:
    return {}


@pytest.fixture
def trained_layer(make_layer, small_stream, _trained_states) -> nn.Module:
    """A fresh ``make_layer()`` in training mode that has learned ``small_stream[:200]``
    (learned once per layer type, then restored from its state_dict)."""
    layer = make_layer()
    name = make_layer.__name__
    if name not in _trained_states:
        layer(small_stream[:N_TRAINED])
        _trained_states[name] = {k: v.clone() for k, v in layer.state_dict().items()}
    else:
        layer.load_state_dict(_trained_states[name])
    return layer


# --- which implementation learns -------------------------------------------------------
def _learn_with(mode: str, call: Callable[..., object], *args, **kwargs):
    """``call(*args, **kwargs)`` (a layer, its ``update``, ...) with the learning loops of
    ``mode`` (``"torch"``, ``"native"`` or ``"auto"``, :mod:`torch_incsfa.backends`): the
    setting applies when a layer learns, not when it is built, so two layers compared
    across implementations each learn inside their own mode."""
    with backends.native.using(mode):
        return call(*args, **kwargs)


@pytest.fixture(scope="session")
def learn_with() -> Callable[..., object]:
    """``learn_with(mode, layer, x, ...)``: ``layer(x, ...)`` under
    ``torch_incsfa.backends.native.using(mode)`` (see ``_learn_with``)."""
    return _learn_with


def _one_hot_walk_sfa(mode: str, steps: int, dtype: torch.dtype = torch.float32):
    """``(sfa, x, starts)``: ``IncSFA(n, 3, whitening_dim=n - 1)`` after one call on the
    one-hot codes of a ``steps``-sample random walk of GridMaze-17 (walk seed 0, layer
    seed 0), learned with the loops of ``mode``: exact data of rank ``n - 1``."""
    from experiments.envs.gridworld import load_layout, observe, random_walk

    layout = load_layout("GridMaze-17")
    cells, starts = random_walk(layout, steps, generator=torch.Generator().manual_seed(0))
    x = observe(layout, cells, "onehot", dtype=dtype)
    torch.manual_seed(0)
    sfa = IncSFA(layout.n_cells, 3, whitening_dim=layout.n_cells - 1, dtype=dtype)
    _learn_with(mode, sfa, x, starts)
    return sfa, x, starts


@pytest.fixture(scope="session")
def one_hot_walk_sfa() -> Callable[..., object]:
    """``one_hot_walk_sfa(mode, steps, dtype)``: see ``_one_hot_walk_sfa``."""
    return _one_hot_walk_sfa


# --- state helpers (exposed as fixtures returning functions) ---------------------------
def _snapshot(module: nn.Module) -> dict[str, Tensor]:
    # state_dict tensors share storage with the module: clone them.
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _assert_same_state(module: nn.Module, before: dict[str, Tensor]) -> None:
    after = module.state_dict()
    assert after.keys() == before.keys()
    changed = [k for k in before if not torch.equal(after[k], before[k])]
    assert not changed, f"buffers changed: {changed}"


@pytest.fixture(scope="session")
def snapshot() -> Callable[[nn.Module], dict[str, Tensor]]:
    """``snapshot(layer)``: a deep copy of every buffer."""
    return _snapshot


@pytest.fixture(scope="session")
def unchanged() -> Callable[[nn.Module], contextlib.AbstractContextManager[None]]:
    """``with unchanged(layer), pytest.raises(...):`` asserts that the failed call left
    every buffer of ``layer`` bit-identical (dtype, shape and values)."""

    @contextlib.contextmanager
    def guard(module: nn.Module) -> Iterator[None]:
        before = _snapshot(module)
        yield
        _assert_same_state(module, before)

    return guard


def _assert_states_close(a: nn.Module, b: nn.Module, rtol: float = 1e-6, atol: float = 1e-6):
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys()
    for key in sa:
        assert sa[key].dtype == sb[key].dtype, key
        torch.testing.assert_close(sa[key], sb[key], rtol=rtol, atol=atol, msg=key)


@pytest.fixture(scope="session")
def assert_states_close() -> Callable[..., None]:
    """``assert_states_close(a, b, rtol=1e-6, atol=1e-6)``: same keys, dtypes, values."""
    return _assert_states_close


def _random_chunks(n: int, seed: int, max_size: int = 40) -> list[tuple[int, int]]:
    g = torch.Generator().manual_seed(seed)
    bounds = [0, 0]  # a leading empty chunk
    while bounds[-1] < n:
        bounds.append(min(n, bounds[-1] + int(torch.randint(1, max_size, (1,), generator=g))))
    return list(itertools.pairwise(bounds))


@pytest.fixture(scope="session")
def random_chunks() -> Callable[..., list[tuple[int, int]]]:
    """``random_chunks(n, seed)``: ``(start, stop)`` pairs covering ``range(n)`` in order,
    an empty chunk first, then random sizes in ``[1, 40)``."""
    return _random_chunks


def _direction_cosines(a: Tensor, b: Tensor) -> Tensor:
    a = a.double() / a.double().norm(dim=1, keepdim=True)
    b = b.double() / b.double().norm(dim=1, keepdim=True)
    return (a * b).sum(1).abs()


@pytest.fixture(scope="session")
def cosines() -> Callable[[Tensor, Tensor], Tensor]:
    """``cosines(a, b)``: sign-invariant cosines between matching rows (float64)."""
    return _direction_cosines


# --- outputs of the room experiments --------------------------------------------------
PLACE_RESULT_KEYS = (
    "reward_per_step_exploit",
    "optimal_reward_per_step",
    "steps_per_second",
    "wall_time_s",
    "config",
)


def _load_place_results(out, places, extra_keys=()) -> dict[str, dict]:
    """Each reward place's ``results.json`` under ``out``, checked to hold the keys every
    room experiment writes and the place's exact optimal reward rate."""
    import json

    from experiments.envs import VisualRoom

    results = {}
    for place in places:
        result = json.loads((out / place / "results.json").read_text())
        for key in (*PLACE_RESULT_KEYS, *extra_keys):
            assert key in result, (place, key)
        assert result["optimal_reward_per_step"] == pytest.approx(
            VisualRoom(place).optimal_reward_per_step()
        )
        results[place] = result
    return results


@pytest.fixture(scope="session")
def load_place_results() -> Callable[..., dict[str, dict]]:
    """``load_place_results(out, places, extra_keys=())`` (see ``_load_place_results``)."""
    return _load_place_results
