"""Constructor arguments of earlier versions, accepted for one more version with a warning.

They are dropped in :data:`REMOVED_IN` (CHANGELOG.md)."""

from __future__ import annotations

import warnings
from typing import Any

REMOVED_IN = "0.3.0"
"""The version that drops the deprecated constructor arguments."""

EXECUTION_POLICY = {
    "backend": "the implementation is the process-wide setting torch_incsfa.backends.native",
    "sync_every": "use torch_incsfa.distributed.sync_every(layer, every, group)",
    "sync_group": "use torch_incsfa.distributed.sync_every(layer, every, group)",
}
"""The layers' execution arguments of earlier versions, and where each went."""


def deprecated_arguments(
    layer: str, given: dict[str, Any], moved: dict[str, str]
) -> dict[str, Any]:
    """The deprecated keyword arguments in ``given`` (the constructor's ``**kwargs``), each
    with a :class:`FutureWarning` saying where it moved (``moved[name]``); any other name
    raises the ``TypeError`` a plain signature would."""
    unknown = sorted(set(given) - set(moved))
    if unknown:
        raise TypeError(f"{layer}.__init__() got unexpected keyword argument(s) {unknown}")
    for name in given:
        warnings.warn(
            f"{layer}({name}=...) is deprecated and will be removed in {REMOVED_IN}: {moved[name]}",
            FutureWarning,
            stacklevel=3,
        )
    return given
