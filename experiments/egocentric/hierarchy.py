"""Slow features of egocentric views: flat linear SFA, hierarchical SFA trained layer by
layer (every stage exact batch SFA of the stage below's outputs) and the online stack.

The views are a function of the (cell, heading) state, and so is every stage's output,
so every stage's statistics are exact moment sums over the states, weighted by the
walk's visit and transition counts (:func:`~experiments.laplacian.methods.
table_moments`): the covariance of the stream is the visit-weighted covariance of the
state table, the derivative covariance comes from the transition counts. All in
float64.

Each architecture (:class:`~experiments.egocentric.stacks.Architecture`: receptive
fields, then quadratic expansions and SFA stages) is solved exactly, layer by layer.
The last stage's first 3 features are measured, by their canonical correlations (over
the states, equal weights) with the first 3 position PVFs and with the (cell, heading)
chain's slowest functions (:func:`~experiments.envs.egocentric.state_pvfs`).

    python -m experiments.egocentric.hierarchy --layouts GridRoom-4,GridMaze-26 --seeds 0 1 2

With ``--online``, each architecture is also built from the library's layers (every
layer at its defaults but for its sizes: :class:`~torch_incsfa.ReceptiveFields` of
IncSFA, a per-field :class:`~torch_incsfa.QuadraticExpansion` with ``groups`` = the
fields, then an IncSFA per stage with quadratic expansions between them) and trained all
at once in one pass over the same walk (a layer restarts when the map of its input
moves, :mod:`torch_incsfa.lineage`); its eval-mode features are measured next to the
batch hierarchy's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

import torch
from torch import Tensor

from experiments.common.run_folder import run_command
from experiments.egocentric.layer_log import LayerLog
from experiments.egocentric.measures import (
    N_TARGETS,
    onehot_sfa,
    parse_view_args,
    position_pvfs,
    slow_features,
    view_parser,
    view_rank,
)
from experiments.egocentric.stacks import (
    ARCHITECTURES,
    SWEEP,
    TRAININGS,
    UPPER_DTYPES,
    Architecture,
    first_stage,
    hierarchy_features,
    online_features,
)
from experiments.envs.egocentric import EgoWorld, ego_random_walk, state_pvfs
from experiments.laplacian.methods import table_moments
from torch_incsfa import QuadraticExpansion
from torch_incsfa.reference import apply_fields, principal_components, subspace_similarity

__all__ = ["main", "markdown", "online_against_batch", "references", "whitening_ceiling"]


def whitening_ceiling(world: EgoWorld, states: Tensor, is_init: Tensor, arch: Architecture,
                      dims: list[int], targets: Tensor) -> dict[int, list[float]]:  # fmt: skip
    """What the first quadratic stage's whitening keeps: for every ``K`` of ``dims``, the
    canonical correlations of ``targets`` (``(n_states, d)``) with the stage's top ``K``
    principal components (of the walk's visit-weighted covariance, as its SFA whitens),
    over the states: the best any linear read-out of that whitened space can do. A ``K``
    beyond the stage's rank takes every direction it has."""
    weight, mean, index = first_stage(world, states, is_init, arch)
    y = apply_fields(world.views.reshape(world.n_states, -1).double(), weight, mean, index)
    expanded = QuadraticExpansion()(y.reshape(world.n_states, index.shape[0], -1))
    expanded = expanded.reshape(world.n_states, -1)
    x_mean, covariance, _ = table_moments(expanded, states, is_init)
    components, eigenvalues = principal_components(covariance, max(dims))
    # Only the directions the stage has (a zero column would make the canonical
    # correlations' QR basis up a direction): K beyond the rank means all of them.
    components = components[eigenvalues > 0]
    projected = (expanded - x_mean) @ components.T  # (n, <= K_max), largest variance first
    return {d: [round(float(v), 3) for v in subspace_similarity(targets, projected[:, :d])]
            for d in dims}  # fmt: skip


def references(layout: str, seed: int, archs: list[Architecture], *, n_steps: int = 200_000,
               k: int = 7, tile_px: int = 4, texture_seed: int = 0) -> list[dict]:  # fmt: skip
    """One walk of ``layout`` seeded ``seed``: the flat linear SFA (whitening dimension
    the rank of the centred views: every direction the pixels have), batch SFA on the
    one-hot state code of the same walk (the ceiling of any function of the state) and
    every architecture's hierarchy, as JSON-able rows."""
    world = EgoWorld(layout, k=k, tile_px=tile_px, texture_seed=texture_seed)
    states, is_init = ego_random_walk(world, n_steps, generator=torch.Generator().manual_seed(seed))
    pvfs = position_pvfs(world, N_TARGETS + 1)[:, 1:]
    chain = state_pvfs(world, N_TARGETS + 1)[:, 1:]

    def row(method: str, description: str, y: Tensor, cost: list[dict]) -> dict:
        first = y[:, :N_TARGETS]
        return {"layout": layout, "seed": seed, "steps": n_steps, "method": method,
                "architecture": description,
                "pvf": [round(float(v), 3) for v in subspace_similarity(first, pvfs)],
                "chain": [round(float(v), 3) for v in subspace_similarity(first, chain)],
                "cost": cost}  # fmt: skip

    start = time.perf_counter()
    rank = view_rank(world.views)
    flat = slow_features(world.views.reshape(world.n_states, -1), states, is_init, rank)
    rows = [row("flat", f"linear SFA, K {rank}", flat,
                [{"stage": "linear SFA", "inputs": world.views[0].numel(), "whitening": rank,
                  "seconds": round(time.perf_counter() - start, 2)}])]  # fmt: skip
    start = time.perf_counter()
    onehot = onehot_sfa(world, states, is_init)  # the ceiling at this walk
    rows.append(row("onehot", f"one-hot (cell, heading), K {world.n_states - 1}", onehot,
                    [{"stage": "linear SFA", "inputs": world.n_states,
                      "seconds": round(time.perf_counter() - start, 2)}]))  # fmt: skip
    for arch in archs:
        y, cost = hierarchy_features(world, states, is_init, arch)
        rows.append(row(arch.name, arch.describe(), y, cost))
    return rows


def online_against_batch(layout: str, seed: int, arch: Architecture, n_steps: int, *,
                         k: int = 7, tile_px: int = 4, texture_seed: int = 0,
                         training: str = "all-at-once", upper_dtype: str = "float32",
                         figures: Path | None = None, records: int = 40,
                         tensorboard: bool = True) -> dict:  # fmt: skip
    """Online (``training``: one of :data:`TRAININGS`; ``upper_dtype``: a key of
    :data:`~experiments.egocentric.stacks.UPPER_DTYPES`) against batch on one walk, as a
    JSON-able row. With ``figures``, the pass is recorded ``records`` times into the run's
    folder under it (:class:`~experiments.egocentric.layer_log.LayerLog`: the per-layer
    curves and maps, and with ``tensorboard`` their TensorBoard events)."""
    world = EgoWorld(layout, k=k, tile_px=tile_px, texture_seed=texture_seed)
    states, is_init = ego_random_walk(world, n_steps, generator=torch.Generator().manual_seed(seed))
    pvfs = position_pvfs(world, N_TARGETS + 1)[:, 1:]
    log = None
    if figures is not None:
        run = f"{layout}-{arch.name}-{training}-seed{seed}"
        title = (f"{layout}, {arch.describe()}, {training}, {upper_dtype} above the fields, "
                 f"seed {seed}, {n_steps:,} steps")  # fmt: skip
        log = LayerLog(world, pvfs, figures / run, title, arch.field_features, tensorboard)
    online, seconds = online_features(world, states, is_init, arch, training=training,
                                      dtype=UPPER_DTYPES[upper_dtype], on_record=log,
                                      record_every=max(1, n_steps // records),
                                      seed=seed)  # fmt: skip
    if log is not None:
        log.finish()
    start = time.perf_counter()
    batch, _ = hierarchy_features(world, states, is_init, arch)
    batch_seconds = time.perf_counter() - start

    def similarity(y: Tensor) -> list[float]:
        return [round(float(v), 3) for v in subspace_similarity(y[:, :N_TARGETS], pvfs)]

    return {"layout": layout, "seed": seed, "steps": n_steps, "architecture": arch.name,
            "training": training, "upper_dtype": upper_dtype,
            "online": similarity(online), "batch": similarity(batch),
            "online_seconds": round(seconds, 1), "batch_seconds": round(batch_seconds, 1),
            "us_per_step": round(1e6 * seconds / n_steps, 1)}  # fmt: skip


def markdown(rows: list[dict]) -> str:
    """The references table: one line per (layout, method), the per-seed canonical
    correlations, their mean, and the mean seconds to train."""
    head = ["layout", "method", "architecture", "vs position PVFs, per seed",
            "mean", "vs (cell, heading) chain, mean", "rank of each stage's input",
            "seconds (train, all stages)"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["layout"], r["method"]), []).append(r)
    for (layout, method), group in groups.items():

        def mean(key: str, g: list[dict] = group) -> str:
            values = torch.tensor([r[key] for r in g]).mean(0)
            return " / ".join(f"{v:.3f}" for v in values.tolist())

        per_seed = "; ".join(" / ".join(f"{v:.2f}" for v in r["pvf"]) for r in group)
        seconds = sum(sum(c["seconds"] for c in r["cost"]) for r in group) / len(group)
        ranks = ", ".join(f"{c['rank']:,}" for c in group[0]["cost"] if "rank" in c) or "-"
        lines.append(f"| {layout} | {method} | {group[0]['architecture']} | {per_seed} | "
                     f"{mean('pvf')} | {mean('chain')} | {ranks} | {seconds:.1f} |")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = view_parser("python -m experiments.egocentric.hierarchy", __doc__,
                         "GridRoom-4,GridMaze-26")  # fmt: skip
    parser.add_argument("--archs", default=",".join(ARCHITECTURES),
                        help=f"comma-separated, of {', '.join(ARCHITECTURES | SWEEP)}")  # fmt: skip
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=200_000, help="walk length")
    parser.add_argument("--whitening-ceilings", type=lambda t: [int(v) for v in t.split(",")],
                        help="instead of the references: whitening_ceiling of each "
                        "architecture's first quadratic stage at these K")  # fmt: skip
    parser.add_argument("--online", action="store_true",
                        help="instead of the references: each architecture as an online "
                        "stack of the library's layers against its batch hierarchy")  # fmt: skip
    parser.add_argument("--training", choices=TRAININGS, default=TRAININGS[0],
                        help="with --online: every layer on every step (default), or the "
                        "walk split into one part per stage, each learning from the frozen "
                        "stages below")  # fmt: skip
    parser.add_argument("--upper-dtype", choices=UPPER_DTYPES, default="float32",
                        help="with --online: the statistics of the stages above the fields "
                        "(default: the library's float32)")  # fmt: skip
    parser.add_argument("--figures", type=Path,
                        help="with --online: record every stage of every run RECORDS times "
                        "into DIR/<layout>-<architecture>-<training>-seed<S>/: "
                        "layer_curves.json, layer_curves.png, layers.png, "
                        "tensorboard/")  # fmt: skip
    parser.add_argument("--records", type=int, default=40,
                        help="with --figures: records per run (default 40)")  # fmt: skip
    parser.add_argument("--no-tensorboard", action="store_true",
                        help="with --figures: no TensorBoard events")  # fmt: skip
    args, names = parse_view_args(parser, argv)
    known = ARCHITECTURES | SWEEP
    if args.records < 1:
        parser.error(f"--records must be >= 1, got {args.records}")
    if args.figures is not None and not args.online:
        parser.error("--figures records the online stacks: it needs --online")
    if any(a not in known for a in args.archs.split(",")):
        parser.error(f"unknown architecture in {args.archs}; known: {', '.join(known)}")
    archs = [known[a] for a in args.archs.split(",")]
    if args.whitening_ceilings:
        return _ceilings(names, args, archs)
    if args.online:
        found = [online_against_batch(name, seed, arch, args.steps, k=args.k,
                                      tile_px=args.tile_px, texture_seed=args.texture_seed,
                                      training=args.training, upper_dtype=args.upper_dtype,
                                      figures=args.figures, records=args.records,
                                      tensorboard=not args.no_tensorboard)
                 for name in names for arch in archs for seed in args.seeds]  # fmt: skip
        for r in found:
            print(json.dumps(r), flush=True)
        if args.out is not None:
            args.out.write_text(json.dumps(found, indent=1) + "\n")
        return 0
    rows: list[dict] = []
    for name in names:
        for seed in args.seeds:
            found = references(name, seed, archs, n_steps=args.steps, k=args.k,
                               tile_px=args.tile_px, texture_seed=args.texture_seed)  # fmt: skip
            for r in found:
                print(json.dumps(r), file=sys.stderr, flush=True)
            rows += found
    if args.out is not None:
        args.out.write_text(json.dumps({"architectures": [asdict(a) for a in archs],
                                        "rows": rows}, indent=1) + "\n")  # fmt: skip
    print(markdown(rows))
    return 0


def _ceilings(names: list[str], args: argparse.Namespace, archs: list[Architecture]) -> int:
    dims = args.whitening_ceilings
    lines = ["| layout | architecture | seed | " + " | ".join(f"K {d}" for d in dims) + " |",
             "|" + "---|" * (3 + len(dims))]  # fmt: skip
    rows = []
    for name in names:
        world = EgoWorld(name, k=args.k, tile_px=args.tile_px, texture_seed=args.texture_seed)
        targets = position_pvfs(world, N_TARGETS + 1)[:, 1:]
        for seed in args.seeds:
            walk = ego_random_walk(world, args.steps, generator=torch.Generator().manual_seed(seed))
            for arch in archs:
                found = whitening_ceiling(world, *walk, arch, dims, targets)
                rows.append({"layout": name, "seed": seed, "architecture": arch.name,
                             "steps": args.steps, "ceilings": found})  # fmt: skip
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
                cells = [" / ".join(f"{v:.2f}" for v in found[d]) for d in dims]
                lines.append(f"| {name} | {arch.name} | {seed} | " + " | ".join(cells) + " |")
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(f"python -m {__spec__.name}", main))
