"""``lamarl demo``: the newcomer's main job, Mean-shift and the shipped policies spelling L-A-M-A-R-L."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

from lamarl.cli.common import JsonOpt, SeedOpt, emit_json, results_table, set_threads, stderr, task_config
from lamarl.errors import check_output
from lamarl.runs import default_run_dir
from lamarl.tables import results_markdown

#: the methods' names in the figure
LABELS = {
    "meanshift": "Mean-shift",
    "lamarl": "LAMARL: paper",  # shipped: the paper's functions
    "generated": "LAMARL: generated",  # shipped-generated: functions no person wrote
}


def demo(
    out: Path | None = typer.Option(None, "--out", help="run directory (default runs/assembly__demo__<seed>__<time>)"),
    seed: int = SeedOpt,
    steps: int = typer.Option(200, "--steps", min=1, help="steps per shape"),
    gif: bool = typer.Option(True, "--gif/--no-gif", help="a GIF per method"),
    mp4: bool = typer.Option(False, "--mp4", help="also an MP4 per method (needs lamarl[video])"),
    fps: float = typer.Option(15, "--fps", min=0.1, help="animation frames per second (a frame every 5 steps)"),
    size: int = typer.Option(480, "--size", min=64, help="animation width and height in pixels"),
    json_out: bool = JsonOpt,
) -> None:
    """The newcomer's main job: no arguments, no API key, no GPU. Mean-shift, the shipped LAMARL policy and
    the policy trained on functions no person wrote (shipped-generated) assemble the letters L-A-M-A-R-L in
    turn; writes trajectories.png (a row per method, the paper's Fig. 5), a trajectory PNG and GIF per method
    and a metrics table into a run directory."""
    from lamarl.evaluate import evaluate_sequence
    from lamarl.learn.policy_file import SHIPPED, SHIPPED_POLICY
    from lamarl.methods import resolve
    from lamarl.provenance import machine
    from lamarl.viz import assembly_title, plot_assembly_grid, require_video_writer, trajectory_row, write_media

    if mp4:
        require_video_writer()
    set_threads("cpu")
    shapes = list("LAMARL")  # the swarm spells the project name
    directory = out or default_run_dir("assembly", "demo", seed)
    check_output(directory, "--out", directory=True)
    directory.mkdir(parents=True, exist_ok=True)
    methods = {"meanshift": (resolve("meanshift")[0], task_config(30, 0.1, 0.4, "area"))}
    if SHIPPED_POLICY.is_file():
        methods["lamarl"] = resolve("shipped")
    else:
        stderr.print("[demo] no shipped policy in this installation; showing Mean-shift only")
    if SHIPPED["shipped-generated"].is_file():
        methods["generated"] = resolve("shipped-generated")
    command = f"lamarl demo --seed {seed} --steps {steps}"
    doc = {"command": command, "run_dir": str(directory), "shapes": shapes, "methods": {}, "media": []}
    report = [f"Produced by `{command}` on {machine()} (30 robots, {steps} steps per shape, shapes in sequence).\n"]
    console = Console(stderr=json_out)
    rows = []
    for name, (make, config) in methods.items():
        stderr.print(f"[demo] {name}: shapes {' -> '.join(shapes)}")
        results, run, task = evaluate_sequence(make, shapes, config, steps_per_shape=steps, seed=seed, record=True)
        doc["media"] += write_media(
            [(run, task.regions)],
            steps,
            config.r_avoid,
            png=directory / f"{name}_trajectories.png",
            gif=directory / f"{name}.gif" if gif else None,
            mp4=directory / f"{name}.mp4" if mp4 else None,
            title=name,
            fps=fps,
            size=size,
            results=results,
            seed=seed,
        )
        rows.append(trajectory_row(LABELS[name], [(run, task.regions)], steps, config.r_avoid, results))
        doc["methods"][name] = [r.to_dict() for r in results]
        report.append(f"## {name}\n\n{results_markdown(results)}")
        console.print(results_table(name, results))
    title = assembly_title([row.name for row in rows], shapes, steps, sequential=True, seed=seed)
    doc["figure"] = str(plot_assembly_grid(rows, directory / "trajectories.png", title=title))
    doc["media"].append(doc["figure"])
    (directory / "metrics.md").write_text("\n".join(report))
    (directory / "metrics.json").write_text(json.dumps(doc, indent=2))
    if json_out:
        emit_json(doc)
        return
    console.print(f"run directory: {directory}")


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
