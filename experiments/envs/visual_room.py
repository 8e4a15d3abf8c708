"""The visual room of Lange & Riedmiller (2010), as used by Luciw & Schmidhuber (2012).

The agent is a 5x5 white square moving on a 6x6 lattice of 5-pixel cells inside a
30x30 grey-scale image. White wall cells form an "L" that, together with the image
borders, encloses a small 2x2 inner room with a single doorway. Every rendered
observation carries i.i.d. Gaussian pixel noise.

Default layout (``#`` wall, ``.`` free, ``D`` doorway, ``R`` inner-room reward,
``B`` bottom-center reward)::

         col 0 1 2 3 4 5
    row 0    . . . # . R
    row 1    . . . # . .
    row 2    . . . # # D
    row 3    . . . . . .
    row 4    . . . . . .
    row 5    . . B . . .

Two faces are offered:

* a fast *model* API (:meth:`VisualRoom.step_model`, :meth:`VisualRoom.render`,
  :meth:`VisualRoom.transition`, ...) working on plain tensors and Python ints, meant for
  the 40,000+ step experiment loops;
* the torchrl :class:`~torchrl.envs.EnvBase` interface (``reset`` / ``step`` /
  ``rollout``) with a one-hot action spec, as torchrl's DQN components expect.

Both share the same agent state and the same seeded :class:`torch.Generator`; the global
torch RNG is never used by the environment itself.
"""

from __future__ import annotations

import numbers
from collections import deque
from collections.abc import Iterable, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, OneHot, Unbounded
from torchrl.envs import EnvBase

__all__ = [
    "ACTION_DELTAS",
    "ACTION_NAMES",
    "CELL_PX",
    "DEFAULT_WALLS",
    "DOORWAY",
    "GRID_SIZE",
    "IMAGE_PIXELS",
    "IMAGE_SIZE",
    "INNER_ROOM",
    "N_ACTIONS",
    "REWARD_PRESETS",
    "VisualRoom",
]

Cell = tuple[int, int]

GRID_SIZE: int = 6
"""Number of cells per side of the square lattice."""
CELL_PX: int = 5
"""Side length of one cell (and of the agent) in pixels."""
IMAGE_SIZE: int = GRID_SIZE * CELL_PX
"""Side length of the observation image in pixels (30)."""
IMAGE_PIXELS: int = IMAGE_SIZE * IMAGE_SIZE
"""Pixels of a flattened observation (900): the input size of every learner of the room."""

DEFAULT_WALLS: tuple[Cell, ...] = ((0, 3), (1, 3), (2, 3), (2, 4))
"""Wall cells of the default L-shaped wall, as ``(row, col)`` with row 0 at the top."""
INNER_ROOM: tuple[Cell, ...] = ((0, 4), (0, 5), (1, 4), (1, 5))
"""The 2x2 inner room enclosed by the default wall and the image borders."""
DOORWAY: Cell = (2, 5)
"""The single free cell connecting the inner room to the rest of the default room."""

REWARD_PRESETS: dict[str, Cell] = {
    "inner-room": (0, 5),
    "bottom-center": (5, 2),
}
"""Named goal cells: the inner room's far corner and the bottom-center cell."""

N_ACTIONS: int = 4
ACTION_NAMES: tuple[str, ...] = ("up", "down", "left", "right")
"""Action ``a`` is named ``ACTION_NAMES[a]``."""
ACTION_DELTAS: tuple[Cell, ...] = ((-1, 0), (1, 0), (0, -1), (0, 1))
"""``(d_row, d_col)`` displacement of each action."""

_WALL_VALUE = 1.0
_AGENT_VALUE = 1.0


