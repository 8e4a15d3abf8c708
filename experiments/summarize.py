"""Run (or gather) IncSFA-TD over several seeds and configurations; write docs/results.md.

    python -m experiments.summarize --seeds 0 1 2 3 4 --configs tuned paper --jobs 2

Each run goes to ``<root>/<config>/seed<k>/``; a run whose ``results.json`` exists is
gathered, not repeated. The figures of the first seed of the first configuration are
copied into ``docs/figures/``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .incsfa_td import PLACES

ROOT = Path(__file__).resolve().parents[1]
FIGURES = ("features.png", "embedding.png", "reward_per_step.png")


def run_dir(root: Path, config: str, seed: int) -> Path:
    return root / config / f"seed{seed}"


def ensure_run(root: Path, config: str, seed: int, extra: list[str]) -> dict:
    out = run_dir(root, config, seed)
    results = out / "results.json"
    if not results.exists():
        command = [
            sys.executable,
            "-m",
            "experiments.incsfa_td",
            "--config",
            config,
            "--seed",
            str(seed),
            "--out",
            str(out),
            "--no-progress",
            *extra,
        ]
        if (out / "checkpoint.pt").exists():
            command = [
                sys.executable,
                "-m",
                "experiments.incsfa_td",
                "--resume",
                str(out),
                "--no-progress",
            ]
        print("running:", " ".join(command[1:]), flush=True)
        subprocess.run(command, cwd=ROOT, check=True, stdout=subprocess.DEVNULL)
    return json.loads(results.read_text())


def _stats(values: list[float]) -> str:
    return f"{statistics.median(values):.3f} [{min(values):.3f}, {max(values):.3f}]"


def table(config: str, runs: list[dict], jobs: int = 2) -> list[str]:
    lines = [
        f"## `--config {config}` ({len(runs)} seeds)",
        "",
        "| measure | median [min, max] |",
        "| --- | --- |",
    ]
    for k in (3, 5):
        key = f"first{k}"
        for i in range(k):
            values = [r["lem_similarity"][key][i] for r in runs]
            lines.append(
                f"| PVF similarity, first {k} features, canonical corr. {i + 1} | "
                f"{_stats(values)} |"
            )
    for place in PLACES:
        fractions = [r["places"][place]["fraction_of_optimal"] for r in runs]
        everything = [
            r["places"][place]["reward_per_step_exploit_all"]
            / r["places"][place]["optimal_reward_per_step"]
            for r in runs
        ]
        optimal = runs[0]["places"][place]["optimal_reward_per_step"]
        lines.append(
            f"| {place}: exploitation reward / optimal ({optimal:.4f}/step), "
            f"after burn-in | {_stats(fractions)} |"
        )
        lines.append(
            f"| {place}: exploitation reward / optimal, all exploitation steps | "
            f"{_stats(everything)} |"
        )
    lines.append(
        f"| wall time of a run (s), {jobs} run{'s' if jobs > 1 else ''} at a time on 2 cores | "
        f"{_stats([r['wall_time_s'] for r in runs])} |"
    )
    lines.append(f"| learning steps per second | {_stats([r['steps_per_second'] for r in runs])} |")
    return lines


def targets(runs: list[dict]) -> list[str]:
    lines = []
    cc3 = [min(r["lem_similarity"]["first3"]) for r in runs]
    ok = statistics.median(cc3) >= 0.90
    lines.append(
        f"- PVF similarity target (all three canonical correlations of the first 3 "
        f"features >= 0.90, median): median of the smallest = "
        f"{statistics.median(cc3):.3f} -> **{'met' if ok else 'not met'}**"
    )
    for place in PLACES:
        f = statistics.median(r["places"][place]["fraction_of_optimal"] for r in runs)
        lines.append(
            f"- reward target ({place}, >= 90% of optimal, median): {100 * f:.1f}% "
            f"-> **{'met' if f >= 0.9 else 'not met'}**"
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.summarize", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument(
        "--configs", nargs="+", default=["tuned", "paper"], choices=["tuned", "paper"]
    )
    parser.add_argument("--root", type=Path, default=Path("runs/summary"))
    parser.add_argument("--jobs", type=int, default=2, help="runs in parallel")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results.md")
    args, extra = parser.parse_known_args(argv)

    jobs = [(c, s) for c in args.configs for s in args.seeds]
    with ThreadPoolExecutor(args.jobs) as pool:
        done = list(pool.map(lambda job: ensure_run(args.root, *job, extra), jobs))
    by_config = {
        c: [r for (cc, _), r in zip(jobs, done, strict=True) if cc == c] for c in args.configs
    }

    command = "python -m experiments.summarize " + " ".join(
        [
            "--seeds",
            *map(str, args.seeds),
            "--configs",
            *args.configs,
            "--jobs",
            str(args.jobs),
            *extra,
        ]
    )
    lines = [
        "# Results: IncSFA-TD on the visual room",
        "",
        "Produced by (from the repository root, after `source .ci/env.sh`):",
        "",
        f"    {command}",
        "",
        "Every number below is measured by that command; nothing is copied from the paper.",
        "PVF similarity: canonical correlations between the noise-free responses of the",
        "first k learned features over the 32 free cells and the first k non-constant",
        "eigenvectors of the combinatorial Laplacian of the true transition graph, measured",
        "at the end of the 40,000-step exploration. Reward: mean reward per step in the",
        "exploitation phase, as a fraction of the exact optimal rate (1 / mean breadth-first",
        "distance to the goal under the teleport distribution).",
        "",
    ]
    for config, runs in by_config.items():
        lines += [*table(config, runs, args.jobs), "", *targets(runs), ""]
        tuned = runs[0]["config"]
        lines.append(
            f"Settings: eta={tuned['lr']}, J={tuned['out_features']}, "
            f"K={tuned['whitening_dim']}, value learner {tuned['value_learner']} with "
            f"alpha={tuned['td_lr']}, discount={tuned['discount']}, constant in the value "
            f"basis: {tuned['value_bias']}, epsilon={tuned['epsilon']}, burn-in "
            f"{tuned['burn_in']} of {tuned['exploit_steps']} exploitation steps."
        )
        lines.append("")
    first = run_dir(args.root, args.configs[0], args.seeds[0])
    figures = ROOT / "docs" / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    lines += [f"## Figures (`--config {args.configs[0]}`, seed {args.seeds[0]})", ""]
    captions = {
        "features.png": "Feature responses over the positions: IncSFA (top, signs aligned) "
        "and the first LEM eigenvectors (bottom).",
        "embedding.png": "A random-walk trajectory embedded on the first three features.",
        "reward_per_step.png": "Reward per step after the reward appears; dashed: optimal.",
    }
    for name in FIGURES:
        shutil.copy(first / name, figures / f"incsfa_td_{name}")
        lines += [f"![{captions[name]}](figures/incsfa_td_{name})", "", captions[name], ""]
    if (args.out.parent / "comparison.md").exists():
        lines += [
            "The baselines on the same room (true PVFs, batch SFA, PCA, deep auto-encoder +",
            "NFQ) are compared in [the comparison](comparison.md).",
            "",
        ]
    args.out.write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
