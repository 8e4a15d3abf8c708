"""Time per update and peak memory against the input size I, for IncSFA and batch SFA.

Every point runs in a fresh process (``--worker``), so that its peak memory is its own:
the peak resident set is reset (``/proc/self/clear_refs``) after the input chunk is
made, and the extra memory is the peak minus the resident set at that moment.

IncSFA: ``whitening_dim=40, out_features=8``, float32, native backend, updates on a
synthetic stationary stream. Batch SFA: ``torch_incsfa.reference.batch_sfa`` on
``--batch-samples`` samples of the same stream; its time per update is the batch time
divided by the number of samples (covariance O(T I^2) + two ``eigh``, O(I^3)).
Both run on one thread, so the slopes are those of the work, not of a shared machine.

    python -m benchmarks.scaling --plot docs/figures/scaling.png
"""

from __future__ import annotations

import argparse
import json
import math
import time

from .common import rss_mb, run_isolated

INCSFA_SIZES = (900, 1600, 4096, 9216, 16384, 36864, 65536)
BATCH_SIZES = (900, 1600, 2500, 4096)


def _reset_peak() -> None:
    with open("/proc/self/clear_refs", "w") as refs:
        refs.write("5")


def _peak_mb() -> float:
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def worker_incsfa(in_features: int, steps: int, backend: str) -> dict:
    import torch

    torch.set_num_threads(1)  # per-core cost (the native loop is single-threaded)
    from torch_incsfa import IncSFA, backends

    from .streams import SyntheticStream

    torch.manual_seed(0)
    stream = SyntheticStream(in_features)
    warm, x = stream.chunk(0, 60), stream.chunk(60, steps)
    base = rss_mb()
    _reset_peak()
    sfa = IncSFA(in_features, 8, whitening_dim=40)
    with backends.native.using(backend):
        sfa.update(warm)  # starts every component, builds the kernels' workspaces
        wall, cpu = time.perf_counter(), time.process_time()
        sfa.update(x)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    finite = all(bool(torch.isfinite(b).all()) for b in sfa.buffers() if b.is_floating_point())
    return {
        "method": f"IncSFA ({backend})",
        "in_features": in_features,
        "steps": steps,
        "seconds_per_update": {"wall": wall / steps, "cpu": cpu / steps},
        "extra_memory_mb": _peak_mb() - base,
        "state_mb": sum(b.numel() * b.element_size() for b in sfa.buffers()) / 2**20,
        "finite": finite,
    }


def worker_batch(in_features: int, samples: int) -> dict:
    import torch

    torch.set_num_threads(1)  # per-core cost, as for IncSFA
    from torch_incsfa import reference

    from .streams import SyntheticStream

    x = SyntheticStream(in_features).chunk(0, samples)
    base = rss_mb()
    _reset_peak()
    wall, cpu = time.perf_counter(), time.process_time()
    weight, _ = reference.batch_sfa(x, 8, whitening_dim=40)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return {
        "method": "batch SFA",
        "in_features": in_features,
        "samples": samples,
        "seconds_total": {"wall": wall, "cpu": cpu},
        "seconds_per_update": {"wall": wall / samples, "cpu": cpu / samples},
        "extra_memory_mb": _peak_mb() - base,
        "finite": bool(torch.isfinite(weight).all()),
    }


def slope(points: list[tuple[float, float]]) -> float:
    """Least-squares slope of log(y) against log(x)."""
    lx = [math.log(x) for x, _ in points]
    ly = [math.log(y) for _, y in points]
    mx, my = sum(lx) / len(lx), sum(ly) / len(ly)
    return sum((a - mx) * (b - my) for a, b in zip(lx, ly, strict=True)) / sum(
        (a - mx) ** 2 for a in lx
    )


