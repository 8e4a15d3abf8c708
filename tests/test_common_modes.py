"""experiments.common.modes.evaluating: eval mode inside the block, each flag back after."""

from __future__ import annotations

import pytest
from torch import nn

from experiments.common.modes import evaluating


def test_evaluating_restores_mixed_flags_even_on_an_error():
    stack = nn.Sequential(nn.Linear(2, 2), nn.Sequential(nn.Linear(2, 2), nn.Linear(2, 2)))
    stack[1][0].eval()  # a frozen layer inside a training stack
    before = [m.training for m in stack.modules()]
    with evaluating(stack) as inside:
        assert inside is stack and not any(m.training for m in stack.modules())
    assert [m.training for m in stack.modules()] == before
    with pytest.raises(RuntimeError), evaluating(stack):
        raise RuntimeError("inside")
    assert [m.training for m in stack.modules()] == before
