"""The cost of the finiteness guard of a learning call (docs/reliability.md), side by
side: one stream of the room (I = 900, K = 40, J = 8, the defaults) learned in chunks,
with the guard as it is and switched off, alternating rounds.

    python -m benchmarks.guard --rounds 3

The guard keeps a copy of the state during calls of at least 256 steps (and of calls
reaching 10x beyond the magnitudes seen); chunks of 100 steps within the range seen skip
it, so their ratio shows the noise of the measurement. The last line forces it on every
one-step call: what skipping it saves.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

from torch_incsfa import IncSFA

from .streams import room_walk


def rate(stream: torch.Tensor, chunk: int, guard: bool | str) -> float:
    """Updates/s over ``stream`` (after 200 warm-up samples), best of 3; ``guard``:
    as it is (True), off (False) or on every call ("forced")."""
    best = float("inf")
    for _ in range(3):
        torch.manual_seed(0)
        sfa = IncSFA(900, 8, whitening_dim=40)
        if not guard:  # instance attributes: the class keeps its settings
            sfa._GUARD_STEPS, sfa._GUARD_RANGE = sys.maxsize, float("inf")
        elif guard == "forced":
            sfa._GUARD_STEPS = 0
        sfa.update(stream[:200])
        start = time.perf_counter()
        for i in range(200, len(stream), chunk):
            sfa.update(stream[i : i + chunk])
        best = min(best, time.perf_counter() - start)
    return (len(stream) - 200) / best


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.guard")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    stream, _ = room_walk(args.steps + 200, seed=0)
    for chunk in (1000, 100):
        ratios = []
        for _ in range(args.rounds):
            off, on = rate(stream, chunk, guard=False), rate(stream, chunk, guard=True)
            ratios.append(on / off)
            print(f"chunk {chunk}: guard off {off:,.0f}, on {on:,.0f} updates/s ({on / off:.3f})")
        print(f"chunk {chunk}: median ratio with the guard {statistics.median(ratios):.3f}\n")
    short = stream[: 200 + args.steps // 10]
    ratios = [rate(short, 1, "forced") / rate(short, 1, True) for _ in range(args.rounds)]
    print(f"chunk 1: the guard forced on every call / as it is: {statistics.median(ratios):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
