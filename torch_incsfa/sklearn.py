"""scikit-learn estimators around the layers: :class:`CCIPCATransformer` and
:class:`IncSFATransformer` (see :doc:`sklearn`).

Each estimator owns one layer (``layer_``, a :class:`~torch_incsfa.CCIPCA` or
:class:`~torch_incsfa.IncSFA` kept in eval mode) and drives it through its public API
only: ``fit`` and ``partial_fit`` call ``layer.update``, ``transform`` is the layer's
eval-mode map, and the fitted attributes are read from the layer on access (so they
always describe its current state). numpy (or CPU torch) in, numpy out.

This module imports scikit-learn (the ``sklearn`` extra); ``import torch_incsfa`` never
does.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch
from sklearn.base import BaseEstimator, ClassNamePrefixFeaturesOutMixin, TransformerMixin
from sklearn.utils import check_random_state
from sklearn.utils.validation import check_array, check_is_fitted, validate_data
from torch import Tensor, nn

from . import backends
from .amnesic import Amnesia
from .ccipca import CCIPCA
from .hyper import CIMCA_KNOBS, rule_record
from .incsfa import IncSFA

__all__ = ["CCIPCATransformer", "IncSFATransformer"]

_FLOATS = [np.float64, np.float32]  # float64 first: what other input is converted to


def _as_array(X: Any) -> Any:
    """A torch tensor as a numpy array (CPU, detached); anything else as it is."""
    if isinstance(X, Tensor):
        return X.detach().cpu().numpy()
    return X


def _numpy(t: Tensor) -> np.ndarray:
    """A copy of ``t`` as numpy: fitted attributes never alias the layer's buffers."""
    return t.detach().cpu().clone().numpy()


@contextlib.contextmanager
def _unchanged_on_error(estimator: BaseEstimator) -> Iterator[None]:
    """Put the estimator's attributes back if the block raises (``validate_data`` sets
    ``n_features_in_`` before the data are known to be learnable; the layers undo a
    refused call themselves)."""
    before = dict(estimator.__dict__)
    try:
        yield
    except BaseException:
        estimator.__dict__.clear()
        estimator.__dict__.update(before)
        raise


def _subspace_covariance(pca: CCIPCA) -> tuple[Tensor, Tensor]:
    """``(B, M)``: the covariance :math:`\\hat C = B^\\top M B` a CCIPCA layer has learned
    inside its principal subspace, ``B`` ``(K, I)`` with orthonormal rows. With subspace
    statistics (``track_subspace``; IncSFA's default rule, CCIPCA's Rayleigh-Ritz step)
    the exact running covariance in their frame (``frame``, ``frame_covariance``);
    otherwise the eigenvector and eigenvalue estimates (where eigenvalues are close,
    those converge more slowly than the subspace they span)."""
    if pca.track_subspace and int(pca.frame_count) > 0:
        return pca.frame, pca.frame_covariance
    return pca.components, torch.diag(pca.eigenvalues)


def _reconstruct(Y: np.ndarray, weight: Tensor, mean: Tensor, pca: CCIPCA) -> np.ndarray:
    """The least-squares linear estimate of ``x`` from the features ``y = W (x - mean)``
    under the covariance :math:`\\hat C` that ``pca`` learned (:func:`_subspace_covariance`):
    :math:`\\hat x = \\bar x + \\hat C W^\\top (W \\hat C W^\\top)^{+} y`. For PCA
    (``W`` = the components) this is ``y @ components + mean``."""
    basis, covariance = _subspace_covariance(pca)
    b, m, w = basis.double(), covariance.double(), weight.double()
    a = b @ w.T  # (K, I) @ (I, J) -> (K, J)
    cross = b.T @ (m @ a)  # (I, K) @ (K, J) -> (I, J): C W^T
    gram = a.T @ m @ a  # (J, K) @ (K, K) @ (K, J) -> (J, J): W C W^T, the features' covariance
    inverse = torch.linalg.pinv(gram, hermitian=True)  # a direction of no variance: ignored
    y = torch.from_numpy(np.asarray(Y, dtype=np.float64))
    x = y @ inverse @ cross.T + mean.double()  # (T, J) @ (J, J) @ (J, I) -> (T, I)
    return x.numpy().astype(Y.dtype, copy=False)


