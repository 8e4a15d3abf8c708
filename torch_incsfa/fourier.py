"""Random Fourier features: a seeded, stateless expansion whose inner products approximate
the Gaussian kernel."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from . import lineage
from ._validation import check_expansion_input, check_number


class RandomFourierFeatures(nn.Module):
    r"""Random Fourier features of the Gaussian kernel (Rahimi & Recht 2007).

    .. math::

        \phi(x) = \sqrt{2 / D}\, \cos(W x + b), \qquad
        W_{ij} \sim \mathcal N(0, 1 / s^2), \quad b_i \sim \mathcal U[0, 2\pi),

    with :math:`D` = ``out_features`` and :math:`s` = ``bandwidth``, so that
    :math:`\mathbb E[\phi(x) \cdot \phi(y)] = \exp(-\lVert x - y \rVert^2 / (2 s^2))`,
    with an error of order :math:`1 / \sqrt D` for one draw. Linear SFA on
    :math:`\phi(x)` approximates SFA in the kernel's feature space: non-linear slow
    features of low-dimensional inputs such as coordinates. The frequencies :math:`W`
    and phases :math:`b` are drawn once, at construction, in float64 on the CPU and then
    cast, so a seed gives the same features in every dtype and on every device (up to
    rounding). They are buffers: they follow ``.to()`` and are saved in the
    ``state_dict``. The layer has no parameters and no state that changes; it is
    differentiable and works the same in training and eval mode.

    Args:
        in_features: input size.
        out_features: number of features :math:`D`.
        bandwidth: the kernel's length scale :math:`s` (``> 0``), in the input's units.
        seed: seeds the draw (a fresh ``torch.Generator().manual_seed(seed)``).
        generator: a CPU ``torch.Generator`` to draw from instead (advanced by the
            draw). Give at most one of ``seed`` and ``generator``; with neither the draw
            comes from torch's global generator (``torch.manual_seed``).
        device: device of the buffers.
        dtype: floating dtype of the buffers (default: ``torch.get_default_dtype()``).

    Shape:
        - Input: :math:`(*, \text{in\_features})`, any leading dimensions, floating point
          and finite.
        - Output: :math:`(*, \text{out\_features})`, in the input's dtype.

    Examples::

        >>> rff = RandomFourierFeatures(2, 4096, bandwidth=0.5, seed=0, dtype=torch.float64)
        >>> x, y = torch.tensor([0.0, 0.0]), torch.tensor([0.3, 0.4])  # 0.5 apart
        >>> approx = float(rff(x.double()) @ rff(y.double()))
        >>> abs(approx - math.exp(-0.5)) < 5 / math.sqrt(4096)
        True
        >>> RandomFourierFeatures(2, 8, seed=1)
        RandomFourierFeatures(in_features=2, out_features=8, bandwidth=1.0)
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        *,
        bandwidth: float = 1.0,
        seed: int | None = None,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        layer = "RandomFourierFeatures"
        check_number(layer, "in_features", in_features, at_least=1, integer=True)
        check_number(layer, "out_features", out_features, at_least=1, integer=True)
        check_number(layer, "bandwidth", bandwidth, above=0)
        if seed is not None and generator is not None:
            raise ValueError("RandomFourierFeatures: give seed or generator, not both")
        if seed is not None:
            check_number(layer, "seed", seed, at_least=0, integer=True)
            generator = torch.Generator().manual_seed(seed)
        if generator is not None and (
            not isinstance(generator, torch.Generator) or generator.device.type != "cpu"
        ):
            raise TypeError(
                f"RandomFourierFeatures: generator must be a CPU torch.Generator, got {generator!r}"
            )
        dtype = torch.get_default_dtype() if dtype is None else dtype
        if not dtype.is_floating_point:
            raise TypeError(f"RandomFourierFeatures: dtype must be floating point, got {dtype}")
        self.in_features = in_features
        self.out_features = out_features
        self.bandwidth = float(bandwidth)
        # Drawn in float64 on the CPU whatever the target, so a seed means one draw.
        shape = (out_features, in_features)
        frequencies = torch.randn(shape, generator=generator, dtype=torch.float64) / bandwidth
        phases = 2 * math.pi * torch.rand(out_features, generator=generator, dtype=torch.float64)
        self.register_buffer("frequencies", frequencies.to(device=device, dtype=dtype))
        self.register_buffer("phases", phases.to(device=device, dtype=dtype))
        self.frequencies: Tensor
        self.phases: Tensor

    def forward(self, x: Tensor) -> Tensor:
        check_expansion_input("RandomFourierFeatures", x, self.in_features, self.phases.device)
        w, b = self.frequencies.to(x.dtype), self.phases.to(x.dtype)
        projected = x @ w.T + b  # (*, I) @ (I, D) -> (*, D)
        features = math.sqrt(2 / self.out_features) * torch.cos(projected)
        return lineage.carry(features, x)  # fixed: its input's version

    def extra_repr(self) -> str:
        return (
            f"in_features={self.in_features}, out_features={self.out_features}, "
            f"bandwidth={self.bandwidth}"
        )
