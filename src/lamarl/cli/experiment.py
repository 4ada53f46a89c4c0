"""``lamarl experiment ...``: the paper's experiments as commands (``prompt-ablation`` = Table II)."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from lamarl.cli.common import JsonOpt, emit_json, set_threads, shape_names, shapes_option, stderr
from lamarl.cli.generate import (
    BaseUrlOpt,
    CacheDirOpt,
    LLMSeedOpt,
    MaxContextOpt,
    MaxSecondsOpt,
    MaxTokensOpt,
    ModelOpt,
    NoStreamOpt,
    ReplayOpt,
    RetriesOpt,
    TemperatureOpt,
    TimeoutOpt,
)
from lamarl.errors import ConfigError, check_output
from lamarl.runs import default_run_dir

WorkersOpt = typer.Option(1, "--workers", min=1, help="independent runs at once, on a local process pool")
RayOpt = typer.Option(
    None, "--ray-address", help="run on Ray: auto | HOST:PORT | local (starts one); needs lamarl[ray]"
)

experiment_app = typer.Typer(
    help="The paper's experiments (table1 and compare: Table I; prompt-ablation: Table II; prior-ablation: "
    "Fig. 6 and its sample efficiency; curves: any runs' learning curves).",
    no_args_is_help=True,
)


@experiment_app.command("prompt-ablation")
def prompt_ablation(
    model: str | None = ModelOpt,
    base_url: str | None = BaseUrlOpt,
    trials: int = typer.Option(200, "--trials", min=1, help="trials per condition"),
    concurrency: int = typer.Option(8, "--concurrency", min=1, max=64, help="generations in flight"),
    out: Path | None = typer.Option(
        None, "-o", "--out", help="run directory (default runs/assembly__prompt-ablation__<time>); rerun to resume"
    ),
    protocol: str = typer.Option(
        "official", "--protocol", help="official (as the paper ran it) | stages (with repairs)"
    ),
    max_repairs: int = typer.Option(2, "--max-repairs", min=0, max=10),
    conditions: str = typer.Option("full,no_api,no_cot,no_api_no_cot", "--conditions", help="comma-separated subset"),
    temperature: float = TemperatureOpt,
    seed: int = LLMSeedOpt,
    max_tokens: int | None = MaxTokensOpt,
    max_seconds: float = MaxSecondsOpt,
    max_context: int | None = MaxContextOpt,
    retries: int = RetriesOpt,
    no_stream: bool = NoStreamOpt,
    price_prompt: float | None = typer.Option(
        None, "--price-prompt", help="USD per million prompt tokens (cost column)"
    ),
    price_completion: float | None = typer.Option(None, "--price-completion", help="USD per million completion tokens"),
    replay: bool = ReplayOpt,
    cache_dir: Path | None = CacheDirOpt,
    timeout: float = TimeoutOpt,
    max_requests: int | None = typer.Option(
        None, "--max-requests", min=1, help="budget of live requests (default: the run's upper bound)"
    ),
    json_out: bool = JsonOpt,
) -> None:
    """Success rate of function generation with and without CoT / basic APIs, judged automatically.

    Exits with code 1 when trials were lost (server errors, time budgets): the table is written, and a
    rerun fills the lost trials in."""
    from lamarl.cli.generate import check_llm_options
    from lamarl.cli.progress import LLMProgress
    from lamarl.experiments.prompt_ablation import AblationConfig, run_prompt_ablation
    from lamarl.llm.recording import open_client

    check_llm_options(base_url, out, cache_dir)
    for flag, price in (("--price-prompt", price_prompt), ("--price-completion", price_completion)):
        if price is not None and not 0 <= price < math.inf:
            raise ConfigError(f"{flag} must be a price of 0 or more (USD per million tokens), got {price}")
    config = AblationConfig(
        model=model or "",
        trials=trials,
        concurrency=concurrency,
        protocol=protocol,
        max_repairs=max_repairs,
        conditions=tuple(c.strip() for c in conditions.split(",") if c.strip()),
        temperature=temperature,
        seed=seed,
        max_tokens=max_tokens,
        max_seconds=max_seconds,
        price_prompt_per_mtok=price_prompt,
        price_completion_per_mtok=price_completion,
    )
    out = out or default_run_dir("assembly", "prompt-ablation")
    client = open_client(
        config.model,
        out,
        base_url=base_url,
        timeout_s=timeout,
        replay=replay,
        cache_dir=cache_dir,
        max_requests=max_requests or config.max_requests(),
        max_context=max_context,
        retries=retries,
        stream=not no_stream,
    )

    def progress(record: dict) -> None:
        if record.get("lost"):
            mark = f"lost ({record['error']})"
        else:
            mark = "ok" if record["success"] else ("judged: fail" if record["generated"] else "no bundle")
        stderr.print(f"{record['condition']:>14s} trial {record['trial']:4d}: {mark}", highlight=False)

    with LLMProgress(stderr, every=30.0) as llm_progress:
        report = run_prompt_ablation(client, out, config, progress=progress, llm_progress=llm_progress)
    if json_out:
        emit_json(report.to_dict())
    else:
        typer.echo(report.markdown())
        stderr.print(f"tables: {report.files['markdown']}, {report.files['json']}")
    if report.unfinished:
        stderr.print(
            f"[red]{report.unfinished} trial(s) have no result[/red] (lost to server errors or their time budget: "
            f"{report.files['lost']}); rerun the same command to fill them in"
        )
        raise typer.Exit(1)


@experiment_app.command("robustness")
def robustness(
    methods: str = typer.Option(
        "meanshift,shipped-real-robots", "--methods", help="comma list: controllers and trained policies, as compare"
    ),
    setting: str = typer.Option(
        "real-robots",
        "--setting",
        help="simulation | real-robots: the swarm (trained policies must have been trained for it)",
    ),
    shapes: list[str] = shapes_option("A..Z,plus"),
    protocol: str = typer.Option("sequential", "--protocol", help="per-shape | sequential"),
    steps: int = typer.Option(300, "--steps", min=1, help="steps per shape"),
    seed: int = typer.Option(0, "--seed", help="the start's and the faults' seed"),
    faults: str | None = typer.Option(
        None, "--faults", help="comma list of fault labels (default: all; see --list-faults)"
    ),
    list_faults: bool = typer.Option(False, "--list-faults", help="print the fault labels and exit"),
    out: Path | None = typer.Option(
        None, "-o", "--out", help="directory for robustness.md / .json / .png; rerun to resume"
    ),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads"),
    json_out: bool = JsonOpt,
) -> None:
    """Every method under every fault of real robots (noise, delays, lost messages, half rate, a dead robot),
    with the fault-free row beside: how each degrades."""
    from lamarl.cli.common import swarm_fields
    from lamarl.evaluate import PROTOCOLS
    from lamarl.experiments.robustness import fault_grid, resolve_for_setting, run_robustness

    set_threads("cpu", threads)
    grid = fault_grid(steps)
    if list_faults:
        for label, fault in grid.items():
            typer.echo(f"{label}: {fault.describe()}")
        return
    if protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    if faults is not None:
        wanted = _names(faults, "--faults")
        unknown = [f for f in wanted if f not in grid]
        if unknown:
            raise ConfigError(f"unknown fault {unknown[0]!r}; choose from: {', '.join(grid)}")
        grid = {"none": grid["none"], **{f: grid[f] for f in wanted}}
    names = _shapes(shapes)
    method_list = _names(methods, "--methods")
    directory = out or default_run_dir("assembly", "robustness", seed)
    check_output(directory, "-o/--out", directory=True)
    resolved = resolve_for_setting(method_list, names, swarm_fields(setting, None, None, None))
    command = (
        f"lamarl experiment robustness --methods {','.join(method_list)} --setting {setting} --shapes {','.join(shapes)} "
        f"--protocol {protocol} --steps {steps} --seed {seed}" + (f" --faults '{faults}'" if faults else "")
    )
    total = len(grid) * len(method_list)
    done = []

    def progress(label: str, method: str, kept: bool) -> None:
        done.append(1)
        stderr.print(
            f"[{len(done)}/{total}] {label}: {method}{' (kept)' if kept else ''}", markup=False, highlight=False
        )

    doc = run_robustness(
        resolved, names, directory, faults=grid, protocol=protocol, steps=steps, seed=seed, command=command,
        progress=progress,
    )  # fmt: skip
    if json_out:
        emit_json({**doc, "out": str(directory)})
        return
    stderr.print(f"wrote {directory}/robustness.md, robustness.json, robustness.png", markup=False)


@experiment_app.command("compare")
def compare_methods(
    methods: str = typer.Option(
        "meanshift,shipped,prior",
        "--methods",
        help="comma list: meanshift, rule, random, prior, shipped, a run dir or a policy file",
    ),
    shapes: list[str] = shapes_option("A..Z,plus"),
    protocol: str = typer.Option(
        "per-shape", "--protocol", help="per-shape | sequential (one swarm, the shapes in turn)"
    ),
    steps: int = typer.Option(300, "--steps", min=1),
    seed: int = typer.Option(0, "--seed"),
    envs: int = typer.Option(1, "--envs", min=1, help="independent initial states per shape"),
    out: Path | None = typer.Option(None, "-o", "--out", help="directory for table.md / table.json"),
    threads: int = typer.Option(
        1, "--threads", min=1, help="torch CPU threads (float reductions, hence digits, depend on it)"
    ),
    fig5: Path | None = typer.Option(
        None, "--fig5", help="also draw the paper's Fig. 5 (the methods on a sequential assembly) to this PNG"
    ),
    figure_shapes: str = typer.Option(
        "L,A,M,A,R,L", "--figure-shapes", help="Fig. 5: the shapes of the drawn sequential assembly"
    ),
    json_out: bool = JsonOpt,
) -> None:
    """Table I side by side: each method on each shape (fixed pose), next to the paper's numbers."""
    from lamarl.evaluate import PROTOCOLS

    set_threads("cpu", threads)

    if protocol not in PROTOCOLS:
        raise ConfigError(f"--protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from lamarl.experiments.compare import evaluate_methods, resolve_methods, write_report

    names = _shapes(shapes)
    method_list = _names(methods, "--methods")
    directory = out or default_run_dir("assembly", "compare", seed)
    check_output(directory, "-o/--out", directory=True)
    if fig5 is not None:
        check_output(fig5, "--fig5")
    figure = _shapes(figure_shapes)
    resolved = resolve_methods(method_list, names)
    command = (
        f"lamarl experiment compare --methods {','.join(method_list)} --shapes {','.join(shapes)} --protocol {protocol} "
        f"--steps {steps} --seed {seed} --envs {envs} --threads {threads}"
    )
    with Progress(
        TextColumn("[bold]compare"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        TextColumn("{task.fields[what]}"),
        console=stderr,
    ) as bar:
        job = bar.add_task("compare", total=len(names) * len(method_list), what="")
        table = evaluate_methods(
            resolved,
            names,
            protocol=protocol,
            steps=steps,
            seed=seed,
            n_envs=envs,
            progress=lambda m, s: bar.update(job, advance=1, what=f"{m} {s}"),
        )
    md, js = write_report(table, directory, command)
    if fig5 is not None:
        from lamarl.experiments.table1 import draw_fig5

        draw_fig5({m: m for m in method_list}, figure, steps, seed, fig5)
    if json_out:
        emit_json(
            {
                "command": command,
                "table_md": str(md),
                "table_json": str(js),
                "fig5": str(fig5) if fig5 is not None else None,
                "avg": {m: rs[-1].to_dict() for m, rs in table.items()},
            }
        )
    else:
        typer.echo(md.read_text())


@experiment_app.command("table1")
def table1(
    out: Path = typer.Option(..., "-o", "--out", help="experiment directory (rerun the command to resume it)"),
    methods: str = typer.Option(
        "lamarl,meanshift,mdr,airl", "--methods", help="trainable methods, controllers or policies"
    ),
    seeds: str = typer.Option("0,1,2", "--seeds", help="comma list of seeds"),
    shapes: list[str] = shapes_option("A..Z,plus"),
    protocol: str = typer.Option("sequential", "--protocol", help="sequential (the paper's) | per-shape"),
    episodes: int = typer.Option(3000, "--episodes", min=1, help="training budget per trained method and seed"),
    envs: int = typer.Option(8, "--envs", min=1, help="parallel environments in training"),
    steps: int = typer.Option(300, "--steps", min=1, help="evaluation steps per shape"),
    expert_pairs: int = typer.Option(1_500_000, "--expert-pairs", min=1, help="AIRL demonstrations per seed"),
    settings: list[str] = typer.Option([], "--set", help="TrainConfig field for every run, KEY=VALUE (JSON value)"),
    figure_shapes: str | None = typer.Option(
        None, "--figure-shapes", help="Fig. 5: the shapes of the drawn sequential assembly (default: the first 6)"
    ),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads per run"),
    workers: int = WorkersOpt,
    ray_address: str | None = RayOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Table I: every method on every shape from the same starts, over seeds, trained where needed; Fig. 5."""
    from lamarl.experiments.table1 import Table1Config, run_table1

    set_threads("cpu", threads)
    train = _train_settings(settings, "table1")
    seed_list = _seed_list(seeds)
    check_output(out, "-o/--out", directory=True)
    cfg = Table1Config(
        methods=tuple(_names(methods, "--methods")),
        seeds=seed_list,
        shapes=tuple(_shapes(shapes)),
        protocol=protocol,
        steps=steps,
        episodes=episodes,
        envs=envs,
        expert_pairs=expert_pairs,
        train=train,
        figure_shapes=tuple(_shapes(figure_shapes)) if figure_shapes is not None else None,
    )
    doc = run_table1(
        cfg,
        out,
        log=lambda message: stderr.print(f"[table1] {message}", highlight=False),
        workers=workers,
        ray_address=ray_address,
        threads=threads,
    )
    if json_out:
        emit_json(
            {
                "out": str(out),
                "table_md": str(out / "table.md"),
                "table_json": str(out / "table.json"),
                "fig5": str(out / "fig5.png"),
                "avg": doc["rows"].get("Avg", {}),
            }
        )
    else:
        typer.echo((out / "table.md").read_text())


@experiment_app.command("prior-ablation")
def prior_ablation(
    out: Path = typer.Option(..., "-o", "--out", help="experiment directory (rerun the command to resume it)"),
    shapes: list[str] = shapes_option("A..Z"),
    seeds: str = typer.Option("0,1,2", "--seeds", help="comma list of seeds"),
    episodes: int = typer.Option(3000, "--episodes", min=1, help="training episodes per arm and seed"),
    eval_every: int = typer.Option(100, "--eval-every", min=1, help="evaluate M2 on every shape every K episodes"),
    eval_steps: int = typer.Option(200, "--eval-steps", min=1, help="steps of each evaluation"),
    envs: int = typer.Option(8, "--envs", min=1, help="parallel environments in training"),
    tolerance: float = typer.Option(0.15, "--tolerance", min=0.001, help="convergence band around the final M2"),
    window: int = typer.Option(3, "--window", min=1, help="moving-average window (evaluations)"),
    hold: int = typer.Option(3, "--hold", min=1, help="evaluations the average must stay in the band"),
    settings: list[str] = typer.Option([], "--set", help="TrainConfig field for every run, KEY=VALUE (JSON value)"),
    threads: int = typer.Option(1, "--threads", min=1, help="torch CPU threads per run"),
    workers: int = WorkersOpt,
    ray_address: str | None = RayOpt,
    json_out: bool = JsonOpt,
) -> None:
    """Ablation 1 (Fig. 6): with and without the prior, M2 per shape over training, sample efficiency SE."""
    from lamarl.experiments.prior_ablation import PriorAblationConfig, run_prior_ablation

    set_threads("cpu", threads)
    train = _train_settings(settings, "prior-ablation")
    check_output(out, "-o/--out", directory=True)
    cfg = PriorAblationConfig(
        shapes=tuple(_shapes(shapes)),
        seeds=_seed_list(seeds),
        episodes=episodes,
        eval_every=eval_every,
        eval_steps=eval_steps,
        envs=envs,
        window=window,
        tolerance=tolerance,
        hold=hold,
        train=train,
    )
    doc = run_prior_ablation(
        cfg,
        out,
        log=lambda message: stderr.print(f"[prior-ablation] {message}", highlight=False),
        workers=workers,
        ray_address=ray_address,
        threads=threads,
    )
    if json_out:
        emit_json(
            {
                "out": str(out),
                "table_md": str(out / "table.md"),
                "table_json": str(out / "table.json"),
                "fig6": str(out / "fig6.png"),
                "se_average": doc["se_average"],
                "se": {name: s["se_mean"] for name, s in doc["shapes"].items()},
            }
        )
    else:
        typer.echo((out / "table.md").read_text())


def _names(value: str, option: str) -> list[str]:
    """A comma list of names, none of them empty."""
    names = [name.strip() for name in value.split(",")]
    if not all(names):
        raise ConfigError(f"{option} must be a comma list of names, got {value!r}")
    return names


def _shapes(value: str | list[str]) -> list[str]:
    """Shapes (a comma list, or a shapes option's values), each loaded at the default task's size (a misspelt
    one fails before any run)."""
    from lamarl.tasks.assembly import AssemblyConfig

    names = shape_names([value] if isinstance(value, str) else value)
    AssemblyConfig().check_shapes(names)
    return names


def _train_settings(settings: list[str], command: str) -> dict:
    """``--set KEY=VALUE`` TrainConfig fields for every run, validated now rather than when the runs start."""
    from lamarl.cli.common import parse_set
    from lamarl.learn.config import TrainConfig

    train, task_fields = parse_set(settings)
    if task_fields:
        raise ConfigError(f"{command} --set takes TrainConfig fields only (no task.KEY)")
    TrainConfig(**train)
    return train


def _seed_list(seeds: str) -> tuple[int, ...]:
    try:
        values = tuple(int(x) for x in seeds.split(",") if x.strip())
    except ValueError:
        raise ConfigError(f"--seeds must be a comma list of integers, got {seeds!r}") from None
    if not values:
        raise ConfigError("--seeds is empty")
    return values


@experiment_app.command("report")
def report(
    directories: list[Path] = typer.Argument(
        ..., help="experiment directories (table1, compare, prior-ablation, prompt-ablation)"
    ),
    out: Path = typer.Option(..., "-o", "--out", help="folder of the page (README.md) and its figures"),
    json_out: bool = JsonOpt,
) -> None:
    """One markdown page of results: Table I, Fig. 5, Fig. 6 and SE, Table II, with commands and machines."""
    from lamarl.experiments.report import kind_of, write_report

    check_output(out, "-o/--out", directory=True)
    page = write_report(directories, out)
    if json_out:
        emit_json({"page": str(page), "sections": {str(d): kind_of(d) for d in directories}})
    else:
        stderr.print(f"wrote {page}")


@experiment_app.command("curves")
def curves(
    runs: list[Path] = typer.Argument(..., help="training run directories (each with eval.csv)"),
    out: Path = typer.Option(..., "-o", "--out", help="output PNG"),
    labels: str | None = typer.Option(None, "--labels", help="comma list of names, one per run"),
    json_out: bool = JsonOpt,
) -> None:
    """Learning curves of several runs on one figure (e.g. with / without the prior: the paper's Fig. 6)."""
    from lamarl.learn.run_log import read_eval_log
    from lamarl.viz import plot_curves

    check_output(out, "-o/--out")
    names = _names(labels, "--labels") if labels is not None else [r.name for r in runs]
    if len(names) != len(runs):
        raise ConfigError(f"--labels names {len(names)} runs but {len(runs)} were given")
    panels: dict[str, dict[str, list[float]]] = {
        "mean M1 over eval shapes": {},
        "colliding pairs (mean over eval shapes)": {},
    }
    xs: list[float] = []
    for run, name in zip(runs, names):
        rows = read_eval_log(run)
        if not rows:
            raise ConfigError(f"{str(run)!r} has no eval.csv (not a training run, or no evaluation yet)")
        episodes = [r["episode"] for r in rows]
        xs = episodes if len(episodes) > len(xs) else xs
        panels["mean M1 over eval shapes"][name] = [r["mean/m1"] for r in rows]
        panels["colliding pairs (mean over eval shapes)"][name] = [r["mean/collisions"] for r in rows]
    plot_curves(xs, panels, out, "training episode")
    if json_out:
        emit_json({"png": str(out), "runs": [str(r) for r in runs], "labels": names, "episodes": xs, "panels": panels})
        return
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.add_typer(experiment_app, name="experiment")