class _LayerTransformer(ClassNamePrefixFeaturesOutMixin, TransformerMixin, BaseEstimator):
    """What both estimators share: input checks, fitted state, transform and inverse."""

    layer_: nn.Module

    # --- what a subclass defines -------------------------------------------------------
    def _make_layer(self, n_features: int, dtype: torch.dtype) -> nn.Module:
        raise NotImplementedError

    def _learn(self, layer: nn.Module, x: Tensor, starts: Tensor | None) -> None:
        raise NotImplementedError

    def _principal_subspace(self) -> CCIPCA:
        raise NotImplementedError

    # --- fitting -----------------------------------------------------------------------
    def _fit_stream(self, X: Any, episode_starts: Any, *, reset: bool) -> None:
        with _unchanged_on_error(self):
            first = reset or not self.__sklearn_is_fitted__()
            X = validate_data(
                self,
                _as_array(X),
                reset=first,
                dtype=_FLOATS,
                ensure_min_samples=2 if reset else 1,
                force_writeable=True,  # torch.from_numpy needs a writeable array
            )
            starts = _check_episode_starts(episode_starts, X.shape[0])
            if first:
                dtype = torch.float32 if X.dtype == np.float32 else torch.float64
                layer = self._make_layer(X.shape[1], dtype).eval()
            else:
                layer = self.layer_
            self._learn(layer, torch.from_numpy(X), starts)
            self.layer_ = layer

    def __sklearn_is_fitted__(self) -> bool:
        return "layer_" in self.__dict__

    def _fitted_layer(self) -> Any:
        check_is_fitted(self)  # NotFittedError, an AttributeError: hasattr() is False
        return self.layer_

    # --- using the fitted layer --------------------------------------------------------
    def transform(self, X: Any) -> np.ndarray:
        """The features of ``X`` (the layer's eval-mode map: pure, nothing is learned).

        Args:
            X: array-like or CPU torch tensor of shape ``(n_samples, n_features_in_)``.

        Returns:
            ``(n_samples, n_components_)`` array of the dtype of ``X`` (float64 for
            non-float input).

        Raises:
            ~sklearn.exceptions.NotFittedError: before ``fit`` or ``partial_fit``.
            ValueError: if ``X`` holds NaN or inf, or has another number of features.
        """
        layer = self._fitted_layer()
        X = validate_data(self, _as_array(X), reset=False, dtype=_FLOATS, force_writeable=True)
        # Eval mode is the pure map (in training mode the layer's forward would learn);
        # the layer stays in it unless someone switched it.
        layer.eval()
        with torch.no_grad():
            return layer(torch.from_numpy(X)).numpy()

    def inverse_transform(self, X: Any) -> np.ndarray:
        """The least-squares linear reconstruction of the inputs from their features.

        :math:`\\hat x = \\bar x + \\hat C W^\\top (W \\hat C W^\\top)^{+} y`, with ``W``
        the map of :meth:`transform` and :math:`\\hat C` the covariance the layer learned
        inside its principal subspace (CCIPCA's, or IncSFA's whitening stage's: the
        running covariance of its subspace statistics where it keeps them, else its
        eigenvector and eigenvalue estimates): the best linear estimate of ``x`` given
        ``y`` under that covariance. For CCIPCA with orthonormal components (right after
        a re-orthonormalisation) this is :class:`sklearn.decomposition.PCA`'s ``y @
        components_ + mean_`` (with the whitening undone); in between it also corrects
        for the components' small departures from orthogonality. For IncSFA it is the
        part of ``x`` that the slow features explain.

        Args:
            X: ``(n_samples, n_components_)`` features.

        Returns:
            ``(n_samples, n_features_in_)`` array of the dtype of ``X``.

        Raises:
            ~sklearn.exceptions.NotFittedError: before ``fit`` or ``partial_fit``.
            ValueError: if ``X`` holds NaN or inf, or does not have ``n_components_``
                columns.
        """
        layer = self._fitted_layer()
        X = check_array(_as_array(X), dtype=_FLOATS)
        if X.shape[1] != self.n_components_:
            raise ValueError(
                f"X has {X.shape[1]} features, but {type(self).__name__}.inverse_transform "
                f"is expecting {self.n_components_} features (n_components_) as input."
            )
        return _reconstruct(X, layer.weight, layer.mean, self._principal_subspace())

    def __sklearn_tags__(self) -> Any:
        tags = super().__sklearn_tags__()
        # Statistics are kept in the dtype of the data first fitted (float32 or float64),
        # and transform returns the dtype of its input.
        tags.transformer_tags.preserves_dtype = ["float64", "float32"]
        return tags

    # --- fitted attributes (read from the layer on access) -----------------------------
    @property
    def mean_(self) -> np.ndarray:
        """``(n_features_in_,)`` running mean of the input."""
        return _numpy(self._fitted_layer().mean)

    @property
    def _n_features_out(self) -> int:
        return self.n_components_  # ClassNamePrefixFeaturesOutMixin's output names


