"""Candid covariance-free incremental PCA (Weng, Zhang & Hwang 2003)."""

from __future__ import annotations

from operator import itemgetter
from typing import Any

import torch
from torch import Tensor

from . import _native, directions, functional, ops
from ._deprecation import (
    EXECUTION_POLICY,
    DistributedAliases,
    deprecated_arguments,
    set_deprecated_schedule,
)
from ._layer import StatefulLayer
from ._validation import (
    check_not_meta,
    check_not_vmapped,
    check_number,
    check_stream_input,
    checked_samples,
)
from .amnesic import Amnesia, as_amnesia
from .ccipca_rules import ccipca_batch_update, ccipca_update
from .hyper import CCIPCAHyper
from .linalg import orthonormalize, whitening_scale
from .state import CCIPCAState
from .subspace import moments_dtype

_pick_state = itemgetter(*CCIPCAState._fields)

__all__ = ["CCIPCA", "ccipca_batch_update", "ccipca_update", "orthonormalize"]


class CCIPCA(StatefulLayer, DistributedAliases):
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
    :mod:`torch_incsfa.subspace`). The frame grows with the components: each starts
    only from what of a sample is new against the frame, whose unit vector becomes the
    frame's next row (:func:`~torch_incsfa.ccipca_rules.start_from_basis`), so on data
    with fewer directions than components the frame holds exactly the directions seen
    and the components beyond the data's rank never start (their rows stay zero; see
    :doc:`exact_inputs`). With ``rayleigh_ritz`` the estimates are then rotated, at each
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
        device: device of the buffers.
        dtype: floating dtype of the statistics (half precision is kept in float32).

    How the updates run is not a constructor argument: the native CPU loop or the
    PyTorch reference is the process-wide setting :mod:`torch_incsfa.backends`. Nor
    does the layer know of other processes: data-parallel learning (a stream per rank,
    one set of statistics) reaches it from outside, as :class:`torch.nn.SyncBatchNorm`
    does BatchNorm. :func:`torch_incsfa.distributed.sync_every` ``(layer, every)``
    schedules merges through the layer's :attr:`segment_hook`,
    :func:`torch_incsfa.distributed.sync` merges now, and
    :func:`~torch_incsfa.distributed.sync_ccipca` says what a merge computes (see
    :doc:`distributed`). The ``backend``, ``sync_every`` and ``sync_group`` arguments of
    earlier versions, and ``sync_()``, still work, with a deprecation warning.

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
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
        **deprecated: Any,
    ) -> None:
        super().__init__()
        old = deprecated_arguments("CCIPCA", deprecated, EXECUTION_POLICY)
        self.backend = _native.check_backend("CCIPCA", old.get("backend"))
        check_number("CCIPCA", "eps", eps, above=0)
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
        moments = {"dtype": moments_dtype(device), "device": device}  # float64 (subspace.py)
        self.register_buffer("frame_covariance", torch.zeros(k, k, **moments))
        self.register_buffer("frame_count", torch.zeros((), dtype=torch.long, device=device))
        set_deprecated_schedule(self, old)  # sync_every= / sync_group= of earlier versions

    _takes_segment_hook = True
    _added_in_version_2 = ("frame", "frame_covariance", "frame_count")
    _moment_buffers = ("frame_covariance",)

    def _reference_buffer(self) -> Tensor:
        return self.running_mean  # what the generic search would find, without the search

    def reset_running_stats(self) -> None:
        """Forget everything learned (in place, so references to buffers stay valid)."""
        self._unsettle()
        self.running_mean.zero_()
        self.vectors.zero_()
        self.counts.zero_()
        self.n_samples.zero_()
        self.frame.zero_()
        self.frame_covariance.zero_()
        self.frame_count.zero_()
        self.__dict__.pop("_directions_told", None)

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any) -> None:
        self.__dict__.pop("_directions_told", None)  # a new state: tell again if need be
        super()._load_from_state_dict(state_dict, prefix, *args)

    def _tell_directions(self, layer: str, asked: str, features: int | None = None) -> None:
        """After learning: say once (:class:`~torch_incsfa.directions.FewerDirectionsWarning`)
        if the data has shown fewer directions than this layer has components, after
        enough samples to tell (:func:`~torch_incsfa.directions.short_of_directions`).
        Only components with subspace statistics start by direction; once every one has
        started (the usual case, after ``K`` samples) this costs a dict lookup."""
        if self.__dict__.get("_directions_told_by_fields"):
            return  # a ReceptiveFields field: the fields say it together
        started = self._directions_to_tell()
        if started is not None:
            directions.tell(layer, started, int(self.n_samples), asked, features)

    def _directions_to_tell(self) -> int | None:
        """The started components if they are to be told now (once: the layer then
        counts as told), else ``None``."""
        if self.__dict__.get("_directions_told") or not self.track_subspace:
            return None
        n = int(self.n_samples)
        started = directions.short_of_directions(self.counts, n, self.orthonormalize_every)
        if started is None:
            if bool(self.counts[-1] > 0):
                self.__dict__["_directions_told"] = True  # all started: nothing to tell
            return None
        self.__dict__["_directions_told"] = True
        return started

    # --- learned quantities --------------------------------------------------------
    @property
    def mean(self) -> Tensor:
        """``(in_features,)`` running mean (zeros when ``center=False``)."""
        return self.running_mean

    @property
    def eigenvalues(self) -> Tensor:
        """``(n_components,)`` eigenvalue estimates, largest first."""
        return torch.sort(self.vectors.norm(dim=1), descending=True, stable=True).values

    @property
    def components(self) -> Tensor:
        """``(n_components, in_features)`` unit eigenvector estimates, sorted like
        :attr:`eigenvalues`."""
        return functional.ccipca_map(self.state, self.hyper, whiten=False)

    @property
    def weight(self) -> Tensor:
        """``(n_components, in_features)`` the eval-mode map: ``y = (x - mean) @ weight.T``.
        Rows sorted like :attr:`components`: the components themselves, or with
        ``whiten`` the components divided by :math:`\\sqrt{\\max(\\lambda_j, \\epsilon)}`."""
        return functional.ccipca_map(self.state, self.hyper, whiten=self.whiten)

    def whitening_scale(self) -> Tensor:
        r"""``(n_components,)`` factors :math:`1 / (\lambda_j \sqrt{\lambda_j})` that turn
        raw projections onto the unnormalised vectors into whitened coordinates:
        ``whitening_matrix() == whitening_scale()[:, None] * vectors``."""
        return whitening_scale(self.vectors.norm(dim=1), self.eps)

    def whitening_matrix(self) -> Tensor:
        r"""``(n_components, in_features)`` matrix :math:`S` with rows
        :math:`\lambda_j^{-1/2}\hat v_j`, in the layer's internal component order
        (stable over time, unlike the sorted order); ``S (x - mean)`` is white."""
        return self.whitening_scale()[:, None] * self.vectors

    # --- the named state and hyperparameters -------------------------------------------
    @property
    def state(self) -> CCIPCAState:
        """The layer's buffers as a :class:`~torch_incsfa.state.CCIPCAState` (the tensors
        themselves: updating them in place updates the layer)."""
        # Straight from the buffer dict: nn.Module attribute lookup is slow, and this
        # runs on every call.
        return CCIPCAState._make(_pick_state(self._buffers))

    @property
    def hyper(self) -> CCIPCAHyper:
        """The layer's hyperparameters as a :class:`~torch_incsfa.hyper.CCIPCAHyper`."""
        # The record's fields in order (init_tolerance left at its default).
        key = (self.amnesia, self.center, self.orthonormalize_every, self.rayleigh_ritz,
               self.track_subspace, self.eps)  # fmt: skip
        return self._memo("hyper", key, lambda: CCIPCAHyper(*key))

    # --- learning ------------------------------------------------------------------
    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Learn from ``x`` (``(I,)`` or ``(T, I)``) regardless of the training flag."""
        self._learn(x)

    def _learn(self, x: Tensor, collect: bool = False) -> Tensor | None:
        self._note_input(x)
        check_not_vmapped("CCIPCA", x)  # first: under vmap the shape is not the real one
        check_not_meta("CCIPCA", self._device)
        check_stream_input("CCIPCA", x, self.in_features, self._device)
        samples, magnitude = checked_samples("CCIPCA", x, self._stats_dtype, self.in_features)
        samples = samples.reshape(-1, self.in_features)
        if len(samples) == 0:  # (0, I): nothing to learn, and no buffer changes
            return samples.new_zeros(0, self.n_components) if collect else None
        y = self._guarded(magnitude, len(samples), lambda: self._learn_checked(samples, collect))
        self._tell_directions("CCIPCA", f"n_components={self.n_components}")
        self._check_map()
        return y

    def _learn_checked(self, samples: Tensor, collect: bool) -> Tensor | None:
        hook = self._segment_hook
        if hook is None:
            return self._learn_samples(samples, collect)
        done, steps = int(self.n_samples), len(samples)
        return self._learn_in_pieces(
            hook, done, steps, lambda a, b: self._learn_samples(samples[a:b], collect), dim=0
        )

    def _learn_samples(self, samples: Tensor, collect: bool) -> Tensor | None:
        """Learn from validated ``(T, I)`` samples of the statistics dtype."""
        with _native.override(self.backend):
            return ops.ccipca_learn(
                self.state, self.hyper, samples, whiten=self.whiten, collect=collect
            )

    def _project(self, x: Tensor) -> Tensor:
        return (x - self.running_mean) @ self.weight.T  # (..., I) @ (I, K) -> (..., K)

    def forward(self, x: Tensor) -> Tensor:
        """Project ``x``; in training mode learn from it first, sample by sample."""
        if not self.training or self._waits(x):  # eval, settled or waiting (lineage)
            # Row by row over any leading dims, values never read: safe under torch.vmap.
            check_stream_input("CCIPCA", x, self.in_features, self._device, batch_dims=True)
            y = self._project(x.to(self._stats_dtype)).to(x.dtype)
            return self._publish(y, x, learned=False)
        with torch.no_grad():
            y = self._learn(x, collect=True)
        assert y is not None
        y = y.to(x.dtype)
        return self._publish(y.squeeze(0) if x.dim() == 1 else y, x, learned=True)

    def _covariance_basis(self) -> tuple[Tensor, Tensor]:
        """``(basis (K, I), covariance (K, K))`` of the centred input: the frame and its
        exact statistics when tracked, else the components and their eigenvalues."""
        if self.track_subspace and int(self.frame_count) > 0:
            return self.frame, self.frame_covariance
        precise = self.frame_covariance.dtype
        return self.components, torch.diag(self.eigenvalues.to(precise))

    def _map_geometry(self) -> tuple[Tensor, Tensor, Tensor]:
        return (self.weight, *self._covariance_basis())

    def _map_clock(self) -> tuple[int, int]:
        return int(self.n_samples), self.orthonormalize_every or self.n_components

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, n_components={self.n_components}, "
            f"whiten={self.whiten}, center={self.center}, amnesia={tuple(self.amnesia)}, "
            f"orthonormalize_every={self.orthonormalize_every}, "
            f"rayleigh_ritz={self.rayleigh_ritz}, track_subspace={self.track_subspace}, "
            f"eps={self.eps}" + self._segment_hook_repr()
        )
