"""The room's TD agent on egocentric views: LSTD on slow features of the (cell, heading)
states, a reward at one goal cell, a one-step look-ahead through the model.

The views are a function of the state, and the features are learned from the
exploration walk and then fixed, so a feature source is a table ``(n_states, J)``:

* ``stack``: the library's layers (:func:`~experiments.egocentric.stacks.build_stack`)
  trained layer by layer in one pass over the walk, every layer at its defaults but for
  its sizes (``training='layer-by-layer'`` of
  :func:`~experiments.egocentric.stacks.online_features`);
* ``all-at-once``: the same layers trained all at once in the same pass;
* ``batch-hierarchy``: the same architecture, every stage exact batch SFA;
* ``onehot-sfa``: exact batch SFA on the one-hot (cell, heading) code (what slow
  features of a perfect code give: the ceiling of the others);
* ``onehot``: the one-hot code itself, a tabular value (the ceiling of the protocol).

The stacks keep the library's float32 statistics (``--upper-dtype float64`` for float64
above the fields). The value uses all ``J`` features, not only the first 3 of the other
pages, and the top stage's input (a quadratic expansion of exact slow features) has
directions down to 1e-9 of its largest variance: until the slow solve's rank
tolerance was set by the samples' rounding
(:func:`torch_incsfa.linalg.sample_rank_tolerance`), float32 layers dropped them, the
stack's features 13-24 missed the batch hierarchy's and the agent got 0.375 and 0.439
of the optimal on GridMaze-7's seeds 6 and 9 (0.946 and 0.915 since, as with float64).

The architecture's top stage gives ``J`` features (``--out-features``, 24 by default:
the room's 12 are too few here, as the value depends on the heading and the
(cell, heading) chain's heading-dependent functions come after its position ones;
on GridMaze-7 12 batch slow features of the one-hot code gave 0.33-0.76 of the optimal
on seeds 0-2, 24 gave 0.89-0.97).
The protocol is the room's (:class:`~experiments.room.protocol.RoomProtocol` at its
defaults: 3,000 value steps of the random policy once the reward appears, 5,000
exploitation steps, the first 1,000 left out of the reward per step, a random action
with probability 0.05, discount 0.99): entering the goal cell (any heading) pays 1 and
teleports the agent to a uniformly drawn state outside the goal cell; LSTD learns the
value of the features and a constant from every transition (the teleport does not
bootstrap); the greedy action scores each action's next state by 1 at the goal and by
the discounted value elsewhere, leaving out a forward move into a wall (the room's
``skip_no_ops``). The optimal reward per step is ``1 / mean_s d(s, goal)`` over the
states outside the goal cell, ``d`` the fewest actions to the goal cell
(:func:`optimal_reward_per_step`); the default goal is the layout's hardest cell, the
one whose optimal reward per step is lowest.

    python -m experiments.egocentric.td --layouts GridMaze-7,GridRoom-4 --steps 60000 --seeds 0 1 2
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time

import torch
from torch import Tensor

from experiments.agents.value_learners import LSTD
from experiments.common.run_folder import run_command
from experiments.egocentric.measures import (
    N_TARGETS,
    parse_view_args,
    position_pvfs,
    slow_features,
    view_parser,
)
from experiments.egocentric.stacks import (
    ARCHITECTURES,
    TRAININGS,
    UPPER_DTYPES,
    Architecture,
    hierarchy_features,
    online_features,
)
from experiments.envs.egocentric import ACTIONS, EgoWorld, ego_random_walk
from experiments.room.protocol import LayerSize, RoomProtocol
from torch_incsfa.reference import subspace_similarity

__all__ = [
    "FEATURES",
    "distances_to_goal",
    "greedy_reward_per_step",
    "hardest_goal",
    "learn_features",
    "optimal_reward_per_step",
    "random_policy_value",
    "run_td",
    "value_fits",
]

FEATURES = ("stack", "all-at-once", "batch-hierarchy", "onehot-sfa", "onehot")
"""The feature sources (see the module docstring)."""
OUT_FEATURES = 2 * LayerSize.out_features
"""The value basis' size: 24 slow features (and a constant), twice the room's (see the
module docstring)."""
UPPER_DTYPE = "float32"
"""The statistics of the online stacks' stages above the fields: the library's (module
docstring)."""
_TD_SEED_OFFSET = 1_000_003  # the TD phases' randomness, apart from the walk's


def distances_to_goal(world: EgoWorld, goal_cell: int) -> Tensor:
    """``(n_states,)`` long: the fewest actions from each state to a state in
    ``goal_cell`` (0 there), by value iteration of the shortest path over
    :attr:`~experiments.envs.egocentric.EgoWorld.next_state`.

    Raises:
        ValueError: ``goal_cell`` not a free cell, or a state that cannot reach it.
    """
    if not 0 <= goal_cell < world.layout.n_cells:
        raise ValueError(f"goal_cell must be a free cell in [0, {world.layout.n_cells}), "
                         f"got {goal_cell}")  # fmt: skip
    unreachable = world.n_states + 1
    d = torch.full((world.n_states,), unreachable, dtype=torch.long)
    at_goal = world.state_cell == goal_cell
    d[at_goal] = 0
    for _ in range(world.n_states):  # a shortest path visits each state at most once
        step = (1 + d[world.next_state].min(1).values).clamp(max=unreachable)
        new = torch.where(at_goal, d, torch.minimum(d, step))
        if torch.equal(new, d):
            break
        d = new
    if bool((d == unreachable).any()):
        raise ValueError(f"some states cannot reach goal cell {goal_cell}")
    return d


def optimal_reward_per_step(world: EgoWorld, goal_cell: int) -> float:
    """The exact optimal long-run reward per step: each cycle starts in a state drawn
    uniformly outside the goal cell and takes at least ``d(s, goal)`` steps, the last
    paying 1, so no policy beats ``1 / mean d`` and a shortest-path policy reaches it."""
    d = distances_to_goal(world, goal_cell)
    outside = world.state_cell != goal_cell
    return float(outside.sum()) / float(d[outside].sum())


def hardest_goal(world: EgoWorld) -> int:
    """The free cell whose optimal reward per step is lowest (the first of ties)."""
    rates = [optimal_reward_per_step(world, c) for c in range(world.layout.n_cells)]
    return min(range(len(rates)), key=rates.__getitem__)


def learn_features(source: str, world: EgoWorld, states: Tensor, is_init: Tensor,
                   arch: Architecture, out_features: int,
                   upper_dtype: str = UPPER_DTYPE, seed: int = 0) -> Tensor:  # fmt: skip
    """The feature table ``(n_states, out_features)`` float64 of ``source`` (one of
    :data:`FEATURES`) learned from the walk ``states``; ``arch``'s top stage is resized
    to ``out_features`` (``onehot`` has ``n_states`` columns whatever it is); the online
    stacks' stages above the fields keep ``upper_dtype`` statistics (a key of
    :data:`~experiments.egocentric.stacks.UPPER_DTYPES`) and start from ``seed``
    (:func:`~experiments.egocentric.stacks.online_features`)."""
    if source not in FEATURES:
        raise ValueError(f"source must be one of {', '.join(FEATURES)}, got {source!r}")
    if source in ("onehot", "onehot-sfa"):
        eye = torch.eye(world.n_states, dtype=torch.float64)
        if source == "onehot":
            return eye
        return slow_features(eye, states, is_init, world.n_states - 1, out_features)
    top_whitening = arch.stages[-1][1]
    arch = dataclasses.replace(arch, stages=(*arch.stages[:-1], (out_features, top_whitening)))
    if source == "batch-hierarchy":
        return hierarchy_features(world, states, is_init, arch)[0]
    training = TRAININGS[1] if source == "stack" else TRAININGS[0]
    return online_features(world, states, is_init, arch, training=training,
                           dtype=UPPER_DTYPES[upper_dtype], seed=seed)[0]  # fmt: skip


def _greedy(state: int, nxt: Tensor, goal_next: Tensor, values_next: Tensor,
            discount: float) -> int:  # fmt: skip
    """The look-ahead's action: 1 for a move into the goal, the discounted value of the
    next state otherwise; a forward move into a wall (``nxt == state``) left out."""
    scores = torch.where(goal_next, torch.ones_like(values_next), discount * values_next)
    return int(torch.argmax(scores.masked_fill(nxt == state, -torch.inf)))


def random_policy_value(world: EgoWorld, goal_cell: int, discount: float) -> Tensor:
    """``(n_states,)`` float64: the exact value of the uniform random policy under the
    protocol's reward (1 for the step into the goal cell, which ends the episode)."""
    at_goal = world.state_cell == goal_cell
    n = world.n_states
    into_goal = at_goal[world.next_state].double()  # (n, 3)
    p = torch.zeros(n, n, dtype=torch.float64)
    rows = torch.arange(n).repeat_interleave(len(ACTIONS))
    p.index_put_((rows, world.next_state.reshape(-1)),
                 (1 - into_goal).reshape(-1) / len(ACTIONS), accumulate=True)  # fmt: skip
    reward = into_goal.mean(1)
    return torch.linalg.solve(torch.eye(n, dtype=torch.float64) - discount * p, reward)