def _check_episode_starts(episode_starts: Any, n_samples: int) -> Tensor | None:
    """``episode_starts`` as a ``(n_samples,)`` bool tensor, or ``None``."""
    if episode_starts is None:
        return None
    starts = np.asarray(_as_array(episode_starts))
    if starts.dtype != np.bool_:
        raise ValueError(
            "episode_starts must be a boolean array of shape (n_samples,), got dtype "
            f"{starts.dtype}"
        )
    if starts.shape != (n_samples,):
        raise ValueError(
            f"episode_starts must have shape (n_samples,) = ({n_samples},) to match X, got "
            f"shape {starts.shape}"
        )
    return torch.from_numpy(starts.copy())


def _resolve_size(name: str, value: Any, default: int, limit: int, limit_name: str) -> int:
    """``value`` (``None``: ``default``) checked to be an int in ``[1, limit]``."""
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an int >= 1 or None, got {value!r}")
    if not 1 <= value <= limit:
        raise ValueError(f"{name}={value} must be between 1 and {limit_name}={limit}")
    return int(value)


class CCIPCATransformer(_LayerTransformer):
    """Incremental PCA by CCIPCA (:class:`~torch_incsfa.CCIPCA`) as a scikit-learn
    transformer.

    The principal components of a data set or of a stream too long to hold in memory, at
    ``O(n_features * n_components)`` time and memory per sample, one sample at a time
    (:class:`sklearn.decomposition.IncrementalPCA` solves an SVD of each batch instead,
    which is exact for the data seen, but ``O(n_features^2)`` per batch). The estimates
    converge to the eigenvectors of the covariance: they are not the exact PCA of a small
    data set. The result does not depend on how the rows are split between
    ``partial_fit`` calls (bit-identical buffers), but it does depend on their order.

    The constructor only stores its arguments; they are checked by the layer in ``fit``
    (messages start with ``CCIPCA:``). The layer keeps its statistics in the dtype of the
    data it is fitted on first (float32 or float64).

    Fitted attributes (read from the layer on each access): ``components_``,
    ``explained_variance_``, ``mean_``, ``n_components_``, ``n_samples_seen_``,
    ``n_features_in_`` (and ``feature_names_in_`` for a DataFrame), ``layer_`` (the
    :class:`~torch_incsfa.CCIPCA` layer itself, in eval mode).

    ``fit_transform(X)`` is ``fit(X).transform(X)``: every row is mapped by the final
    model.

    scikit-learn's checks (:func:`~sklearn.utils.estimator_checks.parametrize_with_checks`,
    ``tests/test_sklearn.py``): all pass, none is expected to fail. The one sklearn
    skips without ``SCIPY_ARRAY_API=1`` (``check_array_api_input``) runs and passes in
    a separate interpreter.

    Args:
        n_components: number of components; ``None``: ``n_features``.
        whiten: scale the outputs to unit variance (divide by the square roots of the
            eigenvalue estimates).
        center: subtract a running mean (``False`` for data known to be zero-mean).
        amnesia: amnesic averaging ``(n1, n2, c, r)`` of the running statistics, a
            weighting of recent samples that lets the estimates follow a drifting
            stream (the default is :class:`~torch_incsfa.Amnesia` ``()``); ``None`` for
            plain averages (the PCA of everything seen).
        orthonormalize_every: re-orthonormalise the estimates every this many samples
            (``"auto"``: ``n_components``; ``None``: never).
        rayleigh_ritz: rotate the estimates to the Ritz vectors of the covariance inside
            the tracked subspace at each re-orthonormalisation.
        eps: floor on the eigenvalues when whitening.
        backend: ``"auto"``, ``"native"`` (compiled loop) or ``"torch"``.

    Examples:
        >>> import numpy as np
        >>> from torch_incsfa.sklearn import CCIPCATransformer
        >>> rng = np.random.default_rng(0)
        >>> X = rng.standard_normal((2000, 6)) * [4.0, 2.0, 1.0, 0.3, 0.2, 0.1]
        >>> pca = CCIPCATransformer(n_components=2, amnesia=None).fit(X)
        >>> pca.transform(X[:5]).shape
        (5, 2)
        >>> bool(abs(pca.components_[0, 0]) > 0.99), bool(abs(pca.components_[1, 1]) > 0.99)
        (True, True)
        >>> error = np.mean((pca.inverse_transform(pca.transform(X)) - X) ** 2)
        >>> bool(error < 0.5)  # what the 4 discarded directions hold: (1 + .09 + .04 + .01) / 6
        True
    """

    def __init__(
        self,
        n_components: int | None = None,
        *,
        whiten: bool = False,
        center: bool = True,
        amnesia: tuple[float, float, float, float] | None = tuple(Amnesia()),
        orthonormalize_every: int | str | None = "auto",
        rayleigh_ritz: bool = True,
        eps: float = 1e-8,
        backend: str = "auto",
    ) -> None:
        self.n_components = n_components
        self.whiten = whiten
        self.center = center
        self.amnesia = amnesia
        self.orthonormalize_every = orthonormalize_every
        self.rayleigh_ritz = rayleigh_ritz
        self.eps = eps
        self.backend = backend

    def fit(self, X: Any, y: Any = None) -> CCIPCATransformer:
        """Forget everything, then learn from the rows of ``X`` in order.

        Args:
            X: array-like or CPU torch tensor, ``(n_samples, n_features)``,
                ``n_samples >= 2``.
            y: ignored.

        Returns:
            The estimator.

        Raises:
            ValueError: for NaN or inf, fewer than 2 samples, invalid parameters
                (``n_components > n_features``, ...). The estimator is left as it was.
        """
        self._fit_stream(X, None, reset=True)
        return self

    def partial_fit(self, X: Any, y: Any = None) -> CCIPCATransformer:
        """Continue learning from the rows of ``X`` (the first call starts the layer).

        Consecutive calls are consecutive chunks of one stream: any split of the same
        rows into calls leaves the same state as one ``fit``.

        Args:
            X: array-like or CPU torch tensor, ``(n_samples, n_features_in_)``, any
                ``n_samples >= 1``.
            y: ignored.

        Returns:
            The estimator.

        Raises:
            ValueError: for NaN or inf, another number of features than before, or
                invalid parameters (first call). The estimator is left as it was.
        """
        self._fit_stream(X, None, reset=False)
        return self

    def _make_layer(self, n_features: int, dtype: torch.dtype) -> CCIPCA:
        k = _resolve_size("n_components", self.n_components, n_features, n_features, "n_features")
        return CCIPCA(
            n_features,
            k,
            whiten=self.whiten,
            center=self.center,
            amnesia=self.amnesia,
            orthonormalize_every=self.orthonormalize_every,
            rayleigh_ritz=self.rayleigh_ritz,
            eps=self.eps,
            dtype=dtype,
        )

    def _learn(self, layer: nn.Module, x: Tensor, starts: Tensor | None) -> None:
        with backends.native.using(self.backend):
            layer.update(x)

    def _principal_subspace(self) -> CCIPCA:
        return self.layer_

    @property
    def components_(self) -> np.ndarray:
        """``(n_components_, n_features_in_)`` unit eigenvector estimates, largest
        eigenvalue first (the rows :meth:`transform` projects on, before whitening)."""
        return _numpy(self._fitted_layer().components)

    @property
    def explained_variance_(self) -> np.ndarray:
        """``(n_components_,)`` eigenvalue estimates (variance along each component),
        largest first."""
        return _numpy(self._fitted_layer().eigenvalues)

    @property
    def n_components_(self) -> int:
        """Number of components."""
        return self._fitted_layer().n_components

    @property
    def n_samples_seen_(self) -> int:
        """Number of samples learned from since the last ``fit``."""
        return int(self._fitted_layer().n_samples)


