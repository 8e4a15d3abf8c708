"""The layers' update steps, written once: functions of a named state and hyperparameters.

This is to :class:`~torch_incsfa.CCIPCA` and :class:`~torch_incsfa.IncSFA` what
``F.batch_norm`` is to ``nn.BatchNorm``: the modules own the buffers and validate the
input; these functions learn from already validated samples, updating the tensors of a
:class:`~torch_incsfa.state.CCIPCAState` / :class:`~torch_incsfa.state.IncSFAState` in
place, with the hyperparameters of a :class:`~torch_incsfa.hyper.CCIPCAHyper` /
:class:`~torch_incsfa.hyper.IncSFAHyper`. They are the PyTorch reference of the compiled
loops (``csrc/``), which implement the same steps on the CPU.

Input layout: ``(B, T, I)``, ``B`` parallel streams of ``T`` time steps; one stream is
``B = 1`` (the per-sample rules :func:`~torch_incsfa.ccipca_update` and
:func:`~torch_incsfa.cimca_update` are the ``B = 1`` cases of the batch rules, and are
what runs then: they skip the batch bookkeeping).

Each function reads the few host-side facts it needs once per call (:class:`Progress`),
never per sample, so its cost is the tensor operations of the rules.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from .amnesic import amnesic_weights
from .ccipca_rules import ccipca_batch_update, ccipca_update
from .cimca import cimca_batch_update, cimca_update
from .hyper import CIMCA, ROUNDING_ULPS, CCIPCAHyper, IncSFAHyper
from .linalg import TINY, orthonormal_rows, orthonormalize, unit_rows, whitening_scale
from .state import CCIPCAState, IncSFAState
from .subspace import (
    accumulate,
    accumulate_centred,
    carry,
    early_reframe,
    frame_change,
    keep_shown_directions,
    mean_square_norm,
    rescale_unrecorded,
    ritz,
    slow_directions,
)


class Reframe(NamedTuple):
    """What a re-orthonormalisation did to the frame of the subspace statistics."""

    change: Tensor | None
    """``(K, K)`` map from the old frame's coordinates to the new one's (``T`` of
    :func:`~torch_incsfa.subspace.frame_change`, times the Ritz rotation if any);
    ``None`` when this was the first frame (there were no statistics to carry)."""


@dataclass
class Progress:
    """The host-side facts about a CCIPCA state that steer its steps, read once per call
    (:meth:`of`) and kept up to date by :func:`ccipca_step`."""

    n: int
    """Samples (time steps) seen."""
    all_started: bool
    """Every component has started (the start-up logic can be skipped)."""
    framed: bool
    """A frame of the subspace statistics exists."""

    @classmethod
    def of(cls, state: CCIPCAState) -> Progress:
        return cls(
            n=int(state.n_samples),
            all_started=bool(state.counts.min() > 0),
            framed=bool(state.frame[0].norm() > 0),
        )


# --- CCIPCA -----------------------------------------------------------------------------
def ccipca_step(
    state: CCIPCAState, hyper: CCIPCAHyper, samples: Tensor, progress: Progress
) -> Reframe | None:
    """One CCIPCA time step on the ``(B, I)`` samples of ``B`` streams (``B = 1``: one
    sample): the running mean, the components, a re-orthonormalisation when due, the
    subspace statistics and the counters. Returns what a re-orthonormalisation at this
    step did, if one took place."""
    progress.n += 1
    single = samples.shape[0] == 1
    shift = 0.0  # how far the mean moves, for the frame covariance (accumulate_centred)
    if hyper.center:
        w_old, w_new = amnesic_weights(state.n_samples.to(samples.dtype) + 1, hyper.amnesia)
        state.running_mean.mul_(w_old).add_(w_new * (samples[0] if single else samples.mean(0)))
        if float(w_old) > 0:
            shift = float(w_new) / float(w_old)
    centred = samples - state.running_mean  # (B, I)
    # With subspace statistics a component starts only from a direction new against
    # the frame, which holds the started components' span (see start_frame_row).
    basis = state.frame if hyper.track_subspace and not progress.all_started else None
    rounding = 0.0
    if basis is not None:
        eps = torch.finfo(samples.dtype).eps
        rounding = ROUNDING_ULPS * eps * float(state.running_mean.norm())
    if single:
        vectors, counts = ccipca_update(
            state.vectors,
            state.counts,
            centred[0],
            hyper.amnesia,
            init_tolerance=hyper.init_tolerance,
            all_started=progress.all_started,
            basis=basis,
            rounding=rounding,
        )
    else:
        vectors, counts = ccipca_batch_update(
            state.vectors, state.counts, centred, hyper.amnesia,
            init_tolerance=hyper.init_tolerance, basis=basis, rounding=rounding,
        )  # fmt: skip
    if not progress.all_started:
        # A component starts whenever the residual first carries a new direction,
        # which can be arbitrarily late (e.g. a stream that is constant at first):
        # check every sample until all have started, or the Gram-Schmidt pass and
        # the fast path would depend on how the stream was split into calls.
        if basis is not None:
            start_frame_row(state, vectors, counts, progress)
        progress.all_started = bool(counts.min() > 0)
    moved = None
    every = hyper.orthonormalize_every
    if every is not None and reframe_due(state, hyper, progress, counts):
        vectors, moved = reframe(state, hyper, vectors, counts, progress)
    state.vectors.copy_(vectors)
    state.counts.copy_(counts)
    state.n_samples.add_(1)
    if progress.framed:
        # Coordinates in the frame itself, fixed between re-orthonormalisations: the
        # statistic then holds one basis exactly, however the vectors move meanwhile
        # (the drift would mix fast directions into the slowest ones).
        moments = state.frame_covariance.dtype  # float64 (subspace.MOMENTS_DTYPE)
        w_old, w_new = amnesic_weights(state.frame_count.to(moments) + 1, hyper.amnesia)
        projections = (centred @ state.frame.T).to(moments)  # (B, I) @ (I, K) -> (B, K)
        covariance = accumulate_centred(state.frame_covariance, projections, w_old, w_new, shift)
        state.frame_covariance.copy_(covariance)
        state.frame_count.add_(1)
    return moved


def start_frame_row(
    state: CCIPCAState, vectors: Tensor, counts: Tensor, progress: Progress
) -> None:
    """The frame follows the components that start: a component that started at this
    step began from a direction new against the frame (orthogonal to it), whose unit
    vector becomes the frame's next row. So from the first start on the frame spans the
    started components, and everything the data has shown so far lies in it: the
    subspace statistics miss nothing of a direction that enters late, because no sample
    before had any of it. (The statistics' rows for the new direction are zero, as they
    should be.)"""
    began = ((counts > 0) & (state.counts == 0)).nonzero().flatten().tolist()
    if began and not progress.framed:
        # The first row: every earlier sample had no new direction, so they were all
        # the same point, the mean's; counted as samples of the statistic (whose
        # weights are then the mean's), the recentring of accumulate_centred makes it
        # the exact covariance of everything seen, the first sample included.
        state.frame_count.fill_(progress.n - 1)
    for j in began:
        state.frame[j] = vectors[j] / vectors[j].norm().clamp_min(TINY)
        progress.framed = True


def reframe_due(state: CCIPCAState, hyper: CCIPCAHyper, progress: Progress, counts: Tensor) -> bool:
    """Whether this step re-orthonormalises: every ``orthonormalize_every`` samples, and
    with subspace statistics also at doubling frame counts before that
    (:func:`~torch_incsfa.subspace.early_reframe`). Without subspace statistics every
    component must have started (Gram-Schmidt needs ``K`` directions); with them the
    started ones are re-orthonormalised among themselves, and a state with started
    components but no frame yet (saved by an earlier version) gets its frame now."""
    every = hyper.orthonormalize_every
    if not hyper.track_subspace:
        return progress.all_started and progress.n % every == 0
    if not (progress.all_started or bool(counts[0] > 0)):
        return False
    count = int(state.frame_count)
    return (
        progress.n % every == 0
        or not progress.framed
        or early_reframe(count, state.vectors.shape[0], every)
    )


def reframe(
    state: CCIPCAState, hyper: CCIPCAHyper, vectors: Tensor, counts: Tensor, progress: Progress
) -> tuple[Tensor, Reframe]:
    """Re-orthonormalise ``vectors`` and move the subspace statistics into the new frame
    (and to the Ritz vectors, with ``rayleigh_ritz``). Returns the new vectors and the
    change of frame coordinates, for the statistics of an owning layer. With subspace
    statistics only the started components (a prefix) are re-orthonormalised; the rows
    of the others stay zero, in the vectors and in the frame."""
    if not hyper.track_subspace:
        return orthonormalize(vectors), Reframe(None)  # each row keeps its norm
    started = len(vectors) if progress.all_started else int((counts > 0).sum())
    units = torch.zeros_like(vectors)  # (K, I)
    units[:started], fractions = orthonormal_rows(vectors[:started])
    norms = vectors.norm(dim=1)  # (K,)
    change = None
    covariance = torch.zeros_like(state.frame_covariance)
    if progress.framed:
        units[:started], replaced = keep_shown_directions(
            units[:started], fractions, vectors[:started], state.frame[:started]
        )
        change = frame_change(units, state.frame)  # (K, K), in the statistics dtype
        change = rescale_unrecorded(change, state.frame_covariance, norms)
        covariance = carry(state.frame_covariance, change)
        # A row taken from the old frame has its variance recorded: that, not the
        # collapsed vector's length, is its eigenvalue estimate.
        recorded = covariance.diagonal()[:started].to(norms.dtype).clamp_min(TINY)
        norms[:started] = torch.where(replaced, recorded, norms[:started])
        if (
            hyper.rayleigh_ritz
            and progress.all_started
            and int(state.frame_count) >= state.vectors.shape[0]
        ):
            values, rotation = ritz(covariance)
            rotation = rotation.to(units.dtype)
            units = rotation @ units  # (K, K) @ (K, I): the Ritz vectors
            change = rotation @ change
            covariance = torch.diag(values)
            # A Ritz value of zero (no variance at all along a direction) would turn the
            # component into a zero vector that CCIPCA can never move again.
            norms = values.to(units.dtype).clamp_min(TINY)
    state.frame.copy_(units)
    state.frame_covariance.copy_(covariance)
    progress.framed = True
    return norms[:, None] * units, Reframe(change)


def ccipca_map(state: CCIPCAState, hyper: CCIPCAHyper, whiten: bool) -> Tensor:
    """``(K, I)`` the eval-mode map of a CCIPCA state, rows sorted by eigenvalue: the
    unit components, or with ``whiten`` the whitening matrix's rows
    :math:`\\lambda_j^{-1/2} \\hat v_j`; ``y = (x - running_mean) @ map.T``."""
    norms = state.vectors.norm(dim=1)
    order = torch.sort(norms, descending=True, stable=True).indices
    if whiten:
        basis = whitening_scale(norms, hyper.eps)[:, None] * state.vectors
    else:
        basis = unit_rows(state.vectors)
    return basis[order]


def ccipca_learn(
    state: CCIPCAState, hyper: CCIPCAHyper, samples: Tensor, *, whiten: bool, collect: bool
) -> Tensor | None:
    """Learn from validated ``(T, I)`` samples of one stream, in order; with ``collect``
    return the ``(T, K)`` outputs, row ``t`` by the map right after step ``t``."""
    progress = Progress.of(state)
    outputs = []
    for t in range(samples.shape[0]):
        sample = samples[t : t + 1]  # (1, I)
        ccipca_step(state, hyper, sample, progress)
        if collect:
            outputs.append((sample - state.running_mean) @ ccipca_map(state, hyper, whiten).T)
    if not collect:
        return None
    # An empty chunk (T = 0) learns nothing and projects to an empty (0, K) output.
    return torch.cat(outputs) if outputs else samples.new_empty(0, state.vectors.shape[0])


# --- IncSFA -----------------------------------------------------------------------------
def learning_rates(cimca: CIMCA | None, n_features: int, like: Tensor) -> Tensor:
    """``(J,)`` CIMCA's rates :math:`\\eta / (1 + c_\\eta i)` before the schedule (zeros
    under the eigen rule, which has none), in ``like``'s dtype and device."""
    index = torch.arange(n_features, dtype=like.dtype, device=like.device)
    if cimca is None:
        return torch.zeros_like(index)
    return cimca.lr / (1 + cimca.lr_feature_decay * index)


