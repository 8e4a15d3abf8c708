"""The online stack on egocentric views, against its own batch hierarchy.

An :class:`~experiments.egocentric_hierarchy.Architecture` built from the library's
layers, every layer at its defaults but for its sizes, trained all at once in one pass
over the walk (``nn.Sequential`` of :class:`~torch_incsfa.ReceptiveFields` of IncSFA, a
per-field :class:`~torch_incsfa.QuadraticExpansion` (``groups`` = the fields), then for
each stage an IncSFA and, between stages, a quadratic expansion); a layer restarts when
the map of its input moves (:mod:`torch_incsfa.lineage`). Measured as the batch
references are: the first 3 features of the eval-mode stack on every state's view, by
their canonical correlations with the first 3 position PVFs, next to the batch
hierarchy of the same architecture on the same walk
(:func:`~experiments.egocentric_hierarchy.hierarchy_features`).

    python -m experiments.egocentric_online --layouts GridRoom-4 --steps 60000 --seeds 0
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import torch
from torch import Tensor, nn

from torch_incsfa import IncSFA, QuadraticExpansion, ReceptiveFields
from torch_incsfa.reference import subspace_similarity

from .egocentric_hierarchy import ARCHITECTURES, Architecture, hierarchy_features
from .egocentric_measures import N_TARGETS
from .envs.egocentric import EgoWorld, ego_random_walk, position_pvfs

__all__ = ["build_stack", "main", "online_features"]


def build_stack(world: EgoWorld, arch: Architecture) -> nn.Sequential:
    """The architecture as layers: every field whitened with all its pixels, every
    stage's IncSFA with ``whitening_dim`` the stage's (all of its input for ``None``)."""
    side = world.k * world.tile_px
    pixels = arch.field_px**2
    fields = ReceptiveFields(IncSFA, image_size=side, field_size=arch.field_px,
                             stride=arch.stride, out_features=arch.field_features,
                             whitening_dim=pixels)  # fmt: skip
    layers: list[nn.Module] = [fields]
    size = fields.out_features
    for i, (out, whitening) in enumerate(arch.stages):
        groups = fields.n_fields if i == 0 else 1  # the first expansion field by field
        expand = QuadraticExpansion(size, groups=groups)
        size = expand.out_features
        layers += [expand, IncSFA(size, out, whitening_dim=whitening or size)]
        size = out
    return nn.Sequential(*layers)


def _forward(stack: nn.Sequential, x: Tensor, is_init: Tensor) -> Tensor:
    for module in stack:  # nn.Sequential has no is_init: the temporal layers get it
        x = module(x, is_init=is_init) if hasattr(module, "reset_stream") else module(x)
    return x


@torch.no_grad()
def online_features(world: EgoWorld, states: Tensor, is_init: Tensor, arch: Architecture,
                    chunk: int = 500) -> tuple[Tensor, float]:  # fmt: skip
    """One pass of the walk through the online stack; the eval-mode features of every
    state ``(n_states, out)`` float64 and the seconds the pass took."""
    stack = build_stack(world, arch)
    views = world.views.reshape(world.n_states, -1)
    start = time.perf_counter()
    for begin in range(0, len(states), chunk):
        part = slice(begin, begin + chunk)
        _forward(stack, views[states[part]], is_init[part])
    seconds = time.perf_counter() - start
    stack.eval()
    return stack(views).double(), seconds


def compare(layout: str, seed: int, arch: Architecture, n_steps: int) -> dict:
    """Online against batch on one walk, as a JSON-able row."""
    world = EgoWorld(layout)
    states, is_init = ego_random_walk(world, n_steps, generator=torch.Generator().manual_seed(seed))
    pvfs = position_pvfs(world, N_TARGETS + 1)[:, 1:]
    online, seconds = online_features(world, states, is_init, arch)
    start = time.perf_counter()
    batch, _ = hierarchy_features(world, states, is_init, arch)
    batch_seconds = time.perf_counter() - start

    def similarity(y: Tensor) -> list[float]:
        return [round(float(v), 3) for v in subspace_similarity(y[:, :N_TARGETS], pvfs)]

    return {"layout": layout, "seed": seed, "steps": n_steps, "architecture": arch.name,
            "online": similarity(online), "batch": similarity(batch),
            "online_seconds": round(seconds, 1), "batch_seconds": round(batch_seconds, 1),
            "us_per_step": round(1e6 * seconds / n_steps, 1)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.egocentric_online",
                                     description=__doc__.split("\n\n")[0])  # fmt: skip
    parser.add_argument("--layouts", default="GridRoom-4")
    parser.add_argument("--archs", default="narrow-fields",
                        help=f"comma-separated, of {', '.join(ARCHITECTURES)}")  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--steps", type=int, default=200_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", help="write the rows here")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    unknown = [a for a in args.archs.split(",") if a not in ARCHITECTURES]
    if unknown:
        parser.error(f"--archs: unknown {unknown}; choose from {list(ARCHITECTURES)}")
    rows = []
    for layout in args.layouts.split(","):
        for name in args.archs.split(","):
            for seed in args.seeds:
                row = compare(layout, seed, ARCHITECTURES[name], args.steps)
                print(json.dumps(row), flush=True)
                rows.append(row)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