def greedy_reward_per_step(world: EgoWorld, goal_cell: int, values: Tensor,
                           protocol: RoomProtocol | None = None) -> float:  # fmt: skip
    """The exact long-run reward per step of the exploiting agent of :func:`run_td` on
    the fixed value table ``values`` ``(n_states,)``: the look-ahead's action with
    probability ``1 - epsilon``, a random one otherwise, the teleport out of the goal;
    from the stationary distribution of that chain."""
    p_ = protocol or RoomProtocol()
    at_goal = world.state_cell == goal_cell
    n = world.n_states
    outside = (~at_goal).double()
    restart = outside / outside.sum()
    chain = torch.zeros(n, n, dtype=torch.float64)
    pays = torch.zeros(n, dtype=torch.float64)
    for s in range(n):
        nxt = world.next_state[s]
        choice = torch.full((len(ACTIONS),), p_.epsilon / len(ACTIONS), dtype=torch.float64)
        choice[_greedy(s, nxt, at_goal[nxt], values[nxt], p_.discount)] += 1 - p_.epsilon
        for a, t in enumerate(nxt.tolist()):
            if at_goal[t] or at_goal[s]:  # into the goal (or never there): the teleport
                chain[s] += choice[a] * restart
                pays[s] += choice[a] * float(at_goal[t] and not at_goal[s])
            else:
                chain[s, t] += choice[a]
    # The stationary distribution: pi (chain - I) = 0 with sum(pi) = 1, least squares.
    system = torch.cat([(chain - torch.eye(n, dtype=torch.float64)).T,
                        torch.ones(1, n, dtype=torch.float64)])  # fmt: skip
    target = torch.cat([torch.zeros(n, dtype=torch.float64), torch.ones(1, dtype=torch.float64)])
    stationary = torch.linalg.lstsq(system, target.unsqueeze(1)).solution.squeeze(1)
    return float(stationary @ pays)


