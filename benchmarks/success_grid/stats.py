"""What a grid's numbers show: the paper's top-5 mean, an evaluation's binomial error, and the rule for a clear gap.

The rule (:func:`gap`): a difference between two methods' mean success over seeds is clear only when
it is larger than both the sum of their seed standard deviations and twice the binomial standard
error of the difference; with one seed of either, nothing is clear. :func:`verdict` and
:func:`ablation_verdict` apply it to a grid's finished cells and write the reports' verdict lines, so
the verdict is computed, never written by hand.
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass

from success_grid.runner import Cell, Settings


def top5_mean(rates: list[float]) -> float:
    """The paper's metric: the mean of the five best periodic evaluations (of all, when fewer).

    Examples:
        >>> top5_mean([0.1, 1.0, 0.5, 0.75, 0.25, 0.5, 0.5])  # of 1.0, 0.75, 0.5, 0.5, 0.5
        0.65
        >>> top5_mean([0.25, 0.75])
        0.5
    """
    best = sorted(rates, reverse=True)[:5]
    return sum(best) / len(best)


def binomial_error(rate: float, episodes: int, seeds: int) -> float:
    """Standard error of a mean success rate over ``seeds`` runs, from the episodes alone.

    Each run counts as one evaluation of ``episodes`` episodes: its evaluations reuse the same held-out
    episode seeds, so averaging them does not shrink this error.

    Examples:
        >>> round(binomial_error(0.5, episodes=20, seeds=1), 3)  # up to 11 points at 20 episodes
        0.112
        >>> round(binomial_error(0.5, episodes=20, seeds=3), 3)
        0.065
    """
    return math.sqrt(rate * (1.0 - rate) / episodes / seeds)


@dataclass(frozen=True)
class Gap:
    """How far one method's mean success (over seeds) is above another's, and what it is judged against.

    Attributes:
        points (float): the difference of the means, in points (negative: below).
        spread (float or None): the two seed standard deviations summed, in points; ``None`` when
            either side has a single seed.
        binomial (float or None): twice the binomial standard error of the difference, in points;
            ``None`` with a single seed.
    """

    points: float
    spread: float | None
    binomial: float | None

    @property
    def clear(self) -> bool:
        """Beyond both the seeds' spread and twice the binomial error (never with one seed)."""
        return self.spread is not None and abs(self.points) > max(self.spread, self.binomial)

    @property
    def reason(self) -> str:
        """The judgement as the reports write it."""
        if self.spread is None:
            return "one seed: no spread to judge by"
        judged = "clear" if self.clear else "not clear"
        return f"{judged}: seeds' spread {self.spread:.1f}, 2 x binomial error {self.binomial:.1f}"


def gap(first: list[float], second: list[float], episodes: int) -> Gap:
    """How far the mean of ``first`` (success rates, one per seed) is above ``second``'s, and whether clearly.

    Two seeds can agree by chance, and ``episodes`` episodes an evaluation are a coarse measure, so a
    gap is clear only beyond both the sum of the two seed standard deviations and twice the
    difference's binomial standard error (:func:`binomial_error` of each side, in quadrature).

    Examples:
        >>> gap([0.9, 0.85, 0.9], [0.3, 0.35, 0.3], episodes=20).reason  # 57 points: beyond both
        "clear: seeds' spread 5.8, 2 x binomial error 14.6"
        >>> wide = gap([1.0, 0.2, 0.9], [0.3, 0.35, 0.3], episodes=20)  # seeds 80 points apart
        >>> round(wide.points, 1), wide.clear
        (38.3, False)
        >>> gap([0.5], [0.2], episodes=20).reason
        'one seed: no spread to judge by'
    """
    points = 100 * (statistics.mean(first) - statistics.mean(second))
    if min(len(first), len(second)) < 2:
        return Gap(points, None, None)
    spread = 100 * (statistics.stdev(first) + statistics.stdev(second))
    error = math.hypot(*(binomial_error(statistics.mean(v), episodes, len(v)) for v in (first, second)))
    return Gap(points, spread, 200 * error)


def top5_of_finished(cells: list[Cell]) -> list[float]:
    """The top-5 mean of each finished cell (one per seed); unfinished cells are left out."""
    return [top5_mean(list(c.success_rates().values())) for c in cells if c.finished]


def seed_counts(first: list[float], second: list[float]) -> str:
    """How many seeds each side of a comparison has, as the verdict lines say it."""
    if len(first) == len(second):
        return f"{len(first)} seed(s) of each"
    return f"{len(first)} and {len(second)} seeds"


def verdict(settings: Settings, grid: list[Cell], *, goal: float | None = None) -> list[str]:
    """DP4 against DP3 (and DP) per task from the finished cells' top-5 means, and the tally against DP3.

    A task is compared once it has finished DP3 and DP4 cells; a method without a finished cell is left
    out of its comparisons. Each line gives the gap, its :class:`Gap` judgement and the seed counts.
    With ``goal`` (points), a last line gives DP4's gap to DP3 averaged over the compared tasks against it.
    """
    lines, clear, gaps = [], 0, []  # gaps: DP4 - DP3 in points, one per compared task
    for task in settings.tasks:
        by_method = {
            m: top5_of_finished([c for c in grid if c.task == task and c.method == m])
            for m in settings.methods
        }
        if not (by_method.get("dp4") and by_method.get("dp3")):
            continue
        parts = []
        for other in ("dp3", "dp"):
            if not by_method.get(other):
                continue
            judged = gap(by_method["dp4"], by_method[other], settings.episodes(task))
            parts.append(f"{judged.points:+.1f} points vs {other} ({judged.reason})")
            if other == "dp3":
                gaps.append(judged.points)
                clear += judged.clear and judged.points > 0
        lines.append(
            f"- {task}: DP4 top-5 mean {', '.join(parts)}; {seed_counts(by_method['dp4'], by_method['dp3'])}"
        )
    compared, wins = len(gaps), sum(points > 0 for points in gaps)
    if not compared:
        return ["- no task has finished DP3 and DP4 cells yet"]
    lines.append(
        f"- **DP4's top-5 mean is above DP3's on {wins} of {compared} task(s), clearly (beyond the seeds' "
        f"spread and twice the binomial error) on {clear}.**"
        + ("" if clear == compared else " Elsewhere this grid does not show DP4 beating DP3.")
    )
    if goal is not None:
        mean = statistics.fmean(gaps)
        partial = "" if compared == len(settings.tasks) else f" (so far: {compared} of {len(settings.tasks)} tasks)"
        lines.append(
            f"- averaged over the tasks{partial}, DP4's top-5 mean is {mean:+.1f} points vs DP3's; the goal is "
            f"{goal:+.0f}: {'met' if mean >= goal else 'not met'}"
        )
    return lines


def ablation_verdict(settings: Settings, task: str, ablation: dict[str, list[Cell]]) -> list[str]:
    """Each row of ``task``'s ablation: its top-5 mean against the ``base`` row's, judged by :func:`gap`."""
    base = top5_of_finished(ablation["base"])
    if not base:
        return ["- base has no finished seed yet"]
    lines = []
    for row, cells in ablation.items():
        values = top5_of_finished(cells)
        if row != "base" and values:
            judged = gap(values, base, settings.episodes(task))
            lines.append(
                f"- {row}: top-5 mean {judged.points:+.1f} points vs base ({judged.reason}); "
                f"{seed_counts(values, base)}"
            )
    return lines
