"""The MDP toolkit's ``IncSFANode`` on a saved stream: the peer of the throughput run.

Runs in its own environment (MDP needs numpy < 1.24), so it imports neither torch nor
the rest of this package::

    python3.11 -m venv .venv-mdp
    .venv-mdp/bin/pip install "numpy<1.24" "mdp==3.6"
    .venv-mdp/bin/python -m benchmarks.mdp_peer stream.npy --steps 2000

Prints one JSON line: updates per second (wall and CPU) of ``IncSFANode.train``.
"""

from __future__ import annotations

import argparse
import json
import time


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("stream", help=".npy file of shape (T, I), float32")
    parser.add_argument("--steps", type=int, default=2000, help="samples to time")
    parser.add_argument("--whitening-dim", type=int, default=40)
    parser.add_argument("--out-features", type=int, default=8)
    args = parser.parse_args()

    import mdp
    import numpy as np

    x = np.load(args.stream).astype(np.float64)[: args.steps + 200]
    node = mdp.nodes.IncSFANode(
        whitening_output_dim=args.whitening_dim, output_dim=args.out_features, eps=0.0002
    )
    node.train(x[:200])  # warm-up (initialisation from the first samples)
    wall, cpu = time.perf_counter(), time.process_time()
    node.train(x[200 : 200 + args.steps])
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    result = {
        "mdp_version": mdp.__version__,
        "numpy_version": np.__version__,
        "steps": args.steps,
        "updates_per_s": {"wall": args.steps / wall, "cpu": args.steps / cpu},
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
