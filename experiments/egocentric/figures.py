"""Figures of an egocentric online stack: what each layer learned, as maps over the layout
in each heading, and how each layer trained (the records of
:mod:`experiments.egocentric.layer_curves`).

* :func:`state_map_image`: features of the (cell, heading) states as one RGB image, a
  row per feature, in it the layout once per heading (up, right, down, left); the
  TensorBoard image and the panels of :func:`plot_layer_maps`;
* :func:`plot_layer_maps`: a row per stage (a field's features, each stage's first
  features, the top's), then the position PVFs they should span;
* :func:`plot_layer_curves`: the per-stage curves over the pass.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import torch
from torch import Tensor

from experiments.common.run_folder import save_figure
from experiments.envs.egocentric import HEADINGS, EgoWorld
from experiments.room.figures import FEATURE_CMAP, WALL_COLOUR
from experiments.room.tensorboard_log import feature_map_image

__all__ = ["centre_field", "onto", "plot_layer_curves", "plot_layer_maps", "state_map_image"]

STATE_CELL_PX = 6
"""Pixels per cell of a layout in :func:`state_map_image` (TensorBoard's)."""
ROW_PX = 800
"""About the width in pixels of a row of four layouts in :func:`plot_layer_maps`."""


@cache
def _heading_cells(world: EgoWorld) -> tuple[tuple[tuple[int, int], ...], tuple[int, int]]:
    """Where every state sits in a row of four copies of the layout (one per heading,
    a wall column between them), and that row's ``(height, width)`` in cells."""
    height, width = world.layout.free.shape
    cells = world.layout.cells
    placed = tuple((cells[c][0], cells[c][1] + h * (width + 1))
                   for c, h in zip(world.state_cell.tolist(), world.state_heading.tolist(),
                                   strict=True))  # fmt: skip
    return placed, (height, 4 * width + 3)


def state_map_image(features: Tensor, world: EgoWorld, cell_px: int = STATE_CELL_PX) -> Tensor:
    """``(H, W, 3)`` uint8: each of the ``J`` columns of ``features`` (``(n_states, J)``,
    the states of ``world`` in order) as a row of four maps of the layout, the agent
    facing up, right, down and left; each feature divided by its largest absolute value,
    blue negative, white 0, red positive, walls grey
    (:func:`~experiments.room.tensorboard_log.feature_map_image`)."""
    cells, grid = _heading_cells(world)
    return feature_map_image(features, list(cells), cell_px=cell_px, columns=1, grid=grid)


def centre_field(fields: Tensor, field_features: int, k: int) -> Tensor:
    """``(n_states, <= k)``: the first ``k`` features of the field in the middle of the
    fields' order (the view's centre row) from the fields' ``(n_states, F J_f)`` outputs,
    ``field_features = J_f`` per field, field by field."""
    first = (fields.shape[1] // field_features // 2) * field_features
    return fields[:, first : first + min(k, field_features)]


def onto(features: Tensor, targets: Tensor) -> Tensor:
    """``features`` (``(n, J)``) mapped onto ``targets`` (``(n, d)``) by the least-squares
    linear map of the centred columns: what of the targets the features' span holds, in
    the targets' own frame (a feature's sign, scale and rotation are arbitrary)."""
    x = features.double() - features.double().mean(0)
    y = targets.double() - targets.double().mean(0)
    return x @ torch.linalg.lstsq(x, y).solution


def plot_layer_maps(outputs: list[Tensor], names: list[str], pvfs: Tensor, world: EgoWorld,
                    field_features: int, path: Path, title: str, k: int = 3) -> None:  # fmt: skip
    """A row per stage: the first ``k`` features of the field at the view's centre
    (``outputs[0]`` holds ``field_features`` per field, field by field), each stage's
    first ``k`` features, the top's mapped onto the PVFs (:func:`onto`), then the first
    ``k`` non-constant position PVFs (``pvfs``, ``(n_states, >= k)``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.patches import Patch

    n_fields = outputs[0].shape[1] // field_features
    rows = [(f"{names[0]}: field {n_fields // 2 + 1} of {n_fields}, its features 1-{k}",
             centre_field(outputs[0], field_features, k))]  # fmt: skip
    rows += [(f"{name}: features 1-{min(k, y.shape[1])}", y[:, :k])
             for name, y in zip(names[1:], outputs[1:], strict=True)]  # fmt: skip
    rows.append((f"top: its features mapped onto PVFs 2-{k + 1} (least squares, centred)",
                 onto(outputs[-1], pvfs[:, :k])))  # fmt: skip
    rows.append((f"truth: position PVFs 2-{k + 1} (the same in every heading)", pvfs[:, :k]))
    cell_px = max(2, ROW_PX // _heading_cells(world)[1][1])  # a row about ROW_PX wide
    images = [state_map_image(values, world, cell_px) for _, values in rows]
    heights = [im.shape[0] for im in images]
    width = max(im.shape[1] for im in images)
    inches = 1 / 100  # an image pixel's size on the page (saved at 110 dpi)
    size = (1.6 + width * inches, 1.0 + (sum(heights) + 30 * len(rows)) * inches)
    fig, axes = plt.subplots(len(rows), 1, figsize=size, squeeze=False,
                             gridspec_kw={"height_ratios": heights})  # fmt: skip
    for ax, (label, _), image in zip(axes[:, 0], rows, images, strict=True):
        extent = (0, image.shape[1], image.shape[0], 0)  # pixels, left-aligned rows
        ax.imshow(image.numpy(), interpolation="nearest", extent=extent)
        ax.set_xlim(0, width)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label, fontsize=9, loc="left")
    fig.suptitle(f"{title}\neach row of four: the layout with the agent facing "
                 f"{', '.join(HEADINGS)}; every feature scaled to its largest |value|",
                 fontsize=9)  # fmt: skip
    bar = fig.colorbar(ScalarMappable(Normalize(-1, 1), FEATURE_CMAP), ax=axes[:, 0],
                       shrink=0.5, pad=0.02, ticks=[-1, 0, 1])  # fmt: skip
    bar.ax.tick_params(labelsize=7)
    wall = Patch(facecolor=WALL_COLOUR, edgecolor="k", lw=0.5, label="wall")
    fig.legend(handles=[wall], loc="lower right", fontsize=8, frameon=False)
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def plot_layer_curves(records: list[dict], path: Path, title: str) -> None:
    """Four panels over the pass, a line per stage: what a linear read-out of its output
    holds of the first 3 PVFs (the smallest of the 3; the top's own 3 features dashed),
    how far its map moved between records (a frozen stage's 0 is not drawn), the samples
    its statistics hold (a drop is a restart) and its slowest feature's slowness (once it
    has solved)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = [r["step"] for r in records]
    names = [s["stage"] for s in records[0]["stages"]]
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), squeeze=False)

    def series(i: int, get) -> tuple[list[int], list[float]]:
        pairs = [(s, get(r["stages"][i])) for s, r in zip(steps, records, strict=True)]
        pairs = [(s, v) for s, v in pairs if v is not None]
        return [s for s, _ in pairs], [v for _, v in pairs]

    ax = axes[0, 0]
    for i, name in enumerate(names[:-1]):
        ax.plot(*series(i, lambda s: s["pvf_readout"] and min(s["pvf_readout"])),
                label=f"{name}: read-out, smallest of 3")  # fmt: skip
    for j in range(3):
        ax.plot(*series(len(names) - 1, lambda s, j=j: s["pvf_readout"] and s["pvf_readout"][j]),
                ls="--", label=f"top: feature {j + 1}")  # fmt: skip
    ax.set_ylim(0, 1.02)
    ax.set_title("canonical correlations with the first 3 PVFs", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    for i, name in enumerate(names):
        s, v = series(i, lambda s: s["drift"] if s["drift"] else None)  # 0: it did not move
        if s:
            ax.semilogy(s, v, label=name)
    ax.set_title("drift of each stage's map since the previous record (none: frozen)",
                 fontsize=9)  # fmt: skip
    ax.legend(fontsize=7)
    ax = axes[1, 0]
    for i, name in enumerate(names):
        ax.step(*series(i, lambda s: s["samples"]), where="post", label=name)
    ax.set_title("samples each stage's statistics hold (a drop: a restart)", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    for i, name in enumerate(names):
        # Zero until a stage's first solve (and after a restart): nothing solved yet.
        s, v = series(i, lambda s: s["slowness"][0] if s["slowness"][0] > 0 else None)
        if s:
            ax.semilogy(s, v, label=name)
    ax.set_title("slowness of each stage's first feature (from its first solve)", fontsize=9)
    ax.legend(fontsize=7)
    for ax in axes.flat:
        ax.set_xlabel("walk step", fontsize=8)
        ax.tick_params(labelsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
