"""Result tables: the rows are built once, then rendered as markdown (files) or by the CLI (terminal)."""

from __future__ import annotations

from collections.abc import Sequence


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A GitHub markdown table, one line per row, ending in a newline."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def result_rows(results: Sequence, show_reward: bool = False) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the paper's Table I for one method: a row per shape, M1 / M2 mean (std), collisions."""
    from lamarl.evaluate import COLUMNS

    header = ["shape", *COLUMNS, *(("mean reward",) if show_reward else ())]
    rows = [
        [r.shape, *(cell(r) for cell in COLUMNS.values()), *((f"{r.mean_reward:.3f}",) if show_reward else ())]
        for r in results
    ]
    return header, rows
