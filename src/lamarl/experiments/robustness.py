"""How methods degrade under the faults of real robots (:mod:`lamarl.faults`): every method under every fault
of a grid, on the same shapes, protocol and seed, as one table and one figure.

Each (fault, method) result is written to ``robustness.json`` as soon as it is measured, so that a cut run
resumes where it stopped; the table and the figure are rebuilt from that file.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from lamarl.errors import ConfigError
from lamarl.evaluate import average_row, evaluate_sequence, evaluate_shapes
from lamarl.faults import FaultConfig
from lamarl.tables import markdown


def fault_grid(steps: int) -> dict[str, FaultConfig]:
    """The faults the issue of real robots asks for, by label; the dead robot stops halfway through the first
    shape (``steps // 2``), inside the assembled swarm, so that the others must go around it from then on."""
    F = FaultConfig
    return {
        "none": F(),
        "position σ 1 cm": F(position_noise=0.01),
        "position σ 2 cm": F(position_noise=0.02),
        "position σ 5 cm": F(position_noise=0.05),
        "velocity σ 5 cm/s": F(velocity_noise=0.05),
        "velocity σ 10 cm/s": F(velocity_noise=0.10),
        "sensing delay 1": F(sensing_delay=1),
        "sensing delay 2": F(sensing_delay=2),
        "sensing delay 3": F(sensing_delay=3),
        "actuation delay 1": F(actuation_delay=1),
        "actuation delay 2": F(actuation_delay=2),
        "actuation delay 3": F(actuation_delay=3),
        "messages lost 10 %": F(message_drop=0.1),
        "messages lost 30 %": F(message_drop=0.3),
        "half control rate": F(control_period=2),
        "one dead robot": F(dead_robots=1, dead_after=steps // 2),
    }


def resolve_for_setting(methods: list[str], shapes: list[str], swarm: dict) -> dict[str, tuple[Callable, object]]:
    """Each method's controller factory and task: controllers on the ``swarm`` fields' task, trained policies on
    their own, which must be the same swarm (robots and radii)."""
    from lamarl.methods import resolve
    from lamarl.tasks.assembly import AssemblyConfig

    if not methods:
        raise ConfigError("no method to measure")
    base = AssemblyConfig().with_swarm(**swarm) if swarm else AssemblyConfig()
    resolved = {}
    for method in methods:
        make, config = resolve(method)
        if config is None:
            config = base
        elif (config.n_robots, config.r_avoid, config.r_sense) != (base.n_robots, base.r_avoid, base.r_sense):
            raise ConfigError(
                f"{method} was trained for {config.n_robots} robots at r_avoid {config.r_avoid} m, r_sense "
                f"{config.r_sense} m, not this setting's {base.n_robots} at {base.r_avoid} m, {base.r_sense} m"
            )
        config = config.model_copy(update={"max_steps": None})
        config.check_shapes(shapes)
        resolved[method] = make, config
    return resolved


def run_robustness(
    resolved: dict[str, tuple[Callable, object]],
    shapes: list[str],
    out: Path,
    *,
    faults: dict[str, FaultConfig],
    protocol: str = "sequential",
    steps: int = 300,
    seed: int = 0,
    command: str = "",
    progress: Callable[[str, str, bool], None] | None = None,
) -> dict:
    """Measure every method under every fault (those already in ``out/robustness.json`` for the same settings are
    kept); returns that document: ``{"command", "settings", "results": {fault: {method: Avg row}}}``."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "robustness.json"
    settings = {"protocol": protocol, "steps": steps, "seed": seed, "shapes": shapes, "methods": list(resolved)}
    doc = {"command": command, "settings": settings, "faults": {}, "results": {}}
    if path.is_file():
        try:
            kept = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path} is not a robustness record ({exc}): move it away to start afresh") from None
        if kept.get("settings", {}) | {"methods": list(resolved)} != settings:
            raise ConfigError(f"{path} holds another protocol, steps, seed or shapes: use another -o to start afresh")
        doc["results"] = kept.get("results", {})
    for label, fault in faults.items():
        doc["faults"][label] = fault.model_dump()
        for method, (make, config) in resolved.items():
            done = method in doc["results"].get(label, {})
            if progress:
                progress(label, method, done)
            if done:
                continue
            if protocol == "sequential":
                rows, _, _ = evaluate_sequence(make, shapes, config, steps_per_shape=steps, seed=seed, faults=fault)
            else:
                rows, _ = evaluate_shapes(make, shapes, config, steps=steps, seed=seed, faults=fault)
            doc["results"].setdefault(label, {})[method] = average_row(rows).to_dict()
            _write(path, doc)
    _write(path, doc)
    (out / "robustness.md").write_text(to_markdown(doc))
    draw_robustness(doc, out / "robustness.png")
    return doc


def _write(path: Path, doc: dict) -> None:
    scratch = path.with_suffix(".json.tmp")
    scratch.write_text(json.dumps(doc, indent=2))
    scratch.replace(path)


KEYS = (
    ("M1", "m1_mean", "{:.3f}"),
    ("M2", "m2_mean", "{:.1f}"),
    ("pairs last 100", "collisions_per_step_last_100", "{:.3f}"),
)


def to_markdown(doc: dict) -> str:
    """One row per fault: each method's M1, M2 and colliding pairs per step over the last 100 steps of a shape
    (averaged over the shapes), each with its change against the fault-free row."""
    s = doc["settings"]
    methods = s["methods"]
    lines = [
        f"Produced by `{doc['command']}`." if doc["command"] else "",
        "",
        f"{s['protocol']} protocol, {len(s['shapes'])} shapes, {s['steps']} steps per shape, seed {s['seed']}; "
        "means over the shapes. In brackets: the change against no fault (M1 in %, the others absolute).",
        "",
    ]
    base = doc["results"].get("none", {})
    header = ["fault"] + [f"{m}: {name}" for m in methods for name, _, _ in KEYS]
    rows = []
    for label in doc["faults"]:
        row = [label]
        for m in methods:
            r = doc["results"].get(label, {}).get(m)
            for name, key, fmt in KEYS:
                if r is None:
                    row.append("-")
                    continue
                cell = fmt.format(r[key])
                if label != "none" and m in base:
                    ref = base[m][key]
                    change = f"{100 * (r[key] - ref) / ref:+.0f} %" if name == "M1" and ref else f"{r[key] - ref:+.3g}"
                    cell += f" ({change})"
                row.append(cell)
        rows.append(row)
    lines.append(markdown(header, rows))
    return "\n".join(lines)


def draw_robustness(doc: dict, path: Path) -> Path:
    """Three panels (M1, M2, colliding pairs once assembled), a bar per method and fault."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = list(doc["faults"])
    methods = doc["settings"]["methods"]
    fig, axes = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True)
    width = 0.8 / len(methods)
    x = np.arange(len(labels))
    for ax, (name, key, _) in zip(axes, KEYS):
        for j, m in enumerate(methods):
            values = [doc["results"].get(label, {}).get(m, {}).get(key, np.nan) for label in labels]
            ax.bar(x + (j - (len(methods) - 1) / 2) * width, values, width, label=m)
        ax.set_ylabel(name + (" (per step)" if "pairs" in name else ""))
        ax.grid(axis="y", alpha=0.3)
    axes[-1].set_xticks(x, labels, rotation=35, ha="right", fontsize=8)
    s = doc["settings"]
    fig.suptitle(f"under faults: {s['protocol']}, {len(s['shapes'])} shapes, {s['steps']} steps each, seed {s['seed']}")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="upper right", fontsize=8, ncols=len(methods))
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