def current_gamma(state: IncSFAState, cimca: CIMCA) -> Tensor:
    """The :math:`\\gamma` of the next CIMCA step: fixed, or the derivative covariance's
    largest eigenvalue estimate times ``gamma_margin``."""
    like = state.mca_weights
    if cimca.gamma is not None:
        return torch.tensor(cimca.gamma, dtype=like.dtype, device=like.device)
    return cimca.gamma_margin * state.derivative_pca.vectors[0].norm()


def solve_slow_features(state: IncSFAState, hyper: IncSFAHyper) -> None:
    """``rule='eigen'``: the slow features become the slow directions of the subspace
    statistics (:func:`~torch_incsfa.subspace.slow_directions`), keeping their signs,
    once those hold at least ``K`` samples and ``K`` derivatives."""
    w = state.whitening
    k = w.vectors.shape[0]
    if int(w.frame_count) < k or int(state.derivative_count) < k:
        return
    eps = hyper.whitening.eps
    # z = S u has coordinates F u / sqrt(max(lambda, eps)) (whitening_scale): the
    # features' coefficients on z are those on F u times that root.
    root = w.vectors.norm(dim=1).clamp_min(eps).sqrt()  # (K,)
    solved = slow_directions(
        w.frame_covariance,
        state.derivative_covariance,
        state.mca_weights.shape[0],
        eps=eps,
        reference=(state.mca_weights / root).T,  # (K, J): the current features
        precision=state.mca_weights.dtype,  # the samples' rounding, not the moments'
        raw_square=mean_square_norm(w.running_mean, w.frame_covariance),
    )
    if solved is not None:
        directions, slowness = solved  # (K, J), (J,)
        state.mca_weights.copy_(directions.T * root)  # (J, K)
        state.running_slowness.copy_(slowness)


