"""Candid covariance-free incremental PCA (Weng, Zhang & Hwang 2003)."""

from __future__ import annotations

from operator import itemgetter
from typing import Any, NamedTuple

import torch
from torch import Tensor

from . import _native, distributed
from ._layer import StatefulLayer
from ._validation import (
    check_not_meta,
    check_not_vmapped,
    check_number,
    check_stream_input,
    checked_samples,
)
from .amnesic import Amnesia, amnesic_weights, as_amnesia
from .hyper import CCIPCAHyper
from .state import CCIPCAState
from .subspace import accumulate, carry, early_reframe, frame_change, ritz

# The layer's buffers of CCIPCAState's fields (their names), in the record's order.
_STATE_BUFFERS = itemgetter(*CCIPCAState._fields)

_TINY = 1e-30


def ccipca_update(
    vectors: Tensor,
    counts: Tensor,
    sample: Tensor,
    amnesia: Amnesia,
    *,
    init_tolerance: float = 1e-3,
    all_started: bool = False,
) -> tuple[Tensor, Tensor]:
    """One CCIPCA step on one centred sample (pure: the inputs are not modified).

    For each component :math:`j = 1..K` in turn, on the residual :math:`u` (which
    starts as the centred sample):

    .. math::

        v_j \\leftarrow w_1\\, v_j + w_2 \\,\\frac{u^\\top v_j}{\\lVert v_j \\rVert}\\, u,
        \\qquad u \\leftarrow u - (u^\\top \\hat v_j)\\, \\hat v_j

    with the amnesic weights :math:`w_1 = (n-1-l)/n`, :math:`w_2 = (1+l)/n` of the
    component's own update count :math:`n`. A component that has not started yet is
    initialised with the residual itself, but only when that residual is not
    degenerate (at least ``init_tolerance`` of the sample's norm): the first centred
    sample is zero, and a residual fully explained by earlier components carries no
    new direction.

    Args:
        vectors: ``(K, I)`` unnormalised eigenvector estimates, :math:`\\lVert v_j\\rVert
            \\approx \\lambda_j`; rows of components not started yet are zero.
        counts: ``(K,)`` int64 number of updates each component has had.
        sample: ``(I,)`` centred sample.
        amnesia: amnesic averaging parameters.
        init_tolerance: relative residual norm below which a component is not started.
        all_started: promise that every count is positive (skips the start-up logic;
            the results are identical).

    Returns:
        The new ``(vectors, counts)``.
    """
    new_vectors = torch.empty_like(vectors)
    norms = vectors.norm(dim=1).clamp_min(_TINY)  # (K,) row j is untouched until its turn
    n = (counts + 1).to(vectors.dtype)
    w_old, w_new = amnesic_weights(n, amnesia)  # (K,), (K,)
    residual = sample
    if all_started:
        # Fast path once every component has begun: ~5 tensor ops per component.
        for j in range(vectors.shape[0]):
            v = vectors[j]
            coef = w_new[j] * (residual @ v) / norms[j]
            v_new = torch.add(w_old[j] * v, residual * coef)
            new_vectors[j] = v_new
            unit = v_new / v_new.norm().clamp_min(_TINY)
            residual = residual - (residual @ unit) * unit
        return new_vectors, counts + 1
    started = counts > 0
    floor = init_tolerance**2 * (sample @ sample)
    begins = torch.zeros_like(started)
    for j in range(vectors.shape[0]):
        v = vectors[j]
        updated = w_old[j] * v + w_new[j] * ((residual @ v) / norms[j]) * residual
        fresh = (residual @ residual) > floor
        begins[j] = fresh & ~started[j]
        v_new = torch.where(started[j], updated, torch.where(fresh, residual, v))
        new_vectors[j] = v_new
        unit = v_new / v_new.norm().clamp_min(_TINY)
        residual = residual - (residual @ unit) * unit
    return new_vectors, counts + (started | begins).long()


