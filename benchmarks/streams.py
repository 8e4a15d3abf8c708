"""Input streams for the benchmarks: the paper's visual room, and a synthetic stream of
any input size (slow sources mixed into I inputs plus noise, generated chunk by chunk)."""

from __future__ import annotations

import math

import torch
from torch import Tensor


def room_walk(steps: int, seed: int = 0, noise: float = 0.05) -> tuple[Tensor, object]:
    """``(steps, 900)`` float32 images of a random walk in the visual room, and the room."""
    from experiments.envs import VisualRoom

    env = VisualRoom(None, noise=noise, seed=seed)
    rng = torch.Generator().manual_seed(seed + 1)
    actions = torch.randint(4, (steps,), generator=rng).tolist()
    images = torch.empty(steps, 900)
    for t, action in enumerate(actions):
        observation, _, _ = env.step_model(action)
        images[t] = observation.reshape(-1)
    return images, env


class SyntheticStream:
    """A stationary stream of ``in_features`` inputs: 16 sinusoids and random walks
    mixed by a fixed random matrix, plus white noise; ``chunk(t0, n)`` is reproducible."""

    def __init__(self, in_features: int, sources: int = 16, noise: float = 0.1, seed: int = 0):
        g = torch.Generator().manual_seed(seed)
        self.in_features = in_features
        self.mixing = torch.randn(sources, in_features, generator=g) / math.sqrt(sources)
        self.frequencies = torch.logspace(-2.5, 0.3, sources)  # slow to fast
        self.phases = 2 * math.pi * torch.rand(sources, generator=g)
        self.noise = noise
        self.seed = seed

    def chunk(self, start: int, steps: int) -> Tensor:
        """``(steps, in_features)`` float32 samples ``start .. start + steps - 1``."""
        t = torch.arange(start, start + steps, dtype=torch.float64)[:, None]
        sources = (math.sqrt(2) * torch.sin(t * self.frequencies + self.phases)).float()
        g = torch.Generator().manual_seed(self.seed * 1_000_003 + start)
        x = sources @ self.mixing
        return x.add_(torch.randn(steps, self.in_features, generator=g), alpha=self.noise)