def _action_to_int(action: object) -> int:
    """Validates a scalar action and converts it to a Python int.

    Args:
        action: A Python/NumPy integer or a single-element integer tensor.

    Returns:
        The action index in ``[0, N_ACTIONS - 1]``.

    Raises:
        TypeError: If ``action`` is a bool, a float, a bool/float tensor or not an integer.
        ValueError: If a tensor action has more than one element, or the index is out of range.
    """
    if type(action) is int:  # fast path
        value = action
    elif isinstance(action, torch.Tensor):
        if action.dtype == torch.bool or action.is_floating_point() or action.is_complex():
            raise TypeError(
                f"action tensor must have an integer dtype, got {action.dtype}; "
                f"pass an index in 0..{N_ACTIONS - 1}"
            )
        if action.numel() != 1 or action.ndim > 1:
            raise ValueError(
                f"action tensor must hold a single index (shape () or (1,)), "
                f"got shape {tuple(action.shape)}"
            )
        value = int(action.reshape(()).item())
    elif isinstance(action, bool) or type(action).__name__ == "bool_":
        raise TypeError(f"action must be an integer in 0..{N_ACTIONS - 1}, got a bool")
    elif isinstance(action, numbers.Integral):
        value = int(action)
    else:
        raise TypeError(
            f"action must be an integer in 0..{N_ACTIONS - 1}, got {type(action).__name__}"
        )
    if not 0 <= value < N_ACTIONS:
        raise ValueError(f"action must be in the valid range 0..{N_ACTIONS - 1}, got {value}")
    return value


