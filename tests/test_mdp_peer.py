"""The MDP toolkit's own tests of its online nodes, ported with their data and tolerances.

``mdp/test/test_CCIPCANode.py::test_ccipcanode_v2`` and
``mdp/test/test_IncSFANode.py::test_incsfa_v2`` (MDP 3.6): a degree-2 polynomial
expansion of two signals, ``sin(t) + cos(11 t)^2`` and ``cos(11 t)``, 500 samples over
``t in [0, 4 pi]``, learned sample by sample in 30 passes; the learned directions are
compared with batch PCA / batch SFA on the 500 samples by ``|cos|`` of matching columns,
to 3 decimals (CCIPCA) and 2 decimals (IncSFA) as numpy's ``assert_almost_equal`` counts
them (``|1 - |cos|| < 1.5 * 10**-decimal``). The layers run with their defaults: no
per-test tuning. (MDP's expansion orders the monomials as ``QuadraticExpansion`` does:
``x1, x2, x1^2, x1 x2, x2^2``; its IncSFA node streams across the pass boundaries, as
one call with the 30 passes concatenated does here.)
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import Tensor

from torch_incsfa import CCIPCA, CIMCA, IncSFA, QuadraticExpansion, reference

PASSES = 30


@pytest.fixture(scope="module")
def expanded() -> Tensor:
    """(500, 5) float64: the expanded two-signal input of both MDP tests."""
    t = torch.linspace(0, 4 * math.pi, 500, dtype=torch.float64)
    x = torch.stack([torch.sin(t) + torch.cos(11 * t) ** 2, torch.cos(11 * t)], dim=1)
    return QuadraticExpansion()(x)


def _abs_cosines(a: Tensor, b: Tensor) -> np.ndarray:
    a, b = a.double(), b.double()
    return ((a * b).sum(1).abs() / (a.norm(dim=1) * b.norm(dim=1))).numpy()


def test_ccipca_matches_batch_pca_to_three_decimals(expanded) -> None:
    data = expanded - expanded.mean(0)  # the MDP test centres its input
    pca = CCIPCA(5, 4)
    pca.update(data.float().repeat(PASSES, 1))  # = sample by sample (chunk invariance)
    components, _, _ = reference.pca(data, 4)
    np.testing.assert_almost_equal(_abs_cosines(pca.components, components), np.ones(4), 3)


def test_incsfa_matches_batch_sfa_to_two_decimals(expanded) -> None:
    torch.manual_seed(0)
    sfa = IncSFA(5, 4, whitening_dim=5)
    sfa.update(expanded.float().repeat(PASSES, 1))
    weight, _ = reference.batch_sfa(expanded, 4, whitening_dim=5)
    np.testing.assert_almost_equal(_abs_cosines(sfa.weight, weight), np.ones(4), 2)


def test_the_papers_rule_does_not_pass_them(expanded) -> None:
    # Why the default changed: CIMCA at the paper's rate (and at MDP's 0.05) misses the
    # 2-decimal bar on the same data (measured 0.33-0.72 and 0.83-1.0).
    torch.manual_seed(0)
    sfa = IncSFA(5, 4, whitening_dim=5, rule=CIMCA(lr=0.05))
    sfa.update(expanded.float().repeat(PASSES, 1))
    weight, _ = reference.batch_sfa(expanded, 4, whitening_dim=5)
    assert _abs_cosines(sfa.weight, weight).min() < 0.985