def ccipca_batch_update(
    vectors: Tensor,
    counts: Tensor,
    samples: Tensor,
    amnesia: Amnesia,
    *,
    init_tolerance: float = 1e-3,
) -> tuple[Tensor, Tensor]:
    """One CCIPCA step on the ``B`` centred samples of one time step of ``B`` parallel
    streams (pure: the inputs are not modified).

    Each component takes *one* step with the mean of the ``B`` per-sample increments,
    and every sample is then deflated by the updated component. For component
    :math:`j = 1..K` in turn, on the residuals :math:`u_b` (which start as the samples):

    .. math::

        v_j \\leftarrow w_1\\, v_j + \\frac{w_2}{B} \\sum_b
            \\frac{u_b^\\top v_j}{\\lVert v_j \\rVert}\\, u_b,
        \\qquad u_b \\leftarrow u_b - (u_b^\\top \\hat v_j)\\, \\hat v_j

    with the amnesic weights of the component's count :math:`n`, which grows by one per
    time step. A component that has not started takes the residual of the first
    stream (lowest ``b``) whose residual is not degenerate, as :func:`ccipca_update`
    does for its one sample. With ``B = 1`` this is :func:`ccipca_update`.

    Args:
        vectors: ``(K, I)`` unnormalised eigenvector estimates.
        counts: ``(K,)`` int64 number of updates each component has had.
        samples: ``(B, I)`` centred samples, ``B >= 1``.
        amnesia: amnesic averaging parameters.
        init_tolerance: relative residual norm below which a component is not started.

    Returns:
        The new ``(vectors, counts)``.
    """
    new_vectors = torch.empty_like(vectors)
    norms = vectors.norm(dim=1).clamp_min(_TINY)  # (K,)
    n = (counts + 1).to(vectors.dtype)
    w_old, w_new = amnesic_weights(n, amnesia)  # (K,), (K,)
    started = counts > 0
    residual = samples  # (B, I)
    floor = init_tolerance**2 * (samples * samples).sum(1)  # (B,)
    begins = torch.zeros_like(started)
    for j in range(vectors.shape[0]):
        v = vectors[j]
        coef = w_new[j] * (residual @ v) / norms[j]  # (B, I) @ (I,) -> (B,)
        updated = w_old[j] * v + (coef @ residual) / residual.shape[0]  # (B,) @ (B, I)
        fresh = (residual * residual).sum(1) > floor  # (B,)
        first_fresh = residual[torch.argmax(fresh.to(torch.uint8))]  # (I,) lowest fresh b
        begins[j] = fresh.any() & ~started[j]
        v_new = torch.where(started[j], updated, torch.where(begins[j], first_fresh, v))
        new_vectors[j] = v_new
        unit = v_new / v_new.norm().clamp_min(_TINY)
        residual = residual - (residual @ unit)[:, None] * unit  # (B, 1) * (I,) -> (B, I)
    return new_vectors, counts + (started | begins).long()


def orthonormalize(vectors: Tensor) -> Tensor:
    """Gram-Schmidt the directions of ``vectors`` in row order, keeping their norms.

    CCIPCA's estimates lose orthogonality where eigenvalues are close; whitening
    with a non-orthogonal basis gives a signal that is not white. Row ``j`` keeps its
    length (the eigenvalue estimate) and sign, and becomes orthogonal to rows ``< j``.

    Args:
        vectors: ``(K, I)`` with ``K <= I`` and non-zero rows.

    Returns:
        ``(K, I)`` with orthogonal rows of the same norms.

    Examples::

        >>> v = orthonormalize(torch.tensor([[2.0, 0.0], [1.0, 1.0]]))
        >>> [round(n, 4) for n in v.norm(dim=1).tolist()]  # the norms are kept
        [2.0, 1.4142]
        >>> v[1].abs()  # row 1 is now orthogonal to row 0
        tensor([0.0000, 1.4142])
    """
    norms = vectors.norm(dim=1, keepdim=True)  # (K, 1)
    q, r = torch.linalg.qr(vectors.T)  # (I, K), (K, K)
    signs = torch.where(torch.diagonal(r) < 0, -1.0, 1.0).to(vectors.dtype)  # (K,)
    return (q * signs).T * norms


class Reframe(NamedTuple):
    """What a re-orthonormalisation did to the frame of the subspace statistics."""

    change: Tensor | None
    """``(K, K)`` map from the old frame's coordinates to the new one's (``T`` of
    :func:`~torch_incsfa.subspace.frame_change`, times the Ritz rotation if any);
    ``None`` when this was the first frame (there were no statistics to carry)."""