def _draw_outside(world: EgoWorld, goal_cell: int, rng: torch.Generator) -> int:
    outside = torch.nonzero(world.state_cell != goal_cell).squeeze(1)
    return int(outside[torch.randint(len(outside), (1,), generator=rng)])


def run_td(world: EgoWorld, features: Tensor, goal_cell: int, seed: int,
           protocol: RoomProtocol | None = None) -> dict:  # fmt: skip
    """The value and exploitation phases on the feature table ``features``
    ``(n_states, J)``: the reward per step after the burn-in, the optimal one and their
    ratio, the goal hits per phase, as a JSON-able dict."""
    p = protocol or RoomProtocol()
    if features.shape[0] != world.n_states or features.dim() != 2:
        raise ValueError(f"features must be (n_states={world.n_states}, J), "
                         f"got {tuple(features.shape)}")  # fmt: skip
    if not bool(torch.isfinite(features).all()):
        raise ValueError("features must be finite")
    rng = torch.Generator().manual_seed(seed + _TD_SEED_OFFSET)
    basis = torch.cat([features.double(), features.new_ones(world.n_states, 1).double()], 1)
    learner = LSTD(basis.shape[1], discount=p.discount)
    at_goal = world.state_cell == goal_cell
    state = _draw_outside(world, goal_cell, rng)
    rewards: list[float] = []
    for t in range(p.value_steps + p.exploit_steps):
        greedy = t >= p.value_steps and float(torch.rand((), generator=rng)) >= p.epsilon
        if greedy:
            nxt = world.next_state[state]
            action = _greedy(state, nxt, at_goal[nxt], learner.value(basis[nxt]), p.discount)
        else:
            action = int(torch.randint(len(ACTIONS), (1,), generator=rng))
        nxt_state = int(world.next_state[state, action])
        reward = float(at_goal[nxt_state])
        if reward:  # the goal pays and teleports; the next transition starts there
            nxt_state = _draw_outside(world, goal_cell, rng)
        learner.update(basis[state], reward, basis[nxt_state], bool(reward))
        rewards.append(reward)
        state = nxt_state
    settled = rewards[p.value_steps + p.burn_in :]
    optimal = optimal_reward_per_step(world, goal_cell)
    rate = sum(settled) / max(len(settled), 1)
    exploit = rewards[p.value_steps :]
    return {"goal_cell": goal_cell, "reward_per_step_exploit": round(rate, 5),
            "optimal_reward_per_step": round(optimal, 5),
            "fraction_of_optimal": round(rate / optimal, 4),
            "goal_hits_value_phase": int(sum(rewards[: p.value_steps])),
            "goal_hits_per_1000_exploit": [int(sum(exploit[i : i + 1000]))
                                           for i in range(0, len(exploit), 1000)]}  # fmt: skip


