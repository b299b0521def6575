"""The validation comparison of DP3, DP4 without and with its world model: success curves and learned terms.

Run the cells (plain recipe runs on the validation episodes, seeds 200000+, disjoint from the demos
and from the evaluation seeds 100000+), then report them:

    python recipes/dp4_robosuite.py encoder=dp3 seed=0 eval.seed=200000 preset.num_updates=2000 \\
        eval.every=1000 run_dir=runs/validation/lift-dp3-s0
    python recipes/dp4_robosuite.py encoder=dp4 encoder.lambda_3d=0 encoder.lambda_4d=0 ... \\
        run_dir=runs/validation/lift-dp4base-s0                     # the DP4 encoder, no world model
    python recipes/dp4_robosuite.py encoder=dp4 ... run_dir=runs/validation/lift-dp4full-s0
    python benchmarks/world_model_validation.py runs/validation --out docs/world_model_validation.md

A cell is a run folder named ``<task>-<method>-s<seed>`` under the root; ``<method>`` is the row label
(``dp3``, ``dp4base``, ``dp4full``, or any other, e.g. ``old-dp4full`` for a run of the earlier code).
The report holds, per task and method, the success rate at every evaluated update (each seed and the
mean), the mean over seeds of the final one, the training action loss over the last quarter of the
updates (how tightly the policy fits its demos: a run that fits them far better than another and
succeeds less has memorised them), and for runs with a world model the last logged value of
each unweighted term of ``loss_3d`` and ``loss_4d`` at its first and last log (are they learning?) and the mean absolute volume
gate of the point encoder (does the policy read the volume?); a plot of the curves goes beside it.
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
from collections import defaultdict
from pathlib import Path

import torch

NAME = re.compile(r"^(?P<task>[a-z0-9_]+?)-(?P<method>[a-z0-9_-]+)-s(?P<seed>\d+)$")
TERMS = [f"unweighted_loss_{frame}_{term}" for frame in ("3d", "4d") for term in ("rgb", "depth", "coverage")]


def read_scalars(path: Path) -> list[tuple[int, float]]:
    """``(step, value)`` rows of a TorchRL CSV logger file (a resumed run may repeat a step: last wins)."""
    if not path.is_file():
        return []
    with open(path) as handle:
        rows = {int(float(step)): float(value) for step, value in csv.reader(handle)}
    return sorted(rows.items())


def volume_gate(run_dir: Path) -> float | None:
    """Mean |gate| of the point encoder's volume channels in the run's final EMA weights (None: no gate)."""
    path = run_dir / "checkpoints" / "last.pt"
    if not path.is_file():
        return None
    state = torch.load(path, map_location="cpu", weights_only=False)
    gates = [value for key, value in state["ema"].items() if key.endswith("volume_gate")]
    return float(torch.cat([g.abs().flatten() for g in gates]).mean()) if gates else None


def load_cells(root: Path) -> dict[tuple[str, str], dict[int, Path]]:
    cells: dict[tuple[str, str], dict[int, Path]] = defaultdict(dict)
    for run_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        match = NAME.match(run_dir.name)
        if match:
            cells[match["task"], match["method"]][int(match["seed"])] = run_dir
    return cells


def late_mean(rows: list[tuple[int, float]]) -> float | None:
    """The mean of a logged scalar over the last quarter of its steps (how well the run fits its demos)."""
    if not rows:
        return None
    start = 0.75 * rows[-1][0]
    return statistics.mean(value for step, value in rows if step >= start)


def percent(value: float) -> str:
    return f"{100 * value:.0f}"


def report(root: Path, plot: Path | None) -> str:
    cells = load_cells(root)
    if not cells:
        raise SystemExit(f"no run folders named <task>-<method>-s<seed> under {root}")
    lines = [
        "| task | method | seeds | success at each evaluation (update: per seed -> mean) | final, mean "
        "| training loss_action, last quarter, mean |",
        "|---|---|---|---|---|---|",
    ]
    terms_lines = [
        "| task | method | seed | "
        + " | ".join(t.removeprefix("unweighted_loss_") for t in TERMS)
        + " | volume gate |",
        "|---|---|---|" + "---|" * (len(TERMS) + 1),
    ]
    curves = {}
    for (task, method), seeds in sorted(cells.items()):
        rates = {
            seed: dict(read_scalars(run_dir / "metrics" / "scalars" / "eval" / "success_rate.csv"))
            for seed, run_dir in seeds.items()
        }
        steps = sorted({step for per_seed in rates.values() for step in per_seed})
        parts, means = [], []
        for step in steps:
            values = [rates[seed][step] for seed in sorted(rates) if step in rates[seed]]
            means.append(statistics.mean(values))
            parts.append(f"{step}: {'/'.join(percent(v) for v in values)} -> {percent(means[-1])}")
        finals = [per_seed[max(per_seed)] for per_seed in rates.values() if per_seed]
        final = percent(statistics.mean(finals)) if finals else "-"
        fits = [late_mean(read_scalars(run_dir / "metrics" / "scalars" / "train" / "loss_action.csv"))
                for run_dir in seeds.values()]
        fits = [fit for fit in fits if fit is not None]
        fit = f"{statistics.mean(fits):.2g}" if fits else "-"
        lines.append(f"| {task} | {method} | {len(finals)} | {'; '.join(parts) or 'running'} | {final} | {fit} |")
        curves[task, method] = (steps, means, len(finals))
        for seed, run_dir in sorted(seeds.items()):
            scalars = run_dir / "metrics" / "scalars" / "train"
            last = [read_scalars(scalars / f"{term}.csv") for term in TERMS]
            if not any(last):
                continue
            values = [f"{rows[0][1]:.3g} -> {rows[-1][1]:.3g}" if rows else "-" for rows in last]
            gate = volume_gate(run_dir)
            terms_lines.append(
                f"| {task} | {method} | {seed} | "
                + " | ".join(values)
                + f" | {'-' if gate is None else f'{gate:.3g}'} |"
            )
    if plot is not None:
        write_plot(curves, plot)
    text = "\n".join(lines)
    if len(terms_lines) > 2:
        header = (
            "Unweighted world-model terms, first -> last logged value, and the learned volume gate "
            "(mean |gate| of the point encoder's volume channels):"
        )
        text += f"\n\n{header}\n\n" + "\n".join(terms_lines)
    return text + "\n"


def write_plot(curves: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({task for task, _ in curves})
    # One colour per method across the panels.
    methods = sorted({method for _, method in curves})
    colours = {method: f"C{i % 10}" for i, method in enumerate(methods)}
    figure, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.4), squeeze=False)
    for axis, task in zip(axes[0], tasks, strict=True):
        for (row_task, method), (steps, means, seeds) in sorted(curves.items()):
            if row_task == task and steps:
                label = f"{method} ({seeds} seeds)"
                axis.plot(steps, [100 * m for m in means], marker="o", color=colours[method], label=label)
        axis.set(title=task, xlabel="updates", ylabel="validation success, % (mean)", ylim=(-5, 105))
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("root", type=Path, help="folder of <task>-<method>-s<seed> run folders")
    parser.add_argument("--out", type=Path, help="write the Markdown here (and the plot beside it, .png)")
    args = parser.parse_args()
    text = report(args.root, None if args.out is None else args.out.with_suffix(".png"))
    if args.out is None:
        print(text)
    else:
        title = (
            "# Validation: DP3, DP4 without and with its world model\n\n"
            "Generated by `benchmarks/world_model_validation.py` from the run folders (validation episodes, "
            "seeds 200000+); do not edit by hand. What it shows: [world_model.md](world_model.md#does-the-policy-gain-from-it-the-validation-comparison).\n\n"
            f"![validation success vs updates]({args.out.with_suffix('.png').name})\n\n"
        )
        args.out.write_text(title + text)
        print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