def solve_now(state: IncSFAState, hyper: IncSFAHyper) -> None:
    """``rule='eigen'``, between the rule's own solves: re-orthonormalise the whitening
    (its frame moves to its current vectors, the statistics with it) and solve, as at a
    scheduled re-orthonormalisation. The solve alone would not do: the features map the
    input through the current vectors, which have moved since the frame was set."""
    w = state.whitening
    progress = Progress.of(w)
    if not progress.framed:
        return
    vectors, moved = reframe(w, hyper.whitening, w.vectors, w.counts, progress)
    w.vectors.copy_(vectors)
    follow_frame(state, moved)
    solve_slow_features(state, hyper)


def follow_frame(state: IncSFAState, moved: Reframe | None) -> None:
    """Carry the derivative statistics along when the whitening's frame moved."""
    if moved is not None and moved.change is not None:
        state.derivative_covariance.copy_(carry(state.derivative_covariance, moved.change))


def cimca_step(
    state: IncSFAState, hyper: IncSFAHyper, derivatives: Tensor, lrs: Tensor, n: int,
    gamma_progress: Progress,
) -> None:  # fmt: skip
    """``rule='cimca'``: the :math:`\\gamma` estimator and one CIMCA step on the ``(m, K)``
    whitened derivatives of one time step (the per-sample rule for one, the batch-mean
    rule for several), after ``mca_start`` samples."""
    cimca = hyper.cimca
    assert cimca is not None
    ccipca_step(state.derivative_pca, hyper.derivative, derivatives, gamma_progress)
    if n <= hyper.mca_start:
        return
    gamma = current_gamma(state, cimca)
    if cimca.lr_half_life is not None:
        lrs = lrs / (1 + state.n_derivatives.to(lrs.dtype) / cimca.lr_half_life)
    # A step is stable only while eta (|dz|^2 + gamma) < 1. While the whitening is
    # young its eigenvalue estimates are tiny and dz can be huge: cap the rate there
    # (inactive in steady state, where |dz|^2 is about 2 whitening_dim at most). For
    # several derivatives |dz|^2 = ||dz dz^T|| becomes the Frobenius norm of their
    # mean outer product (>= its largest eigenvalue).
    single = derivatives.shape[0] == 1
    if single:
        size = derivatives[0] @ derivatives[0]
    else:
        size = torch.linalg.matrix_norm(derivatives.T @ derivatives / derivatives.shape[0])
    lrs = torch.minimum(lrs, 1 / (1 + size + gamma))
    if single:
        weights = cimca_update(state.mca_weights, derivatives[0], lrs, gamma)
    else:
        weights = cimca_batch_update(state.mca_weights, derivatives, lrs, gamma)
    state.mca_weights.copy_(weights)