class IncSFATransformer(_LayerTransformer):
    """Incremental slow feature analysis (:class:`~torch_incsfa.IncSFA`) as a
    scikit-learn transformer.

    The rows of ``X`` are one **temporally ordered** stream, oldest first: the slow
    features are the directions of the whitened input whose temporal differences
    ``x[t] - x[t-1]`` have the least variance, slowest first, unit variance. Use it
    where the order of the rows carries the signal (time series, trajectories of an
    agent); :class:`CCIPCATransformer` (or PCA) where it does not.

    **Streams and episodes.** ``fit(X)`` forgets everything and learns ``X`` as one
    stream. Consecutive ``partial_fit`` calls are consecutive chunks of one stream:
    the temporal difference joins the last row of a call to the first row of the next
    one, so any split of the rows into calls leaves the same state as one ``fit``
    (bit-identical). Where a new episode starts (rows that do not follow the previous
    one), pass ``episode_starts`` (``True`` on the first row of each episode: no
    difference is taken into it), or call :meth:`reset_stream` between calls.

    **Order dependence.** The estimator is order dependent by design: shuffling the
    rows destroys what it learns from. scikit-learn has no tag for this; do not use it
    where rows are resampled or shuffled before ``fit`` (shuffled cross-validation
    splits, bootstrap). Every check of
    :func:`~sklearn.utils.estimator_checks.parametrize_with_checks` passes, none is
    expected to fail (``tests/test_sklearn.py``; ``check_array_api_input``, which
    sklearn skips without ``SCIPY_ARRAY_API=1``, runs and passes in a separate
    interpreter): the checks that permute or split rows
    (``check_methods_sample_order_invariance``, ``check_methods_subset_invariance``)
    do so to the input of ``transform``, which maps each row on its own, and none
    compares fits on differently ordered rows.

    ``fit_transform(X)`` is ``fit(X).transform(X)``: every row is mapped by the final
    model (unlike the layer's training-mode output, where row ``t`` sees the state
    after learning it).

    The constructor only stores its arguments; they are checked in ``fit`` (the sizes
    here, the rest by the layer, with messages starting ``IncSFA:``). The slow features
    start from a random orthonormal basis (``random_state``), replaced by the first
    solve of ``rule="eigen"`` after about ``2 whitening_dim`` samples; a stream much
    shorter than that gives random features. The statistics are kept in the dtype of
    the data fitted on first (float32 or float64).

    Fitted attributes (read from the layer on each access): ``components_``,
    ``slowness_``, ``mean_``, ``n_components_``, ``whitening_dim_``,
    ``n_samples_seen_``, ``n_features_in_`` (and ``feature_names_in_`` for a
    DataFrame), ``layer_`` (the :class:`~torch_incsfa.IncSFA` layer itself, in eval
    mode).

    Args:
        n_components: number of slow features (the layer's ``out_features``);
            ``None``: ``whitening_dim``.
        whitening_dim: principal components kept by the whitening stage; ``None``:
            ``n_features``. For high-dimensional input keep it well below
            ``n_features``: noise directions get amplified otherwise.
        rule: ``"eigen"`` (exact solve of running statistics) or ``"cimca"`` (the
            paper's covariance-free rule).
        lr: rule ``cimca``: learning rate (``None``: the layer's default).
        gamma: rule ``cimca``: fixed lateral-inhibition strength (``None``: estimated).
        gamma_margin: rule ``cimca``: factor on the estimate of ``gamma``.
        lr_feature_decay: rule ``cimca``: slower rates for higher features.
        lr_half_life: rule ``cimca``: decay of the rates.
        mca_start: samples the whitening sees before the slow features learn.
        amnesia: amnesic averaging ``(n1, n2, c, r)`` of every running statistic;
            ``None`` (default): plain averages over everything seen.
        orthonormalize_every: re-orthonormalise the whitening (and solve, under
            ``eigen``) every this many samples; ``"auto"``: the layer's schedule.
        eps: floor on the whitening eigenvalues.
        backend: ``"auto"``, ``"native"`` (compiled loop) or ``"torch"``.
        random_state: seed (int, ``RandomState`` or ``None``) of the random initial
            slow features; the global torch RNG is left untouched.

    Examples:
        >>> import numpy as np
        >>> from torch_incsfa.sklearn import IncSFATransformer
        >>> t = np.arange(3000.0)
        >>> sources = np.stack([np.sin(0.005 * t), np.sin(0.1 * t), np.sin(0.7 * t)], 1)
        >>> X = sources @ np.random.default_rng(0).standard_normal((3, 5))
        >>> sfa = IncSFATransformer(n_components=1, whitening_dim=3, random_state=0).fit(X)
        >>> y = sfa.transform(X)
        >>> y.shape
        (3000, 1)
        >>> bool(abs(np.corrcoef(y[:, 0], sources[:, 0])[0, 1]) > 0.99)  # the slowest source
        True
    """

    def __init__(
        self,
        n_components: int | None = None,
        *,
        whitening_dim: int | None = None,
        rule: str = "eigen",
        lr: float | None = None,
        gamma: float | None = None,
        gamma_margin: float | None = None,
        lr_feature_decay: float | None = None,
        lr_half_life: float | None = None,
        mca_start: int = 0,
        amnesia: tuple[float, float, float, float] | None = None,
        orthonormalize_every: int | str | None = "auto",
        eps: float = 1e-8,
        backend: str = "auto",
        random_state: int | np.random.RandomState | None = None,
    ) -> None:
        self.n_components = n_components
        self.whitening_dim = whitening_dim
        self.rule = rule
        self.lr = lr
        self.gamma = gamma
        self.gamma_margin = gamma_margin
        self.lr_feature_decay = lr_feature_decay
        self.lr_half_life = lr_half_life
        self.mca_start = mca_start
        self.amnesia = amnesia
        self.orthonormalize_every = orthonormalize_every
        self.eps = eps
        self.backend = backend
        self.random_state = random_state

    def fit(self, X: Any, y: Any = None, *, episode_starts: Any = None) -> IncSFATransformer:
        """Forget everything, then learn from the rows of ``X`` as one stream, in order.

        Args:
            X: array-like or CPU torch tensor, ``(n_samples, n_features)``,
                consecutive samples, oldest first; ``n_samples >= 2``.
            y: ignored.
            episode_starts: optional bool array ``(n_samples,)``, ``True`` on the
                first row of each episode (no temporal difference is taken into it).

        Returns:
            The estimator.

        Raises:
            ValueError: for NaN or inf, fewer than 2 samples, a malformed
                ``episode_starts``, invalid parameters. The estimator is left as it was.
        """
        self._fit_stream(X, episode_starts, reset=True)
        return self

    def partial_fit(
        self, X: Any, y: Any = None, *, episode_starts: Any = None
    ) -> IncSFATransformer:
        """Continue the stream with the rows of ``X`` (the first call starts it).

        The first row of ``X`` follows the last row of the previous call (its temporal
        difference is learned) unless ``episode_starts[0]`` is ``True`` or
        :meth:`reset_stream` was called in between. Any split of a stream into calls
        leaves the same state as one ``fit``.

        Args:
            X: array-like or CPU torch tensor, ``(n_samples, n_features_in_)``,
                any ``n_samples >= 1``.
            y: ignored.
            episode_starts: optional bool array ``(n_samples,)``, ``True`` on the
                first row of each episode.

        Returns:
            The estimator.

        Raises:
            ValueError: for NaN or inf, another number of features than before, a
                malformed ``episode_starts``, invalid parameters (first call). The
                estimator is left as it was.
        """
        self._fit_stream(X, episode_starts, reset=False)
        return self

    def reset_stream(self) -> IncSFATransformer:
        """End the current episode: the next ``partial_fit`` starts a new one (no
        temporal difference joins it to the rows learned so far). Nothing else is
        forgotten.

        Returns:
            The estimator.

        Raises:
            ~sklearn.exceptions.NotFittedError: before ``fit`` or ``partial_fit``.
        """
        self._fitted_layer().reset_stream()
        return self

    def _make_layer(self, n_features: int, dtype: torch.dtype) -> IncSFA:
        k = _resolve_size("whitening_dim", self.whitening_dim, n_features, n_features,
                          "n_features")  # fmt: skip
        j = _resolve_size("n_components", self.n_components, k, k, "whitening_dim")
        # The layer draws its initial slow features from the global torch RNG: seed it
        # from random_state inside a fork, which leaves the caller's RNG as it was.
        seed = int(check_random_state(self.random_state).randint(np.iinfo(np.int32).max))
        # The rule's knobs are estimator parameters (scikit-learn's get_params/set_params
        # need flat ones): None is each one's default.
        knobs = {name: getattr(self, name) for name in CIMCA_KNOBS}
        knobs = {name: value for name, value in knobs.items() if value is not None}
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return IncSFA(
                n_features,
                j,
                whitening_dim=k,
                rule=rule_record(self.rule, knobs) or "eigen",
                mca_start=self.mca_start,
                amnesia=self.amnesia,
                orthonormalize_every=self.orthonormalize_every,
                eps=self.eps,
                dtype=dtype,
            )

    def _learn(self, layer: nn.Module, x: Tensor, starts: Tensor | None) -> None:
        with backends.native.using(self.backend):
            layer.update(x, is_init=starts)

    def _principal_subspace(self) -> CCIPCA:
        return self.layer_.whitening

    @property
    def components_(self) -> np.ndarray:
        """``(n_components_, n_features_in_)`` the map of :meth:`transform`:
        ``transform(X) == (X - mean_) @ components_.T``, slowest feature first."""
        return _numpy(self._fitted_layer().weight)

    @property
    def slowness_(self) -> np.ndarray:
        """``(n_components_,)`` each feature's mean squared temporal difference
        (smaller is slower; see :attr:`IncSFA.slowness <torch_incsfa.IncSFA.slowness>`)."""
        return _numpy(self._fitted_layer().slowness)

    @property
    def n_components_(self) -> int:
        """Number of slow features."""
        return self._fitted_layer().out_features

    @property
    def whitening_dim_(self) -> int:
        """Principal components kept by the whitening stage."""
        return self._fitted_layer().whitening_dim

    @property
    def n_samples_seen_(self) -> int:
        """Number of samples (time steps) learned from since the last ``fit``."""
        return int(self._fitted_layer().whitening.n_samples)
