"""The log of one online stack's pass (``python -m experiments.egocentric.hierarchy
--online --figures DIR``): its per-stage records (:mod:`~experiments.egocentric.
layer_curves`) into TensorBoard while it trains, then the records as JSON and the two
figures of :mod:`~experiments.egocentric.figures`.

A run's folder ``DIR/<layout>-<architecture>-<training>-seed<S>/`` holds
``layer_curves.json``, ``layer_curves.png``, ``layers.png`` and ``tensorboard/``, whose
tags are (``<stage>``: ``fields``, ``stage 2``, ..., ``top``, spaces as ``_``):

* ``layers/<stage>/samples``, ``layers/<stage>/version``, ``layers/<stage>/drift``:
  the record's entries of that name;
* ``layers/<stage>/pvf_readout_cc{1,2,3}``: its canonical correlations with the first 3
  position PVFs (the top's: its first 3 features);
* ``layers/<stage>/maps``: an image of the stage's first 3 features (a field's, for the
  fields) over the layout in each heading (:func:`~experiments.egocentric.figures.
  state_map_image`).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import Tensor, nn

from experiments.common.run_folder import GuardedWriter, write_text
from experiments.egocentric.figures import (
    centre_field,
    plot_layer_curves,
    plot_layer_maps,
    state_map_image,
)
from experiments.egocentric.layer_curves import layer_record, stage_names, stage_outputs
from experiments.envs.egocentric import EgoWorld
from experiments.room.tensorboard_log import write_image

__all__ = ["MAP_FEATURES", "LayerLog"]

MAP_FEATURES = 3
"""Features per stage in the maps (the figure's and TensorBoard's)."""


class LayerLog:
    """``on_record`` of :func:`~experiments.egocentric.stacks.online_features`: records
    every learning stage of the stack, writes them to TensorBoard, and with
    :meth:`finish` the JSON and the figures.

    Args:
        world: the views' world.
        pvfs: ``(n_states, >= 3)`` the position PVFs the stages are measured against.
        folder: the run's folder (created).
        title: the figures' title (layout, architecture, training, seed).
        field_features: slow features per receptive field.
        tensorboard: write the TensorBoard events too.
    """

    def __init__(self, world: EgoWorld, pvfs: Tensor, folder: Path, title: str,
                 field_features: int, tensorboard: bool = True) -> None:  # fmt: skip
        folder.mkdir(parents=True, exist_ok=True)
        self.world, self.pvfs, self.folder, self.title = world, pvfs, folder, title
        self.field_features = field_features
        self.views = world.views.reshape(world.n_states, -1)
        self.records: list[dict] = []
        self._maps: list[Tensor] | None = None
        self.stack: nn.Sequential | None = None
        self.writer = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            events = folder / "tensorboard"
            self.writer = GuardedWriter(SummaryWriter(str(events)), events)

    def __call__(self, stack: nn.Sequential, step: int) -> None:
        self.stack = stack
        outputs = stage_outputs(stack, self.views)
        row, self._maps = layer_record(stack, outputs, self.pvfs[:, :3], step, self._maps)
        self.records.append(row)
        if self.writer is None:
            return
        for stage, (y, _) in zip(row["stages"], outputs, strict=True):
            name = "layers/" + stage["stage"].replace(" ", "_")
            for key in ("samples", "version", "drift"):
                if stage[key] is not None:
                    self.writer.add_scalar(f"{name}/{key}", stage[key], step)
            for j, value in enumerate(stage["pvf_readout"] or []):
                self.writer.add_scalar(f"{name}/pvf_readout_cc{j + 1}", value, step)
            shown = (centre_field(y, self.field_features, MAP_FEATURES)
                     if stage["stage"] == "fields" else y[:, :MAP_FEATURES])  # fmt: skip
            write_image(self.writer, f"{name}/maps", state_map_image(shown, self.world), step)

    @torch.no_grad()
    def finish(self) -> list[Path]:
        """Write ``layer_curves.json`` and the two figures; returns their paths."""
        if self.writer is not None:
            self.writer.close()
        paths = [self.folder / "layer_curves.json"]
        write_text(paths[0], json.dumps(self.records, indent=1) + "\n")
        if self.stack is None:
            return paths
        outputs = [y for y, _ in stage_outputs(self.stack, self.views)]
        paths.append(self.folder / "layers.png")
        plot_layer_maps(outputs, stage_names(self.stack), self.pvfs, self.world,
                        self.field_features, paths[-1], self.title, k=MAP_FEATURES)  # fmt: skip
        paths.append(self.folder / "layer_curves.png")
        plot_layer_curves(self.records, paths[-1], self.title)
        return paths