def derivative_step(
    state: IncSFAState, hyper: IncSFAHyper, differences: Tensor, lrs: Tensor,
    progress: Progress, gamma_progress: Progress,
) -> None:  # fmt: skip
    """Learn from the ``(m, I)`` raw temporal differences of one time step (``m <= B``
    streams had a previous sample in the same episode)."""
    w = state.whitening
    amnesia = hyper.whitening.amnesia
    if hyper.eigen:
        if progress.framed:
            moments = state.derivative_covariance.dtype  # float64 (subspace.MOMENTS_DTYPE)
            coordinates = (differences @ w.frame.T).to(moments)  # (m, K): F d, as CCIPCA's
            w_old, w_new = amnesic_weights(state.derivative_count.to(moments) + 1, amnesia)
            covariance = accumulate(state.derivative_covariance, coordinates, w_old, w_new)
            state.derivative_covariance.copy_(covariance)
            state.derivative_count.add_(1)
    else:
        scale = whitening_scale(w.vectors.norm(dim=1), hyper.whitening.eps)
        derivatives = differences @ w.vectors.T * scale  # (m, K) whitened: S d
        cimca_step(state, hyper, derivatives, lrs, progress.n, gamma_progress)
        # CIMCA's features move every step: their slowness is a running average of
        # the squared responses (rule 'eigen' reads it off each solve instead).
        count = state.n_derivatives.to(differences.dtype) + 1
        w_old, w_new = amnesic_weights(count, amnesia)
        speed = (derivatives @ state.mca_weights.T).square().mean(0)  # (m, J) -> (J,)
        state.running_slowness.mul_(w_old).add_(w_new * speed)
    state.n_derivatives.add_(1)


