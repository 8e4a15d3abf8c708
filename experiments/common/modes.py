"""Reading a module in eval mode without changing how it trains afterwards."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from torch import nn

__all__ = ["evaluating"]


@contextlib.contextmanager
def evaluating(module: nn.Module) -> Iterator[nn.Module]:
    """``with evaluating(stack): stack(x)``: every submodule in eval mode inside the block
    (a stateful layer then only maps: nothing learns), each one's own training flag back
    after it, even where the flags were mixed (a frozen layer inside a training stack)."""
    flags = [m.training for m in module.modules()]
    module.eval()
    try:
        yield module
    finally:
        for sub, flag in zip(module.modules(), flags, strict=True):
            sub.training = flag
