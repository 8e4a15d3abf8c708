"""The K x K subspace statistics (torch_incsfa.subspace) against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torch_incsfa.linalg import orthonormal_rows, orthonormalize
from torch_incsfa.subspace import (
    COLLAPSE_ULPS,
    accumulate,
    carry,
    frame_change,
    keep_shown_directions,
    rescale_unrecorded,
    ritz,
    slow_directions,
)


def _orthonormal_rows(k: int, n: int, g: torch.Generator) -> torch.Tensor:
    return torch.linalg.qr(torch.randn(n, k, generator=g, dtype=torch.float64))[0].T


def test_carry_equals_recomputing_in_the_new_frame() -> None:
    # Two frames of the same 4-d subspace of R^12: the covariance of the samples'
    # coordinates, carried from one to the other, is exactly the covariance computed
    # in the other frame.
    g = torch.Generator().manual_seed(0)
    frame = _orthonormal_rows(4, 12, g)  # (4, 12)
    rotation = torch.linalg.qr(torch.randn(4, 4, generator=g, dtype=torch.float64))[0]
    new_frame = rotation @ frame
    samples = torch.randn(500, 4, generator=g, dtype=torch.float64) @ frame  # in the span
    old = samples @ frame.T  # (500, 4) coordinates
    new = samples @ new_frame.T
    carried = carry(old.T @ old / 500, frame_change(new_frame, frame))
    torch.testing.assert_close(carried, new.T @ new / 500, rtol=1e-12, atol=1e-12)


def test_carry_drops_what_leaves_the_subspace() -> None:
    g = torch.Generator().manual_seed(1)
    basis = _orthonormal_rows(3, 10, g)
    frame, new_frame = basis[:2], basis[1:]  # share one direction
    change = frame_change(new_frame, frame)  # (2, 2)
    torch.testing.assert_close(change, torch.tensor([[0.0, 1.0], [0.0, 0.0]], dtype=torch.float64))
    statistic = torch.tensor([[4.0, 1.0], [1.0, 9.0]], dtype=torch.float64)
    carried = carry(statistic, change)
    # Only the shared direction's variance survives, in the new frame's first slot.
    torch.testing.assert_close(carried, torch.tensor([[9.0, 0.0], [0.0, 0.0]], dtype=torch.float64))


def test_accumulate_is_the_running_average() -> None:
    g = torch.Generator().manual_seed(2)
    batches = torch.randn(50, 3, 5, generator=g, dtype=torch.float64)  # 50 steps of B = 3
    statistic = torch.zeros(5, 5, dtype=torch.float64)
    for n, batch in enumerate(batches, start=1):
        statistic = accumulate(statistic, batch, 1 - 1 / n, 1 / n)
    flat = batches.reshape(-1, 5)
    torch.testing.assert_close(statistic, flat.T @ flat / len(flat), rtol=1e-12, atol=1e-12)


def test_ritz_is_the_sorted_eigendecomposition() -> None:
    g = torch.Generator().manual_seed(3)
    a = torch.randn(6, 6, generator=g, dtype=torch.float64)
    covariance = a @ a.T
    values, rotation = ritz(covariance)
    assert (values[:-1] >= values[1:]).all()
    torch.testing.assert_close(rotation @ rotation.T, torch.eye(6, dtype=torch.float64))
    torch.testing.assert_close(rotation @ covariance @ rotation.T, torch.diag(values))
    np.testing.assert_allclose(
        values.numpy(), np.sort(np.linalg.eigvalsh(covariance.numpy()))[::-1]
    )


@pytest.mark.parametrize("n_out", [1, 3, 6])
def test_slow_directions_solve_the_generalised_eigenproblem(n_out) -> None:
    g = torch.Generator().manual_seed(4)
    a = torch.randn(6, 6, generator=g, dtype=torch.float64)
    b = torch.randn(6, 6, generator=g, dtype=torch.float64)
    covariance, derivative = a @ a.T + 0.1 * torch.eye(6, dtype=torch.float64), b @ b.T
    solved = slow_directions(covariance, derivative, n_out, eps=0.0)
    assert solved is not None
    directions, slowness = solved  # (6, J), (J,)
    # Unit variance, uncorrelated, and D-diagonal with the J smallest generalised
    # eigenvalues (numpy: the eigenvalues of C^-1 D).
    gram = directions.T @ covariance @ directions
    torch.testing.assert_close(gram, torch.eye(n_out, dtype=torch.float64), rtol=0, atol=1e-10)
    torch.testing.assert_close(
        directions.T @ derivative @ directions, torch.diag(slowness), rtol=0, atol=1e-10
    )
    expected = np.sort(
        np.linalg.eigvals(np.linalg.solve(covariance.numpy(), derivative.numpy())).real
    )
    np.testing.assert_allclose(slowness.numpy(), expected[:n_out], rtol=1e-9)


def test_slow_directions_keep_the_reference_signs() -> None:
    g = torch.Generator().manual_seed(5)
    a = torch.randn(5, 5, generator=g, dtype=torch.float64)
    b = torch.randn(5, 5, generator=g, dtype=torch.float64)
    covariance, derivative = a @ a.T + torch.eye(5, dtype=torch.float64), b @ b.T
    first, _ = slow_directions(covariance, derivative, 3, eps=0.0)
    flipped = first * torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    again, _ = slow_directions(covariance, derivative, 3, eps=0.0, reference=flipped)
    torch.testing.assert_close(again, flipped)


def test_slow_directions_need_a_direction_the_data_has() -> None:
    singular = torch.zeros(4, 4, dtype=torch.float64)
    assert slow_directions(singular, torch.eye(4, dtype=torch.float64), 2, eps=0.0) is None
    # Not even with the eps ridge, which once made it solvable by giving directions of no
    # variance the variance eps: a direction the data does not have is not whitened.
    assert slow_directions(singular, torch.eye(4, dtype=torch.float64), 2, eps=1e-3) is None


def test_slow_directions_stay_in_the_span_the_covariance_has() -> None:
    # C of rank 3 in a 5-dim frame (exact data: the other two directions have rounding-
    # level variance in C and in D, an arbitrary ratio that would come out "slowest").
    g = torch.Generator().manual_seed(6)
    basis = torch.linalg.qr(torch.randn(5, 5, generator=g, dtype=torch.float64))[0]
    present, absent = basis[:, :3], basis[:, 3:]
    covariance = present @ torch.diag(torch.tensor([4.0, 2.0, 1.0], dtype=torch.float64))
    covariance = covariance @ present.T + 1e-20 * absent @ absent.T
    b = torch.randn(3, 3, generator=g, dtype=torch.float64)
    derivative = present @ (b @ b.T) @ present.T + 1e-24 * absent @ absent.T
    directions, slowness = slow_directions(covariance, derivative, 4, eps=1e-8)
    assert torch.count_nonzero(directions[:, 3]) == 0 and float(slowness[3]) == 0.0
    found = directions[:, :3]
    torch.testing.assert_close(absent.T @ found, torch.zeros(2, 3, dtype=torch.float64),
                               rtol=0, atol=1e-12)  # fmt: skip
    torch.testing.assert_close(found.T @ covariance @ found,
                               torch.eye(3, dtype=torch.float64), rtol=0, atol=1e-10)  # fmt: skip
    # the slowness: the generalised eigenvalues of the problem restricted to the span
    restricted = np.linalg.eigvals(
        np.linalg.solve((present.T @ covariance @ present).numpy(),
                        (present.T @ derivative @ present).numpy())
    ).real  # fmt: skip
    np.testing.assert_allclose(slowness[:3].numpy(), np.sort(restricted), rtol=1e-9)


def test_rescale_unrecorded_fills_what_the_old_frame_never_saw() -> None:
    # The new frame keeps two directions of the old one and swaps the third for a
    # direction orthogonal to it (a sprite entering a field whose frame held noise):
    # that row is scaled so the carried variance is CCIPCA's estimate plus what was
    # recorded; the kept rows are not touched.
    g = torch.Generator().manual_seed(0)
    basis = _orthonormal_rows(4, 20, g)  # (4, 20)
    frame, new_frame = basis[:3], torch.cat([basis[:2], basis[3:]])
    statistic = torch.diag(torch.tensor([2.0, 1.0, 0.5], dtype=torch.float64))
    change = frame_change(new_frame, frame)
    eigenvalues = torch.tensor([2.0, 1.0, 8.0], dtype=torch.float64)
    carried = carry(statistic, rescale_unrecorded(change, statistic, eigenvalues))
    torch.testing.assert_close(carried[:2, :2], statistic[:2, :2], rtol=1e-12, atol=1e-15)
    # A direction wholly new has nothing carried: its zero row has nothing to scale.
    assert float(carried[2, 2].abs()) < 1e-15
    # Partly new: 1 % of the direction in the old span, recorded variance 0.5 * 0.01.
    mixed = torch.cat([basis[:2], (0.1 * basis[2:3] + 0.99499 * basis[3:])])
    mixed = mixed / mixed.norm(dim=1, keepdim=True)
    change = frame_change(mixed, frame)
    scaled = carry(statistic, rescale_unrecorded(change, statistic, eigenvalues))
    recorded = float(carry(statistic, change)[2, 2])  # 0.005
    unrecorded = 1 - float(change[2].square().sum())  # 0.99
    assert float(scaled[2, 2]) == pytest.approx(recorded + unrecorded * 8.0, rel=1e-9)
    torch.testing.assert_close(scaled[:2, :2], statistic[:2, :2], rtol=1e-12, atol=1e-15)
    # A direction whose recorded part is not that small (ratio under UNRECORDED_RATIO)
    # is carried as it is.
    small = carry(statistic, rescale_unrecorded(change, statistic, eigenvalues * 1e-3))
    torch.testing.assert_close(small, carry(statistic, change), rtol=0, atol=0)


def test_slow_directions_keep_small_directions_of_float32_samples() -> None:
    # Float64 moments of float32 samples: a direction the data does not have has variance
    # of the samples' rounding, eps32^2 E|x|^2; one of 1e-7 of the largest is the data's
    # and is kept (the tolerance of float32 moments, largest * K * eps32 = 4.8e-7 of it
    # here, dropped it), while one of 1e-18 is rounding and is dropped.
    g = torch.Generator().manual_seed(7)
    basis = torch.linalg.qr(torch.randn(4, 4, generator=g, dtype=torch.float64))[0]
    variances = torch.tensor([1.0, 0.5, 1e-7, 1e-18], dtype=torch.float64)
    covariance = basis @ torch.diag(variances) @ basis.T
    derivative = basis @ torch.diag(torch.tensor([0.9, 0.5, 1e-9, 1e-18],
                                                 dtype=torch.float64)) @ basis.T  # fmt: skip
    kw = {"eps": 0.0, "precision": torch.float32}
    directions, slowness = slow_directions(covariance, derivative, 4, **kw, raw_square=2.0)
    # the small direction is the slowest (slowness 1e-9 / 1e-7 = 0.01), the rounding one is
    # not solved for
    assert float(slowness[0]) == pytest.approx(0.01, rel=1e-6)
    unit = (basis.T @ directions[:, 0].double()).abs()[2] * 1e-7**0.5  # unit variance
    assert float(unit) == pytest.approx(1.0, rel=1e-5)
    assert torch.count_nonzero(directions[:, 3]) == 0 and float(slowness[3]) == 0.0
    # the same statistics from samples of a larger raw scale (E|x|^2 = 1e9, a large mean:
    # their rounding floor K eps32^2 E|x|^2 is 5.7e-5): 1e-7 is then rounding too
    _, coarse = slow_directions(covariance, derivative, 4, **kw, raw_square=1e9)
    torch.testing.assert_close(coarse.double(), torch.tensor([0.9, 1.0, 0.0, 0.0],
                               dtype=torch.float64), rtol=1e-6, atol=0)  # fmt: skip


def test_orthonormal_rows_report_each_rows_new_fraction() -> None:
    # Rows of norms 1e4 and 1e-4 (CCIPCA's eigenvalue estimates on badly scaled data):
    # normalised before the QR, the small row's direction is exact, and its new part
    # against the first row is the fraction.
    vectors = torch.tensor([[1e4, 0.0, 0.0], [1e-4, 1e-4 * 1e-3, 0.0]], dtype=torch.float64)
    units, fractions = orthonormal_rows(vectors)
    torch.testing.assert_close(units, torch.tensor([[1.0, 0, 0], [0, 1.0, 0]], dtype=torch.float64))
    torch.testing.assert_close(fractions, torch.tensor([1.0, 1e-3], dtype=torch.float64))
    torch.testing.assert_close(orthonormalize(vectors).norm(dim=1), vectors.norm(dim=1))


def test_keep_shown_directions_replaces_a_collapsed_row_with_the_old_frames_least_covered() -> None:
    # The old frame spans e0, e1, e2 (directions the data has shown). The new vectors: row
    # 0 turned into e1; row 1 is e1 but for float32 rounding towards e3, a direction outside
    # the old frame; row 2 is e2. Gram-Schmidt would make row 1 of that rounding (e3); the
    # guard takes the old row the new rows cover least, e0.
    eye = torch.eye(4)
    frame = eye[:3]
    vectors = torch.stack([eye[1], eye[1] + 1e-6 * eye[3], eye[2]])
    units, fractions = orthonormal_rows(vectors)
    assert float(fractions[1]) < COLLAPSE_ULPS * torch.finfo(torch.float32).eps
    assert float(units[1] @ eye[3]) ** 2 > 0.99  # the rounding, made a frame row
    kept, replaced = keep_shown_directions(units, fractions, vectors, frame)
    assert replaced.tolist() == [False, True, False]
    torch.testing.assert_close(kept @ kept.T, torch.eye(3), atol=1e-6, rtol=0)
    torch.testing.assert_close(kept[1].abs(), eye[0])
    assert float((kept @ eye[3]).norm()) < 1e-6  # nothing outside the data's directions
    # A row new by more than the floor keeps its Gram-Schmidt direction.
    vectors[1] = eye[1] + 1e-2 * eye[3]
    units, fractions = orthonormal_rows(vectors)
    same, replaced = keep_shown_directions(units, fractions, vectors, frame)
    assert not bool(replaced.any()) and torch.equal(same, units)
