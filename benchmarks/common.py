"""Shared helpers for the benchmark scripts: one thread, medians, interleaved CPU+wall timing, a table printer.

This machine is shared with training runs, so a comparison is only fair when its variants see the same
load: :func:`time_interleaved` runs them in rounds (A, B, A, B, ...) in one process and reports both
this process's CPU time (not inflated by waiting for a core) and wall time, and :func:`load_average`
goes with every table.
"""

from __future__ import annotations

import os
import statistics
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

# Two torch threads on a 2-core machine stall 10-100x at random (measured); benchmarks use one.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)


def median_ms(
    fn: Callable[[], object],
    *,
    repeats: int = 20,
    warmup: int = 3,
    clock: Callable[[], float] = time.perf_counter,
) -> float:
    """Median time of ``fn()`` in milliseconds, after ``warmup`` untimed calls.

    ``clock`` is wall time by default; ``time.process_time`` gives this process's CPU time, which,
    unlike wall time, is not inflated by waiting for a core on a loaded machine.
    """
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = clock()
        fn()
        times.append((clock() - start) * 1e3)
    return statistics.median(times)


@dataclass(frozen=True)
class Timing:
    """Medians over the repeats of one variant, in milliseconds."""

    cpu_ms: float  # this process's CPU time (time.process_time)
    wall_ms: float  # wall time (time.perf_counter)

    def __truediv__(self, other: Timing) -> Timing:
        """The ratio of two timings, clock by clock."""
        return Timing(self.cpu_ms / other.cpu_ms, self.wall_ms / other.wall_ms)


def time_interleaved(
    variants: Mapping[str, Callable[[], object]], *, repeats: int = 10, warmup: int = 2
) -> dict[str, Timing]:
    """Times every variant ``repeats`` times, in rounds (A, B, C, A, B, C, ...), after ``warmup`` rounds.

    Each variant is built once by the caller; interleaving spreads the machine's load over all of them
    alike, so their ratios hold even when the absolute times drift.

    Examples:
        >>> timings = time_interleaved({"sum": lambda: sum(range(1000)), "max": lambda: max(range(1000))}, repeats=3)
        >>> sorted(timings), timings["sum"].cpu_ms >= 0
        (['max', 'sum'], True)
    """
    for _ in range(warmup):
        for fn in variants.values():
            fn()
    cpu = {name: [] for name in variants}
    wall = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            wall_start, cpu_start = time.perf_counter(), time.process_time()
            fn()
            cpu[name].append((time.process_time() - cpu_start) * 1e3)
            wall[name].append((time.perf_counter() - wall_start) * 1e3)
    return {name: Timing(statistics.median(cpu[name]), statistics.median(wall[name])) for name in variants}


def with_setting(module: object, name: str, value: object, fn: Callable[[], object]) -> Callable[[], None]:
    """``fn`` run with ``module.name`` set to ``value``, restored after each call: a variant that differs
    from the code as it is by one module constant (a size bound, a threshold), for :func:`time_interleaved`.

    Examples:
        >>> import types
        >>> module = types.SimpleNamespace(LIMIT=3)
        >>> seen = []
        >>> with_setting(module, "LIMIT", 0, lambda: seen.append(module.LIMIT))()
        >>> seen, module.LIMIT
        ([0], 3)
    """

    def run() -> None:
        saved = getattr(module, name)
        setattr(module, name, value)
        try:
            fn()
        finally:
            setattr(module, name, saved)

    return run


class Stopwatch:
    """CPU and wall time of the named parts of a procedure run in rounds; medians over the rounds.

    Time spent in a part twice within one round adds up (e.g. a module's forward and its backward).

    Examples:
        >>> watch = Stopwatch()
        >>> for _ in range(3):
        ...     watch.next_round()
        ...     with watch.part("build"):
        ...         data = list(range(1000))
        ...     with watch.part("sum"):
        ...         total = sum(data)
        >>> list(watch.medians())
        ['build', 'sum']
    """

    def __init__(self) -> None:
        self._rounds: list[dict[str, list[float]]] = []

    def next_round(self) -> None:
        self._rounds.append(defaultdict(lambda: [0.0, 0.0]))

    @contextmanager
    def part(self, name: str) -> Iterator[None]:
        wall_start, cpu_start = time.perf_counter(), time.process_time()
        yield
        spent = self._rounds[-1][name]
        spent[0] += (time.process_time() - cpu_start) * 1e3
        spent[1] += (time.perf_counter() - wall_start) * 1e3

    def medians(self) -> dict[str, Timing]:
        """Per part, in the order first seen: the medians over the rounds of its CPU and wall times."""
        names = dict.fromkeys(name for spent in self._rounds for name in spent)
        return {
            name: Timing(
                statistics.median(spent[name][0] for spent in self._rounds),
                statistics.median(spent[name][1] for spent in self._rounds),
            )
            for name in names
        }


def load_average() -> str:
    """The 1, 5 and 15 minute load averages and the core count, to print with every table."""
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} / {five:.2f} / {fifteen:.2f} (1 / 5 / 15 min) on {os.cpu_count()} cores"


def print_table(headers: Sequence[str], rows: Sequence[Sequence[object]]) -> None:
    """Prints a Markdown table, so the output can be pasted into docs and issue notes as is."""
    cells = [[f"{c:.3g}" if isinstance(c, float) else str(c) for c in row] for row in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) for i, h in enumerate(headers)]
    print("| " + " | ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True)) + " |")
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in cells:
        print("| " + " | ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) + " |")
