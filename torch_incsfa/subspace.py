"""Second-moment statistics inside CCIPCA's tracked subspace: the ``K x K`` side of the layers.

CCIPCA finds the principal subspace quickly, but where eigenvalues are close (the
one-hot-like codes of a sprite moving on a grid have a nearly flat spectrum) its
vectors have no preferred orientation inside that subspace: they keep rotating, and
their norms, the eigenvalue estimates, are noisy. Whitening with them gives a signal
that is not white, and the slow features inherit the error.

So the layers also keep ``K x K`` running averages of the projections of the data on
an orthonormal *frame* :math:`F` of the tracked subspace: the covariance of the centred
input :math:`E[(F u)(F u)^\\top]` (CCIPCA) and of the temporal differences
:math:`E[(F \\dot x)(F \\dot x)^\\top]` (IncSFA). Between re-orthonormalisations each
sample is projected on the current unit vectors of CCIPCA (which move by ``O(1/n)`` per
sample); at each re-orthonormalisation the frame moves to the new orthonormal basis
:math:`Q` and every statistic is carried into it,

.. math::

    S \\leftarrow T S T^\\top, \\qquad T = Q F^\\top, \\qquad F \\leftarrow Q,

so a statistic always holds consistent coordinates, however far the vectors have
rotated since the stream began. What these statistics give exactly, within the
subspace, is what CCIPCA's vectors give only approximately: the covariance (a
Rayleigh-Ritz step, :func:`ritz`) and the slow directions (:func:`slow_directions`, a
generalised eigenproblem). Everything here is ``O(K^2)`` or ``O(K^3)``; the only
``O(I K^2)`` product, :func:`frame_change`, runs once per re-orthonormalisation, so per
sample the cost stays ``O(I K)`` amortised.

The statistics are held in float64 whatever the layer's dtype (:func:`moments_dtype`):
they are averages of hundreds of thousands of samples, and in float32 their rounding
drifts by more than the gaps between the slowest eigenvalues of, say, the one-hot codes
of a large maze. At ``O(K^2)`` per sample against the ``O(I K)`` of the rest, the cost
is small.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .linalg import TINY, new_part, sample_rank_tolerance

MOMENTS_DTYPE = torch.float64
"""The dtype of the ``K x K`` subspace statistics (CCIPCA's ``frame_covariance``,
IncSFA's ``derivative_covariance``), whatever the layer's statistics dtype."""


def moments_dtype(device: torch.device | str | None) -> torch.dtype:
    """:data:`MOMENTS_DTYPE`, or float32 on a device without float64 (Apple's MPS)."""
    return torch.float32 if torch.device(device or "cpu").type == "mps" else MOMENTS_DTYPE


def early_reframe(count: int, dim: int, every: int) -> bool:
    """Whether a frame that holds ``count`` samples moves before its regular schedule
    (every ``every`` samples): at ``count = K 2^j < every``. Early in a stream the
    subspace still moves quickly, and what of it lies outside the frame is lost to the
    statistics until the next move; so the frame follows it at doubling intervals first
    (and the slow features of IncSFA's eigen rule come after about 2 K samples)."""
    if count < dim or count >= every or count % dim:
        return False
    multiple = count // dim
    return multiple & (multiple - 1) == 0  # a power of two


def frame_change(new_frame: Tensor, frame: Tensor) -> Tensor:
    """``(K, K)`` map :math:`T = Q F^\\top` from coordinates in ``frame`` to coordinates in
    ``new_frame`` (both ``(K, I)`` with orthonormal rows): for a vector in the span of
    ``frame``, ``new_frame @ x == T @ (frame @ x)``. Whatever of ``frame``'s span lies
    outside the new one is dropped."""
    return new_frame @ frame.T  # (K, I) @ (I, K) -> (K, K)


COLLAPSE_ULPS = 4096
"""A row of the re-orthonormalised frame whose unit vector is new against the rows
before it by less than this many ``eps`` of the vectors' dtype is *collapsed*
(:func:`keep_shown_directions`): about ``eps / fraction`` of its direction, here more
than 1/4096, is the rounding of what it shares with the earlier rows. In float32 that
is a fraction below 4.9e-4; in float64, below 9.1e-13."""


def keep_shown_directions(
    units: Tensor, fractions: Tensor, vectors: Tensor, frame: Tensor
) -> tuple[Tensor, Tensor]:
    r"""The re-orthonormalised frame with each *collapsed* row (new fraction below
    :data:`COLLAPSE_ULPS` ``eps``) replaced by the old frame's row that the rows before
    it cover least, and the rows after the first collapsed one orthogonalised again in
    order.

    Why: between two re-orthonormalisations CCIPCA's sequential deflation by vectors that
    are not orthogonal lets a component of small variance swing into the span of the
    larger ones (on exact data whose variances span many orders of magnitude: measured,
    new fractions of 1e-7 to 1e-4 within a few hundred samples). Gram-Schmidt then makes its row
    out of that tiny new part, in which the vector's rounding, ``eps`` of its length, is
    a share ``eps / fraction``: in float32 the frame row is then mostly rounding and
    points largely outside the data's span (on a one-hot walk with every other cell's
    code 1,000 times larger, 0.87 of a frame row lay in the direction no centred sample
    has, and a direction the data has was missing from the frame). The old frame's rows
    hold directions the data has shown (a component starts only from one, and the frame
    follows them), and the one least covered by the rows so far is the direction the
    collapse would lose: it stands in for the collapsed row, whose statistics are then
    carried exactly. If even that one lies in the earlier rows' span, the row keeps its
    Gram-Schmidt direction. On data whose rows never collapse (noisy images, float64
    layers in practice) nothing changes.

    Args:
        units: ``(K, I)`` the orthonormal rows (:func:`~torch_incsfa.linalg.orthonormal_rows`).
        fractions: ``(K,)`` their new fractions.
        vectors: ``(K, I)`` the vectors they were made from (non-zero rows).
        frame: ``(K, I)`` the old frame's rows.

    Returns:
        ``(units, replaced)``: the rows, and a ``(K,)`` bool mask of the rows now taken
        from the old frame.
    """
    floor = COLLAPSE_ULPS * torch.finfo(units.dtype).eps
    replaced = torch.zeros(len(units), dtype=torch.bool, device=units.device)
    collapsed = (fractions < floor).nonzero().flatten()
    if not len(collapsed):
        return units, replaced
    units = units.clone()
    for j in range(int(collapsed[0]), len(units)):
        row = new_part(vectors[j] / vectors[j].norm().clamp_min(TINY), units[:j])
        if float(row.norm()) < floor:
            # The old frame's row that the rows so far cover least (the direction the
            # collapse lost: not necessarily row j's own, which the earlier rows may have
            # turned into).
            covered = (units[:j] @ frame.T).square().sum(0)  # (K,)
            old = new_part(frame[int(covered.argmin())], units[:j])
            if float(old.norm()) >= floor:
                row, replaced[j] = old, True
        units[j] = row / row.norm().clamp_min(TINY)
    return units, replaced


def carry(statistic: Tensor, change: Tensor) -> Tensor:
    """A second moment expressed in the old frame, expressed in the new one:
    :math:`T S T^\\top`, in the statistic's dtype (the change may be in the layer's)."""
    change = change.to(statistic.dtype)
    return change @ statistic @ change.T  # (K, K) @ (K, K) @ (K, K)


UNRECORDED_RATIO = 100.0
"""How much more unrecorded than recorded variance (CCIPCA's estimate against the
carried statistic) a new frame direction must have for :func:`rescale_unrecorded` to
scale it. Below it the recorded part is kept as it is: early in a stream the frame moves
every doubling of its count and CCIPCA's estimates are still rough (sinusoid mixtures
give ratios up to about 7 there); scaling by them biases the slowest directions (by 18 %
at 20,000 samples, measured), where the incomplete statistic only delays them."""


def rescale_unrecorded(change: Tensor, statistic: Tensor, eigenvalues: Tensor) -> Tensor:
    r"""``change`` with each row scaled so that the carried statistic holds, along each
    new frame direction, the variance the frame could not record.

    A frame only records the data's projections on itself: of a new direction
    :math:`q_j` only the part in the old frame's span, a fraction
    :math:`r_j = \lVert T_j \rVert^2` of it, has statistics. Where CCIPCA's vector swung
    to something new (a sprite entering a receptive field whose vectors had so far seen
    only noise), :math:`r_j` is small and the carried variance :math:`c_j = (T S
    T^\top)_{jj}` a small part of the truth; whitening by it scales the direction up by
    orders of magnitude (a field's outputs reach thousands). CCIPCA's own estimate
    :math:`\lambda_j` (the vector's norm) saw every sample: it fills the unrecorded part,
    :math:`c_j + (1 - r_j) \lambda_j`, by scaling row :math:`j` of ``T`` by
    :math:`s_j = \sqrt{1 + (1 - r_j) \lambda_j / c_j}`. A congruence by
    :math:`\mathrm{diag}(s)` of every carried statistic (the owning layer's derivative
    covariance too) keeps their slowness ratios: the recorded part stands for the
    direction, at the variance CCIPCA measured. Where the span did not change,
    :math:`r_j = 1` to rounding and nothing moves (below ``K`` ulps of the change's
    dtype, the rounding of :math:`r_j`, the fraction counts as zero).

    Args:
        change: ``(K, K)`` :func:`frame_change`, rows in the new frame.
        statistic: ``(K, K)`` the frame covariance, in the old frame.
        eigenvalues: ``(K,)`` CCIPCA's eigenvalue estimates along the new frame's rows.
    """
    moments = statistic.dtype
    t = change.to(moments)
    rounding = change.shape[0] * torch.finfo(change.dtype).eps
    unrecorded = (1 - (t * t).sum(1)).clamp_min(0)  # (K,)
    unrecorded = torch.where(unrecorded > rounding, unrecorded, 0)
    carried = ((t @ statistic) * t).sum(1)  # (K,) diag(T S T^T)
    # Below the statistic's rounding a direction has no recorded part to stand for it
    # (the slow solve leaves it out, as a direction the data has not shown).
    recorded = carried > rounding * carried.max().clamp_min(0)
    ratio = unrecorded * eigenvalues.to(moments) / carried.clamp_min(TINY)
    scale = torch.where(recorded & (ratio > UNRECORDED_RATIO), (1 + ratio).sqrt(), 1)
    return (scale[:, None] * t).to(change.dtype)


def accumulate(statistic: Tensor, projections: Tensor, w_old: Tensor, w_new: Tensor) -> Tensor:
    """One step of a running second moment: ``w_old S + w_new mean_b(p_b p_b^T)``.

    Args:
        statistic: ``(K, K)`` the running average so far.
        projections: ``(B, K)`` the projections of the ``B`` samples of one time step
            (``B = 1`` for one stream).
        w_old, w_new: the (amnesic) weights of this step.
    """
    outer = projections.T @ projections / projections.shape[0]  # (K, B) @ (B, K) -> (K, K)
    return w_old * statistic + w_new * outer


def accumulate_centred(
    statistic: Tensor, projections: Tensor, w_old: Tensor, w_new: Tensor, shift: float
) -> Tensor:
    r"""One step of a running covariance of samples centred by a running mean that moved
    at this step (Welford's recursion, in frame coordinates):

    .. math::

        C \leftarrow w_1 \left(C + s s^\top\right) + w_2\, \mathrm{mean}_b\, p_b p_b^\top,
        \qquad s = -\rho\, \bar p,

    where :math:`p_b = F (x_b - \bar x_n)` are the projections of the samples centred
    by the *updated* mean, :math:`\bar p` their mean, and :math:`\rho = v_2 / v_1` the
    ratio of the mean's own weights at this step (:math:`\bar x_n = v_1 \bar x_{n-1} +
    v_2\, \mathrm{mean}_b x_b`, so the mean moved by :math:`\rho\, \mathrm{mean}_b (x_b
    - \bar x_n)`). :math:`C + s s^\top` re-centres what was held about the old mean on
    the new one: for plain averages this is the exact covariance of the samples about
    their current mean, where :func:`accumulate` of the centred projections is biased
    low by every early sample's distance to a young mean (a bias that decays like
    ``log n / n``, but on data whose slow eigenvalues are 1e-4 apart, one-hot codes of a
    large maze, it mixes them). For one sample the two terms are one:
    :math:`(w_2 + w_1 \rho^2)\, p p^\top`.

    Args:
        statistic: ``(K, K)`` the running covariance so far.
        projections: ``(B, K)`` the step's centred samples in frame coordinates.
        w_old, w_new: the statistic's (amnesic) weights of this step.
        shift: :math:`\rho`, ``0`` for a mean that did not move (``center=False``, or
            the first sample).
    """
    if projections.shape[0] == 1:
        return accumulate(statistic, projections, w_old, w_new + w_old * shift * shift)
    mean = projections.mean(0, keepdim=True)  # (1, K)
    return accumulate(statistic, projections, w_old, w_new) + (w_old * shift * shift) * (
        mean.T @ mean
    )


def ritz(covariance: Tensor) -> tuple[Tensor, Tensor]:
    """Rayleigh-Ritz inside the subspace: the eigendecomposition of the frame covariance.

    Args:
        covariance: ``(K, K)`` covariance of the data's coordinates in a frame.

    Returns:
        ``(values, rotation)``: the Ritz values, largest first, ``(K,)``, and the
        ``(K, K)`` orthogonal ``rotation`` whose rows are the Ritz vectors in frame
        coordinates, so ``rotation @ frame`` are the Ritz vectors themselves and the
        covariance in that rotated frame is ``diag(values)``. Computed in float64 and
        returned in ``covariance``'s dtype. Each Ritz vector takes the sign that agrees
        with the frame's row of the same index (``rotation[i, i] >= 0``): an
        eigensolver's signs are arbitrary, and may differ between two nearly equal
        matrices, so a component would otherwise flip whenever rounding decides.
    """
    symmetric = covariance.double()
    values, vectors = torch.linalg.eigh((symmetric + symmetric.T) / 2)  # ascending
    rotation = vectors.flip(1).T
    rotation = rotation * torch.where(torch.diagonal(rotation) < 0, -1.0, 1.0)[:, None]
    return values.flip(0).to(covariance.dtype), rotation.to(covariance.dtype)


def mean_square_norm(mean: Tensor, covariance: Tensor) -> float:
    r"""The samples' mean squared norm :math:`E|x|^2 = |m|^2 + \mathrm{tr}\, C` as far as
    a layer knows it (``mean`` its running mean, ``covariance`` its frame covariance), in
    float64: the scale of the samples' rounding (``raw_square`` of :func:`slow_directions`;
    an empty ``mean`` for samples of mean zero)."""
    return float(mean.double().square().sum()) + float(torch.diagonal(covariance.double()).sum())


def slow_directions(
    covariance: Tensor,
    derivative_covariance: Tensor,
    n_out: int,
    *,
    eps: float,
    reference: Tensor | None = None,
    precision: torch.dtype | None = None,
    raw_square: float | None = None,
) -> tuple[Tensor, Tensor] | None:
    """Linear SFA inside the subspace: the generalised eigenproblem
    :math:`\\dot C g = \\lambda C g`, smallest :math:`\\lambda` first.

    With :math:`C` the frame covariance of the input and :math:`\\dot C` that of the
    temporal differences, the slow feature :math:`y_i = g_i^\\top (F u)` has unit
    variance (:math:`g_i^\\top C g_i = 1`) and slowness :math:`E[\\dot y_i^2] =
    \\lambda_i`: batch SFA on the running statistics, restricted to the tracked
    subspace. Solved as an ordinary symmetric eigenproblem after a Cholesky whitening
    :math:`C + \\epsilon I = L L^\\top`, in float64.

    Args:
        covariance: ``(K, K)`` :math:`C`.
        derivative_covariance: ``(K, K)`` :math:`\\dot C`.
        n_out: number of slow directions ``J <= K``.
        eps: ridge added to :math:`C` (the layers' eigenvalue floor): directions with
            less variance than that are not amplified beyond it.
        reference: optional ``(K, J)`` earlier directions in the same coordinates; each
            new direction takes the sign that correlates positively with its reference
            (the features keep their signs from one solve to the next).
        precision: the dtype the data was rounded in (the layer's, when the moments are
            float64 from float32 samples); ``None``: ``covariance``'s. It sets the rank
            tolerance and the dtype of the result.
        raw_square: the samples' mean squared norm :math:`E|x|^2` (the running mean's
            squared norm plus the covariance's trace), which sets their rounding;
            ``None``: the trace of ``covariance`` (samples of mean zero;
            :func:`mean_square_norm`).

    Where :math:`C` has fewer directions than ``K`` (exact, rank-deficient data: one-hot
    codes, rendered frames, constant pixels), the problem is solved only in the span
    :math:`C` has (eigenvalues above :func:`~torch_incsfa.linalg.sample_rank_tolerance`
    of the moments and of the samples, ``precision``): a direction the data does not have
    has rounding-level variance in both :math:`C` and :math:`\\dot C`, so its ratio is
    arbitrary and would come out "slowest". Directions beyond that span are zero, with
    slowness zero.

    Returns:
        ``(directions, slowness)``: ``(K, J)`` columns :math:`g_i` and ``(J,)``
        :math:`\\lambda_i`, in ``precision``; ``None`` if :math:`C + \\epsilon I` is
        not positive definite (too few samples yet).
    """
    dtype = covariance.dtype if precision is None else precision
    c = covariance.double()
    c = (c + c.T) / 2
    d = derivative_covariance.double()
    d = (d + d.T) / 2
    spectrum, basis = torch.linalg.eigh(c)  # ascending
    square = mean_square_norm(c.new_zeros(0), c) if raw_square is None else raw_square
    present = spectrum > sample_rank_tolerance(spectrum, c.shape[0], covariance.dtype, dtype,
                                               square)  # fmt: skip
    if bool(present.all()):
        c = c + eps * torch.eye(c.shape[0], dtype=torch.float64, device=c.device)
        factor, info = torch.linalg.cholesky_ex(c)
        if int(info) != 0:
            return None
        # M = L^-1 D L^-T: the derivative covariance of the whitened coordinates L^-1 F u.
        half = torch.linalg.solve_triangular(factor, d, upper=False)  # L^-1 D
        whitened = torch.linalg.solve_triangular(factor, half.T, upper=False)  # L^-1 D L^-T
        slowest, vectors = torch.linalg.eigh((whitened + whitened.T) / 2)  # ascending
        directions = torch.linalg.solve_triangular(factor.T, vectors[:, :n_out], upper=True)
        slowness = slowest[:n_out]
    else:
        if not bool(present.any()):
            return None
        # Whiten in the span C has: U = V_r diag(lambda_r)^-1/2, then U^T D U; the
        # directions beyond it stay zero, with slowness zero.
        span = basis[:, present] / spectrum[present].sqrt()  # (K, r)
        whitened = span.T @ d @ span  # (r, r)
        slowest, vectors = torch.linalg.eigh((whitened + whitened.T) / 2)  # ascending
        found = min(n_out, span.shape[1])
        directions = c.new_zeros(c.shape[0], n_out)
        directions[:, :found] = span @ vectors[:, :found]
        slowness = c.new_zeros(n_out)
        slowness[:found] = slowest[:found]
    if reference is not None:
        agreement = (directions * (c @ reference.double())).sum(0)  # (J,) cov(y_new, y_old)
        directions = directions * torch.where(agreement < 0, -1.0, 1.0).to(torch.float64)
    return directions.to(dtype), slowness.to(dtype)