def incsfa_features(state: IncSFAState, hyper: IncSFAHyper, samples: Tensor) -> Tensor:
    """``(B, J)`` slow features of ``(B, I)`` samples under the current state, without
    forming :math:`S`: :math:`S u = ` scale :math:`\\cdot (V u)`."""
    w = state.whitening
    scale = whitening_scale(w.vectors.norm(dim=1), hyper.whitening.eps)
    z = (samples - w.running_mean) @ w.vectors.T * scale  # (B, K)
    return z @ state.mca_weights.T  # (B, J)


def incsfa_learn(
    state: IncSFAState,
    hyper: IncSFAHyper,
    samples: Tensor,
    starts: Tensor | None,
    lrs: Tensor,
    *,
    collect: bool,
) -> Tensor | None:
    """Learn from validated ``(B, T, I)`` samples of ``B`` parallel streams, time step by
    time step: the whitening CCIPCA on the step's ``B`` samples, the temporal differences
    of the streams that continue an episode (never across ``starts`` or a stream without
    a previous sample), the slow features (a solve at each re-orthonormalisation under the
    eigen rule, a CIMCA step under ``cimca``). ``state.previous_input`` is ``(I,)`` for
    ``B = 1`` and ``(B, I)`` otherwise. With ``collect`` return the ``(B, T, J)`` features,
    row ``t`` by the state right after step ``t``.

    Args:
        state: the layer's buffers, updated in place.
        hyper: the layer's hyperparameters.
        samples: ``(B, T, I)`` in the statistics dtype.
        starts: optional ``(B, T)`` bool, ``True`` where an episode starts.
        lrs: ``(J,)`` CIMCA's rates before the schedule (:func:`learning_rates`).
        collect: whether to return the features.
    """
    n_streams, n_steps, n_inputs = samples.shape
    previous = state.previous_input.view(n_streams, n_inputs)
    # Host-side facts, read once per call: which stream learns a derivative when.
    has_previous = state.has_previous.view(n_streams).tolist()
    flags = None if starts is None else starts.tolist()
    progress = Progress.of(state.whitening)
    gamma_progress = Progress.of(state.derivative_pca)
    outputs = []
    for t in range(n_steps):
        x = samples[:, t]  # (B, I)
        moved = ccipca_step(state.whitening, hyper.whitening, x, progress)
        if hyper.eigen:
            follow_frame(state, moved)
        learns = [b for b in range(n_streams)
                  if has_previous[b] and not (flags is not None and flags[b][t])]  # fmt: skip
        if len(learns) == n_streams:
            derivative_step(state, hyper, x - previous, lrs, progress, gamma_progress)
        elif learns:
            index = torch.tensor(learns, device=x.device)
            differences = x[index] - previous[index]
            derivative_step(state, hyper, differences, lrs, progress, gamma_progress)
        if hyper.eigen and moved is not None and progress.n > hyper.mca_start:
            solve_slow_features(state, hyper)
        previous.copy_(x)
        has_previous = [True] * n_streams
        if collect:
            outputs.append(incsfa_features(state, hyper, x))
    if n_steps:
        state.has_previous.fill_(True)
    if not collect:
        return None
    if not outputs:
        return samples.new_empty(n_streams, 0, state.mca_weights.shape[0])
    return torch.stack(outputs, dim=1)  # (B, T, J)
