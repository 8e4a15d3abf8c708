"""Incremental slow feature analysis (Kompella, Luciw & Schmidhuber 2012)."""

from __future__ import annotations

from operator import itemgetter
from typing import Any

import torch
from torch import Tensor

from . import _native, functional, lineage, ops
from ._deprecation import (
    EXECUTION_POLICY,
    DistributedAliases,
    deprecated_arguments,
    set_deprecated_schedule,
)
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
from .amnesic import NO_AMNESIA, Amnesia, as_amnesia
from .ccipca import CCIPCA
from .hyper import CIMCA, CIMCA_KNOBS, RULES, IncSFAHyper, rule_record
from .state import IncSFAState
from .subspace import moments_dtype

_pick_own = itemgetter(*IncSFAState._fields[2:])  # the buffers of its own

__all__ = ["RULES", "IncSFA"]

_MOVED_ARGUMENTS = {
    **{name: f"pass rule=CIMCA({name}=...) (torch_incsfa.CIMCA)" for name in CIMCA_KNOBS},
    **EXECUTION_POLICY,
}


class IncSFA(StatefulLayer, DistributedAliases):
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
        rule: ``"eigen"`` (default), or the paper's CIMCA rule: ``"cimca"`` (its
            default setting) or a :class:`~torch_incsfa.CIMCA` record with its learning
            rate, :math:`\\gamma` and schedule (``lr``, ``gamma``, ``gamma_margin``,
            ``lr_feature_decay``, ``lr_half_life``; see there). Those knobs were
            constructor arguments before; passing them so still works, with a
            deprecation warning.
        mca_start: number of samples the whitening stage sees before the slow
            features start learning (a warm-up: no CIMCA step, or no solve, before).
        amnesia: amnesic averaging parameters of every running statistic (the mean,
            the whitening, the subspace statistics, the :math:`\\gamma` estimator and
            the slowness estimate); ``None`` (default) for plain running averages of
            raw data: the features are then those of everything seen, and a change of
            the input's statistics late in a stream (an agent exploiting instead of
            exploring) moves them only by its share of the data. Learning from the
            outputs of a layer that learns too (a stack trained all at once), ``None``
            forgets as :data:`torch_incsfa.lineage.STACKED_AMNESIA` does: the young
            layers' early outputs must not stay in the statistics for good.
            :data:`~torch_incsfa.NO_AMNESIA` averages plainly in every case.
        orthonormalize_every: re-orthonormalise the whitening basis (and move the
            frame of the subspace statistics, and solve under ``eigen``) every this
            many samples; ``"auto"``: every ``16 whitening_dim`` samples under
            ``eigen``, every ``whitening_dim`` under ``cimca`` (whose whitening must
            stay orthonormal at every step); ``None`` never (``cimca`` only).
        eps: floor on the whitening eigenvalues.
        device: device of the buffers.
        dtype: floating dtype of the statistics (half precision is kept in float32).

    How the updates are executed is not a constructor argument: the native CPU loops or
    the PyTorch reference is the process-wide setting :mod:`torch_incsfa.backends`. Nor
    does the layer know of other processes: data-parallel learning (streams per rank,
    one set of statistics) reaches it from outside, as :class:`torch.nn.SyncBatchNorm`
    does BatchNorm. :func:`torch_incsfa.distributed.sync_every` ``(layer, every)``
    schedules merges through the layer's :attr:`segment_hook` (its whitening and
    :math:`\\gamma` estimator merge with it), :func:`torch_incsfa.distributed.sync`
    merges now, and :func:`~torch_incsfa.distributed.sync_incsfa` says what a merge
    computes (see :doc:`distributed`). The ``backend``, ``sync_every`` and
    ``sync_group`` arguments of earlier versions, and ``sync_()``, still work, with a
    deprecation warning.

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
        rule: str | CIMCA = "eigen",
        mca_start: int = 0,
        amnesia: Amnesia | tuple[float, float, float, float] | None = None,
        orthonormalize_every: int | str | None = "auto",
        eps: float = 1e-8,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        **deprecated: Any,
    ) -> None:
        super().__init__()
        old = deprecated_arguments("IncSFA", deprecated, _MOVED_ARGUMENTS)
        self.backend = _native.check_backend("IncSFA", old.get("backend"))
        for name, size in (("in_features", in_features), ("out_features", out_features),
                           ("whitening_dim", whitening_dim)):  # fmt: skip
            check_number("IncSFA", name, size, at_least=1, integer=True)
        check_number("IncSFA", "eps", eps, above=0)
        if not 1 <= out_features <= whitening_dim <= in_features:
            raise ValueError(
                "IncSFA: need 1 <= out_features <= whitening_dim <= in_features, got "
                f"out_features={out_features}, whitening_dim={whitening_dim}, "
                f"in_features={in_features}"
            )
        # None was each knob's default: given as None it is not given.
        knobs = {k: old[k] for k in CIMCA_KNOBS if old.get(k) is not None}
        cimca = rule_record(rule, knobs)
        rule = "eigen" if cimca is None else "cimca"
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
        # The rule's knobs as attributes (None under the eigen rule), read by hyper.
        self.lr = None if cimca is None else cimca.lr
        self.gamma = None if cimca is None else cimca.gamma
        self.gamma_margin = None if cimca is None else cimca.gamma_margin
        self.lr_feature_decay = None if cimca is None else cimca.lr_feature_decay
        self.lr_half_life = None if cimca is None else cimca.lr_half_life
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
            **factory_kwargs,
        )
        self.whitening.backend = self.backend
        self.orthonormalize_every = orthonormalize_every
        # The gamma estimator of rule='cimca' (unused by rule='eigen').
        self.derivative_pca = CCIPCA(
            whitening_dim,
            1,
            center=False,
            amnesia=amnesia,
            orthonormalize_every=None,
            **factory_kwargs,
        )
        self.derivative_pca.backend = self.backend
        self._automatic_amnesia = amnesia is None
        self.register_buffer(
            "mca_weights", torch.empty(out_features, whitening_dim, **factory_kwargs)
        )
        self.register_buffer("previous_input", torch.zeros(in_features, **factory_kwargs))
        self.register_buffer("has_previous", torch.zeros((), dtype=torch.bool, device=device))
        self.register_buffer("running_slowness", torch.zeros(out_features, **factory_kwargs))
        self.register_buffer("n_derivatives", torch.zeros((), dtype=torch.long, device=device))
        # rule='eigen': the temporal differences' covariance in the whitening's frame.
        k = whitening_dim
        moments = {"dtype": moments_dtype(device), "device": device}  # float64 (subspace.py)
        self.register_buffer("derivative_covariance", torch.zeros(k, k, **moments))
        self.register_buffer("derivative_count", torch.zeros((), dtype=torch.long, device=device))
        self.reset_running_stats()
        set_deprecated_schedule(self, old)  # sync_every= / sync_group= of earlier versions

    _takes_segment_hook = True
    _added_in_version_2 = ("derivative_covariance", "derivative_count")
    _moment_buffers = ("derivative_covariance",)

    def _reference_buffer(self) -> Tensor:
        return self.mca_weights  # what the generic search would find, without the search

    def reset_running_stats(self) -> None:
        """Forget everything learned; the slow features restart from random unit
        vectors drawn from the global RNG (seed it with ``torch.manual_seed``)."""
        self._unsettle()
        self.__dict__.pop("_forget_until", None)  # it holds nothing of a moving input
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

    def set_streams(self, streams: int) -> None:
        """Keep the previous samples of ``streams`` parallel streams (what a ``(B, T, I)``
        call with ``B = streams`` does first). A change of the number starts a new
        episode in every stream; the same number changes nothing."""
        check_number("IncSFA", "streams", streams, at_least=1, integer=True)
        # The stream buffers keep their single-stream shapes (I,) and () for one
        # stream, so old checkpoints and code keep working.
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

    def _check_checkpoint_rules(self, state_dict: dict[str, Any], prefix: str) -> None:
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

    def _fit_to_checkpoint(self, state_dict: dict[str, Any], prefix: str) -> None:
        previous = state_dict.get(prefix + "previous_input")
        if isinstance(previous, Tensor):
            self.set_streams(1 if previous.dim() == 1 else previous.shape[0])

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
        cimca = self.hyper.cimca
        return None if cimca is None else functional.current_gamma(self.state, cimca)

    @property
    def amnesia(self) -> Amnesia:
        """The amnesic parameters of every running statistic (set on both stages)."""
        return self.whitening.amnesia

    @amnesia.setter
    def amnesia(self, value: Amnesia | tuple[float, float, float, float] | None) -> None:
        self._automatic_amnesia = value is None
        if value is None:
            self._learn_as_stacked(self.__dict__.get("_stacked", False))
        else:
            self.whitening.amnesia = self.derivative_pca.amnesia = as_amnesia(value)

    def _learn_as_stacked(self, stacked: bool) -> None:
        # amnesia=None: plain averages of raw data, forgetting of a learning layer's
        # outputs, and after its input has stopped learning until the layer holds twice
        # the samples it held then (torch_incsfa.lineage.STACKED_AMNESIA says why).
        if not self._automatic_amnesia:
            return
        held = int(self.whitening.n_samples)
        marks = self.__dict__  # "_forget_until": None while the input learns, then a count
        if stacked:
            marks["_forget_until"] = None
        elif "_forget_until" in marks and marks["_forget_until"] is None:
            marks["_forget_until"] = 2 * held
        until = marks.get("_forget_until")
        forgetting = stacked or (until is not None and held < until)
        if not forgetting:
            marks.pop("_forget_until", None)
        wanted = lineage.STACKED_AMNESIA if forgetting else NO_AMNESIA
        if self.whitening.amnesia != wanted:
            self.whitening.amnesia = self.derivative_pca.amnesia = wanted

    # --- the named state and hyperparameters -------------------------------------------
    @property
    def state(self) -> IncSFAState:
        """The layer's buffers, its two CCIPCA stages' included, as an
        :class:`~torch_incsfa.state.IncSFAState` (the tensors themselves)."""
        # Straight from the module and buffer dicts: nn.Module attribute lookup is slow,
        # and this runs on every call.
        stages = self._modules
        return IncSFAState(
            stages["whitening"].state, stages["derivative_pca"].state, *_pick_own(self._buffers)
        )

    @property
    def hyper(self) -> IncSFAHyper:
        """The layer's hyperparameters as an :class:`~torch_incsfa.hyper.IncSFAHyper`."""
        stages = self._modules
        # The CIMCA knobs in CIMCA's field order.
        knobs = (self.lr, self.gamma, self.gamma_margin, self.lr_feature_decay,
                 self.lr_half_life)  # fmt: skip
        key = (stages["whitening"].hyper, stages["derivative_pca"].hyper, self.rule, knobs,
               self.mca_start)  # fmt: skip

        def build() -> IncSFAHyper:
            cimca = CIMCA(*knobs) if self.rule == "cimca" else None
            return IncSFAHyper(key[0], key[1], cimca, self.mca_start)

        return self._memo("hyper", key, build)

    def learning_rates(self) -> Tensor:
        """``(out_features,)`` CIMCA's rates before the schedule (zeros under
        ``rule='eigen'``)."""
        return functional.learning_rates(self.hyper.cimca, self.out_features, self.mca_weights)

    def _learning_inputs(self) -> tuple[IncSFAHyper, Tensor]:
        """The record and the rates a learning call passes to the operator; the rates
        kept while the record and the buffers' dtype and device stay (read-only: the
        kernels never write them)."""
        hyper, like = self.hyper, self._buffers["mca_weights"]
        key = (hyper, like.dtype, like.device)
        lrs = self._memo("learning_rates", key, self.learning_rates)
        return hyper, lrs

    # --- learning ------------------------------------------------------------------
    @torch.no_grad()
    def update(self, x: Tensor, is_init: Tensor | None = None) -> None:
        """Learn from ``x`` regardless of the training flag (see :meth:`forward`)."""
        self._learn(x, is_init, collect=False)

    def _learn(self, x: Tensor, is_init: Tensor | None, collect: bool) -> Tensor | None:
        # Validate everything before the first buffer changes.
        self._note_input(x)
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
        y = self._guarded(magnitude, steps,
                          lambda: self._learn_checked(x, streams, starts, collect))  # fmt: skip
        self.whitening._tell_directions(
            "IncSFA", f"whitening_dim={self.whitening_dim}", self.out_features
        )
        self._check_map()
        return y

    def _learn_checked(
        self, x: Tensor, streams: int, starts: Tensor | None, collect: bool
    ) -> Tensor | None:
        self.set_streams(streams)
        # x is in the statistics dtype already (checked_samples); the op takes (B, T, I).
        samples = x.reshape(streams, -1, self.in_features)
        if starts is not None:
            starts = starts.reshape(streams, -1)
        with _native.override(self.backend):
            y = self._learn_steps(samples, starts, collect)
        if y is None or x.dim() == 3:
            return y
        return y[0]  # one stream: (1, T, J) -> (T, J)

    def _learn_steps(self, samples: Tensor, starts: Tensor | None, collect: bool) -> Tensor | None:
        """Learn ``(B, T, I)`` validated samples, in the pieces the
        :attr:`~torch_incsfa._layer.StatefulLayer.segment_hook` cuts them into, if any."""
        hook = self._segment_hook
        if hook is None:
            return self._learn_chunk(samples, starts, collect)

        def learn(start: int, stop: int) -> Tensor | None:
            part = None if starts is None else starts[..., start:stop]
            return self._learn_chunk(samples[..., start:stop, :], part, collect)

        done, steps = int(self.whitening.n_samples), samples.shape[-2]
        return self._learn_in_pieces(hook, done, steps, learn, dim=-2)

    def _learn_chunk(self, samples: Tensor, starts: Tensor | None, collect: bool) -> Tensor | None:
        hyper, lrs = self._learning_inputs()
        return ops.incsfa_learn(self.state, hyper, samples, starts, lrs, collect=collect)

    @property
    def _solves(self) -> bool:
        return self.hyper.eigen

    @torch.no_grad()
    def solve_(self) -> IncSFA:
        """Re-orthonormalise the whitening and solve the slow features now, from the
        statistics of every sample seen (``rule='eigen'``), and return ``self``.

        The eigen rule solves at each re-orthonormalisation of the whitening, every
        ``orthonormalize_every`` samples (``16 * whitening_dim`` by default), so between
        two solves the features lag the statistics by up to that many samples. Call this
        at the end of a stream to have the features of all of it: on exact data they are
        then batch SFA of the same samples (``docs/laplacian.md``). Nothing changes while
        a solve is not possible yet (fewer than ``whitening_dim`` samples, or not past
        ``mca_start``). The next solve of the rule comes at the next
        re-orthonormalisation, as before.

        Raises:
            ValueError: under ``rule='cimca'``, whose features are learned step by step
                and keep no statistics to solve.
        """
        hyper = self.hyper
        if not hyper.eigen:
            raise ValueError(
                "IncSFA.solve_: rule='cimca' keeps no subspace statistics to solve; its "
                "features are learned step by step (rule='eigen' solves)"
            )
        if int(self.whitening.n_samples) > hyper.mca_start:
            functional.solve_now(self.state, hyper)
        return self

    def forward(self, x: Tensor, is_init: Tensor | None = None) -> Tensor:
        """Slow features of ``x``; in training mode learn from ``x`` first, in order.

        Consecutive calls continue one stream: a sequence fed in one call, in chunks
        or sample by sample leaves the same buffers. Inputs are validated before any
        statistic changes, so a rejected call leaves the layer exactly as it was.
        """
        learn = self.training and not self._waits(x)  # settled, or waiting (lineage)
        if learn:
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
        return self._publish(y.squeeze(0) if x.dim() == 1 and y.dim() == 2 else y, x, learn)

    def _map_geometry(self) -> tuple[Tensor, Tensor, Tensor]:
        return (self.weight, *self.whitening._covariance_basis())

    def _map_clock(self) -> tuple[int, int]:
        return int(self.whitening.n_samples), self.orthonormalize_every or self.whitening_dim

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
            f"orthonormalize_every={self.orthonormalize_every}" + self._segment_hook_repr()
        )
