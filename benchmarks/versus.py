"""This checkout against an earlier revision, side by side: the update rate (I = 900,
K = 40, J = 8, float32, native loop) of each, timed in alternating processes so that
both see the same machine load.

    python -m benchmarks.versus --rev f1248f1 --rounds 5
    python -m benchmarks.versus --rev f1248f1 --streams 64   # B parallel streams
    python -m benchmarks.versus --rev f1248f1 --per-call     # one sample per call
    python -m benchmarks.versus --rev f1248f1 --forward      # one sfa(frame) per sample

With ``--per-call`` every sample is its own ``update()`` call, as in an agent's loop
(``for frame in stream: sfa(frame)``): the rate then includes each call's validation and
dispatch. ``--forward`` calls ``sfa(frame)`` itself, the agent's call (the features and
their :mod:`torch_incsfa.lineage` tags too). With ``--streams B`` each update is one time
step of B streams (cut from one room walk, as ``benchmarks.throughput``'s streams section
does) and the rate is in samples/s.

The revision is checked out with ``git worktree`` into a temporary folder and its native
extension built into its own ``TORCH_EXTENSIONS_DIR`` (once, about 30 s). Each round
runs one process per side; each process times ``--steps`` updates after a warm-up, best
of 3. Configurations are keyword arguments of ``IncSFA`` (``--old`` and ``--new``, JSON),
flat as earlier revisions took them (``lr``, ``lr_half_life``, ..., ``backend``,
``sync_every``): on a side whose API moved them (``rule=CIMCA(...)``, the process-wide
``torch_incsfa.backends.native``, ``distributed.sync_every``) the timer spells them that
way, e.g. ``--new '{"rule": "cimca", "lr": 0.002, "backend": "native"}'``.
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
# Runs inside either side's checkout, so it may use nothing of this one: it reads its
# parameters as JSON from argv and spells the configuration in that side's API.
TIMER = r"""
import contextlib, json, sys, time
import torch
params = json.loads(sys.argv[1])
sys.path.insert(0, params["root"])
import torch_incsfa
from torch_incsfa import IncSFA, _native
assert _native.is_available(), _native._error
from benchmarks.streams import room_walk

# The configuration is flat keyword arguments of the old constructor. Revisions with
# torch_incsfa.backends / CIMCA / distributed.sync_every take the execution policy out
# of the constructor and the CIMCA knobs as one record (rule=CIMCA(...); a JSON object
# as "rule" is that record's fields): spell it their way, without deprecation warnings.
config = dict(params["config"])
backend = config.pop("backend", None) if hasattr(torch_incsfa, "backends") else None
sync = getattr(getattr(torch_incsfa, "distributed", None), "sync_every", None)
every = config.pop("sync_every", None) if sync is not None else None
if hasattr(torch_incsfa, "CIMCA"):
    knobs = {k: config.pop(k) for k in torch_incsfa.CIMCA.__dataclass_fields__ if k in config}
    rule = config.get("rule", "eigen")
    if isinstance(rule, dict):
        config["rule"] = torch_incsfa.CIMCA(**rule, **knobs)
    elif rule == "cimca":
        config["rule"] = torch_incsfa.CIMCA(**knobs)
    else:  # knobs without the CIMCA rule: the library's own error
        config.update(knobs)


def learning():
    if backend is None:
        return contextlib.nullcontext()
    return torch_incsfa.backends.native.using(backend)


torch.set_num_threads(1)
B, steps = params["streams"], params["steps"]
if B == 1:
    x, _ = room_walk(steps + 200, seed=0)
    warm, timed = x[:200], x[200:]
else:
    walk, _ = room_walk(B * 600 + steps + 10, seed=0)
    x = torch.stack([walk[b * 600 : b * 600 + steps + 10] for b in range(B)])
    warm, timed = x[:, :10], x[:, 10:]
samples = list(timed) if params["per_call"] else [timed]  # one (I,) sample a call
# --forward: the agent's own call, sfa(frame) in training mode (learn, then the features
# and their lineage tags), instead of update()
learn = (lambda s: sfa(s)) if params.get("forward") else (lambda s: sfa.update(s))
best = float("inf")
for _ in range(3):
    torch.manual_seed(0)
    sfa = IncSFA(900, 8, whitening_dim=40, **config)
    if every is not None:
        sync(sfa, every)
    with learning():
        sfa.update(warm)
        start = time.perf_counter()
        for chunk in samples:
            learn(chunk)
        best = min(best, time.perf_counter() - start)
print(json.dumps(B * steps / best))
"""


def rate(root: Path, extensions: Path, config: dict, steps: int, streams: int,
         per_call: bool, forward: bool = False) -> float:  # fmt: skip
    params = {"root": str(root), "steps": steps, "config": config, "streams": streams,
              "per_call": per_call, "forward": forward}  # fmt: skip
    env = {**os.environ, "TORCH_EXTENSIONS_DIR": str(extensions), "PYTHONPATH": str(root)}
    out = subprocess.run([sys.executable, "-c", TIMER, json.dumps(params)], cwd=root, env=env,
                         check=True, capture_output=True, text=True)  # fmt: skip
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
    parser.add_argument(
        "--per-call",
        action="store_true",
        help="one sample per update() call (the per-call cost: validation, records, "
        "dispatch) instead of one call for all steps",
    )
    parser.add_argument(
        "--forward",
        action="store_true",
        help="one sample per forward call, sfa(frame) in training mode, as the room's "
        "agent calls it (implies --per-call)",
    )
    args = parser.parse_args(argv)
    args.per_call = args.per_call or args.forward
    if args.per_call and args.streams != 1:
        parser.error("--per-call times one stream (leave out --streams)")
    old_config, new_config = json.loads(args.old), json.loads(args.new)
    steps = args.steps or (3_000 if args.per_call else 20_000 if args.streams == 1 else 400)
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
                    rates[name].append(
                        rate(
                            root,
                            extensions,
                            config,
                            steps,
                            args.streams,
                            args.per_call,
                            args.forward,
                        )
                    )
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
