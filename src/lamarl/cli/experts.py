"""``lamarl experts collect``: expert demonstrations for AIRL, resumable, in the learner's observation layout."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from lamarl.cli.common import JsonOpt, SeedOpt, emit_json, set_threads, shape_names, shapes_option, stderr
from lamarl.errors import ConfigError, LamarlError, check_output
from lamarl.methods import CONTROLLERS


class CollectionInterrupted(LamarlError):
    """Ctrl-C during a collection: the finished chunks stay on disk and the same command resumes."""

    exit_code = 130


experts_app = typer.Typer(help="Expert demonstrations (o, a, o') for AIRL.")


@experts_app.command("collect")
def collect(
    out: Path = typer.Option(..., "-o", "--out", help="expert directory (rerun the command to resume it)"),
    shapes: list[str] = shapes_option("A..Z", "shapes the episodes draw from, as in training"),
    pairs: int = typer.Option(1_500_000, "--pairs", min=1, help="(o, a) pairs to collect (the paper: 1.5e6)"),
    controller: str = typer.Option("meanshift", "--controller", help="the expert (the paper: meanshift)"),
    obs_layout: str = typer.Option(
        "official", "--obs-layout", help="paper | official: the learner's (tuned: official)"
    ),
    envs: int = typer.Option(8, "--envs", min=1, help="episodes simulated in parallel (one chunk)"),
    episode_length: int = typer.Option(200, "--episode-length", min=1),
    robots: int = typer.Option(30, "--robots", min=1, help="swarm size n_robot"),
    seed: int = SeedOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Run a controller on randomised shapes and store what it saw and did, chunk by chunk."""
    from lamarl.learn.experts import collect_experts, expert_spec
    from lamarl.provenance import provenance
    from lamarl.tasks.assembly import AssemblyConfig

    set_threads("cpu")
    check_output(out, "-o/--out", directory=True)
    if controller not in CONTROLLERS or CONTROLLERS[controller].needs_bundle:
        choices = ", ".join(n for n, c in CONTROLLERS.items() if not c.needs_bundle)
        raise ConfigError(f"--controller must be one of {choices}, got {controller!r}")
    if obs_layout not in ("paper", "official"):
        raise ConfigError(f"--obs-layout must be 'paper' or 'official', got {obs_layout!r}")
    names = shape_names(shapes)
    task = AssemblyConfig(obs_layout=obs_layout, shapes=tuple(names), n_robots=robots, max_steps=episode_length)
    task.check_shapes(names)
    command = provenance()["command"] or "lamarl experts collect"
    spec = expert_spec(
        task, controller=controller, pairs=pairs, envs=envs, episode_length=episode_length, seed=seed, command=command
    )
    chunk = (
        f"{spec.chunks} chunk{'s' if spec.chunks != 1 else ''} of {spec.rows_per_chunk:,} pairs "
        f"(a chunk is {spec.envs} whole episodes: {spec.envs} envs x {robots} robots x {episode_length} steps)"
    )
    if not json_out:
        stderr.print(f"collecting {chunk} -> {out}", markup=False, highlight=False)
    done = [0]

    def advance(finished: int, total: int) -> None:
        done[0] = finished
        bar.update(job, completed=finished)

    try:
        with Progress(
            TextColumn("[bold]experts"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("chunks"),
            TimeRemainingColumn(),
            console=stderr,
        ) as bar:
            job = bar.add_task("experts", total=spec.chunks)
            spec = collect_experts(out, spec, progress=advance)
    except KeyboardInterrupt:
        raise CollectionInterrupted(
            f"interrupted: {done[0]} of {spec.chunks} chunks are complete in {out}; "
            "run the same command again to resume (finished chunks are kept)"
        ) from None
    doc = {
        "out": str(out),
        "controller": spec.controller,
        "pairs": spec.chunks * spec.rows_per_chunk,
        "chunks": spec.chunks,
        "obs_layout": obs_layout,
        "seed": spec.seed,
        "command": spec.command,
    }
    if json_out:
        emit_json(doc)
    else:
        rounded = f" (--pairs {pairs:,} rounded up to whole chunks)" if doc["pairs"] != pairs else ""
        stderr.print(
            f"{doc['pairs']:,} pairs in {chunk}{rounded} -> {out}; "
            f"train with: lamarl train --method airl --experts {out}",
            markup=False,
            highlight=False,
        )


def register(app: typer.Typer) -> None:
    app.add_typer(experts_app, name="experts")
