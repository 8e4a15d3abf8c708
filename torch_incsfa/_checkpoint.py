"""Checkpoint format versions of the stateful layers, and the migrations between them.

``nn.Module.state_dict`` records ``version=_version`` for every module in
``state_dict._metadata``; :class:`~torch_incsfa._layer.StatefulLayer` sets ``_version`` to
:data:`VERSION`, one number for the whole library (a layer's format is its buffers, and
those of the layers it contains). A checkpoint of an older version is brought to the
current one by the migrations of :data:`MIGRATIONS`, applied in order, on the load's own
copy of the state dict (the caller's is never modified) and before anything is checked
or copied: the migrated checkpoint then passes the same checks as a current one.

To change the format: add the buffers (with their initial values) to the layers, write
the function that turns a checkpoint of version ``VERSION`` into one of ``VERSION + 1``,
add it to :data:`MIGRATIONS` and bump :data:`VERSION`; keep a small checkpoint of the
old version under ``tests/data`` to load in the tests.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import torch
from torch import nn


def _v1_to_v2(layer: Any, state_dict: dict[str, Any], prefix: str) -> None:
    """Version 2 added the subspace statistics (CCIPCA ``frame``, ``frame_covariance``,
    ``frame_count``; IncSFA ``derivative_covariance``, ``derivative_count``): they start at
    their initial values, zero (no frame yet, nothing averaged), and fill from the next
    samples. Every other buffer is unchanged."""
    for name in layer._added_in_version_2:
        state_dict.setdefault(prefix + name, torch.zeros_like(layer._buffers[name]))


Migration = Callable[[Any, dict[str, Any], str], None]

MIGRATIONS: dict[int, Migration] = {
    1: _v1_to_v2,
}
"""``MIGRATIONS[v](layer, state_dict, prefix)`` turns the entries ``prefix + name`` of
``layer``'s own buffers from format ``v`` into format ``v + 1``, in place (``prefix`` is
``''`` or ends with a dot). It sees one layer at a time: nested layers are migrated on
their own, each from the version its metadata records."""

VERSION = max(MIGRATIONS) + 1
"""The current checkpoint format; 1 is the first (torch-incsfa 0.1)."""

assert sorted(MIGRATIONS) == list(range(1, VERSION)), "one migration per version step"


def recorded_version(metadata: Mapping[str, Any], key: str) -> int:
    """The format version ``metadata`` records for the module at ``key`` (its path in the
    checkpoint, ``''`` for the root). Metadata without an entry or a version for it (torch
    convention: from before versions were recorded) means version 1."""
    return metadata.get(key, {}).get("version", 1)


def migrate(layer: Any, state_dict: dict[str, Any], prefix: str, version: Any) -> None:
    """Bring ``layer``'s entries of ``state_dict`` from format ``version`` to
    :data:`VERSION`, one step at a time. A version this library cannot read (newer than
    its own, or not a version at all) is refused before anything changes."""
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise RuntimeError(
            f"{type(layer).__name__}: checkpoint of '{prefix[:-1]}' records format version "
            f"{version!r}, which is not a torch-incsfa checkpoint format (1 to {VERSION})"
        )
    if version > VERSION:
        raise RuntimeError(
            f"{type(layer).__name__}: checkpoint of '{prefix[:-1]}' has format version "
            f"{version}, newer than this torch-incsfa reads (version {VERSION}): it was "
            "saved by a later release; upgrade torch-incsfa to load it"
        )
    for step in range(version, VERSION):
        MIGRATIONS[step](layer, state_dict, prefix)


class LoadCall(NamedTuple):
    """What the running ``nn.Module.load_state_dict`` call was given."""

    root: nn.Module  # the module load_state_dict was called on
    strict: bool  # the caller's flag
    metadata: Mapping[str, Any] | None  # the checkpoint's, for every module of the load


def enclosing_load() -> LoadCall | None:
    """The innermost ``nn.Module.load_state_dict`` call on the stack, if any.

    ``nn.Module.load_state_dict`` (torch 2.x, checked on 2.13) calls every module's
    ``_load_from_state_dict`` and every load-state-dict pre-hook with ``strict=True``
    whatever the caller asked for, and applies ``strict`` itself after everything is
    copied; a child of a plain module also gets only its part of the checkpoint, without
    ``_metadata``. A layer that validates its checkpoint before the first copy needs the
    caller's flag and the metadata, so it reads them from that call's arguments (the
    documented parameters ``self``, ``strict``, ``state_dict``, not torch internals)."""
    code = nn.Module.load_state_dict.__code__
    frame = sys._getframe(1)
    while frame is not None and frame.f_code is not code:
        frame = frame.f_back
    if frame is None:
        return None
    arguments = frame.f_locals
    metadata = getattr(arguments["state_dict"], "_metadata", None)
    return LoadCall(arguments["self"], bool(arguments["strict"]), metadata)