class CCIPCA(StatefulLayer):
    """Candid covariance-free incremental PCA as a stateful, no-grad layer.

    Keeps a running mean and ``n_components`` unnormalised eigenvector estimates
    :math:`v_j` (their norms estimate the eigenvalues :math:`\\lambda_j` of the input
    covariance), updated one sample at a time with :func:`ccipca_update`. Nothing of
    size ``in_features x in_features`` is ever formed: time and memory per sample are
    ``O(in_features * n_components)``.

    The running mean uses the same amnesic average:
    :math:`\\bar x \\leftarrow w_1 \\bar x + w_2 x`.

    **Subspace statistics and Rayleigh-Ritz.** Where eigenvalues are close, CCIPCA's
    vectors converge slowly and keep rotating inside the subspace they span (which they
    find quickly). With ``track_subspace`` the layer also keeps the ``K x K`` running
    covariance of the centred samples' coordinates in an orthonormal frame of that
    subspace (``frame``, ``frame_covariance``, ``frame_count``; same amnesic weights),
    carried into the new frame at each re-orthonormalisation (see
    :mod:`torch_incsfa.subspace`); the first frame is set as soon as every component
    has started. With ``rayleigh_ritz`` the estimates are then rotated, at each
    re-orthonormalisation, to the eigenvectors of that covariance (the Ritz vectors,
    exact within the subspace) and their norms set to its eigenvalues, so right after
    each re-orthonormalisation the components are sorted and the whitening is exact
    inside the subspace. ``O(K^2)`` per sample and ``O(I K^2 + K^3)`` per
    re-orthonormalisation.

    Args:
        in_features: input size :math:`I`.
        n_components: number of principal components :math:`K \\le I` to estimate.
        whiten: if ``True`` the output is :math:`\\lambda_j^{-1/2} \\hat v_j^\\top
            (x - \\bar x)` (unit variance), else the plain projection.
        center: subtract a running mean before the update (``False`` for signals
            known to be zero-mean, e.g. temporal differences).
        amnesia: amnesic averaging parameters ``(n1, n2, c, r)``; ``None`` for
            plain averaging. Default :class:`~torch_incsfa.amnesic.Amnesia` ``()``.
        orthonormalize_every: re-orthonormalise the estimates (Gram-Schmidt in
            component order, norms kept) after every this many samples, and carry the
            subspace statistics into the new frame (see below); ``"auto"`` (default):
            every ``n_components`` samples; ``None`` never (Weng's original rule, no
            subspace statistics). The cost, ``O(I K^2)``, is amortised to ``O(I K)``
            per sample when this is ``>= K``.
        rayleigh_ritz: at each re-orthonormalisation, also rotate the estimates to the
            Ritz vectors of the subspace covariance, with the Ritz values as norms
            (default ``True``; ``False`` keeps the Gram-Schmidt directions and CCIPCA's
            own eigenvalue estimates).
        track_subspace: keep the subspace statistics (``None``, the default: when
            ``rayleigh_ritz`` needs them; IncSFA's slow-feature solve asks for them
            without the rotation). Needs ``orthonormalize_every``.
        eps: floor on eigenvalues when whitening.
        backend: ``"auto"`` (the compiled CPU loop when available, see
            :doc:`performance`), ``"native"`` or ``"torch"`` (per-sample
            :func:`ccipca_update`); both compute the same updates up to float rounding.
        sync_every: data-parallel learning: after every this many samples learned
            (whenever ``n_samples`` reaches a multiple of it, also inside a chunk)
            merge the statistics over ``sync_group`` with :meth:`sync_`; ``None``
            (default) never. A no-op unless :mod:`torch.distributed` is initialised
            with more than one rank.
        sync_group: the process group of those merges (``None``: the default group).
            Not part of the state.
        device: device of the buffers.
        dtype: floating dtype of the statistics (half precision is kept in float32).

    **Data-parallel learning** (:meth:`sync_`, ``sync_every``; see :doc:`distributed`).
    Each rank learns from its own stream; a merge replaces every rank's statistics by
    the same combination: the running mean is the ``n_samples``-weighted average (the
    exact mean of the pooled data for plain averages), each vector :math:`v_j` the
    ``counts[j]``-weighted average of the ranks' (sign-aligned) vectors, re-orthonormalised
    in component order with the average of the ranks' norms as eigenvalue estimate (a
    running average of :math:`(u^\\top \\hat v_j)\\, u` merges like the mean, up to the
    ranks' small differences in :math:`\\hat v_j`), the subspace statistics each
    rank's carried into the merged frame (the merged unit vectors) and
    ``frame_count``-weighted, and the counters the per-rank mean, rounded up: they
    count samples per rank, so the amnesic weights after a merge are
    those of one stream of that length (with equal counts the merged mean is then the
    amnesic mean of the rank-averaged stream). Every rank must call the same number of
    merges: give every rank the same number of samples between merges, or a rank
    waits in the collective (until the group's ``timeout``). An input rejected by the
    checks raises on its rank before any update or collective.

    Shape:
        - Input: :math:`(I)` or :math:`(T, I)`, ``T`` consecutive samples, oldest first.
        - Output: :math:`(K)` or :math:`(T, K)`, components ordered by eigenvalue,
          largest first. In training mode row ``t`` is computed with the state right
          after the update on sample ``t``. Eval mode projects any :math:`(..., I)`
          to :math:`(..., K)`, purely (safe under ``torch.vmap``).

    Examples::

        >>> pca = CCIPCA(50, 5)
        >>> y = pca(torch.randn(1000, 50))  # learns from 1000 samples
        >>> pca.components.shape, pca.eigenvalues.shape
        (torch.Size([5, 50]), torch.Size([5]))
        >>> _ = pca.eval()
        >>> pca(torch.randn(3, 50)).shape  # eval: projects, changes nothing
        torch.Size([3, 5])
    """

    def __init__(
        self,
        in_features: int,
        n_components: int,
        *,
        whiten: bool = False,
        center: bool = True,
        amnesia: Amnesia | tuple[float, float, float, float] | None = Amnesia(),  # noqa: B008
        orthonormalize_every: int | str | None = "auto",
        rayleigh_ritz: bool = True,
        track_subspace: bool | None = None,
        eps: float = 1e-8,
        backend: str = "auto",
        sync_every: int | None = None,
        sync_group: Any = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.backend = _native.check_backend("CCIPCA", backend)
        check_number("CCIPCA", "sync_every", sync_every, at_least=1, optional=True, integer=True)
        check_number("CCIPCA", "eps", eps, above=0)
        self.sync_every = sync_every
        self.sync_group = sync_group
        check_number("CCIPCA", "in_features", in_features, at_least=1, integer=True)
        check_number("CCIPCA", "n_components", n_components, at_least=1, integer=True)
        if n_components > in_features:
            raise ValueError(
                f"CCIPCA: n_components={n_components} exceeds in_features={in_features}"
            )
        if orthonormalize_every == "auto":
            orthonormalize_every = n_components
        if orthonormalize_every is not None and (
            isinstance(orthonormalize_every, (str, bool))
            or not isinstance(orthonormalize_every, int)
            or orthonormalize_every < 1
        ):
            raise ValueError(
                f"CCIPCA: orthonormalize_every must be an int >= 1, 'auto' or None, got "
                f"{orthonormalize_every!r}"
            )
        factory_kwargs = {"device": device, "dtype": dtype}
        if dtype is not None and not dtype.is_floating_point:
            raise TypeError(f"CCIPCA: dtype must be floating, got {dtype}")
        self.in_features = in_features
        self.n_components = n_components
        self.whiten = whiten
        self.center = center
        self.amnesia = as_amnesia(amnesia)
        self.orthonormalize_every = orthonormalize_every
        if orthonormalize_every is None:
            # Without re-orthonormalisations there is no frame to keep statistics in.
            if track_subspace:
                raise ValueError("CCIPCA: track_subspace needs orthonormalize_every")
            rayleigh_ritz = track_subspace = False
        self.rayleigh_ritz = bool(rayleigh_ritz)
        self.track_subspace = self.rayleigh_ritz if track_subspace is None else track_subspace
        self.eps = eps
        k = n_components
        self.register_buffer("running_mean", torch.zeros(in_features, **factory_kwargs))
        self.register_buffer("vectors", torch.zeros(k, in_features, **factory_kwargs))
        self.register_buffer("counts", torch.zeros(k, dtype=torch.long, device=device))
        self.register_buffer("n_samples", torch.zeros((), dtype=torch.long, device=device))
        # The subspace statistics: zero until the first re-orthonormalisation sets a frame.
        self.register_buffer("frame", torch.zeros(k, in_features, **factory_kwargs))
        self.register_buffer("frame_covariance", torch.zeros(k, k, **factory_kwargs))
        self.register_buffer("frame_count", torch.zeros((), dtype=torch.long, device=device))

    _added_in_version_2 = ("frame", "frame_covariance", "frame_count")

    def _reference_buffer(self) -> Tensor:
        return self.running_mean  # what the generic search would find, without the search

    def reset_running_stats(self) -> None:
        """Forget everything learned (in place, so references to buffers stay valid)."""
        self.running_mean.zero_()
        self.vectors.zero_()
        self.counts.zero_()
        self.n_samples.zero_()
        self.frame.zero_()
        self.frame_covariance.zero_()
        self.frame_count.zero_()

    # --- learned quantities --------------------------------------------------------
    @property
    def mean(self) -> Tensor:
        """``(in_features,)`` running mean (zeros when ``center=False``)."""
        return self.running_mean

    @property
    def eigenvalues(self) -> Tensor:
        """``(n_components,)`` eigenvalue estimates, largest first."""
        return self._order()[0]

    @property
    def components(self) -> Tensor:
        """``(n_components, in_features)`` unit eigenvector estimates, sorted like
        :attr:`eigenvalues`."""
        _, order = self._order()
        return self._unit_vectors()[order]

    @property
    def weight(self) -> Tensor:
        """``(n_components, in_features)`` the eval-mode map: ``y = (x - mean) @ weight.T``.
        Rows sorted like :attr:`components`: the components themselves, or with
        ``whiten`` the components divided by :math:`\\sqrt{\\max(\\lambda_j, \\epsilon)}`."""
        _, order = self._order()
        basis = self.whitening_matrix() if self.whiten else self._unit_vectors()
        return basis[order]

    def _order(self) -> tuple[Tensor, Tensor]:
        values, order = torch.sort(self.vectors.norm(dim=1), descending=True, stable=True)
        return values, order

    def _unit_vectors(self) -> Tensor:
        norms = self.vectors.norm(dim=1, keepdim=True).clamp_min(_TINY)
        return self.vectors / norms

    def whitening_scale(self) -> Tensor:
        r"""``(n_components,)`` factors :math:`1 / (\lambda_j \sqrt{\lambda_j})` that turn
        raw projections onto the unnormalised vectors into whitened coordinates:
        ``whitening_matrix() == whitening_scale()[:, None] * vectors``."""
        values = self.vectors.norm(dim=1)  # (K,)
        return 1.0 / (values.clamp_min(_TINY) * values.clamp_min(self.eps).sqrt())

    def whitening_matrix(self) -> Tensor:
        r"""``(n_components, in_features)`` matrix :math:`S` with rows
        :math:`\lambda_j^{-1/2}\hat v_j`, in the layer's internal component order
        (stable over time, unlike the sorted order); ``S (x - mean)`` is white."""
        return self.whitening_scale()[:, None] * self.vectors

    # --- learning ------------------------------------------------------------------
    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Learn from ``x`` (``(I,)`` or ``(T, I)``) regardless of the training flag."""
        self._learn(x)

    def _learn(self, x: Tensor, collect: bool = False) -> Tensor | None:
        check_not_vmapped("CCIPCA", x)  # first: under vmap the shape is not the real one
        check_not_meta("CCIPCA", self._device)
        check_stream_input("CCIPCA", x, self.in_features, self._device)
        samples, magnitude = checked_samples("CCIPCA", x, self._stats_dtype, self.in_features)
        samples = samples.reshape(-1, self.in_features)
        if len(samples) == 0:  # (0, I): nothing to learn, and no buffer changes
            return samples.new_zeros(0, self.n_components) if collect else None
        return self._guarded(magnitude, len(samples),
                             lambda: self._learn_checked(samples, collect))  # fmt: skip

    def _learn_checked(self, samples: Tensor, collect: bool) -> Tensor | None:
        every = self.sync_every
        if every is None or not distributed.is_active(self.sync_group):
            return self._learn_samples(samples, collect)
        outputs = []
        for start, stop, sync in distributed.sync_segments(
            int(self.n_samples), len(samples), every
        ):
            outputs.append(self._learn_samples(samples[start:stop], collect))
            if sync:
                self.sync_()
        return torch.cat(outputs) if collect else None

    @torch.no_grad()
    def sync_(self, group: Any = None) -> CCIPCA:
        """Merge the statistics with the other ranks of ``group`` (default: the layer's
        ``sync_group``), in place; every rank of the group must call it. A no-op without
        an initialised process group of more than one rank. See :doc:`distributed`."""
        distributed.sync_ccipca(self, self.sync_group if group is None else group)
        return self

    def _learn_samples(self, samples: Tensor, collect: bool) -> Tensor | None:
        """Learn from validated ``(T, I)`` samples of the statistics dtype."""
        native = _native.select("CCIPCA", self.backend, self._device)
        if native is not None:
            return self._learn_native(native, samples, collect)
        start = self._prepare()
        outputs = []
        for offset, sample in enumerate(samples):
            self._step(sample, start + offset + 1)
            if collect:
                outputs.append(self._project(sample.unsqueeze(0)))
        if not collect:
            return None
        # An empty chunk (T = 0) learns nothing and projects to an empty (0, K) output.
        return torch.cat(outputs) if outputs else samples.new_empty(0, self.n_components)

    def _hyper_record(self) -> CCIPCAHyper:
        """The hyperparameters as a record (what the compiled loop reads by name)."""
        return CCIPCAHyper(
            amnesia=self.amnesia,
            center=self.center,
            orthonormalize_every=self.orthonormalize_every,
            rayleigh_ritz=self.rayleigh_ritz,
            track_subspace=self.track_subspace,
            eps=self.eps,
        )

    def _state_record(self) -> CCIPCAState:
        """The buffers as a record (the tensors themselves: updates go to the layer)."""
        # The buffers named as the record's fields, straight from the buffer dict (no
        # attribute lookups: ReceptiveFields asks every field's layer on every call).
        return CCIPCAState._make(_STATE_BUFFERS(self._buffers))

    def _learn_native(self, native, samples: Tensor, collect: bool) -> Tensor | None:
        """The compiled loop (``csrc/stream.cpp``), then the outputs of every row."""
        rows = len(samples) if collect else 0
        proj = samples.new_empty(rows, self.n_components)  # (T, K) V u, unsorted
        norms = samples.new_empty(rows, self.n_components)  # (T, K) |v_j| after each step
        _native.run_ccipca(native, samples, self._state_record(), self._hyper_record(), proj, norms)
        if not collect:
            return None
        # _project row by row: sort by eigenvalue, scale like the basis it uses.
        order = torch.sort(norms, dim=1, descending=True, stable=True).indices  # (T, K)
        if self.whiten:
            scale = 1.0 / (norms.clamp_min(_TINY) * norms.clamp_min(self.eps).sqrt())
        else:
            scale = 1.0 / norms.clamp_min(_TINY)
        return torch.gather(proj * scale, 1, order)

    def _prepare(self) -> int:
        """Read the host-side facts a call needs (one sync per call, none per sample)."""
        self._all_started = bool(self.counts.min() > 0)
        self._framed = bool(self.frame[0].norm() > 0)
        return int(self.n_samples)

    def _step(self, sample: Tensor, n: int) -> Reframe | None:
        """Update on one validated sample; ``n`` is the sample count including it.
        Returns what a re-orthonormalisation at this sample did, if one took place."""
        if self.center:
            w_old, w_new = amnesic_weights(self.n_samples.to(sample.dtype) + 1, self.amnesia)
            self.running_mean.mul_(w_old).add_(w_new * sample)
        centred = sample - self.running_mean
        vectors, counts = ccipca_update(
            self.vectors, self.counts, centred, self.amnesia, all_started=self._all_started
        )
        return self._finish_step(vectors, counts, centred[None], n)

    def _step_streams(self, samples: Tensor, n: int) -> Reframe | None:
        """:meth:`_step` for the ``(B, I)`` samples of one time step of ``B`` parallel
        streams (:func:`ccipca_batch_update`; the running mean moves towards their mean)."""
        if self.center:
            w_old, w_new = amnesic_weights(self.n_samples.to(samples.dtype) + 1, self.amnesia)
            self.running_mean.mul_(w_old).add_(w_new * samples.mean(0))
        centred = samples - self.running_mean  # (B, I)
        vectors, counts = ccipca_batch_update(self.vectors, self.counts, centred, self.amnesia)
        return self._finish_step(vectors, counts, centred, n)

    def _finish_step(
        self, vectors: Tensor, counts: Tensor, centred: Tensor, n: int
    ) -> Reframe | None:
        """The part of a step after the CCIPCA update: re-orthonormalisation, subspace
        statistics, counters. ``centred`` is ``(B, I)``."""
        if not self._all_started:
            # A component starts whenever the residual first carries a new direction,
            # which can be arbitrarily late (e.g. a stream that is constant at first):
            # check every sample until all have started, or the Gram-Schmidt pass and
            # the fast path would depend on how the stream was split into calls.
            self._all_started = bool(counts.min() > 0)
        reframe = None
        every = self.orthonormalize_every
        # With subspace statistics the first frame comes as soon as every component has
        # started, the next ones at doubling sample counts (early_reframe), then every
        # `every` samples.
        early = self.track_subspace and (
            not self._framed or early_reframe(int(self.frame_count), self.n_components, every or 0)
        )
        if every is not None and self._all_started and (n % every == 0 or early):
            vectors, reframe = self._reframe(vectors)
        self.vectors.copy_(vectors)
        self.counts.copy_(counts)
        self.n_samples.add_(1)
        if self._framed:
            # Coordinates in the frame itself, fixed between re-orthonormalisations: the
            # statistic then holds one basis exactly, however the vectors move meanwhile
            # (the drift would mix fast directions into the slowest ones).
            count = self.frame_count.to(vectors.dtype) + 1
            w_old, w_new = amnesic_weights(count, self.amnesia)
            projections = centred @ self.frame.T  # (B, I) @ (I, K) -> (B, K)
            covariance = accumulate(self.frame_covariance, projections, w_old, w_new)
            self.frame_covariance.copy_(covariance)
            self.frame_count.add_(1)
        return reframe

    def _reframe(self, vectors: Tensor) -> tuple[Tensor, Reframe]:
        """Re-orthonormalise ``vectors`` and move the subspace statistics into the new
        frame (and to the Ritz vectors, with ``rayleigh_ritz``). Returns the new vectors
        and the change of frame coordinates, for the statistics of an owning layer."""
        norms = vectors.norm(dim=1)  # (K,)
        units = orthonormalize(vectors) / norms.clamp_min(_TINY)[:, None]  # (K, I)
        if not self.track_subspace:
            return orthonormalize(vectors), Reframe(None)
        change = None
        covariance = torch.zeros_like(self.frame_covariance)
        if self._framed:
            change = frame_change(units, self.frame)  # (K, K)
            covariance = carry(self.frame_covariance, change)
            if self.rayleigh_ritz and int(self.frame_count) >= self.n_components:
                values, rotation = ritz(covariance)
                units = rotation @ units  # (K, K) @ (K, I): the Ritz vectors
                change = rotation @ change
                covariance = torch.diag(values)
                # A Ritz value of zero (no variance at all along a direction) would turn the
                # component into a zero vector that CCIPCA can never move again.
                norms = values.clamp_min(_TINY)
        self.frame.copy_(units)
        self.frame_covariance.copy_(covariance)
        self._framed = True
        return norms[:, None] * units, Reframe(change)

    def _project(self, x: Tensor) -> Tensor:
        return (x - self.running_mean) @ self.weight.T  # (..., I) @ (I, K) -> (..., K)

    def forward(self, x: Tensor) -> Tensor:
        """Project ``x``; in training mode learn from it first, sample by sample."""
        if not self.training:
            # Row by row over any leading dims, values never read: safe under torch.vmap.
            check_stream_input("CCIPCA", x, self.in_features, self._device, batch_dims=True)
            return self._project(x.to(self._stats_dtype)).to(x.dtype)  # (..., K)
        with torch.no_grad():
            y = self._learn(x, collect=True)
        assert y is not None
        y = y.to(x.dtype)
        return y.squeeze(0) if x.dim() == 1 else y

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, n_components={self.n_components}, "
            f"whiten={self.whiten}, center={self.center}, amnesia={tuple(self.amnesia)}, "
            f"orthonormalize_every={self.orthonormalize_every}, "
            f"rayleigh_ritz={self.rayleigh_ritz}, track_subspace={self.track_subspace}, "
            f"eps={self.eps}"
            + ("" if self.sync_every is None else f", sync_every={self.sync_every}")
        )
