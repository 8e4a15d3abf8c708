"""The paper's Fig. 1 panels, drawn from a run's measured results."""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor

from .analysis import pvfs
from .envs import VisualRoom
from .envs.visual_room import GRID_SIZE, INNER_ROOM

SMOOTHING = 200
"""Width (steps) of the moving average in the reward-per-step panel."""


def feature_grid(features: Tensor, env: VisualRoom) -> Tensor:
    """``(n_cells, J) -> (J, 6, 6)`` maps of feature values, NaN on walls."""
    maps = torch.full((features.shape[1], GRID_SIZE, GRID_SIZE), float("nan"))
    for i, (r, c) in enumerate(env.free_cells):
        maps[:, r, c] = features[i].float()
    return maps


def _align_signs(features: Tensor, reference: Tensor) -> Tensor:
    """Flip each feature to correlate positively with the same-index reference column."""
    signs = torch.sign((features * reference).sum(0))
    return features * torch.where(signs == 0, 1.0, signs)


def random_walk_cells(env: VisualRoom, steps: int, seed: int) -> list[int]:
    """A noise-free random walk through the model, for the trajectory embedding."""
    g = torch.Generator().manual_seed(seed)
    cell = env.cell_index((GRID_SIZE - 1, 0))
    cells = [cell]
    for a in torch.randint(4, (steps,), generator=g).tolist():
        cell = int(env.next_index_table[cell, a])
        cells.append(cell)
    return cells


def plot_features(features: Tensor, env: VisualRoom, path: Path, k: int = 5) -> None:
    """IncSFA feature responses over the grid of positions beside the first LEM PVFs."""
    import matplotlib.pyplot as plt

    _, lem = pvfs(env, k)
    k = min(k, features.shape[1])
    incsfa = _align_signs(features[:, :k].double(), lem[:, :k])
    fig, axes = plt.subplots(2, k, figsize=(2.1 * k, 4.4), squeeze=False)
    for row, (name, values) in enumerate((("IncSFA", incsfa), ("LEM", lem[:, :k]))):
        maps = feature_grid(values, env)
        for j in range(k):
            ax = axes[row, j]
            ax.imshow(maps[j].numpy(), cmap="viridis")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{name} {j + 1}", fontsize=9)
    fig.suptitle("Feature responses over the agent's positions (walls blank)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _plot_trajectory_embeddings(
    panels: list[tuple[str, Tensor]], env: VisualRoom, path: Path, seed: int, title: str
) -> None:
    """One panel per ``(name, (cells, 2 or 3) values)``: a random-walk trajectory drawn on
    the values of the cells it visits, every cell as a dot, the two landmark cells named."""
    import matplotlib.pyplot as plt

    cells = random_walk_cells(env, 600, seed)
    marks = {"UL": env.cell_index((0, 0)), "R": env.cell_index(INNER_ROOM[-1])}
    dims = panels[0][1].shape[1]
    fig = plt.figure(figsize=(9, 4.4))
    for i, (name, values) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d" if dims == 3 else None)
        ax.plot(*values[cells].T.tolist(), lw=0.6, alpha=0.7)
        ax.scatter(*values.T.tolist(), s=8, c="k")
        for label, idx in marks.items():
            ax.text(*values[idx].tolist(), label, fontsize=11, color="crimson")
        ax.set_title(name)
        ax.set_xticks([])
        ax.set_yticks([])
        if dims == 3:
            ax.set_zticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_embedding(features: Tensor, env: VisualRoom, path: Path, seed: int = 0) -> None:
    """A trajectory embedded on the first three non-constant features, IncSFA and LEM."""
    _, lem = pvfs(env, 3)
    incsfa = _align_signs(features[:, :3].double(), lem)
    title = "Embedding of a random-walk trajectory on the first three features"
    _plot_trajectory_embeddings([("IncSFA", incsfa), ("LEM", lem)], env, path, seed, title)


def plot_code_embedding(codes: Tensor, env: VisualRoom, path: Path, seed: int = 0) -> None:
    """The embedding figure for a 2-D code (the auto-encoder's bottleneck): a random-walk
    trajectory on the code beside the same trajectory on the first two LEM PVFs."""
    _, lem = pvfs(env, 2)
    panels = [("auto-encoder code", codes[:, :2].double()), ("LEM", lem)]
    title = "Embedding of a random-walk trajectory on a 2-D code"
    _plot_trajectory_embeddings(panels, env, path, seed, title)


def moving_average(values: list[float], width: int) -> Tensor:
    x = torch.tensor(values, dtype=torch.float64)
    if len(x) < width:
        return x.cumsum(0) / torch.arange(1, len(x) + 1)
    kernel = torch.ones(width, dtype=torch.float64) / width
    return torch.nn.functional.conv1d(x.view(1, 1, -1), kernel.view(1, 1, -1)).view(-1)


def plot_rewards(results: dict, places: tuple[str, ...], value_steps: int, path: Path) -> None:
    """Reward per step (moving average) through the random-walk and exploit phases."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for place in places:
        r = results[place]
        curve = moving_average(r["rewards"], SMOOTHING)
        x = torch.arange(len(curve)) + min(SMOOTHING, len(r["rewards"])) - 1
        (line,) = ax.plot(x.tolist(), curve.tolist(), label=place, lw=1.2)
        ax.axhline(r["optimal_reward_per_step"], color=line.get_color(), ls="--", lw=0.8)
    ax.axvline(value_steps, color="k", lw=0.8)
    ax.text(value_steps * 0.5, ax.get_ylim()[1] * 0.92, "random walk", ha="center")
    ax.text(value_steps * 1.5, ax.get_ylim()[1] * 0.92, "exploit", ha="left")
    ax.set_xlabel("steps after the reward appears")
    ax.set_ylabel(f"reward per step ({SMOOTHING}-step mean)")
    ax.set_title("Same features, different reward functions (dashed: optimal)", fontsize=10)
    ax.legend(loc="center right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


FIGURES = ("features.png", "embedding.png", "reward_per_step.png")
"""The figures of one IncSFA-TD run (:func:`write_figures`)."""


def write_figures(out: Path, results: dict, config) -> list[Path]:
    """All panels of one run, into ``out``; returns the paths written."""
    env = VisualRoom(None, noise=config.noise)
    features = torch.tensor(results["explore"]["features"])
    paths = [out / name for name in FIGURES]
    plot_features(features, env, paths[0])
    plot_embedding(features, env, paths[1], seed=config.seed)
    plot_rewards(results, config.places, config.value_steps, paths[2])
    return paths
