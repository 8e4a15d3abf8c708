"""A hierarchy of slow feature layers against flat IncSFA on a high-resolution visual room.

The room of :mod:`experiments.room.incsfa_td` rendered ``--scale`` times finer (default 4:
120x120 pixels, cells of 20 pixels, the same 6x6 lattice, walls and per-pixel noise), and
two feature learners run through the *same* IncSFA-TD protocol (exploration, then value
learning and exploitation for each reward place; the code is
:class:`experiments.room.agent.IncSFATD`, only the feature source and the room
differ):

* ``hierarchy``: :class:`~torch_incsfa.ReceptiveFields` of IncSFA (overlapping fields of
  ``--field-size`` pixels, ``--stride`` apart, ``--field-features`` slow features each),
  :class:`~torch_incsfa.QuadraticExpansion` of their concatenated outputs, then a top
  IncSFA giving the ``--out-features`` features of the value basis. ``--training online``
  (default) trains every layer at once from the previous layer's training output (a
  layer restarts whenever the map of its input has moved, :mod:`torch_incsfa.lineage`);
  ``--training greedy`` trains the fields alone on the first ``--greedy-fraction`` of
  the exploration, freezes them (``.eval()``), then trains the top layer on their
  outputs. Under either, the fields are frozen in the reward phases and the top layer
  keeps learning.
* ``flat``: one IncSFA on all the pixels (14,400 at scale 4), the learner of
  :mod:`experiments.room.incsfa_td` at the higher resolution.

Every IncSFA (fields, top, flat) has the library's defaults but for its sizes; the
flags ``--rule``, ``--lr``, ``--lr-half-life``, ... override them for all of them (e.g.
``--rule cimca --lr 0.002 --lr-half-life 5000``, the paper's rule at the rates this
experiment used before ``rule='eigen'``). The value learner, discount and the other
protocol settings are those of :class:`experiments.room.agent.Config`.

Measured for each: the PVF similarity (canonical correlations of the first 3 and 5
features with the Laplacian eigenmap of the true transition graph), exploitation reward
vs optimal, wall time, updates/s of the exploration and the size of the learned state.

Run ``python -m experiments.room.hierarchy --help``; results go to ``--out``
(``results.json``, ``comparison.png`` and one IncSFA-TD output folder per model).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor, nn

from experiments.common.cli import add_config_flags, build_config, checked, flag_type, given_values
from experiments.common.modes import evaluating
from experiments.common.run_folder import (
    RunFiles,
    RunFolderError,
    add_out_flags,
    out_folder,
    run_command,
    save_figure,
    write_text,
)
from experiments.envs import VisualRoom
from experiments.envs.visual_room import IMAGE_SIZE
from experiments.room.agent import Config, IncSFATD
from experiments.room.analysis import pvf_similarity
from experiments.room.feature_sources import CellTableFeatures, IncSFAFeatures
from experiments.room.hierarchy_figures import field_maps_image, plot_layer_curves, plot_layers
from experiments.room.protocol import LAYER_OVERRIDES, PLACES, incsfa_arguments
from experiments.room.tensorboard_log import write_image
from torch_incsfa import IncSFA, QuadraticExpansion, ReceptiveFields, lineage

MODELS = ("hierarchy", "flat")
PROG = "python -m experiments.room.hierarchy"
RUN_FILES = RunFiles(PROG, ("results.json", "comparison.png", *MODELS))
"""What a run writes into its folder (each model's IncSFA-TD run in its own subfolder):
``--overwrite`` removes these."""


@dataclass
class HierConfig(Config):
    """The IncSFA-TD configuration plus the room's resolution and the hierarchy."""

    scale: int = checked(4, ge=1)
    """Resolution factor of the room: 30 * scale pixels a side."""
    field_size: int = checked(40, ge=1, le="image_size")
    """Side of a receptive field in pixels (2x2 cells at scale 4)."""
    stride: int = checked(20, ge=1)
    """Distance between neighbouring fields in pixels (one cell at scale 4)."""
    field_features: int = checked(4, ge=1, le="field_whitening")
    """Slow features of each field's IncSFA."""
    field_whitening: int = checked(6, ge=1)
    """Whitening dimension of each field's IncSFA."""
    top_whitening: int = checked(40, ge=1)
    """Whitening dimension of the top IncSFA (``whitening_dim`` is the flat model's)."""
    share_weights: bool = False
    """One IncSFA for all fields (the fields are its parallel streams)."""
    training: str = checked("online", choices=("online", "greedy"))
    """``online`` (all layers learn at once; a layer restarts when the map of its input
    moves, :mod:`torch_incsfa.lineage`) or ``greedy`` (fields first, then frozen)."""
    greedy_fraction: float = checked(0.25, ge=0, le=1)
    """Share of the exploration spent training the fields alone (``greedy`` only)."""
    explore_chunk: int = checked(100, ge=1)
    """Exploration images per call of the learner. The random walk does not depend on
    the features and the layers learn a chunk exactly as its images one by one, so
    this changes the cost only."""

    @property
    def image_size(self) -> int:
        """Side of the room's images in pixels."""
        return IMAGE_SIZE * self.scale

    @property
    def in_features(self) -> int:
        """Pixels of an observation: the flat IncSFA's input size (its
        ``incsfa_config()``; the top layer and the fields take the same overrides, with
        their own sizes)."""
        return self.image_size**2

    def field_config(self) -> dict:
        """Each field's IncSFA, without ``in_features`` (``ReceptiveFields`` sets it
        from the field size)."""
        config = self.incsfa_config()
        del config["in_features"]
        return config | {"out_features": self.field_features, "whitening_dim": self.field_whitening}


def build_hierarchy(config: HierConfig) -> nn.Sequential:
    """Receptive fields of IncSFA -> quadratic expansion -> top IncSFA.

    Every layer is at the library's defaults but for its sizes (and the command's
    overrides): trained all at once, the top learns once the fields' maps are calm,
    forgetting while they learn, and the fields settle after at least 20,000 samples
    (:data:`~torch_incsfa.lineage.SETTLE_AFTER_PER_INPUT` per pixel of a field;
    :mod:`torch_incsfa.lineage`, docs/hierarchy.md)."""
    fields = ReceptiveFields(
        IncSFA,
        image_size=config.image_size,
        field_size=config.field_size,
        stride=config.stride,
        share_weights=config.share_weights,
        **incsfa_arguments(config.field_config()),
    )
    expanded = QuadraticExpansion.out_features_for(fields.out_features)
    top_settings = config.incsfa_config() | {
        "in_features": expanded,
        "whitening_dim": config.top_whitening,
    }
    top = IncSFA(**incsfa_arguments(top_settings))
    return nn.Sequential(fields, QuadraticExpansion(fields.out_features), top)


def state_bytes(module: nn.Module) -> int:
    """Bytes of everything the module's state_dict holds."""
    return sum(t.numel() * t.element_size() for t in module.state_dict().values())


class HierarchyFeatures(CellTableFeatures):
    """An ``nn.Sequential`` stack behind :class:`experiments.room.feature_sources.FeatureSource`
    (one noisy image in, the top features out)."""

    weight = None  # no single linear map to show

    def __init__(self, config: HierConfig) -> None:
        self.stack = build_hierarchy(config)
        self.greedy = config.training == "greedy"
        # Greedy: the fields stop learning at switch_at. Either way they stop when the
        # exploration ends: in the reward phases the agent's own visits are far from
        # uniform, and the top layer (which keeps learning) must not lose its statistics
        # to a drift of the fields towards them.
        self.switch_at = (
            int(config.greedy_fraction * config.explore_steps)
            if self.greedy
            else config.explore_steps
        )
        self.steps = 0
        self.fields_version = 0  # what the fields' outputs carry (torch_incsfa.lineage)
        self.top_restarts = 0
        self._codes: Tensor | None = None  # frozen fields' outputs of the clean images
        self._apply_schedule()

    @property
    def out_features(self) -> int:
        return self.stack[-1].out_features

    def _apply_schedule(self) -> None:
        # The fields are frozen for good from switch_at (greedy: until then they learn
        # alone; online: with the rest of the stack).
        if self.steps >= self.switch_at:
            self.stack[0].eval()

    def _forward(self, x: Tensor, is_init: Tensor) -> Tensor:
        # nn.Sequential has no is_init: hand it to the layers with a temporal state.
        top = self.stack[-1]
        seen = int(top.whitening.n_samples)
        for module in self.stack:
            if isinstance(module, IncSFA | ReceptiveFields):
                x = module(x, is_init=is_init)
            else:
                x = module(x)
            if module is self.stack[0]:
                self.fields_version = (lineage.version_of(x) or (0,))[0]
        held = int(top.whitening.n_samples)
        # Fewer than all the chunk's samples added: it started again on a new version of
        # the fields (none added: it waited for the fields to settle, torch_incsfa.lineage).
        if top.training and held != seen and held < seen + len(x):
            self.top_restarts += 1
        return x

    @torch.no_grad()
    def learn(self, x: Tensor, is_init: Tensor) -> None:
        """Learn from a ``(T, I)`` chunk of consecutive images."""
        if self.greedy and self.steps < self.switch_at:
            k = min(len(x), self.switch_at - self.steps)
            self.stack[0](x[:k], is_init=is_init[:k])  # the rest of the stack is absent
            self.steps += k
            self._apply_schedule()
            x, is_init = x[k:], is_init[k:]
            if not len(x):
                return
        self._forward(x, is_init)
        self.steps += len(x)
        self._apply_schedule()

    @torch.no_grad()
    def __call__(self, x: Tensor, *, is_init: bool, cell: int) -> Tensor:
        """Learn from one image, return the top layer's features ``(J,)``."""
        if self.greedy and self.steps < self.switch_at:
            self.learn(x.reshape(1, -1), torch.tensor([is_init]))
            return x.new_zeros(self.out_features)
        y = self._forward(x.reshape(1, -1), torch.tensor([is_init]))  # (1, J)
        self.steps += 1
        self._apply_schedule()
        return y[0]

    @property
    def slowness(self) -> Tensor:
        """``(J,)`` the top layer's slowness estimates."""
        return self.stack[-1].slowness

    @torch.no_grad()
    def cell_features(self, env: VisualRoom) -> Tensor:
        """``(n_cells, J)`` eval-mode features of the noise-free image of every cell."""
        return self.layer_features(env)[1]

    @torch.no_grad()
    def layer_features(self, env: VisualRoom) -> tuple[Tensor, Tensor]:
        """Eval-mode features of the noise-free image of every cell, per layer: the
        fields' ``(n_cells, F, J_f)`` and the top's ``(n_cells, J)``."""
        fields = self.stack[0]
        frozen = not fields.training
        with evaluating(self.stack):
            images = env.clean_images.reshape(env.n_cells, -1)
            # Frozen fields map the (fixed) clean images to fixed codes: compute them
            # once, not at every look-ahead of the reward phases.
            codes = self._codes if frozen and self._codes is not None else fields(images)
            if frozen:
                self._codes = codes
            top = self.stack[1:](codes).double()
            return codes.reshape(env.n_cells, fields.n_fields, -1).double(), top

    def layer_record(self, env: VisualRoom, top: Tensor, previous: Tensor | None
                     ) -> tuple[dict, Tensor]:  # fmt: skip
        """One row of the per-layer training curves (:mod:`experiments.room.hierarchy_figures`)
        and the fields' ``(F, J_f, I_f)`` maps it was made from (the next ``previous``);
        ``top``: the top's ``(n_cells, J)`` features of the clean images
        (:meth:`layer_features`).

        ``fields_drift``: how far each field's map moved since the previous record, by
        :func:`torch_incsfa.lineage.subspace_drift` over the field's own input (what
        the versions measure; mean and largest over the fields, ``None`` at the first);
        the versions of the fields' map and how often the top restarted for it; the top's
        first 3 canonical correlations with the PVFs; every layer's slowness (the fields'
        averaged over the fields)."""
        layers = self.stack[0].layers
        weights, frames, moments = lineage.output_maps(self.stack[0])  # (F, J_f, I_f), ...
        drift = None
        if previous is not None:
            drift = lineage.subspace_drift(weights, previous, frames, moments)
        slowness = torch.stack([layer.slowness for layer in layers]).double().mean(0)
        row = {
            "step": self.steps,
            "top_pvf_first3": pvf_similarity(top, env)["first3"],
            "fields_drift": None if drift is None else float(drift.mean()),
            "fields_drift_max": None if drift is None else float(drift.max()),
            "fields_version": self.fields_version,
            "top_restarts": self.top_restarts,
            "fields_slowness": slowness.tolist(),
            "top_slowness": self.stack[-1].slowness.double().tolist(),
        }
        return row, weights

    def reset_stream(self) -> None:
        for module in self.stack:
            if isinstance(module, IncSFA | ReceptiveFields):
                module.reset_stream()

    def state_dict(self) -> dict:
        return {"stack": self.stack.state_dict(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.stack.load_state_dict(state["stack"])
        self._codes = None
        self.steps = state["steps"]
        self.stack.train()
        self._apply_schedule()


class HierarchicalRoomTD(IncSFATD):
    """IncSFA-TD with a room of ``config.scale`` and, for ``hierarchy``, the stack."""

    def __init__(self, config: HierConfig, out: Path, model: str) -> None:
        self.model = model
        self.layer_curves: list[dict] = []  # one row per log of the stack's layers
        self._last_fields: Tensor | None = None
        super().__init__(config, out)

    def _make_features(self) -> HierarchyFeatures | IncSFAFeatures:
        if self.model == "hierarchy":
            return HierarchyFeatures(self.config)
        return IncSFAFeatures(IncSFA(**incsfa_arguments(self.config.incsfa_config())))

    def _make_env(self, reward: str | None) -> VisualRoom:
        cfg = self.config
        return VisualRoom(reward, noise=cfg.noise, seed=cfg.seed, scale=cfg.scale)

    def _explore(self) -> None:
        # IncSFATD._explore, a chunk of images per call (same random walk, same updates).
        cfg = self.config
        started = time.perf_counter()
        while self.phase_step < cfg.explore_steps:
            n = min(cfg.explore_chunk, cfg.explore_steps - self.phase_step)
            frames, starts = [], []
            for _ in range(n):
                obs, _, teleported = self.env.step_model(self._random_action())
                frames.append(obs.reshape(-1))
                starts.append(teleported)
            x, is_init = torch.stack(frames), torch.tensor(starts)  # (n, I), (n,)
            self.sfa.learn(x, is_init)
            logs = self.total_steps // cfg.log_every
            for _ in range(n):
                self._tick()
            if self.total_steps // cfg.log_every > logs:  # a log interval ended in the chunk
                self._log_features("explore", self.total_steps)
        self.explore_seconds = time.perf_counter() - started
        self._finish_exploration()

    def _log_features(self, tag: str, step: int) -> None:
        super()._log_features(tag, step)  # the top's features (TensorBoard only)
        if self.model != "hierarchy":
            return
        fields, top = self.sfa.layer_features(self.env)  # once per log, for both uses
        row, self._last_fields = self.sfa.layer_record(self.env, top, self._last_fields)
        row["phase"] = tag
        self.layer_curves.append(row)
        if self.writer is None:
            return
        columns = self.sfa.stack[0].grid_shape[1]
        for j in range(fields.shape[2]):
            image = field_maps_image(fields, self.env, columns, j)
            write_image(self.writer, f"{tag}/layers/fields_feature{j + 1}_maps", image, step)
        scalars = {
            "top_pvf_first3_min": min(row["top_pvf_first3"]),
            "fields_version": row["fields_version"],
            "top_restarts": row["top_restarts"],
            "fields_drift_mean": row["fields_drift"],
            "fields_drift_max": row["fields_drift_max"],
        }
        scalars |= {f"fields_slowness_{j + 1}": v for j, v in enumerate(row["fields_slowness"])}
        for name, value in scalars.items():
            if value is not None:
                self.writer.add_scalar(f"{tag}/layers/{name}", value, step)

    def _finish_exploration(self) -> None:
        super()._finish_exploration()
        if self.model != "hierarchy":
            return
        fields, top = self.sfa.layer_features(self.env)
        columns = self.sfa.stack[0].grid_shape[1]
        plot_layers(fields, top, self.env, columns, self.out / "layers.png")
        explored = [r for r in self.layer_curves if r["phase"] == "explore"]
        write_text(self.out / "layer_curves.json", json.dumps(explored, indent=1))
        if explored:
            plot_layer_curves(explored, self.out / "layer_curves.png")

    def learner_state_bytes(self) -> int:
        module = self.sfa.stack if self.model == "hierarchy" else self.sfa.layer
        return state_bytes(module)


def run_model(
    config: HierConfig, model: str, out: Path, progress: bool, tensorboard: bool = False
) -> dict:
    """One model through the whole protocol; its IncSFA-TD outputs go to ``out/model``
    (with ``tensorboard``, its TensorBoard log in ``out/model/tensorboard``)."""
    # The results' configuration names the model's feature source.
    cfg = dataclasses.replace(config, features="incsfa" if model == "flat" else "hierarchy")
    agent = HierarchicalRoomTD(cfg, out / model, model)
    summary = agent.run(progress=progress, tensorboard=tensorboard)
    explore_rate = cfg.explore_steps / agent.explore_seconds
    return {
        "pvf_similarity": summary["lem_similarity"],
        "pvf_similarity_first3_min": min(summary["lem_similarity"]["first3"]),
        "places": {
            place: {
                "fraction_of_optimal": r["fraction_of_optimal"],
                "reward_per_step_exploit": r["reward_per_step_exploit"],
                "optimal_reward_per_step": r["optimal_reward_per_step"],
                "pvf_similarity_final": r["lem_similarity_final"],
            }
            for place, r in summary["places"].items()
        },
        "wall_time_s": summary["wall_time_s"],
        "steps_per_second_all_phases": summary["steps_per_second"],
        "explore_seconds": agent.explore_seconds,
        "explore_updates_per_second": explore_rate,
        "state_bytes": agent.learner_state_bytes(),
        # Every log of the stack's layers (exploration and reward phases); none for flat.
        "layer_curves": agent.layer_curves,
    }


def plot_comparison(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(results)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    width = 0.8 / max(len(models), 1)
    for i, model in enumerate(models):
        first3 = results[model]["pvf_similarity"]["first3"]
        axes[0].bar([k + i * width for k in range(3)], first3, width, label=model)
        places = results[model]["places"]
        fractions = [places[p]["fraction_of_optimal"] for p in places]
        axes[1].bar([k + i * width for k in range(len(places))], fractions, width, label=model)
        axes[2].bar(i, results[model]["explore_updates_per_second"], 0.6, label=model)
    centre = width * (len(models) - 1) / 2  # ticks under the middle of each group
    axes[0].set(title="PVF similarity (first 3)", ylim=(0, 1.05))
    axes[0].set_xticks([k + centre for k in range(3)], ["cc1", "cc2", "cc3"])
    axes[0].axhline(0.9, color="k", lw=0.8, ls="--")
    first_places = list(next(iter(results.values()))["places"])
    axes[1].set(title="exploitation reward / optimal", ylim=(0, 1.05))
    axes[1].set_xticks([k + centre for k in range(len(first_places))], first_places)
    axes[1].axhline(0.9, color="k", lw=0.8, ls="--")
    axes[2].set(title="exploration updates/s", xticks=range(len(models)))
    axes[2].set_xticklabels(models)
    axes[0].legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


def parse_args(argv: list[str] | None = None) -> tuple[HierConfig, argparse.Namespace]:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated subset")
    parser.add_argument("--reward", choices=(*PLACES, "both"), default="both")
    add_out_flags(parser, RUN_FILES, Path("runs/hierarchical"))
    parser.add_argument("--threads", type=flag_type(int, ge=1), default=1, help="torch CPU threads")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--no-tensorboard",
        action="store_true",
        help="no TensorBoard log (each model's in MODEL/tensorboard: the top's features and "
        "curves, the fields' feature maps, every layer's drift, versions and slowness)",
    )
    flags = (
        "seed",
        "noise",
        "scale",
        "explore_steps",
        "value_steps",
        "exploit_steps",
        "burn_in",
        "out_features",
        "whitening_dim",
        *LAYER_OVERRIDES,
        "value_learner",
        "td_lr",
        "discount",
        "skip_no_ops",
        "field_size",
        "stride",
        "field_features",
        "field_whitening",
        "top_whitening",
        "share_weights",
        "training",
        "greedy_fraction",
        "explore_chunk",
        "log_every",
    )
    add_config_flags(parser, HierConfig, only=flags)
    args = parser.parse_args(argv)
    models = tuple(m for m in args.models.split(",") if m)
    unknown = set(models) - set(MODELS)
    if unknown or not models:
        parser.error(f"--models: choose from {MODELS}, got {args.models!r}")
    args.models = models
    values = given_values(args, HierConfig)
    values["places"] = PLACES if args.reward == "both" else (args.reward,)
    args.out = out_folder(parser, args)
    return build_config(parser, HierConfig, values), args


def main(argv: list[str] | None = None) -> int:
    config, args = parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        RUN_FILES.prepare(args.out, overwrite=args.overwrite)
    except RunFolderError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    results = {}
    for model in args.models:
        results[model] = run_model(config, model, args.out, progress=not args.no_progress,
                                   tensorboard=not args.no_tensorboard)  # fmt: skip
    summary = {
        "command": "python -m experiments.room.hierarchy " + " ".join(sys.argv[1:] or argv or []),
        "config": dataclasses.asdict(config),
        "image_size": config.image_size,
        "results": results,
    }
    write_text(args.out / "results.json", json.dumps(summary, indent=2))
    plot_comparison(results, args.out / "comparison.png")
    print(f"\nroom {config.image_size}x{config.image_size}, seed {config.seed}")
    header = f"{'model':10s} {'PVF first3':>24s} {'min':>6s} "
    header += " ".join(f"{p[:12]:>12s}" for p in config.places)
    print(header + f" {'wall s':>7s} {'upd/s':>7s} {'state MB':>8s}")
    for model, r in results.items():
        first3 = "/".join(f"{c:.3f}" for c in r["pvf_similarity"]["first3"])
        rewards = " ".join(f"{r['places'][p]['fraction_of_optimal']:12.3f}" for p in config.places)
        print(
            f"{model:10s} {first3:>24s} {r['pvf_similarity_first3_min']:6.3f} {rewards} "
            f"{r['wall_time_s']:7.1f} {r['explore_updates_per_second']:7.0f} "
            f"{r['state_bytes'] / 1e6:8.2f}"
        )
    print(f"results: {args.out / 'results.json'}, figure: {args.out / 'comparison.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(run_command(f"python -m {__spec__.name}", main))
