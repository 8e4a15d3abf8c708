"""This checkout against an earlier revision, side by side: the update rate (I = 900,
K = 40, J = 8, float32, native loop) of each, timed in alternating processes so that
both see the same machine load.

    python -m benchmarks.versus --rev f1248f1 --rounds 5
    python -m benchmarks.versus --rev f1248f1 --streams 64   # B parallel streams

With ``--streams B`` each update is one time step of B streams (cut from one room walk,
as ``benchmarks.throughput``'s streams section does) and the rate is in samples/s.

The revision is checked out with ``git worktree`` into a temporary folder and its native
extension built into its own ``TORCH_EXTENSIONS_DIR`` (once, about 30 s). Each round
runs one process per side; each process times ``--steps`` updates after a warm-up, best
of 3. Configurations are keyword arguments of ``IncSFA`` for that side's API (``--old``
and ``--new``, JSON).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TIMER = r"""
import json, sys, time, torch
sys.path.insert(0, {root!r})
from torch_incsfa import IncSFA, _native
assert _native.is_available(), _native._error
from benchmarks.streams import room_walk
torch.set_num_threads(1)
B, steps = {streams}, {steps}
if B == 1:
    x, _ = room_walk(steps + 200, seed=0)
    warm, timed = x[:200], x[200:]
else:
    walk, _ = room_walk(B * 600 + steps + 10, seed=0)
    x = torch.stack([walk[b * 600 : b * 600 + steps + 10] for b in range(B)])
    warm, timed = x[:, :10], x[:, 10:]
best = float("inf")
for _ in range(3):
    torch.manual_seed(0)
    sfa = IncSFA(900, 8, whitening_dim=40, **{config!r})
    sfa.update(warm)
    start = time.perf_counter()
    sfa.update(timed)
    best = min(best, time.perf_counter() - start)
print(json.dumps(B * steps / best))
"""


def rate(root: Path, extensions: Path, config: dict, steps: int, streams: int) -> float:
    code = TIMER.format(root=str(root), steps=steps, config=config, streams=streams)
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(extensions), "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", code], cwd=root, env=env, check=True,
                         capture_output=True, text=True)  # fmt: skip
    return float(out.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.versus")
    parser.add_argument("--rev", required=True, help="the earlier revision (git)")
    parser.add_argument("--old", default="{}", help="IncSFA kwargs for the revision, JSON")
    parser.add_argument("--new", default="{}", help="IncSFA kwargs for this checkout, JSON")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help="time steps timed (default 20,000; 400 with --streams)",
    )
    parser.add_argument("--streams", type=int, default=1, help="B parallel streams")
    args = parser.parse_args(argv)
    old_config, new_config = json.loads(args.old), json.loads(args.new)
    steps = args.steps or (20_000 if args.streams == 1 else 400)
    unit = "updates/s" if args.streams == 1 else "samples/s"
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "tree"
        subprocess.run(["git", "worktree", "add", "--detach", str(tree), args.rev], cwd=ROOT,
                       check=True, capture_output=True)  # fmt: skip
        try:
            sides = {
                f"{args.rev} {old_config}": (tree, Path(tmp) / "ext-old", old_config),
                f"this checkout {new_config}": (ROOT, Path(tmp) / "ext-new", new_config),
            }
            rates: dict[str, list[float]] = {name: [] for name in sides}
            for _ in range(args.rounds):
                for name, (root, extensions, config) in sides.items():
                    rates[name].append(rate(root, extensions, config, steps, args.streams))
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=ROOT,
                           check=False, capture_output=True)  # fmt: skip
    names = list(rates)
    for name in names:
        values = rates[name]
        print(f"{name}: median {statistics.median(values):,.0f} {unit} "
              f"(rounds: {', '.join(f'{v:,.0f}' for v in values)})")  # fmt: skip
    ratios = [new / old for old, new in zip(rates[names[0]], rates[names[1]], strict=True)]
    print(f"new / old, per round: {', '.join(f'{r:.3f}' for r in ratios)}; "
          f"median {statistics.median(ratios):.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
