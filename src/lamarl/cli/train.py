"""``lamarl train``: MADDPG with the prior regulariser, resumable, with progress on a terminal or in a log."""

from __future__ import annotations

import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from lamarl.cli.common import (
    JsonOpt,
    emit_json,
    parse_set,
    set_threads,
    shape_names,
    shapes_option,
    stderr,
    swarm_fields,
)
from lamarl.device import has_native_bf16
from lamarl.errors import ConfigError, validation_message
from lamarl.runs import default_run_dir


def _progress_bar() -> Progress:
    return Progress(
        TextColumn("[bold]train"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("episodes"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[status]}"),
        console=stderr,
        transient=False,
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
                print(
                    f"train: episode {done}/{total}  {info.get('wall_seconds', 0):.0f} s  {_status(info)}",
                    file=sys.stderr,
                    flush=True,
                )

        trainer.progress = log_line
        summary = trainer.run()
    else:
        with _progress_bar() as bar:
            job = bar.add_task("train", total=trainer.cfg.episodes, completed=trainer.episode, status="")
            trainer.progress = lambda done, total, info: bar.update(
                job, completed=min(done, total), status=_status(info)
            )
            summary = trainer.run()
    curves = write_learning_curves(trainer.run_dir)
    if curves:
        summary["learning_curves"] = str(curves)
    if json_out:
        emit_json(summary)
    else:
        Console().print(
            f"done: {summary['episodes_done']} episodes in {summary['wall_seconds']:.1f} s of rollouts and updates "
            f"({summary['seconds_per_episode']:.3f} s/episode), plus "
            f"{summary['timing_seconds'].get('evaluation', 0.0):.1f} s of periodic evaluations; "
            f"run directory {summary['run_dir']}"
        )
    return summary


def write_learning_curves(directory: Path) -> Path | None:
    """``learning_curves.png`` from the run's ``eval.csv``: M1, M2 and collisions of each evaluation shape."""
    from lamarl.learn.run_log import read_eval_log
    from lamarl.viz import plot_curves

    rows = read_eval_log(directory)
    if len(rows) < 2:
        return None
    episodes = [r["episode"] for r in rows]
    shapes = sorted({k.split("/")[0] for k in rows[0] if k.endswith("/m1") and not k.startswith("mean")})
    panels = {
        "coverage M1": {s: [r[f"{s}/m1"] for r in rows] for s in shapes},
        "uniformity M2 (variance)": {s: [r[f"{s}/m2"] for r in rows] for s in shapes},
        "colliding pairs (sum over eval steps and starts)": {s: [r[f"{s}/collisions"] for r in rows] for s in shapes},
    }
    return plot_curves(episodes, panels, directory / "learning_curves.png", "training episode")


def _opt(name: str, flag: str, **kw):
    """An option whose default and help come from :class:`~lamarl.learn.config.TrainConfig` (unset: the
    config's default or the preset's value)."""
    from lamarl.learn.config import field_help

    return typer.Option(None, flag, help=field_help(name), show_default=False, **kw)


#: what ``--resume`` takes from the command line; every other setting is the run's own (its config.json)
RESUME_TAKES = ("resume", "episodes", "threads", "log_every", "json_out")


def _refuse_beside_resume(ctx: typer.Context) -> None:
    """A resumed run keeps its settings: a flag it would ignore is refused rather than dropped."""
    ignored = [
        "/".join([p.opts[0], *p.secondary_opts])
        for p in ctx.command.params
        if p.name not in RESUME_TAKES and getattr(ctx.get_parameter_source(p.name), "name", None) == "COMMANDLINE"
    ]
    if ignored:
        takes = ", ".join(p.opts[0] for p in ctx.command.params if p.name in RESUME_TAKES[1:])
        raise ConfigError(
            f"--resume continues a run with the settings it started with, so it cannot honour {', '.join(ignored)}; "
            f"it takes {takes} (start a new run with --out for other settings)"
        )


def train(
    ctx: typer.Context,
    method: str | None = _opt("method", "--method"),
    functions: str | None = _opt("functions", "--functions"),
    preset: str | None = _opt("preset", "--preset"),
    episodes: int | None = _opt("episodes", "--episodes", min=1),
    envs: int | None = _opt("envs", "--envs", min=1),
    seed: int | None = _opt("seed", "--seed"),
    out: Path | None = typer.Option(
        None, "--out", help="run directory (default runs/assembly__<method>__<bundle>__<seed>__<time>)"
    ),
    resume: Path | None = typer.Option(None, "--resume", help="continue the run in this directory"),
    eval_every: int | None = _opt("eval_every", "--eval-every", min=1),
    checkpoint_every: int | None = _opt("checkpoint_every", "--checkpoint-every", min=1),
    keep_best: bool | None = _opt("keep_best", "--keep-best/--keep-last"),
    log_every: int = typer.Option(
        50, "--log-every", min=1, help="a plain progress line every N episodes when stderr is not a terminal"
    ),
    episode_length: int | None = _opt("episode_length", "--episode-length", min=1),
    batch_size: int | None = _opt("batch_size", "--batch-size", min=1),
    updates_per_episode: int | None = _opt("updates_per_episode", "--updates-per-episode", min=0),
    alpha: float | None = _opt("alpha", "--alpha", min=0.0),
    obs_layout: str | None = _opt("obs_layout", "--obs-layout"),
    shapes: list[str] | None = shapes_option(None, "training shapes (default A..Z)"),
    robots: int | None = typer.Option(None, "--robots", min=1, help="swarm size n_robot (default 30)"),
    setting: str | None = typer.Option(
        None,
        "--setting",
        help="simulation | real-robots (the paper's 8 robots: collision distance 0.5 m, r_sense 0.9 m)",
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        help="a YAML or JSON file of TrainConfig fields (task fields under 'task:'); flags given beside it win",
    ),
    settings: list[str] = typer.Option(
        [],
        "--set",
        help="any TrainConfig field, KEY=VALUE (JSON value); task.KEY=VALUE for the task, e.g. --set gamma=0.99 --set task.area=2.0",
    ),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads"),
    experts: Path | None = _opt("experts", "--experts"),
    precision: str | None = _opt("precision", "--precision"),
    device: str | None = _opt("device", "--device"),
    json_out: bool = JsonOpt,
) -> None:
    """Train a shared-parameter MADDPG policy for shape assembly; --resume continues a run."""
    from lamarl.errors import check_output
    from lamarl.learn.config import preset_values, read_config_file, write_config_file
    from lamarl.learn.train import TrainConfig, Trainer
    from lamarl.shapes import LETTERS
    from lamarl.tasks.assembly import AssemblyConfig

    set_threads(device or "cpu", threads)
    if resume is not None:
        _refuse_beside_resume(ctx)
        trainer = Trainer.resume(resume, episodes=episodes)
        stderr.print(f"resuming {resume} at episode {trainer.episode}/{trainer.cfg.episodes}")
        _warn_emulated_bf16(trainer.cfg)
        _run(trainer, json_out, log_every)
        return
    if obs_layout not in (None, "paper", "official"):
        raise ConfigError(f"--obs-layout must be 'paper' or 'official', got {obs_layout!r}")
    given = dict(
        method=method,
        functions=functions,
        preset=preset,
        episodes=episodes,
        envs=envs,
        seed=seed,
        eval_every=eval_every,
        checkpoint_every=checkpoint_every,
        keep_best=keep_best,
        episode_length=episode_length,
        batch_size=batch_size,
        updates_per_episode=updates_per_episode,
        device=device,
        alpha=alpha,
        precision=precision,
        obs_layout=obs_layout,
        experts=str(experts) if experts else None,
    )
    top, task_fields = parse_set(settings)
    from_file = read_config_file(config) if config is not None else {}
    file_task = from_file.pop("task", None) or {}
    fields = {**from_file, **{k: v for k, v in given.items() if v is not None}, **top}
    task_given = {
        "shapes": shape_names(shapes) if shapes is not None else None,
        **swarm_fields(setting, robots, None, None),
    }
    task_fields = {**file_task, **{k: v for k, v in task_given.items() if v is not None}, **task_fields}
    try:
        layout = fields.get("obs_layout") or preset_values(fields.get("preset", "tuned"))["obs_layout"]
        task = AssemblyConfig(
            **{
                "obs_layout": layout,
                "shapes": LETTERS,
                "max_steps": fields.get("episode_length", TrainConfig.model_fields["episode_length"].default),
                **task_fields,
            }
        )
        cfg = TrainConfig(**fields, task=task)
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"invalid option {validation_message(exc)}") from None
    source = f"experts-{Path(cfg.experts).name}" if cfg.experts else Path(cfg.functions).name  # what teaches
    directory = out or default_run_dir("assembly", cfg.method, source, cfg.seed)
    check_output(directory, "--out", directory=True)
    if experts is not None and not experts.is_dir():
        raise ConfigError(f"--experts {str(experts)!r} is no directory of demonstrations (lamarl experts collect)")
    cfg.task.check_shapes(cfg.task.shapes)  # before the bundle's sandboxed check, which takes seconds
    trainer = Trainer(cfg, directory, unique=out is None)
    if config is not None and config.suffix.lower() != ".json":  # config.json is always there
        write_config_file(cfg, trainer.run_dir / f"config{config.suffix.lower()}")
    taught = f"reward from the experts in {cfg.experts}" if cfg.experts else f"bundle {cfg.functions}"
    stderr.print(f"training {cfg.method} ({cfg.preset} preset, {taught}) -> {trainer.run_dir}", markup=False)
    for warning in trainer.warnings:
        stderr.print(f"warning: {warning}", markup=False, highlight=False)
    _warn_emulated_bf16(cfg)
    _run(trainer, json_out, log_every)


def _warn_emulated_bf16(cfg) -> None:
    if cfg.precision == "bf16" and not has_native_bf16(cfg.device):
        stderr.print(
            f"warning: precision bf16 on {cfg.device}, which has no native bf16 matmuls: the updates are emulated "
            "and run several times slower than fp32 (use the default fp32 here)"
        )


def register(app: typer.Typer) -> None:
    app.command("train")(train)