class VisualRoom(EnvBase):
    """Noisy 30x30 visual room with a 6x6 cell lattice, an inner room and teleporting reward.

    The agent occupies one free cell and is drawn as a 5x5 white square; walls are white
    cells, the background is 0. Actions ``0=up, 1=down, 2=left, 3=right`` move the agent by
    one cell; moving into a wall or off the grid leaves it in place. Every rendered
    observation gets i.i.d. ``N(0, noise**2)`` pixel noise (not clipped).

    If a goal is set, entering it yields reward 1. In the model API (:meth:`step_model`)
    the agent then teleports to a uniformly random free non-goal cell and the returned
    observation shows the teleport destination. In the torchrl API the goal-entering step
    is ``terminated`` (its ``"next"`` observation shows the agent on the goal) and the
    subsequent ``reset`` draws the uniformly random free non-goal cell, which is the same
    teleport distribution.

    Args:
        reward: ``None`` (no reward, exploration phase), a preset name (``"inner-room"`` ->
            cell (0, 5), ``"bottom-center"`` -> cell (5, 2)) or a free ``(row, col)`` cell.
        noise: Standard deviation of the additive Gaussian pixel noise (default 0.05).
        seed: Seed of the environment's private :class:`torch.Generator`. ``None`` seeds it
            non-deterministically (without touching the global RNG).
        start: Optional fixed start cell used by every reset (and at construction).
            ``None`` draws a uniformly random free cell, excluding the goal if any.
        walls: Wall cells; defaults to :data:`DEFAULT_WALLS`. The free cells must form a
            single connected component.
        scale: Resolution factor: cells (and the agent) are ``5 * scale`` pixels wide, the
            image ``30 * scale`` (e.g. ``scale=4``: 120x120). The lattice, the dynamics and
            the per-pixel noise are the same; the default 1 is the paper's 30x30 room.
        device: Device of all tensors produced by the environment.
        dtype: Floating dtype of observations and rewards.

    Raises:
        ValueError: On an unknown reward preset, a goal/start/wall outside the grid or on a
            wall, a start equal to the goal, negative noise, or a disconnected layout.
        TypeError: If ``dtype`` is not a floating dtype.
    """

    def __init__(
        self,
        reward: str | Cell | None = None,
        *,
        noise: float = 0.05,
        seed: int | None = None,
        start: Cell | None = None,
        walls: Iterable[Cell] = DEFAULT_WALLS,
        scale: int = 1,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> None:
        super().__init__(device=device, batch_size=torch.Size([]))
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        noise = float(noise)
        if not noise >= 0.0:
            raise ValueError(f"noise must be a non-negative standard deviation, got {noise}")
        self.noise: float = noise
        if isinstance(scale, bool) or not isinstance(scale, int) or scale < 1:
            raise ValueError(f"scale must be a positive int, got {scale!r}")
        self.scale: int = scale
        self.cell_px: int = CELL_PX * scale
        """Side of one cell (and of the agent) in pixels."""
        self.image_size: int = IMAGE_SIZE * scale
        """Side of the observation image in pixels."""
        self.dtype: torch.dtype = dtype
        self._tdevice = torch.device(device) if device is not None else torch.device("cpu")

        # ---- layout -------------------------------------------------------------------
        wall_set: set[Cell] = set()
        for w in walls:
            cell = (int(w[0]), int(w[1]))
            if not self._in_grid(cell):
                raise ValueError(f"wall cell {cell} is outside the {GRID_SIZE}x{GRID_SIZE} grid")
            wall_set.add(cell)
        self.walls: tuple[Cell, ...] = tuple(sorted(wall_set))
        self.free_cells: list[Cell] = [
            (r, c) for r in range(GRID_SIZE) for c in range(GRID_SIZE) if (r, c) not in wall_set
        ]
        self._index: dict[Cell, int] = {cell: i for i, cell in enumerate(self.free_cells)}
        if len(self.free_cells) < 2:
            raise ValueError("the layout needs at least two free cells")

        next_list: list[list[int]] = []
        for r, c in self.free_cells:
            row = []
            for dr, dc in ACTION_DELTAS:
                target = (r + dr, c + dc)
                row.append(self._index.get(target, self._index[(r, c)]))
            next_list.append(row)
        self._next_list = next_list
        self.next_index_table: torch.Tensor = torch.tensor(
            next_list, dtype=torch.long, device=self._tdevice
        )
        if (self._bfs(0) < 0).any():
            raise ValueError("the free cells of the layout must form one connected component")

        # ---- goal / start ---------------------------------------------------------------
        self.goal: Cell | None = self._resolve_goal(reward)
        self.goal_index: int | None = None if self.goal is None else self._index[self.goal]
        if start is not None:
            start = (int(start[0]), int(start[1]))
            self._check_free(start, "start")
            if start == self.goal:
                raise ValueError(f"start cell {start} must differ from the goal cell")
        self.start: Cell | None = start
        self._start_index: int | None = None if start is None else self._index[start]

        # ---- precomputed images ---------------------------------------------------------
        size, px = self.image_size, self.cell_px
        background = torch.zeros(size, size, dtype=dtype, device=self._tdevice)
        for r, c in self.walls:
            background[r * px : (r + 1) * px, c * px : (c + 1) * px] = _WALL_VALUE
        images = background.expand(self.n_cells, size, size).clone()
        for i, (r, c) in enumerate(self.free_cells):
            images[i, r * px : (r + 1) * px, c * px : (c + 1) * px] = _AGENT_VALUE
        self._clean_images = images

        # ---- randomness -----------------------------------------------------------------
        self._generator = torch.Generator(device=self._tdevice)
        self._seed_generator(seed)
        self._agent: int = self._draw_start()

        # ---- torchrl specs --------------------------------------------------------------
        spec_device = self._tdevice
        self.observation_spec = Composite(
            observation=Unbounded(shape=(size, size), dtype=dtype, device=spec_device),
            cell=Categorical(self.n_cells, shape=(), dtype=torch.long, device=spec_device),
            shape=(),
        )
        self.action_spec = OneHot(N_ACTIONS, device=spec_device)
        self.reward_spec = Unbounded(shape=(1,), dtype=dtype, device=spec_device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(1,), dtype=torch.bool, device=spec_device),
            terminated=Categorical(2, shape=(1,), dtype=torch.bool, device=spec_device),
            shape=(),
        )

    # ------------------------------------------------------------------------------------
    # layout helpers
    # ------------------------------------------------------------------------------------
    @staticmethod
    def _in_grid(cell: Cell) -> bool:
        return 0 <= cell[0] < GRID_SIZE and 0 <= cell[1] < GRID_SIZE

    def _check_free(self, cell: Cell, what: str) -> None:
        if not self._in_grid(cell):
            raise ValueError(f"{what} cell {cell} is outside the {GRID_SIZE}x{GRID_SIZE} grid")
        if cell not in self._index:
            raise ValueError(f"{what} cell {cell} is a wall, not a free cell")

    def _resolve_goal(self, reward: str | Cell | None) -> Cell | None:
        if reward is None:
            return None
        if isinstance(reward, str):
            if reward not in REWARD_PRESETS:
                raise ValueError(
                    f"unknown reward preset {reward!r}; expected one of "
                    f"{sorted(REWARD_PRESETS)}, a (row, col) cell or None"
                )
            goal = REWARD_PRESETS[reward]
        else:
            goal = (int(reward[0]), int(reward[1]))
        self._check_free(goal, "goal")
        return goal

    def _bfs(self, source: int) -> torch.Tensor:
        """Breadth-first hop distances from free-cell index ``source`` (-1 if unreachable)."""
        dist = [-1] * len(self.free_cells)
        dist[source] = 0
        queue = deque([source])
        while queue:
            i = queue.popleft()
            for j in self._next_list[i]:
                if dist[j] < 0:
                    dist[j] = dist[i] + 1
                    queue.append(j)
        return torch.tensor(dist, dtype=torch.long, device=self._tdevice)

    @property
    def n_cells(self) -> int:
        """Number of free cells (32 for the default layout)."""
        return len(self.free_cells)

    @property
    def clean_images(self) -> torch.Tensor:
        """Noise-free image of the agent in every free cell, shape ``(n_cells, 30, 30)``.

        The tensor is shared with the environment; do not modify it in place.
        """
        return self._clean_images

    @property
    def generator(self) -> torch.Generator:
        """The environment's private random generator (noise, starts and teleports)."""
        return self._generator

    def cell_index(self, cell: Cell) -> int:
        """Returns the index of a free cell in :attr:`free_cells` (row-major order).

        Args:
            cell: A ``(row, col)`` tuple.

        Returns:
            The free-cell index in ``[0, n_cells)``.

        Raises:
            ValueError: If ``cell`` is outside the grid or a wall.
        """
        cell = (int(cell[0]), int(cell[1]))
        self._check_free(cell, "query")
        return self._index[cell]

    def transition(self, cell: Cell, action: int) -> Cell:
        """Deterministic successor of ``cell`` under ``action``.

        Args:
            cell: A free ``(row, col)`` cell.
            action: ``0=up, 1=down, 2=left, 3=right``.

        Returns:
            The cell reached; equal to ``cell`` if the move hits a wall or a border. (No
            teleport is applied here: this is the raw movement model.)

        Raises:
            ValueError: If ``cell`` is not a free cell or ``action`` is out of range.
            TypeError: If ``action`` is not an integer.
        """
        a = _action_to_int(action)
        return self.free_cells[self._next_list[self.cell_index(cell)][a]]

    def adjacency(self) -> torch.Tensor:
        """Adjacency matrix of the free-cell graph.

        Returns:
            A symmetric 0/1 tensor of shape ``(n_cells, n_cells)`` and the env dtype with
            ``A[i, j] = 1`` iff a single move connects the distinct cells ``i`` and ``j``
            (no self-loops).
        """
        n = self.n_cells
        adj = torch.zeros(n, n, dtype=self.dtype, device=self._tdevice)
        rows = torch.arange(n, device=self._tdevice).unsqueeze(1).expand(n, N_ACTIONS)
        adj[rows.reshape(-1), self.next_index_table.reshape(-1)] = 1.0
        adj.fill_diagonal_(0.0)
        return adj

    def distances_to_goal(self) -> torch.Tensor:
        """Shortest-path (BFS) distances from every free cell to the goal.

        Returns:
            A long tensor of shape ``(n_cells,)``; the goal itself has distance 0.

        Raises:
            ValueError: If the environment has no goal (``reward=None``).
        """
        if self.goal_index is None:
            raise ValueError("distances_to_goal() needs a goal; this VisualRoom has reward=None")
        return self._bfs(self.goal_index)

    def optimal_reward_per_step(self) -> float:
        """Exact optimal long-run reward per step.

        Under a shortest-path policy each renewal cycle starts at a cell ``c`` drawn
        uniformly from the free non-goal cells and lasts ``d(c, goal)`` steps, the last of
        which earns reward 1, so the rate is ``1 / mean_{c != goal} d(c, goal)``. No policy
        can do better because every cycle takes at least ``d(c, goal)`` steps.

        Returns:
            The optimal reward rate as a Python float.

        Raises:
            ValueError: If the environment has no goal (``reward=None``).
        """
        dist = self.distances_to_goal()
        total = int(dist.sum().item())  # the goal contributes 0
        return (self.n_cells - 1) / total

    # ------------------------------------------------------------------------------------
    # rendering and randomness
    # ------------------------------------------------------------------------------------
    def _seed_generator(self, seed: int | None) -> None:
        if seed is None:
            self._generator.seed()
        else:
            self._generator.manual_seed(int(seed))

    def _randint(self, high: int) -> int:
        return int(
            torch.randint(high, (1,), generator=self._generator, device=self._tdevice).item()
        )

    def _draw_non_goal(self) -> int:
        """Uniform free cell index, excluding the goal if there is one."""
        if self.goal_index is None:
            return self._randint(self.n_cells)
        k = self._randint(self.n_cells - 1)
        return k if k < self.goal_index else k + 1

    def _draw_start(self) -> int:
        return self._start_index if self._start_index is not None else self._draw_non_goal()

    def _noisy(self, clean: torch.Tensor, noise: bool) -> torch.Tensor:
        if not noise or self.noise == 0.0:
            return clean.clone()
        eps = torch.randn(
            clean.shape, generator=self._generator, dtype=self.dtype, device=self._tdevice
        )
        return clean + self.noise * eps

    def render(self, cell: Cell, noise: bool = True) -> torch.Tensor:
        """Renders the observation of the agent standing in ``cell``.

        Args:
            cell: A free ``(row, col)`` cell.
            noise: Whether to add the Gaussian pixel noise (drawn from the env generator).

        Returns:
            A fresh ``(30, 30)`` tensor.

        Raises:
            ValueError: If ``cell`` is not a free cell.
        """
        return self._noisy(self._clean_images[self.cell_index(cell)], noise)

    def render_index(
        self, idx: torch.Tensor | int | Sequence[int], noise: bool = True
    ) -> torch.Tensor:
        """Vectorised rendering from free-cell indices.

        Args:
            idx: Integer tensor (any shape) or int / sequence of ints of free-cell indices.
            noise: Whether to add independent pixel noise to every image.

        Returns:
            A tensor of shape ``(*idx.shape, 30, 30)``.

        Raises:
            TypeError: If ``idx`` is not an integer tensor.
            ValueError: If an index is outside ``[0, n_cells)``.
        """
        idx = torch.as_tensor(idx, device=self._tdevice)
        if idx.dtype == torch.bool or idx.is_floating_point() or idx.is_complex():
            raise TypeError(f"idx must be an integer tensor, got dtype {idx.dtype}")
        if idx.numel() and (int(idx.min()) < 0 or int(idx.max()) >= self.n_cells):
            raise ValueError(f"cell indices must lie in 0..{self.n_cells - 1}")
        return self._noisy(self._clean_images[idx.long()], noise)

    # ------------------------------------------------------------------------------------
    # fast model API
    # ------------------------------------------------------------------------------------
    @property
    def agent_cell(self) -> Cell:
        """The agent's current ``(row, col)`` cell."""
        return self.free_cells[self._agent]

    @property
    def agent_index(self) -> int:
        """The agent's current free-cell index."""
        return self._agent

    def set_agent(self, cell: Cell) -> None:
        """Places the agent in ``cell``.

        Args:
            cell: A free ``(row, col)`` cell other than the goal.

        Raises:
            ValueError: If ``cell`` is not free or is the goal (the agent never rests there).
        """
        i = self.cell_index(cell)
        if i == self.goal_index:
            raise ValueError(f"cannot place the agent on the goal cell {self.goal}")
        self._agent = i

    def reset_model(self) -> torch.Tensor:
        """Model-API reset: re-draws the start cell (or uses ``start``) and renders it.

        Returns:
            The noisy ``(30, 30)`` observation of the new position.
        """
        self._agent = self._draw_start()
        return self._noisy(self._clean_images[self._agent], True)

    def step_model(self, action: int) -> tuple[torch.Tensor, float, bool]:
        """Fast step without tensordicts.

        Moves the agent; if it enters the goal it earns 1.0 and teleports to a uniformly
        random free non-goal cell. Then renders the noisy observation of the agent's new
        position (the teleport destination after a teleport).

        Args:
            action: ``0=up, 1=down, 2=left, 3=right`` (Python/NumPy int or 0-d int tensor).

        Returns:
            ``(obs, reward, teleported)``: a fresh ``(30, 30)`` tensor, the reward (1.0 on
            the goal-entering step, else 0.0) and whether the agent teleported.

        Raises:
            TypeError: If ``action`` is a bool, a float or a non-integer.
            ValueError: If ``action`` is outside ``0..3`` or a tensor with several elements.
        """
        a = action if type(action) is int and 0 <= action < N_ACTIONS else _action_to_int(action)
        nxt = self._next_list[self._agent][a]
        if nxt == self.goal_index:
            reward, teleported = 1.0, True
            nxt = self._draw_non_goal()
        else:
            reward, teleported = 0.0, False
        self._agent = nxt
        return self._noisy(self._clean_images[nxt], True), reward, teleported

    # ------------------------------------------------------------------------------------
    # torchrl API
    # ------------------------------------------------------------------------------------
    def _action_from_tensordict(self, tensordict: TensorDictBase) -> int:
        action = tensordict.get("action")
        if not isinstance(action, torch.Tensor):
            return _action_to_int(action)
        if action.ndim == 1 and action.shape[0] == N_ACTIONS:
            if action.is_floating_point() or action.is_complex():
                raise TypeError(
                    f"one-hot action must have a bool or integer dtype, got {action.dtype}"
                )
            hot = action.to(torch.long)
            if bool(((hot != 0) & (hot != 1)).any()) or int(hot.sum()) != 1:
                raise ValueError(
                    f"one-hot action must contain exactly one 1 among {N_ACTIONS} entries, "
                    f"got {action.tolist()}"
                )
            return int(hot.argmax())
        if action.ndim <= 1 and action.numel() == 1:
            return _action_to_int(action)
        raise ValueError(
            f"action must be one-hot of shape ({N_ACTIONS},) or an index of shape () or (1,), "
            f"got shape {tuple(action.shape)}"
        )

    def _make_td(self, index: int, reward: float | None, terminated: bool) -> TensorDict:
        dev = self._tdevice
        flag = torch.tensor([terminated], dtype=torch.bool, device=dev)
        data = {
            "observation": self._noisy(self._clean_images[index], True),
            "cell": torch.tensor(index, dtype=torch.long, device=dev),
            "done": flag,
            "terminated": flag.clone(),
        }
        if reward is not None:
            data["reward"] = torch.tensor([reward], dtype=self.dtype, device=dev)
        return TensorDict(data, batch_size=torch.Size([]), device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDict:
        self._agent = self._draw_start()
        return self._make_td(self._agent, None, False)

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        a = self._action_from_tensordict(tensordict)
        nxt = self._next_list[self._agent][a]
        self._agent = nxt
        hit = nxt == self.goal_index
        return self._make_td(nxt, 1.0 if hit else 0.0, hit)

    def _set_seed(self, seed: int | None) -> None:
        self._seed_generator(seed)
