"""``lamarl train``: MADDPG with the prior regulariser, resumable, with progress on a terminal or in a log."""

from __future__ import annotations

import json
import sys
from datetime import datetime
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from lamarl.cli.common import DeviceOpt, JsonOpt, SeedOpt, emit_json, pydantic_message, set_threads, stderr
from lamarl.errors import ConfigError


def _progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]train"), BarColumn(), MofNCompleteColumn(), TextColumn("episodes"),
        TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(), TextColumn("{task.fields[status]}"),
        console=stderr, transient=False,
    )


def _status(info: dict) -> str:
    status = f"{info.get('steps_per_s', 0):,.0f} steps/s  reward {info.get('reward_mean', 0):.3f}"
    if "mean/m1" in info:
        status += f"  eval M1 {info['mean/m1']:.3f} M2 {info['mean/m2']:.1f}"
    return status


def _run(trainer, json_out: bool, log_every: int = 50) -> dict:
    if not stderr.is_terminal:  # a log file: plain lines, one every log_every episodes
        last = [trainer.episode // log_every]

        def log_line(done: int, total: int, info: dict) -> None:
            if done // log_every > last[0] or done >= total:
                last[0] = done // log_every
                print(f"train: episode {done}/{total}  {info.get('wall_seconds', 0):.0f} s  {_status(info)}",
                      file=sys.stderr, flush=True)

        trainer.progress = log_line
        summary = trainer.run()
    else:
        with _progress_bar() as bar:
            job = bar.add_task("train", total=trainer.cfg.episodes, completed=trainer.episode, status="")
            trainer.progress = lambda done, total, info: bar.update(job, completed=min(done, total), status=_status(info))
            summary = trainer.run()
    curves = write_learning_curves(trainer.run_dir)
    if curves:
        summary["learning_curves"] = str(curves)
    if json_out:
        emit_json(summary)
    else:
        Console().print(f"done: {summary['episodes_done']} episodes in {summary['wall_seconds']:.1f} s "
                        f"({summary['seconds_per_episode']:.3f} s/episode); run directory {summary['run_dir']}")
    return summary


def write_learning_curves(directory: Path) -> Optional[Path]:
    """``learning_curves.png`` from the run's ``eval.csv``: M1, M2 and collisions of each evaluation shape."""
    import csv

    from lamarl.viz import plot_curves

    path = directory / "eval.csv"
    if not path.is_file():
        return None
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    if len(rows) < 2:
        return None
    episodes = [float(r["episode"]) for r in rows]
    shapes = sorted({k.split("/")[0] for k in rows[0] if k.endswith("/m1") and not k.startswith("mean")})
    panels = {
        "coverage M1": {s: [float(r[f"{s}/m1"]) for r in rows] for s in shapes},
        "uniformity M2 (variance)": {s: [float(r[f"{s}/m2"]) for r in rows] for s in shapes},
        "colliding pairs (sum over eval steps)": {s: [float(r[f"{s}/collisions"]) for r in rows] for s in shapes},
    }
    return plot_curves(episodes, panels, directory / "learning_curves.png", "training episode")


def _parse_set(items: list[str]) -> tuple[dict, dict]:
    """``--set key=value`` pairs -> (TrainConfig fields, task fields); values are JSON or plain strings."""
    top, task = {}, {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        if key.startswith("task."):
            task[key[5:]] = value
        else:
            top[key] = value
    return top, task


def train(
    method: str = typer.Option("lamarl", "--method", help="lamarl (prior + bundle reward) | no-prior | mdr"),
    functions: Optional[str] = typer.Option(None, "--functions", help="function bundle (default: paper; mdr for --method mdr)"),
    preset: str = typer.Option("tuned", "--preset", help="tuned (the authors' code made collision-free, docs/study_collisions.md; default, it trained the shipped policies) | official (the authors' code) | paper (the values the paper states)"),
    episodes: Optional[int] = typer.Option(None, "--episodes", min=1, help="training episodes (default 3000)"),
    envs: int = typer.Option(8, "--envs", min=1, help="parallel environments"),
    seed: int = SeedOpt,
    out: Optional[Path] = typer.Option(None, "--out", help="run directory (default runs/assembly__<method>__<bundle>__<seed>__<time>)"),
    resume: Optional[Path] = typer.Option(None, "--resume", help="continue the run in this directory"),
    eval_every: int = typer.Option(100, "--eval-every", min=1, help="evaluate every N episodes"),
    checkpoint_every: int = typer.Option(50, "--checkpoint-every", min=1, help="checkpoint every N episodes"),
    log_every: int = typer.Option(50, "--log-every", min=1, help="a plain progress line every N episodes when stderr is not a terminal"),
    episode_length: int = typer.Option(200, "--episode-length", min=1),
    batch_size: int = typer.Option(512, "--batch-size", min=1),
    updates_per_episode: int = typer.Option(20, "--updates-per-episode", min=0),
    alpha: Optional[float] = typer.Option(None, "--alpha", min=0.0, help="prior weight in the actor loss (default: preset)"),
    obs_layout: Optional[str] = typer.Option(None, "--obs-layout", help="paper (190 numbers) | official (192; default: preset)"),
    shapes: Optional[str] = typer.Option(None, "--shapes", help="training shapes: comma list of letters, plus, image files (default A..Z)"),
    robots: int = typer.Option(30, "--robots", min=1, help="swarm size n_robot"),
    settings: list[str] = typer.Option([], "--set", help="any TrainConfig field, KEY=VALUE (JSON value); task.KEY=VALUE for the task, e.g. --set gamma=0.99 --set task.area=2.0"),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads"),
    precision: str = typer.Option("fp32", "--precision", help="fp32 | bf16 (autocast matmuls in updates: faster)"),
    device: str = DeviceOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Train a shared-parameter MADDPG policy for shape assembly; --resume continues a run."""
    from lamarl.learn.train import METHODS, PRESETS, Trainer, TrainConfig
    from lamarl.shapes import LETTERS, parse_shape_list
    from lamarl.tasks.assembly import AssemblyConfig

    set_threads(device, threads)
    if resume is not None:
        trainer = Trainer.resume(resume, episodes=episodes)
        stderr.print(f"resuming {resume} at episode {trainer.episode}/{trainer.cfg.episodes}")
        _run(trainer, json_out, log_every)
        return
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if obs_layout not in (None, "paper", "official"):
        raise ConfigError(f"--obs-layout must be 'paper' or 'official', got {obs_layout!r}")
    top, task_fields = _parse_set(settings)
    layout = obs_layout or top.get("obs_layout") or PRESETS[preset]["obs_layout"]
    fields = dict(
        method=method, functions=functions, preset=preset, episodes=episodes or 3000, envs=envs, seed=seed,
        eval_every=eval_every, checkpoint_every=checkpoint_every, episode_length=episode_length,
        batch_size=batch_size, updates_per_episode=updates_per_episode, device=device, alpha=alpha,
        precision=precision, obs_layout=layout,
    )
    fields.update(top)
    try:
        task = AssemblyConfig(
            obs_layout=layout, shapes=parse_shape_list(shapes) if shapes else LETTERS, n_robots=robots,
            max_steps=fields["episode_length"], **task_fields,
        )
        cfg = TrainConfig(**fields, task=task)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(pydantic_message(exc)) from None
    default = out is None
    directory = out or Path("runs") / f"assembly__{method}__{Path(cfg.functions).name}__{seed}__{datetime.now():%Y%m%d-%H%M%S}"
    trainer = Trainer(cfg, directory, unique=default)
    stderr.print(f"training {method} ({preset} preset, bundle {cfg.functions}) -> {trainer.run_dir}")
    _run(trainer, json_out, log_every)


def register(app: typer.Typer) -> None:
    app.command("train")(train)
