"""What the room experiments write to TensorBoard: the tags, the feature-map image and
the hparams record.

Every tag is ``<phase>/<group>/<name>``: ``<phase>`` is ``explore`` or a reward place
(``inner-room``, ``bottom-center``), ``<group>`` what is measured (``features``,
``whitening``, ``pvf_similarity``, ``reward``, ``value``, ``speed``, ``final``, ...).
:data:`TAGS` lists them per experiment; docs/experiment.md shows the same tables
(``python -m experiments.room.tensorboard_log`` prints them, and a test checks that the page
holds them and that a run writes exactly these tags).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from functools import cache

import torch
from torch import Tensor

from experiments.envs.visual_room import GRID_SIZE

CELL_PX = 20
"""Pixels per room cell in the feature-map image: a 6x6 map is a 120-pixel tile."""
COLUMNS = 4
"""Tiles per row of the feature-map image (feature 1 top left, row by row)."""
GAP_PX = 4
"""Black gap between the tiles."""
WALL_RGB = (128, 128, 128)
"""Colour of the wall cells (mid grey: no feature value there)."""
HISTOGRAM_BINS = 64
"""Equal-width bins of the histograms (:func:`write_histogram`)."""
COLOUR_MAP = "RdBu_r"
"""Diverging colour map of the feature values: blue negative, white 0, red positive."""


@dataclass(frozen=True)
class Tag:
    """One row of the tag table: ``pattern`` with ``<phase>`` (explore or a place),
    ``<place>`` (a reward place), ``<i>`` (feature 1..J) and ``{a,b}`` (each of a, b)."""

    pattern: str
    kind: str
    meaning: str


_SPAN = "1 minus the smallest canonical correlation between the features over the 32 cells"
TAGS: dict[str, tuple[Tag, ...]] = {
    "incsfa_td": (
        Tag("<phase>/whitening/subspace_change", "scalar",
            "mean squared sine of the principal angles between the whitening's subspace "
            "now and one log interval ago (0: it did not move; IncSFA only)"),
        Tag("<phase>/features/span_change", "scalar",
            f"{_SPAN} now and one interval ago (0: the span of the features did not move)"),
        Tag("<phase>/features/weight_change", "scalar",
            "relative change of the feature map `weight` since the last interval"),
        Tag("<phase>/features/slowness_<i>", "scalar",
            "the layer's slowness estimate of feature i (IncSFA only)"),
        Tag("<phase>/features/maps", "image",
            "the features over the room, one tile per feature (1 top left, row by row), "
            "each scaled to its largest absolute value over the free cells: blue "
            "negative, white 0, red positive; walls grey"),
        Tag("<phase>/features/weight", "histogram",
            "the entries of the `(J, 900)` feature map `weight` (not for `--features pvf`)"),
        Tag("<phase>/pvf_similarity/first3_cc{1,2,3}", "scalar",
            "canonical correlations of the first 3 features with the first 3 true PVFs "
            "(needs the true model: a check the experiment can afford, a learner in the "
            "wild cannot)"),
        Tag("<phase>/pvf_similarity/first5_min", "scalar",
            "the smallest of the 5 canonical correlations with the first 5 PVFs (J >= 5)"),
        Tag("<phase>/speed/steps_per_second", "scalar",
            "learning steps per second of wall time over the last interval, logging "
            "included"),
        Tag("<place>/reward/per_step", "scalar", "mean reward per step over the last interval"),
        Tag("<place>/value/td_error_abs", "scalar",
            "mean absolute TD error over the last interval"),
        Tag("<place>/value/theta", "histogram", "the value coefficients theta"),
        Tag("explore/embedding/trajectory", "embedding",
            "a 600-step random walk on the first three features after exploration "
            "(projector tab; labels: the cells)"),
        Tag("explore/final/pvf_similarity_first{3,5}_min", "scalar, hparams metric",
            "the smallest canonical correlation with the first 3 (5) PVFs after exploration"),
        Tag("<place>/final/fraction_of_optimal", "scalar, hparams metric",
            "exploitation reward per step after the burn-in, as a fraction of the optimum"),
        Tag("<place>/final/pvf_similarity_first3_min", "scalar, hparams metric",
            "the smallest canonical correlation with the first 3 PVFs at the place's end"),
    ),
    "ae_nfq": (
        Tag("explore/autoencoder/loss", "scalar",
            "reconstruction loss of every 10th training step (step: training step)"),
        Tag("<place>/nfq/loss", "scalar",
            "NFQ's Q-error per iteration (step: 100 x fit + iteration)"),
        Tag("<place>/reward/per_step", "scalar", "mean reward per step over the last interval"),
    ),
    "torchrl_td": (
        Tag("explore/features/slowness_<i>", "scalar",
            "the layer's slowness estimate of feature i, every 1,000 frames"),
        Tag("explore/pvf_similarity/first{3,5}_min", "scalar",
            "the smallest canonical correlation with the first 3 (5) PVFs after exploration"),
        Tag("<place>/reward/per_step", "scalar", "mean reward per frame over the last 500"),
        Tag("<place>/value/loss", "scalar", "the value head's TD(0) loss of the last update"),
    ),
}  # fmt: skip
"""The tags each experiment writes (docs/experiment.md, "TensorBoard")."""


def tags_table(experiment: str) -> str:
    """The markdown table of ``experiment``'s tags, as docs/experiment.md shows it.

    Raises:
        KeyError: for an experiment that is not in :data:`TAGS`.
    """
    lines = ["| tag | kind | meaning |", "| --- | --- | --- |"]
    lines += [f"| `{t.pattern}` | {t.kind} | {t.meaning} |" for t in TAGS[experiment]]
    return "\n".join(lines)


def expand(pattern: str, *, places: tuple[str, ...], n_features: int) -> list[str]:
    """The concrete tags of a pattern, for a run over ``places`` with ``n_features`` J.

    Args:
        pattern: a :class:`Tag` pattern.
        places: the run's reward places.
        n_features: the run's number of features J (``<i>`` runs over 1..J).

    Returns:
        Every tag the pattern stands for, in order.
    """
    tags = [pattern]
    for name, values in (
        ("<phase>", ("explore", *places)),
        ("<place>", places),
        ("<i>", [str(i) for i in range(1, n_features + 1)]),
    ):
        tags = [t.replace(name, v) for t in tags for v in (values if name in t else [name])]
    out = []
    for tag in tags:
        match = re.search(r"\{([^}]*)\}", tag)
        if match is None:
            out.append(tag)
            continue
        for value in match.group(1).split(","):
            out.append(tag[: match.start()] + value + tag[match.end() :])
    return out


@cache
def _colour_table() -> Tensor:
    """``(256, 3)`` uint8 RGB of :data:`COLOUR_MAP`, from -1 (row 0) to +1 (row 255)."""
    import matplotlib
    import numpy as np

    rgba = matplotlib.colormaps[COLOUR_MAP](np.linspace(0.0, 1.0, 256))
    return torch.from_numpy((rgba[:, :3] * 255).round()).to(torch.uint8)


def feature_map_image(
    features: Tensor,
    free_cells: list[tuple[int, int]],
    *,
    cell_px: int = CELL_PX,
    columns: int = COLUMNS,
    grid: tuple[int, int] = (GRID_SIZE, GRID_SIZE),
) -> Tensor:
    """The features over the room (or any grid of cells) as one RGB image: a tile per
    feature.

    Each feature is divided by its largest absolute value over the free cells (a
    feature's sign and scale are arbitrary), then coloured by :data:`COLOUR_MAP`
    symmetrically around 0; walls are :data:`WALL_RGB`. Non-finite values count as 0.

    Args:
        features: ``(n_cells, J)`` feature values of the free cells.
        free_cells: the ``(row, col)`` of each of the ``n_cells`` free cells.
        cell_px: pixels per cell.
        columns: tiles per row (at most J are used).
        grid: ``(height, width)`` in cells of a tile (the room's 6 x 6 by default; a
            grid layout's for the egocentric study).

    Returns:
        ``(H, W, 3)`` uint8 image (``add_image(..., dataformats="HWC")``).

    Raises:
        ValueError: if ``features`` is not ``(len(free_cells), J)``, or ``cell_px`` or
            ``columns`` is below 1, or a free cell lies outside ``grid``.

    Examples:
        Two features on two free cells, (0, 0) and (0, 1): two 120-pixel tiles.

        >>> import torch
        >>> image = feature_map_image(torch.tensor([[1.0, -2.0], [0.5, 2.0]]), [(0, 0), (0, 1)])
        >>> tuple(image.shape)
        (120, 244, 3)
        >>> image[0, 0].tolist(), image[0, 20].tolist()  # feature 1: its maximum, half of it
        ([103, 0, 31], [229, 131, 104])
        >>> image[0, 124].tolist(), image[-1, -1].tolist()  # feature 2's minimum; a wall
        ([5, 48, 97], [128, 128, 128])
    """
    if features.dim() != 2 or features.shape[0] != len(free_cells):
        raise ValueError(
            f"features must be (n_cells, J) = ({len(free_cells)}, J), got {tuple(features.shape)}"
        )
    if cell_px < 1 or columns < 1:
        raise ValueError(f"cell_px and columns must be >= 1, got {cell_px} and {columns}")
    outside = [(r, c) for r, c in free_cells if not (0 <= r < grid[0] and 0 <= c < grid[1])]
    if outside:
        raise ValueError(f"free cells {outside[:3]} lie outside the {grid[0]} x {grid[1]} grid")
    n_features = features.shape[1]
    values = torch.nan_to_num(features.double().T, nan=0.0, posinf=0.0, neginf=0.0)  # (J, n)
    scale = values.abs().amax(1, keepdim=True)
    normed = torch.where(scale > 0, values / scale.clamp_min(1e-300), 0.0)  # in [-1, 1]
    index = ((normed + 1) * 127.5).round().long().clamp(0, 255)  # (J, n) rows of the map
    fixed = torch.tensor([(0, 0, 0), WALL_RGB], dtype=torch.uint8)  # gap, wall
    table = torch.cat([fixed, _colour_table()[index.reshape(-1)]])  # (2 + J n, 3)
    cells = tuple(map(tuple, free_cells))
    layout = _pixel_layout(cells, n_features, cell_px, columns, tuple(grid))
    # index_select: a quarter of the time of table[layout] (0.6 ms for 12 features)
    return table.index_select(0, layout.reshape(-1)).reshape(*layout.shape, 3)


@cache
def _pixel_layout(
    free_cells: tuple[tuple[int, int], ...],
    n_features: int,
    cell_px: int,
    columns: int,
    grid: tuple[int, int],
) -> Tensor:
    """``(H, W)`` row of :func:`feature_map_image`'s colour table per pixel: 0 the gaps,
    1 the walls, ``2 + j n_cells + i`` feature j at free cell i (made once per layout)."""
    cell = torch.ones(*grid, dtype=torch.long)  # walls
    for i, (r, c) in enumerate(free_cells):
        cell[r, c] = 2 + i
    cell = cell.repeat_interleave(cell_px, 0).repeat_interleave(cell_px, 1)  # (T_h, T_w)
    tile_h, tile_w = grid[0] * cell_px, grid[1] * cell_px
    columns = min(columns, n_features)
    n_rows = -(-n_features // columns)
    layout = torch.zeros(
        n_rows * (tile_h + GAP_PX) - GAP_PX, columns * (tile_w + GAP_PX) - GAP_PX, dtype=torch.long
    )
    for j in range(n_features):
        r, c = divmod(j, columns)
        top, left = r * (tile_h + GAP_PX), c * (tile_w + GAP_PX)
        offset = torch.where(cell >= 2, j * len(free_cells), 0)
        layout[top : top + tile_h, left : left + tile_w] = cell + offset
    return layout


def write_image(writer, tag: str, image: Tensor, step: int) -> None:
    """``image`` (``(H, W, 3)`` uint8) into ``writer`` as a PNG: what
    ``SummaryWriter.add_image`` writes, without its resampling (a no-op at scale 1, but
    it costs as much as the encoding) and with a fast compression level (flat tiles
    compress well at any level): 3 ms instead of 8 ms a call for the 12 feature maps."""
    import io

    from PIL import Image
    from tensorboard.compat.proto.summary_pb2 import Summary

    buffer = io.BytesIO()
    Image.fromarray(image.numpy()).save(buffer, format="PNG", compress_level=1)
    height, width, channels = image.shape
    png = Summary.Image(
        height=height, width=width, colorspace=channels, encoded_image_string=buffer.getvalue()
    )
    writer.file_writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=png)]), step)


def write_histogram(writer, tag: str, values: Tensor, step: int) -> None:
    """A histogram of ``values`` in :data:`HISTOGRAM_BINS` equal bins, counted by
    ``torch.histogram``: ``SummaryWriter.add_histogram`` (numpy, ~1,500 bins by default)
    takes 6-9 ms a call on the ``(12, 900)`` feature weight, this well under 1 ms.
    Non-finite values are left out (and a histogram of none is not written)."""
    flat = values.detach().double().flatten()
    flat = flat[flat.isfinite()]
    if flat.numel() == 0:
        return
    counts, edges = torch.histogram(flat, bins=HISTOGRAM_BINS)
    writer.add_histogram_raw(
        tag,
        min=float(flat.min()),
        max=float(flat.max()),
        num=flat.numel(),
        sum=float(flat.sum()),
        sum_squares=float(flat.square().sum()),
        bucket_limits=edges[1:].tolist(),
        bucket_counts=counts.tolist(),
        global_step=step,
    )


def hparam_value(value) -> bool | int | float | str:
    """A config value as the hparams plugin takes it: numbers, strings and booleans as
    they are, ``None`` as ``"unset"``, sequences joined by commas."""
    if value is None:
        return "unset"
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    if isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def write_hparams(writer, config: dict, metrics: dict[str, tuple[float, int]]) -> None:
    """One hparams record into ``writer``'s own event file (the run's folder, not a
    sub-run as ``SummaryWriter.add_hparams`` makes): the run's ``config`` and its final
    ``metrics`` (tag -> (value, step)), each metric also written as a scalar.

    Args:
        writer: a ``torch.utils.tensorboard.SummaryWriter``.
        config: field -> value (:func:`hparam_value` converts each).
        metrics: metric tag -> (value, global step).
    """
    from torch.utils.tensorboard.summary import hparams

    values = {name: hparam_value(v) for name, v in config.items()}
    for summary in hparams(values, {tag: value for tag, (value, _) in metrics.items()}):
        writer.file_writer.add_summary(summary)
    for tag, (value, step) in metrics.items():
        writer.add_scalar(tag, value, step)