def value_fits(world: EgoWorld, goal_cell: int, states: Tensor, is_init: Tensor,
               dims: list[int], protocol: RoomProtocol | None = None) -> dict:  # fmt: skip
    """What a linear value on slow features can do for the look-ahead agent, with no
    learning error: the exact reward per step (a fraction of the optimal) of the agent
    of :func:`greedy_reward_per_step` on the random policy's exact value
    (:func:`random_policy_value`, which LSTD estimates in the value phase), and on its
    least-squares fit over the states by ``J`` batch slow features of the one-hot code
    and a constant, for every ``J`` of ``dims`` (below ``n_states``)."""
    p = protocol or RoomProtocol()
    value = random_policy_value(world, goal_cell, p.discount)
    optimal = optimal_reward_per_step(world, goal_cell)
    eye = torch.eye(world.n_states, dtype=torch.float64)
    found = {"exact": round(greedy_reward_per_step(world, goal_cell, value, p) / optimal, 3)}
    for j in (d for d in dims if d < world.n_states):
        basis = slow_features(eye, states, is_init, world.n_states - 1, j)
        basis = torch.cat([basis, torch.ones(world.n_states, 1, dtype=torch.float64)], 1)
        fit = basis @ torch.linalg.lstsq(basis, value.unsqueeze(1)).solution.squeeze(1)
        found[str(j)] = round(greedy_reward_per_step(world, goal_cell, fit, p) / optimal, 3)
    return found


def _row(world: EgoWorld, layout: str, source: str, seed: int, steps: int, arch: Architecture,
         out_features: int, goal_cell: int, upper_dtype: str) -> dict:  # fmt: skip
    states, is_init = ego_random_walk(world, steps, generator=torch.Generator().manual_seed(seed))
    start = time.perf_counter()
    features = learn_features(source, world, states, is_init, arch, out_features, upper_dtype,
                              seed)  # fmt: skip
    seconds = time.perf_counter() - start
    pvfs = position_pvfs(world, N_TARGETS + 1)[:, 1:]
    similarity = subspace_similarity(features[:, :N_TARGETS], pvfs)
    return {"layout": layout, "features": source, "seed": seed, "steps": steps,
            "architecture": arch.name, "out_features": out_features,
            "upper_dtype": upper_dtype,
            "pvf_first_3": [round(float(v), 4) for v in similarity],
            "feature_seconds": round(seconds, 1),
            **run_td(world, features, goal_cell, seed)}  # fmt: skip


