"""Telling the user, once, that the data has fewer directions than a layer was asked for.

A CCIPCA component with subspace statistics starts only from a direction the data has
shown (:func:`~torch_incsfa.ccipca_rules.start_from_basis`): on exact, rank-deficient
data (one-hot codes, rendered frames, constant pixels, channels that are combinations of
each other) components beyond the data's rank never start. Their rows stay zero, they
whiten nothing, and IncSFA's features beyond the rank are zero
(:func:`~torch_incsfa.subspace.slow_directions`): defined values, never huge ones. That is
the right answer, but rarely what the user meant by ``whitening_dim``, so the layer says
so, once, when the stream has gone long enough without a new direction to tell.
"""

from __future__ import annotations

import warnings

from torch import Tensor


class FewerDirectionsWarning(UserWarning):
    """The input has shown fewer directions than the layer's components (see
    :mod:`torch_incsfa.directions`)."""


def short_of_directions(counts: Tensor, n_samples: int, patience: int) -> int | None:
    """How many components have started, if that is fewer than asked and the data has
    had its chance: at least ``patience`` samples seen, and no new direction for the
    second half of the stream (the newest component's count, the samples since it
    started, is at least half of ``n_samples``; a walk still discovering cells keeps
    starting components and is not told). ``None`` otherwise.

    Args:
        counts: ``(K,)`` the components' update counts (started ones are a prefix).
        n_samples: samples seen.
        patience: samples before anything is said (the layer's
            ``orthonormalize_every``: its first regular re-orthonormalisation).
    """
    started = int((counts > 0).sum())
    if started == len(counts) or n_samples < patience:
        return None
    if started and 2 * int(counts[started - 1]) < n_samples:
        return None
    return started


def tell(layer: str, started: int, n_samples: int, asked: str, features: int | None) -> None:
    """Warn (:class:`FewerDirectionsWarning`) that ``layer`` keeps ``started`` of the
    components ``asked`` for (e.g. ``"whitening_dim=10"``); ``features``: its number of
    output features, of which those beyond ``started`` are zero (``None``: not a slow
    feature layer)."""
    zero = ""
    if features is not None and features == started + 1:
        zero = f"; slow feature {features} is zero"
    elif features is not None and features > started:
        zero = f"; slow features {started + 1}..{features} are zero"
    warnings.warn(
        f"{layer}: the input has shown {started} direction(s) in {n_samples} samples, "
        f"fewer than {asked}, and no new one in the second half of them: the layer "
        f"keeps {started} component(s), the others stay zero and whiten nothing{zero}. "
        "Exact, rank-deficient data (one-hot codes, rendered frames, constant pixels) "
        "do this; a smaller whitening_dim / n_components says the same without this "
        "warning (see the docs' 'Exact and rank-deficient inputs').",
        FewerDirectionsWarning,
        stacklevel=4,
    )
