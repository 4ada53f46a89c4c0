"""Result tables: the rows are built once, then rendered as markdown (files) or by the CLI (terminal)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: What the columns mean, under every results table (terminal and markdown).
LEGEND = (
    "M1: coverage (higher is better); M2: Voronoi uniformity, the paper's formula (lower is better); "
    "M2 auth: the authors' formula. Each is the mean over the steps (and envs), with its standard deviation "
    "over the same steps in brackets. pairs: colliding pairs per step."
)
LEGEND_LAST_100 = " last100: the last 100 steps of each shape, the assembled swarm."


def rate(x: float) -> str:
    """Two decimals, or two significant digits below 0.1, so that 0.0004 pairs per step does not read 0.00."""
    if x == 0 or abs(x) >= 0.1:
        return f"{x:.2f}"
    return np.format_float_positional(x, precision=2, unique=False, fractional=False, trim="-")


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub markdown table, one line per row, ending in a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def shows_last_100(results: Sequence) -> bool:
    """The last-100-step columns say something new only where a shape runs more than 100 steps."""
    return any(r.steps > 100 for r in results)


def result_rows(
    results: Sequence, show_reward: bool = False, *, terminal: bool = False
) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the paper's Table I for one method: a row per shape, M1 / M2 mean (std), collisions.

    ``terminal``: short headers, and each mean above its (std), so that the table fits 80 columns."""
    from lamarl.evaluate import TABLE_COLUMNS

    columns = [c for c in TABLE_COLUMNS if not c.last_100 or shows_last_100(results)]
    header = ["shape", *(c.short if terminal else c.header for c in columns)]
    header += [("reward" if terminal else "mean reward")] if show_reward else []
    rows = []
    for r in results:
        cells = [c.cell(r) for c in columns]
        if terminal:
            cells = [text.replace(" (", "\n(") for text in cells]
        rows.append([r.shape, *cells, *((f"{r.mean_reward:.3f}",) if show_reward else ())])
    return header, rows


def legend(results: Sequence) -> str:
    """The legend line of a results table."""
    return LEGEND + (LEGEND_LAST_100 if shows_last_100(results) else "")


def results_markdown(results: Sequence, show_reward: bool = False) -> str:
    """A method's results as a markdown table with its legend below."""
    return markdown(*result_rows(results, show_reward)) + "\n" + legend(results) + "\n"