def markdown(rows: list[dict]) -> str:
    """One line per (layout, features): the per-seed fraction of optimal, its minimum
    and median, and the smallest of the first 3 canonical correlations per seed."""
    lines = ["| layout | goal cell | features | fraction of optimal, per seed | min | median | "
             "PVF first 3, smallest per seed |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        groups.setdefault((r["layout"], r["features"]), []).append(r)
    for (layout, source), group in groups.items():
        fractions = [r["fraction_of_optimal"] for r in group]
        median = float(torch.tensor(fractions).median())
        lines.append(
            f"| {layout} | {group[0]['goal_cell']} | {source} | "
            + ", ".join(f"{f:.3f}" for f in fractions)
            + f" | {min(fractions):.3f} | {median:.3f} | "
            + (
                ", ".join(f"{min(r['pvf_first_3']):.3f}" for r in group)
                if source != "onehot"
                else "- (not slow features)"
            )
            + " |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = view_parser("python -m experiments.egocentric.td", __doc__, "GridMaze-7,GridRoom-4")
    parser.add_argument(
        "--features",
        default="stack,batch-hierarchy,onehot-sfa,onehot",
        help=f"comma-separated, of {', '.join(FEATURES)}",
    )
    parser.add_argument(
        "--arch",
        default="narrow-fields",
        choices=sorted(ARCHITECTURES),
        help="the stack's architecture (its top stage resized to --out-features)",
    )
    parser.add_argument(
        "--out-features", type=int, default=OUT_FEATURES, help="slow features of the value basis"
    )
    parser.add_argument(
        "--upper-dtype",
        choices=UPPER_DTYPES,
        default=UPPER_DTYPE,
        help="statistics of the online stacks' stages above the fields",
    )
    parser.add_argument("--goal-cell", type=int, help="the goal (default: the hardest cell)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=60_000, help="exploration walk length")
    parser.add_argument(
        "--value-fits",
        type=lambda t: [int(v) for v in t.split(",")],
        help="instead of the agent: value_fits at these J, per layout and seed",
    )
    args, names = parse_view_args(parser, argv)
    sources = args.features.split(",")
    if any(s not in FEATURES for s in sources):
        parser.error(f"unknown features in {args.features}; known: {', '.join(FEATURES)}")
    if args.out_features < 1:
        parser.error(f"--out-features must be >= 1, got {args.out_features}")
    rows: list[dict] = []
    for name in names:
        world = EgoWorld(name, k=args.k, tile_px=args.tile_px, texture_seed=args.texture_seed)
        goal = hardest_goal(world) if args.goal_cell is None else args.goal_cell
        if not 0 <= goal < world.layout.n_cells:
            parser.error(f"--goal-cell must be in [0, {world.layout.n_cells}) for {name}")
        if args.value_fits:
            for seed in args.seeds:
                walk = ego_random_walk(world, args.steps,
                                       generator=torch.Generator().manual_seed(seed))  # fmt: skip
                rows.append({"layout": name, "goal_cell": goal, "seed": seed,
                             "steps": args.steps,
                             "fraction_of_optimal": value_fits(world, goal, *walk,
                                                               args.value_fits)})  # fmt: skip
                print(json.dumps(rows[-1]), flush=True)
            continue
        for source in sources:
            for seed in args.seeds:
                rows.append(_row(world, name, source, seed, args.steps,
                                 ARCHITECTURES[args.arch], args.out_features, goal,
                                 args.upper_dtype))  # fmt: skip
                print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
    if not args.value_fits:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    sys.exit(run_command(f"python -m {__spec__.name}", main))
