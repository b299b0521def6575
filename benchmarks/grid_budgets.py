"""The validation curves behind the grid's per-task budgets: success vs updates on the validation seeds.

The grid (``benchmarks/success.py``) needs a budget per task at which DP3 lands where a 10-point
difference is visible, roughly 30-80% success. Those budgets are chosen here, on runs of the recipe
evaluated on the validation episodes (``eval.seed=200000``: disjoint from the demos, seeds 0+, and from
the grid's evaluation episodes, 100000+), never on the grid's own results:

    python recipes/dp4_robosuite.py task=stack encoder=dp3 data.num_demos=40 preset.num_updates=4000 \\
        preset.eval_every=1000 eval.max_steps=160 eval.workers=1 eval.seed=200000 \\
        run_dir=runs/budgets/val-stack-dp3-40d
    python benchmarks/grid_budgets.py runs/budgets --out docs/results_budgets.md

Every run folder under the root with a ``summary.json`` counts (its task, encoder, demos, updates,
evaluation steps, evaluations and wall time are read from it); a run on any other evaluation seed
is refused. The report holds one row per run, a plot of the curves, and per task the grid's current
budget beside the validation success measured nearest to it, so the choice can be checked.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from success import GRID
from success_grid.report import markdown_table

VALIDATION_SEED = 200000
TARGET = (0.30, 0.80)  # DP3's success where a 10-point difference shows (the grid issue's range)


def load_runs(root: Path) -> list[dict]:
    """The runs' summaries, sorted by task, method, demos; raises on a run not on the validation seeds."""
    runs = []
    for path in sorted(root.glob("*/summary.json")):
        summary = json.loads(path.read_text())
        config = summary["config"]
        if config["eval"]["seed"] < VALIDATION_SEED:
            raise ValueError(
                f"{path.parent}: evaluated on seeds from {config['eval']['seed']}; budgets are chosen on "
                f"the validation episodes (eval.seed >= {VALIDATION_SEED}) only"
            )
        runs.append(
            {
                "name": path.parent.name,
                "task": config["task"]["name"],
                "method": summary["encoder"],
                "demos": config["data"]["num_demos"],
                "updates": summary["updates"],
                "finished": summary["finished"],
                "max_steps": config["eval"]["max_steps"],
                "curve": [(e["update"], e["success_rate"]) for e in summary["evaluations"]],
                "minutes": summary["wall_seconds"] / 60,
            }
        )
    return sorted(runs, key=lambda r: (r["task"], r["method"], r["demos"], r["name"]))


def in_target(rate: float) -> bool:
    """Whether a success rate lies in the range where the grid can show a 10-point difference.

    Examples:
        >>> in_target(0.3), in_target(0.85), in_target(0.05)
        (True, False, False)
    """
    return TARGET[0] <= rate <= TARGET[1]


def nearest(runs: list[dict], task: str, demos: int, updates: int) -> str:
    """DP3's validation success nearest the budget (same demos, closest evaluated update), as text."""
    points = [
        (abs(update - updates), update, rate, run["name"])
        for run in runs
        if run["task"] == task and run["method"] == "dp3" and run["demos"] == demos
        for update, rate in run["curve"]
    ]
    if not points:
        return f"no DP3 validation run with {demos} demos"
    _, update, rate, name = min(points)
    return f"{100 * rate:.0f}% at {update} updates ({name}){'' if in_target(rate) else ', outside 30-80%'}"


def plot(runs: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({run["task"] for run in runs})
    fig, axes = plt.subplots(1, len(tasks), figsize=(4 * len(tasks), 3.2), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for run in (r for r in runs if r["task"] == task):
            steps, rates = zip(*run["curve"], strict=True) if run["curve"] else ((), ())
            ax.plot(steps, [100 * r for r in rates], marker="o", label=f"{run['method']}, {run['demos']} demos, {run['updates']}-update run")
        ax.axhspan(100 * TARGET[0], 100 * TARGET[1], color="0.9", zorder=0)
        ax.set(title=task, xlabel="updates", ylim=(-3, 103))
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("validation success (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def report(root: Path, plot_path: Path) -> str:
    runs = load_runs(root)
    if not runs:
        raise FileNotFoundError(f"no run folder with a summary.json under {root}")
    plot(runs, plot_path)
    rows = [
        [
            run["task"],
            run["method"],
            str(run["demos"]),
            f"{run['updates']}{'' if run['finished'] else ' (unfinished)'}",
            str(run["max_steps"]),
            ", ".join(f"{update}: {100 * rate:.0f}" for update, rate in run["curve"]) or "-",
            f"{run['minutes']:.0f}",
        ]
        for run in runs
    ]
    budget_rows = [
        [task, str(GRID.demos(task)), str(GRID.updates[task]), nearest(runs, task, GRID.demos(task), GRID.updates[task])]
        for task in GRID.tasks
    ]
    return "\n".join(
        [
            "# Grid budgets: validation curves",
            "",
            "Generated by `benchmarks/grid_budgets.py`; do not edit by hand. Every run: the recipe, preset `cpu`, "
            f"evaluated on 20 validation episodes (seeds {VALIDATION_SEED}+, disjoint from the demos and from the "
            "grid's evaluation seeds 100000+); a run's learning rate decays to 0 at its last update, so a point "
            "before the end is not a run of that length. The shaded band of the plot is 30-80% success.",
            "",
            markdown_table(
                ["task", "method", "demos", "updates", "episode cap", "validation success (%) at update", "wall (min)"],
                rows,
            ),
            "",
            f"![validation curves]({plot_path.name})",
            "",
            "## The grid's budgets (benchmarks/success.py) against these curves",
            "",
            "The choice per task, and why Stack and PickPlaceCan get the largest budget that fits instead "
            "of one in range, is written in `benchmarks/success.py`'s docstring.",
            "",
            markdown_table(["task", "demos", "updates", "DP3's validation success nearest that budget"], budget_rows),
            "",
        ]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", type=Path, help="folder of validation run folders")
    parser.add_argument("--out", type=Path, default=Path("docs/results_budgets.md"))
    args = parser.parse_args()
    text = report(args.root, args.out.with_suffix(".png"))
    args.out.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
