"""Table I side by side: several methods x shapes, next to the numbers the paper reports.

A method is ``meanshift``, ``rule``, ``random``, ``prior`` (the bundle's prior policy alone), or a
trained policy: ``shipped``, a run directory or a policy file. Every method runs the same protocol
(:func:`lamarl.evaluate.evaluate_shapes`: fixed pose, ``steps`` steps, mean (std) over the steps).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from lamarl.errors import ConfigError
from lamarl.evaluate import COLUMNS, ShapeResult, average_row, evaluate_sequence, evaluate_shapes
from lamarl.tables import markdown

#: The paper's Table I: M1 and M2, mean (std) over 300 steps, 30 robots. "Avg" is over all 26 letters.
#: Its M2 is on a normalised scale (see lamarl.metrics); compare M2 trends, not values.
PAPER_TABLE_I = {
    "LAMARL": {
        "R": ((0.55, 0.07), (0.12, 0.10)),
        "L": ((0.61, 0.10), (0.12, 0.10)),
        "plus": ((0.54, 0.08), (0.14, 0.09)),
        "B": ((0.54, 0.06), (0.12, 0.07)),
        "O": ((0.54, 0.10), (0.12, 0.07)),
        "T": ((0.59, 0.06), (0.10, 0.08)),
        "Avg": ((0.5837, 0.07), (0.1189, 0.08)),
    },
    "Mean-shift": {
        "R": ((0.55, 0.06), (0.12, 0.08)),
        "L": ((0.63, 0.10), (0.10, 0.09)),
        "plus": ((0.55, 0.09), (0.13, 0.13)),
        "B": ((0.53, 0.06), (0.13, 0.08)),
        "O": ((0.52, 0.07), (0.13, 0.07)),
        "T": ((0.60, 0.07), (0.09, 0.08)),
        "Avg": ((0.5815, 0.07), (0.1211, 0.08)),
    },
    "MDR": {
        "R": ((0.54, 0.06), (0.13, 0.10)),
        "L": ((0.55, 0.10), (0.15, 0.11)),
        "plus": ((0.48, 0.06), (0.19, 0.09)),
        "B": ((0.52, 0.07), (0.15, 0.11)),
        "O": ((0.53, 0.09), (0.13, 0.12)),
        "T": ((0.57, 0.07), (0.15, 0.08)),
        "Avg": ((0.5634, 0.07), (0.1533, 0.09)),
    },
    "AIRL": {
        "R": ((0.53, 0.07), (0.17, 0.09)),
        "L": ((0.53, 0.12), (0.20, 0.13)),
        "plus": ((0.49, 0.09), (0.20, 0.12)),
        "B": ((0.50, 0.08), (0.18, 0.10)),
        "O": ((0.53, 0.12), (0.13, 0.09)),
        "T": ((0.54, 0.07), (0.18, 0.09)),
        "Avg": ((0.5411, 0.08), (0.1821, 0.10)),
    },
}


#: a method resolved: its controller factory and the task it is evaluated on
Resolved = dict[str, tuple[Callable, object]]


def resolve_methods(methods: list[str], shapes: list[str]) -> Resolved:
    """Every method's controller and task, with every shape loaded at that task's size: a misspelt method or
    shape fails here, before any evaluation, not after some."""
    from lamarl.methods import resolve
    from lamarl.tasks.assembly import AssemblyConfig

    if not methods:
        raise ConfigError("no method to compare")
    resolved = {}
    for method in methods:
        make, config = resolve(method)
        config = (config or AssemblyConfig()).model_copy(update={"max_steps": None})
        config.check_shapes(shapes)
        resolved[method] = make, config
    return resolved


def compare(methods: list[str], shapes: list[str], **options) -> dict[str, list[ShapeResult]]:
    """Evaluate every method on every shape in one protocol (:func:`evaluate_methods`), all resolved first."""
    return evaluate_methods(resolve_methods(methods, shapes), shapes, **options)


def evaluate_methods(
    resolved: Resolved,
    shapes: list[str],
    *,
    protocol: str = "per-shape",
    steps: int = 300,
    seed: int = 0,
    n_envs: int = 1,
    device: str = "cpu",
    progress: Callable[[str, str], None] | None = None,
) -> dict[str, list[ShapeResult]]:
    """Every resolved method on every shape in one protocol; each list ends with the ``Avg`` row."""
    table: dict[str, list[ShapeResult]] = {}
    for method, (make, config) in resolved.items():
        if protocol == "sequential":
            results, _, _ = evaluate_sequence(
                make, shapes, config, steps_per_shape=steps, seed=seed, n_envs=n_envs, device=device
            )
            if progress:
                for shape in shapes:
                    progress(method, shape)
        else:
            results, _ = evaluate_shapes(
                make,
                shapes,
                config,
                steps=steps,
                seed=seed,
                n_envs=n_envs,
                device=device,
                progress=(lambda shape, m=method: progress(m, shape)) if progress else None,
            )
        table[method] = results + ([average_row(results)] if len(results) > 1 else [])
    return table


def to_markdown(table: dict[str, list[ShapeResult]], command: str) -> str:
    """M1, M2 (paper definition), collisions per method, then the paper's Table I for reference."""
    methods = list(table)
    shapes = [r.shape for r in table[methods[0]]]
    from lamarl.provenance import machine

    lines = [
        f"Produced by `{command}` on {machine()}.",
        "",
        "Ours: M1 and M2 mean (std) over the steps; colliding pairs per step (mean over the steps, and over the last 100).",
        "",
    ]
    for title, cell in COLUMNS.items():
        rows = [[shape, *(cell(table[m][i]) for m in methods)] for i, shape in enumerate(shapes)]
        lines += [f"### {title}", "", markdown(["shape", *methods], rows)]
    lines.append(paper_table_markdown())
    return "\n".join(lines)


def paper_table_markdown() -> str:
    """The paper's Table I, for reference beside ours."""
    paper_methods = list(PAPER_TABLE_I)
    rows = [
        [
            shape,
            *(f"{m1} ({s1}) / {m2} ({s2})" for m in paper_methods for (m1, s1), (m2, s2) in [PAPER_TABLE_I[m][shape]]),
        ]
        for shape in PAPER_TABLE_I["LAMARL"]
    ]
    return "\n".join(
        [
            "### The paper's Table I (M1 / M2, mean (std); its Avg is over the 26 letters)",
            "",
            markdown(["shape", *paper_methods], rows),
        ]
    )


def write_report(table: dict[str, list[ShapeResult]], directory: Path, command: str) -> tuple[Path, Path]:
    directory.mkdir(parents=True, exist_ok=True)
    md = directory / "table.md"
    md.write_text(to_markdown(table, command))
    js = directory / "table.json"
    js.write_text(
        json.dumps(
            {
                "command": command,
                "results": {m: [r.to_dict() for r in rs] for m, rs in table.items()},
                "paper_table_i": PAPER_TABLE_I,
            },
            indent=2,
        )
    )
    return md, js