def measure(incsfa_sizes=INCSFA_SIZES, batch_sizes=BATCH_SIZES, batch_samples: int = 4000) -> dict:
    """Run every point in its own process; return the points and the fitted slopes."""
    points = []
    for size in incsfa_sizes:
        steps = max(200, min(4000, int(4e8 / (size * 40 * 9))))
        points.append(
            run_isolated(
                "benchmarks.scaling",
                "--worker",
                "incsfa",
                "--in-features",
                str(size),
                "--steps",
                str(steps),
            )
        )
    for size in batch_sizes:
        points.append(
            run_isolated(
                "benchmarks.scaling",
                "--worker",
                "batch",
                "--in-features",
                str(size),
                "--batch-samples",
                str(batch_samples),
            )
        )
    fits = {}
    for method in sorted({p["method"] for p in points}):
        mine = [p for p in points if p["method"] == method]
        fits[method] = {
            "time_slope": slope([(p["in_features"], p["seconds_per_update"]["cpu"]) for p in mine]),
            "memory_slope": slope(
                [(p["in_features"], max(p["extra_memory_mb"], 1e-3)) for p in mine]
            ),
        }
    state = [(p["in_features"], p["state_mb"]) for p in points if "state_mb" in p]
    if len(state) > 1:
        fits["IncSFA (native)"]["state_memory_slope"] = slope(state)
    covariance_gb = 65536**2 * 4 / 1e9
    return {"points": points, "slopes": fits, "batch_covariance_gb_at_65536": covariance_gb}


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_time, ax_mem) = plt.subplots(1, 2, figsize=(10, 4))
    styles = {"IncSFA (native)": ("C0", "o"), "batch SFA": ("C3", "s")}
    for method, (color, marker) in styles.items():
        mine = [p for p in result["points"] if p["method"] == method]
        if not mine:
            continue
        fit = result["slopes"][method]
        sizes = [p["in_features"] for p in mine]
        ax_time.loglog(
            sizes,
            [p["seconds_per_update"]["cpu"] * 1e6 for p in mine],
            marker=marker,
            color=color,
            label=f"{method}: slope {fit['time_slope']:.2f}",
        )
        ax_mem.loglog(
            sizes,
            [max(p["extra_memory_mb"], 1e-1) for p in mine],
            marker=marker,
            color=color,
            label=f"{method}: slope {fit['memory_slope']:.2f}",
        )
    # batch SFA's covariance alone, extrapolated: I^2 float32 values
    sizes = [900, 4096, 16384, 65536]
    ax_mem.loglog(
        sizes,
        [s * s * 4 / 2**20 for s in sizes],
        "--",
        color="C3",
        alpha=0.5,
        label="covariance I x I (float32)",
    )
    ax_time.set(xlabel="input size I", ylabel="CPU time per update (us)", title="time per update")
    ax_mem.set(xlabel="input size I", ylabel="peak extra memory (MB)", title="memory")
    for ax in (ax_time, ax_mem):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("IncSFA (K = 40, J = 8) against batch SFA (4,000 samples), float32, 1 core")
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="IncSFA vs batch SFA against input size")
    parser.add_argument("--worker", choices=["incsfa", "batch"], help=argparse.SUPPRESS)
    parser.add_argument("--in-features", type=int, default=900, help=argparse.SUPPRESS)
    parser.add_argument("--steps", type=int, default=1000, help=argparse.SUPPRESS)
    parser.add_argument("--backend", default="native", help=argparse.SUPPRESS)
    parser.add_argument("--batch-samples", type=int, default=4000)
    parser.add_argument("--plot", help="write the log-log figure here (PNG)")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--quick", action="store_true", help="fewer sizes")
    args = parser.parse_args(argv)
    if args.worker == "incsfa":
        print(json.dumps(worker_incsfa(args.in_features, args.steps, args.backend)))
        return 0
    if args.worker == "batch":
        print(json.dumps(worker_batch(args.in_features, args.batch_samples)))
        return 0
    sizes = (900, 4096, 16384, 65536) if args.quick else INCSFA_SIZES
    batch = (900, 1600) if args.quick else BATCH_SIZES
    result = measure(sizes, batch, args.batch_samples)
    if args.plot:
        plot(result, args.plot)
    if args.json:
        with open(args.json, "w") as out:
            json.dump(result, out, indent=2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
