"""Incremental slow feature analysis (Kompella, Luciw & Schmidhuber 2012)."""

from __future__ import annotations

from operator import itemgetter
from typing import Any

import torch
from torch import Tensor

from . import _native, distributed
from ._layer import StatefulLayer
from ._validation import (
    check_is_init,
    check_not_meta,
    check_not_vmapped,
    check_number,
    check_stream_input,
    check_streams,
    checked_samples,
)
from .amnesic import Amnesia, amnesic_weights
from .ccipca import CCIPCA, Reframe
from .cimca import cimca_batch_update, cimca_update
from .hyper import CIMCA, IncSFAHyper
from .state import IncSFAState
from .subspace import accumulate, carry, slow_directions

# IncSFAState's fields after its two CCIPCA stages: the layer's own buffers.
_OWN_BUFFERS = itemgetter(*IncSFAState._fields[2:])

RULES = ("eigen", "cimca")


_TINY = 1e-30
# The paper's rule and its knobs, with the values of the authors' setting.
_CIMCA_DEFAULTS = {
    "lr": 2e-4,
    "gamma_margin": 1.2,
    "lr_feature_decay": 0.0,
}


class IncSFA(StatefulLayer):
    """Incremental slow feature analysis as a stateful, no-grad layer.

    Each training sample :math:`x_t` goes through the pipeline of the paper:

    1. running mean :math:`\\bar x` and CCIPCA on :math:`x_t - \\bar x`, giving the
       whitening matrix :math:`S = \\Lambda^{-1/2} \\hat V` (``whitening_dim`` rows);
    2. the temporal difference :math:`\\dot x_t = x_t - x_{t-1}`, never across an
       episode start (``is_init``) or :meth:`reset_stream`, whitened with the current
       :math:`S` (differencing the raw inputs keeps the drift of the whitening stage
       out of the derivative);
    3. the slow features: the minor components of the whitened derivative covariance,
       by one of two rules.

    ``rule="eigen"`` (default): the layer keeps the ``K x K`` covariances of the centred
    input and of its temporal differences in an orthonormal frame of the whitening's
    subspace, carried along when the frame moves
    (:mod:`~torch_incsfa.subspace`), and at each re-orthonormalisation (every
    ``16 whitening_dim`` samples, at doubling intervals before that) solves the
    generalised eigenproblem :math:`\\dot C g = \\lambda C g` of those running
    statistics exactly (:func:`~torch_incsfa.subspace.slow_directions`): batch SFA on
    everything seen, restricted to the tracked subspace, with no learning rate. Each new
    solution keeps the signs of the previous one. ``O(I K)`` per sample and ``O(I K^2 +
    K^3)`` per solve, amortised.

    ``rule="cimca"``: the paper's covariance-free rule, one CIMCA step per derivative:

    a. :math:`\\gamma` from a one-component CCIPCA on :math:`\\dot z` (its eigenvalue
       times ``gamma_margin``), unless ``gamma`` is given;
    b. CIMCA with sequential addition (:func:`~torch_incsfa.cimca.cimca_update`) on
       :math:`\\dot z`, learning rates :math:`\\eta_i = \\eta / (1 + c_\\eta i)`, capped at
       :math:`1 / (1 + \\lVert \\dot z \\rVert^2 + \\gamma)` so that no step can diverge
       while the whitening is still young (the cap is inactive in steady state).

    CIMCA converges at about :math:`\\eta` times the eigengap per step, which on close
    slow eigenvalues takes far longer than a stream lasts; the eigen rule has no such
    limit (measured seed by seed in :doc:`robustness`, the reasons in
    :doc:`algorithms`).

    The output is the affine map :math:`y = W_{mca} S (x - \\bar x)`, exposed as
    ``(x - mean) @ weight.T``: slow features, slowest first, about unit variance.

    **Parallel streams.** An input of shape ``(B, T, I)`` holds ``B`` independent
    streams (e.g. ``B`` environments) that share one set of statistics. Each time step
    is *one* update of every statistic with the mean of the ``B`` per-sample steps
    taken from the same state: the running mean moves towards the batch mean, each
    CCIPCA component towards the mean of the ``B`` increments (every sample is then
    deflated by the updated component, :func:`~torch_incsfa.ccipca.ccipca_batch_update`),
    the subspace statistics average the step's ``B`` samples and ``m <= B``
    derivatives, CIMCA steps with the batch mean :math:`\\dot C_t = \\frac1m \\sum_b
    \\dot z_b \\dot z_b^\\top` of those derivatives
    (:func:`~torch_incsfa.cimca.cimca_batch_update`; its rate cap uses
    :math:`\\lVert \\dot C_t \\rVert_F`, which is :math:`\\lVert \\dot z \\rVert^2`
    for one derivative), and the slowness estimate averages the ``m`` squared
    responses. Temporal differences never cross streams and ``is_init`` is ``(B, T)``.
    Counters (``n_samples``, ``n_derivatives``, the ``mca_start`` and ``lr_half_life``
    clocks) count time steps, so ``lr`` is a rate per time step: the averaged step is
    less noisy, which allows a larger ``lr`` than one stream does (about ``B`` times
    larger converges in ``B`` times fewer steps, up to the stability cap). ``B = 1``
    is exactly the single-stream layer. The previous sample of every stream is kept
    (buffers ``previous_input`` ``(B, I)`` and ``has_previous`` ``(B,)``); a call with
    a different number of streams than the last one starts a new episode everywhere.

    Nothing of size ``in_features x in_features`` is formed: time and memory per
    update are ``O(in_features * whitening_dim)``.

    Args:
        in_features: input size :math:`I`.
        out_features: number of slow features :math:`J \\le` ``whitening_dim``.
        whitening_dim: number of principal components kept by the whitening stage,
            :math:`K \\ll I` (noise directions get amplified otherwise).
        rule: ``"eigen"`` (default) or ``"cimca"`` (the paper's), see above.
        lr: rule ``cimca``: slow-feature learning rate :math:`\\eta` (default 0.0002,
            the paper's).
        gamma: rule ``cimca``: fixed lateral-inhibition strength :math:`\\gamma`;
            ``None`` estimates it online. It must exceed the largest eigenvalue of the
            derivative covariance; for white input that eigenvalue is at most 4.
        gamma_margin: rule ``cimca``: factor applied to the online estimate of that
            eigenvalue (default 1.2).
        lr_feature_decay: rule ``cimca``: :math:`c_\\eta`, slower rates for higher
            features (the authors' code uses 1.2); 0 (default) gives every feature the
            rate ``lr``.
        lr_half_life: rule ``cimca``: if set, the rates decay as :math:`\\eta_i(t) =
            \\eta_i / (1 + t / \\tau)` with :math:`t` the number of derivative updates so
            far and :math:`\\tau` this value; ``None`` keeps them constant.
            (These five apply to ``cimca`` only: given with ``rule="eigen"`` they raise.)
        mca_start: number of samples the whitening stage sees before the slow
            features start learning (a warm-up: no CIMCA step, or no solve, before).
        amnesia: amnesic averaging parameters of every running statistic (the mean,
            the whitening, the subspace statistics, the :math:`\\gamma` estimator and
            the slowness estimate); ``None`` (default) for plain running averages: the
            features are then those of everything seen, and a change of the input's
            statistics late in a stream (an agent exploiting instead of exploring)
            moves them only by its share of the data.
        orthonormalize_every: re-orthonormalise the whitening basis (and move the
            frame of the subspace statistics, and solve under ``eigen``) every this
            many samples; ``"auto"``: every ``16 whitening_dim`` samples under
            ``eigen``, every ``whitening_dim`` under ``cimca`` (whose whitening must
            stay orthonormal at every step); ``None`` never (``cimca`` only).
        eps: floor on the whitening eigenvalues.
        backend: ``"auto"`` (the compiled CPU loop when available, see
            :doc:`performance`), ``"native"`` or ``"torch"`` (the per-sample reference
            implementation); both compute the same updates up to float rounding.
        sync_every: data-parallel learning: after every this many time steps learned
            (whenever the whitening's ``n_samples`` reaches a multiple of it, also
            inside a chunk) merge the statistics over ``sync_group`` with
            :meth:`sync_`; ``None`` (default) never. A no-op unless
            :mod:`torch.distributed` is initialised with more than one rank.
        sync_group: the process group of those merges (``None``: the default group).
            Not part of the state.
        device: device of the buffers.
        dtype: floating dtype of the statistics (half precision is kept in float32).

    **Data-parallel learning** (:meth:`sync_`, ``sync_every``; see :doc:`distributed`).
    Each rank learns from its own stream(s) with its own copy of the layer (start every
    rank from the same state: the same seed or checkpoint); a merge gives every rank
    the same statistics. The whitening CCIPCA and the :math:`\\gamma` estimator merge
    as :class:`~torch_incsfa.CCIPCA` does (count-weighted averages of the mean and of
    the sign-aligned vectors, re-orthonormalised, averaged norms; each rank's subspace
    statistics, the derivative covariance with them, are carried into the merged frame
    and count-weighted). Under ``rule="eigen"`` the slow features are then solved again
    from the merged statistics (identical on every rank). Under ``rule="cimca"`` the
    slowness estimate is the ``n_derivatives``-weighted average, and the CIMCA weights,
    which are no average of anything, are averaged with equal weights and normalised
    (model averaging, as local SGD does). Signs are aligned with the first rank's before
    averaging, flipping the whitened coordinates consistently, so that every rank's
    layer computes the same function first. Counters become the per-rank mean, rounded
    up: ``lr``, ``lr_half_life``, ``mca_start`` and the amnesic weights keep counting
    time steps, as in the parallel-stream mode, to which ``sync_every=1`` is close
    (the ranks' mean step). The previous sample of each stream (``previous_input``,
    ``has_previous``) stays local. Every rank must take part in the same number of
    merges (the same number of time steps between them); a rank whose input is rejected
    raises before any update or collective, and the others wait in their next merge.

    Shape:
        - Input: :math:`(I)`, :math:`(T, I)` (consecutive samples, oldest first) or
          :math:`(B, T, I)` (``B`` parallel streams).
        - ``is_init``: optional bool :math:`(T)` (or :math:`(B, T)`), ``True`` where a
          new episode starts.
        - Output: :math:`(J)`, :math:`(T, J)` or :math:`(B, T, J)`. In training mode row
          ``t`` uses the state right after learning from time step ``t``; eval mode is a
          pure affine map, differentiable with respect to the input, that accepts any
          leading dims :math:`(..., I)` and is safe under ``torch.vmap`` (learning under
          ``vmap`` raises: see :doc:`torchrl`).

    Examples::

        >>> sfa = IncSFA(20, 3, whitening_dim=8)
        >>> t = torch.arange(2000.0)
        >>> sources = torch.stack([torch.sin(0.01 * k * t) for k in range(1, 9)], 1)
        >>> y = sfa(sources @ torch.randn(8, 20))  # learn from the stream
        >>> _ = sfa.eval()
        >>> sfa(torch.randn(5, 20)).shape
        torch.Size([5, 3])
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        whitening_dim: int,
        rule: str = "eigen",
        lr: float | None = None,
        gamma: float | None = None,
        gamma_margin: float | None = None,
        lr_feature_decay: float | None = None,
        lr_half_life: float | None = None,
        mca_start: int = 0,
        amnesia: Amnesia | tuple[float, float, float, float] | None = None,
        orthonormalize_every: int | str | None = "auto",
        eps: float = 1e-8,
        backend: str = "auto",
        sync_every: int | None = None,
        sync_group: Any = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self.backend = _native.check_backend("IncSFA", backend)
        check_number("IncSFA", "sync_every", sync_every, at_least=1, optional=True, integer=True)
        for name, size in (("in_features", in_features), ("out_features", out_features),
                           ("whitening_dim", whitening_dim)):  # fmt: skip
            check_number("IncSFA", name, size, at_least=1, integer=True)
        check_number("IncSFA", "eps", eps, above=0)
        self.sync_every = sync_every
        self.sync_group = sync_group
        if not 1 <= out_features <= whitening_dim <= in_features:
            raise ValueError(
                "IncSFA: need 1 <= out_features <= whitening_dim <= in_features, got "
                f"out_features={out_features}, whitening_dim={whitening_dim}, "
                f"in_features={in_features}"
            )
        if rule not in RULES:
            raise ValueError(f"IncSFA: rule must be one of {RULES}, got {rule!r}")
        cimca_knobs = {
            "lr": lr,
            "gamma": gamma,
            "gamma_margin": gamma_margin,
            "lr_feature_decay": lr_feature_decay,
            "lr_half_life": lr_half_life,
        }
        if rule == "eigen":
            given = [name for name, value in cimca_knobs.items() if value is not None]
            if given:
                raise ValueError(
                    f"IncSFA: {', '.join(given)} only appl{'ies' if len(given) == 1 else 'y'} "
                    "to rule='cimca' (the default rule='eigen' has no learning rate: it "
                    "solves for the slow features of its running statistics)"
                )
        else:
            lr = _CIMCA_DEFAULTS["lr"] if lr is None else lr
            gamma_margin = _CIMCA_DEFAULTS["gamma_margin"] if gamma_margin is None else gamma_margin
            if lr_feature_decay is None:
                lr_feature_decay = _CIMCA_DEFAULTS["lr_feature_decay"]
            check_number("IncSFA", "lr", lr, above=0)
            check_number("IncSFA", "lr_feature_decay", lr_feature_decay, at_least=0)
            check_number("IncSFA", "lr_half_life", lr_half_life, above=0, optional=True)
            check_number("IncSFA", "gamma", gamma, above=0, optional=True)
            check_number("IncSFA", "gamma_margin", gamma_margin, above=0)
        check_number("IncSFA", "mca_start", mca_start, at_least=0, integer=True)
        if orthonormalize_every == "auto":
            # CIMCA needs a nearly orthonormal whitening at every step. The eigen rule
            # only needs the frame to follow the subspace (its statistics hold the
            # metric; early on the frame moves at doubling intervals), and its O(I K^2
            # + K^3) move-and-solve amortises to a few percent every 16 K samples.
            orthonormalize_every = 16 * whitening_dim if rule == "eigen" else whitening_dim
        elif isinstance(orthonormalize_every, str):
            raise ValueError(
                f"IncSFA: orthonormalize_every must be an int, None or 'auto', got "
                f"{orthonormalize_every!r}"
            )
        if rule == "eigen" and orthonormalize_every is None:
            raise ValueError(
                "IncSFA: rule='eigen' needs orthonormalize_every (its statistics move with "
                "the whitening's frame at each re-orthonormalisation); use 'auto' or an int"
            )
        factory_kwargs = {"device": device, "dtype": dtype}
        self.in_features = in_features
        self.out_features = out_features
        self.whitening_dim = whitening_dim
        self.rule = rule
        self.lr = lr
        self.gamma = gamma
        self.gamma_margin = gamma_margin
        self.lr_feature_decay = lr_feature_decay
        self.lr_half_life = lr_half_life
        self.mca_start = mca_start
        self.eps = eps
        self.whitening = CCIPCA(
            in_features,
            whitening_dim,
            whiten=True,
            amnesia=amnesia,
            orthonormalize_every=orthonormalize_every,
            # The slow-feature solve uses the subspace statistics directly; rotating the
            # whitening basis to the Ritz vectors would only move the CIMCA weights' frame.
            rayleigh_ritz=False,
            track_subspace=rule == "eigen",
            eps=eps,
            backend=backend,
            **factory_kwargs,
        )
        self.amnesia = self.whitening.amnesia
        self.orthonormalize_every = orthonormalize_every
        # The gamma estimator of rule='cimca' (unused by rule='eigen').
        self.derivative_pca = CCIPCA(
            whitening_dim,
            1,
            center=False,
            amnesia=amnesia,
            orthonormalize_every=None,
            backend=backend,
            **factory_kwargs,
        )
        self.register_buffer(
            "mca_weights", torch.empty(out_features, whitening_dim, **factory_kwargs)
        )
        self.register_buffer("previous_input", torch.zeros(in_features, **factory_kwargs))
        self.register_buffer("has_previous", torch.zeros((), dtype=torch.bool, device=device))
        self.register_buffer("running_slowness", torch.zeros(out_features, **factory_kwargs))
        self.register_buffer("n_derivatives", torch.zeros((), dtype=torch.long, device=device))
        # rule='eigen': the temporal differences' covariance in the whitening's frame.
        k = whitening_dim
        self.register_buffer("derivative_covariance", torch.zeros(k, k, **factory_kwargs))
        self.register_buffer("derivative_count", torch.zeros((), dtype=torch.long, device=device))
        self.reset_running_stats()

    _added_in_version_2 = ("derivative_covariance", "derivative_count")

    def _reference_buffer(self) -> Tensor:
        return self.mca_weights  # what the generic search would find, without the search

    def reset_running_stats(self) -> None:
        """Forget everything learned; the slow features restart from random unit
        vectors drawn from the global RNG (seed it with ``torch.manual_seed``)."""
        self.whitening.reset_running_stats()
        self.derivative_pca.reset_running_stats()
        start = torch.randn(self.whitening_dim, self.out_features, dtype=torch.float64)
        orthonormal = torch.linalg.qr(start)[0].T  # (J, K) orthonormal rows
        self.mca_weights.copy_(orthonormal)
        self.previous_input.zero_()
        self.has_previous.fill_(False)
        self.running_slowness.zero_()
        self.n_derivatives.zero_()
        self.derivative_covariance.zero_()
        self.derivative_count.zero_()

    def reset_stream(self) -> None:
        """Forget the previous sample of every stream: the next one starts a new episode."""
        self.has_previous.fill_(False)

    @property
    def n_streams(self) -> int:
        """Number of parallel streams whose previous samples are kept (1 for ``(T, I)``
        input)."""
        return 1 if self.previous_input.dim() == 1 else self.previous_input.shape[0]

    def _set_streams(self, streams: int) -> None:
        # Called after validation only. The stream buffers keep their single-stream
        # shapes (I,) and () for one stream, so old checkpoints and code keep working.
        if streams == self.n_streams:
            return
        shape = () if streams == 1 else (streams,)
        like = self.previous_input
        self.previous_input = like.new_zeros((*shape, self.in_features))
        self.has_previous = self.has_previous.new_zeros(shape)

    _STREAM_BUFFERS = ("previous_input", "has_previous")

    def _checkpoint_shape_ok(self, name: str, value: Tensor, buf: Tensor) -> bool:
        if name in self._STREAM_BUFFERS:
            # Any number of streams: (I,) / () for one, (B, I) / (B,) for B > 1.
            if name == "previous_input":
                return value.shape[-1:] == buf.shape[-1:]
            return value.dim() <= 1
        return super()._checkpoint_shape_ok(name, value, buf)

    def _check_checkpoint(self, state_dict: dict[str, Any], prefix: str, strict: bool) -> None:
        super()._check_checkpoint(state_dict, prefix, strict)
        previous = state_dict.get(prefix + "previous_input")
        has_previous = state_dict.get(prefix + "has_previous")
        if not isinstance(previous, Tensor):
            previous = self.previous_input  # a non-strict load keeps the current one
        if not isinstance(has_previous, Tensor):
            has_previous = self.has_previous
        if isinstance(previous, Tensor) and isinstance(has_previous, Tensor):
            if (
                previous.dim() not in (1, 2)
                or tuple(has_previous.shape) != tuple(previous.shape[:-1])
                or (previous.dim() == 2 and previous.shape[0] < 2)
            ):
                raise RuntimeError(
                    f"IncSFA: checkpoint does not match this layer: buffer "
                    f"'{prefix}has_previous' has shape {tuple(has_previous.shape)} but "
                    f"'{prefix}previous_input' has shape {tuple(previous.shape)} "
                    f"(layer: {self._hyperparameters()})"
                )

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, *args) -> None:
        self._upgrade_checkpoint(state_dict, prefix)
        self._check_checkpoint(state_dict, prefix, strict and not self._non_strict_load)
        previous = state_dict.get(prefix + "previous_input")
        if isinstance(previous, Tensor):
            self._set_streams(1 if previous.dim() == 1 else previous.shape[0])
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, *args)

    # --- learned quantities --------------------------------------------------------
    @property
    def mean(self) -> Tensor:
        """``(in_features,)`` running mean of the input."""
        return self.whitening.mean

    @property
    def weight(self) -> Tensor:
        """``(out_features, in_features)`` affine map: ``y = (x - mean) @ weight.T``."""
        return self.mca_weights @ self.whitening.whitening_matrix()  # (J,K)@(K,I) -> (J,I)

    @property
    def slowness(self) -> Tensor:
        """``(out_features,)`` each feature's mean squared temporal difference
        :math:`E[\\dot y_i^2]` (smaller is slower): under ``rule='eigen'`` the generalised
        eigenvalues of the last solve (exact for the running statistics, the features
        having unit variance there), under ``rule='cimca'`` a running mean of the
        squared responses."""
        return self.running_slowness

    @property
    def current_gamma(self) -> Tensor | None:
        """The :math:`\\gamma` the next CIMCA step uses (fixed or estimated); ``None``
        under ``rule='eigen'``, which has no such step."""
        if self.rule == "eigen":
            return None
        if self.gamma is not None:
            return torch.tensor(self.gamma, dtype=self._stats_dtype, device=self._device)
        return self.gamma_margin * self.derivative_pca.vectors[0].norm()

    def _learning_rates(self) -> Tensor:
        """``(J,)`` CIMCA's rates before the schedule (zeros under ``rule='eigen'``)."""
        index = torch.arange(self.out_features, dtype=self._stats_dtype, device=self._device)
        if self.rule == "eigen":
            return torch.zeros_like(index)
        return self.lr / (1 + self.lr_feature_decay * index)

    # --- learning ------------------------------------------------------------------
    @torch.no_grad()
    def update(self, x: Tensor, is_init: Tensor | None = None) -> None:
        """Learn from ``x`` regardless of the training flag (see :meth:`forward`)."""
        self._learn(x, is_init, collect=False)

    def _learn(self, x: Tensor, is_init: Tensor | None, collect: bool) -> Tensor | None:
        # Validate everything before the first buffer changes.
        check_not_vmapped("IncSFA", x)  # first: under vmap the shape is not the real one
        check_not_meta("IncSFA", self._device)
        check_stream_input("IncSFA", x, self.in_features, self._device, streams=True)
        check_streams("IncSFA", x)
        streams = x.shape[0] if x.dim() == 3 else 1
        steps = 1 if x.dim() == 1 else x.shape[-2]
        starts = None
        if is_init is not None:
            starts = check_is_init(
                "IncSFA", is_init, steps, self._device, x.shape[0] if x.dim() == 3 else None
            )
        x, magnitude = checked_samples("IncSFA", x, self._stats_dtype, self.in_features)
        if x.dim() > 1 and x.shape[-2] == 0:  # T = 0: nothing to learn, no buffer changes
            return x.new_zeros(*x.shape[:-1], self.out_features) if collect else None
        return self._guarded(magnitude, steps,
                             lambda: self._learn_checked(x, streams, starts, collect))  # fmt: skip

    def _learn_checked(
        self, x: Tensor, streams: int, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        self._set_streams(streams)
        native = _native.select("IncSFA", self.backend, self._device)
        if native is not None and not self._native_compatible():
            native = None
        # x is in the statistics dtype already (checked_samples).
        if streams == 1:
            samples = x.reshape(-1, self.in_features)
            starts = None if starts is None else starts.reshape(-1)
            y = self._learn_synced(native, samples, starts, collect)
            if y is not None and x.dim() == 3:
                y = y.unsqueeze(0)  # (T, J) -> (1, T, J)
            return y
        return self._learn_synced(native, x, starts, collect)

    def _learn_synced(
        self, native: Any, samples: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        """Learn ``(T, I)`` or ``(B, T, I)`` validated samples, merging with the other
        ranks whenever the time-step count reaches a multiple of ``sync_every``."""
        every = self.sync_every
        if every is None or not distributed.is_active(self.sync_group):
            return self._learn_chunk(native, samples, starts, collect)
        done, steps = int(self.whitening.n_samples), samples.shape[-2]
        outputs = []
        for start, stop, sync in distributed.sync_segments(done, steps, every):
            part = None if starts is None else starts[..., start:stop]
            outputs.append(self._learn_chunk(native, samples[..., start:stop, :], part, collect))
            if sync:
                self.sync_()
        return torch.cat(outputs, dim=-2) if collect else None

    def _learn_chunk(
        self, native: Any, samples: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        if native is not None:
            return self._learn_native(native, samples, starts, collect)
        if samples.dim() == 2:
            return self._learn_stream(samples, starts, collect)
        return self._learn_streams(samples, starts, collect)

    @torch.no_grad()
    def sync_(self, group: Any = None) -> IncSFA:
        """Merge the statistics with the other ranks of ``group`` (default: the layer's
        ``sync_group``), in place; every rank of the group must call it. A no-op without
        an initialised process group of more than one rank. See :doc:`distributed`."""
        distributed.sync_incsfa(self, self.sync_group if group is None else group)
        return self

    def _native_compatible(self) -> bool:
        # The compiled loop shares one amnesic function between its statistics, as
        # the constructor sets them up; anything edited afterwards runs in PyTorch.
        return (
            self.derivative_pca.amnesia == self.whitening.amnesia == self.amnesia
            and self.whitening.center
            and not self.whitening.rayleigh_ritz
            and self.whitening.track_subspace == (self.rule == "eigen")
            and not self.derivative_pca.center
            and self.derivative_pca.orthonormalize_every is None
        )

    def _hyper_record(self) -> IncSFAHyper:
        """The hyperparameters as a record (what the compiled loops read by name)."""
        cimca = None
        if self.rule == "cimca":
            cimca = CIMCA(
                lr=self.lr,
                gamma=self.gamma,
                gamma_margin=self.gamma_margin,
                lr_feature_decay=self.lr_feature_decay,
                lr_half_life=self.lr_half_life,
            )
        # _modules: no nn.Module attribute lookup (ReceptiveFields asks every field).
        whitening = self._modules["whitening"]._hyper_record()
        return IncSFAHyper(whitening, cimca, self.mca_start)

    def _state_record(self) -> IncSFAState:
        """The buffers as a record (the tensors themselves: updates go to the layer)."""
        # The buffers named as the record's fields, straight from the dicts: nn.Module
        # attribute lookup is slow, and ReceptiveFields asks every field's layer for this
        # on every call.
        stages = self._modules
        return IncSFAState(
            stages["whitening"]._state_record(),
            stages["derivative_pca"]._state_record(),
            *_OWN_BUFFERS(self._buffers),
        )

    def _learn_native(
        self, native: Any, samples: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        """The compiled loop: ``samples`` is ``(T, I)`` or ``(B, T, I)``."""
        shape = (*samples.shape[:-1], self.out_features)
        out = samples.new_empty(shape if collect else (0,))
        state, hyper = self._state_record(), self._hyper_record()
        _native.run_incsfa(native, samples, starts, state, self._learning_rates(), hyper, out)
        return out if collect else None

    def _learn_stream(self, samples: Tensor, starts: Tensor | None, collect: bool) -> Tensor | None:
        """The reference loop of one stream: ``(T, I)`` samples, sample by sample."""
        steps = [False] * len(samples) if starts is None else starts.tolist()
        w = self.whitening
        n = w._prepare()
        self.derivative_pca._prepare()
        has_previous = bool(self.has_previous)
        lrs = self._learning_rates()
        outputs = []
        for sample, starts_episode in zip(samples, steps, strict=True):
            n += 1
            reframe = w._step(sample, n)
            self._follow_frame(reframe)
            if has_previous and not starts_episode:
                self._learn_derivatives((sample - self.previous_input)[None], n, lrs)
            self._solve_at(reframe, n)
            self.previous_input.copy_(sample)
            has_previous = True
            if collect:
                # Whitened coordinates without forming S: S u = scale * (V u).
                centred = sample - w.running_mean
                z = w.whitening_scale() * (w.vectors @ centred)  # (K,)
                outputs.append(self.mca_weights @ z)  # (J,)
        self.has_previous.fill_(has_previous)
        if not collect:
            return None
        # An empty chunk (T = 0) learns nothing and maps to an empty (0, J) output.
        return torch.stack(outputs) if outputs else samples.new_empty(0, self.out_features)

    def _learn_streams(
        self, samples: Tensor, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        """The reference loop of ``B`` parallel streams: ``(B, T, I)``, step by step."""
        w = self.whitening
        n_streams, n_steps, _ = samples.shape
        # Host-side facts, read once per call: which stream learns a derivative when.
        flags = [[False] * n_steps] * n_streams if starts is None else starts.tolist()
        has_previous = self.has_previous.tolist()
        n = w._prepare()
        self.derivative_pca._prepare()
        lrs = self._learning_rates()
        outputs = []
        for t in range(n_steps):
            x = samples[:, t]  # (B, I)
            n += 1
            reframe = w._step_streams(x, n)
            self._follow_frame(reframe)
            learns = [b for b in range(n_streams) if has_previous[b] and not flags[b][t]]
            if learns:
                index = torch.tensor(learns, device=x.device)
                self._learn_derivatives(x[index] - self.previous_input[index], n, lrs)
            self._solve_at(reframe, n)
            self.previous_input.copy_(x)
            has_previous = [True] * n_streams
            if collect:
                centred = x - w.running_mean  # (B, I)
                z = centred @ w.vectors.T * w.whitening_scale()  # (B, I) @ (I, K) -> (B, K)
                outputs.append(z @ self.mca_weights.T)  # (B, K) @ (K, J) -> (B, J)
        if n_steps:
            self.has_previous.fill_(True)
        if not collect:
            return None
        if not outputs:
            return samples.new_empty(n_streams, 0, self.out_features)
        return torch.stack(outputs, dim=1)  # (B, T, J)

    def _follow_frame(self, reframe: Reframe | None) -> None:
        """Carry the derivative statistics along when the whitening's frame moved."""
        if self.rule == "eigen" and reframe is not None and reframe.change is not None:
            self.derivative_covariance.copy_(carry(self.derivative_covariance, reframe.change))

    def _learn_derivatives(self, differences: Tensor, n: int, lrs: Tensor) -> None:
        """Learn from the ``(m, I)`` temporal differences ``d`` of one time step (``m = 1``
        for one stream)."""
        w = self.whitening
        raw = differences @ w.vectors.T  # (m, I) @ (I, K) -> (m, K): V d
        derivatives = raw * w.whitening_scale()  # (m, K) whitened: S d
        if self.rule == "eigen":
            if w._framed:
                coordinates = differences @ w.frame.T  # (m, K): F d, as CCIPCA's statistic
                count = self.derivative_count.to(raw.dtype) + 1
                w_old, w_new = amnesic_weights(count, self.amnesia)
                covariance = accumulate(self.derivative_covariance, coordinates, w_old, w_new)
                self.derivative_covariance.copy_(covariance)
                self.derivative_count.add_(1)
        else:
            self._cimca_step(derivatives, n, lrs)
            # CIMCA's features move every step: their slowness is a running average of
            # the squared responses (rule 'eigen' reads it off each solve instead).
            w_old, w_new = amnesic_weights(self.n_derivatives.to(raw.dtype) + 1, self.amnesia)
            speed = (derivatives @ self.mca_weights.T).square().mean(0)  # (m, J) -> (J,)
            self.running_slowness.mul_(w_old).add_(w_new * speed)
        self.n_derivatives.add_(1)

    def _cimca_step(self, derivatives: Tensor, n: int, lrs: Tensor) -> None:
        """rule='cimca': the gamma estimator and one CIMCA step on ``(m, K)`` whitened
        derivatives (the per-sample rule for one, the batch-mean rule for several)."""
        single = len(derivatives) == 1
        if single:
            self.derivative_pca._step(derivatives[0], 0)
        else:
            self.derivative_pca._step_streams(derivatives, 0)
        if n <= self.mca_start:
            return
        gamma = self.current_gamma
        if self.lr_half_life is not None:
            lrs = lrs / (1 + self.n_derivatives.to(lrs.dtype) / self.lr_half_life)
        # A step is stable only while eta (|dz|^2 + gamma) < 1. While the whitening is
        # young its eigenvalue estimates are tiny and dz can be huge: cap the rate there
        # (inactive in steady state, where |dz|^2 is about 2 whitening_dim at most). For
        # several derivatives |dz|^2 = ||dz dz^T|| becomes the Frobenius norm of their
        # mean outer product (>= its largest eigenvalue).
        if single:
            size = derivatives[0] @ derivatives[0]
        else:
            size = torch.linalg.matrix_norm(derivatives.T @ derivatives / len(derivatives))
        lrs = torch.minimum(lrs, 1 / (1 + size + gamma))
        if single:
            weights = cimca_update(self.mca_weights, derivatives[0], lrs, gamma)
        else:
            weights = cimca_batch_update(self.mca_weights, derivatives, lrs, gamma)
        self.mca_weights.copy_(weights)

    def _solve_at(self, reframe: Reframe | None, n: int) -> None:
        """rule='eigen': at each re-orthonormalisation of the whitening (early ones at
        doubling intervals included, :func:`~torch_incsfa.subspace.early_reframe`), the
        slow features become the slow directions of the subspace statistics
        (:func:`~torch_incsfa.subspace.slow_directions`), once they hold at least K
        samples and K derivatives."""
        if self.rule != "eigen" or reframe is None or n <= self.mca_start:
            return
        w, k = self.whitening, self.whitening_dim
        if int(w.frame_count) < k or int(self.derivative_count) < k:
            return
        # z = S u has coordinates F u / sqrt(max(lambda, eps)) (CCIPCA.whitening_scale):
        # the features' coefficients on z are those on F u times that root.
        root = w.vectors.norm(dim=1).clamp_min(self.eps).sqrt()  # (K,)
        solved = slow_directions(
            w.frame_covariance,
            self.derivative_covariance,
            self.out_features,
            eps=self.eps,
            reference=(self.mca_weights / root).T,  # (K, J): the current features
        )
        if solved is not None:
            directions, slowness = solved  # (K, J), (J,)
            self.mca_weights.copy_(directions.T * root)  # (J, K)
            self.running_slowness.copy_(slowness)

    def forward(self, x: Tensor, is_init: Tensor | None = None) -> Tensor:
        """Slow features of ``x``; in training mode learn from ``x`` first, in order.

        Consecutive calls continue one stream: a sequence fed in one call, in chunks
        or sample by sample leaves the same buffers. Inputs are validated before any
        statistic changes, so a rejected call leaves the layer exactly as it was.
        """
        if self.training:
            with torch.no_grad():
                y = self._learn(x, is_init, collect=True)
            assert y is not None
        else:
            # Any leading dims (torchrl's [B, T] batches, under vmap or not); no value is
            # read and no buffer written, so this branch is safe under torch.vmap.
            check_stream_input("IncSFA", x, self.in_features, self._device, batch_dims=True)
            if is_init is not None:
                streams = tuple(x.shape[:-2]) if x.dim() >= 3 else None
                steps = 1 if x.dim() == 1 else x.shape[-2]
                check_is_init("IncSFA", is_init, steps, self._device, streams)
            centred = x.to(self._stats_dtype) - self.mean
            y = centred @ self.weight.T  # (..., T, I) @ (I, J) -> (..., T, J)
        y = y.to(x.dtype)
        return y.squeeze(0) if x.dim() == 1 and y.dim() == 2 else y

    def extra_repr(self) -> str:
        text = (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"whitening_dim={self.whitening_dim}, rule={self.rule!r}, "
        )
        if self.rule == "cimca":
            gamma = "auto" if self.gamma is None else self.gamma
            text += (
                f"lr={self.lr}, gamma={gamma}, gamma_margin={self.gamma_margin}, "
                f"lr_feature_decay={self.lr_feature_decay}, lr_half_life={self.lr_half_life}, "
            )
        return (
            text + f"mca_start={self.mca_start}, amnesia={tuple(self.amnesia)}, "
            f"orthonormalize_every={self.orthonormalize_every}"
            + ("" if self.sync_every is None else f", sync_every={self.sync_every}")
        )
