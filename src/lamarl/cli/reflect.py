"""``lamarl reflect``: training results back into the next generation, round by round (resumable, replayable).

The output directory holds ``reflect.json`` (the settings), ``round-K/`` (``bundle/``, ``train/seed<S>/``,
``conditions/``, ``eval.json``, ``feedback.md``: the message the LLM got), ``reference.json`` (Mean-shift on
the validation shapes), ``llm/`` (every request, reply and the cache) and ``summary.json``. Rerun the same
command to resume; ``--replay`` answers every request from the cache.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lamarl.cli.common import JsonOpt, emit_json, set_threads, stderr
from lamarl.cli.generate import (
    AnswerDirOpt,
    BaseUrlOpt,
    CacheDirOpt,
    MaxContextOpt,
    MaxTokensOpt,
    ModelOpt,
    NoStreamOpt,
    ReplayOpt,
    RetriesOpt,
    TemperatureOpt,
    TimeoutOpt,
    check_llm_options,
)
from lamarl.errors import ConfigError


def reflect(
    generation: str = typer.Argument(..., help="the bundle of round 0: a generated bundle directory or a bundled name"),
    out: Path = typer.Option(..., "-o", "--out", help="reflection directory (rerun the command to resume it)"),
    rounds: int = typer.Option(3, "--rounds", min=0, max=20, help="revisions after round 0"),
    episodes: int = typer.Option(1000, "--episodes", min=1, help="training episodes per round and seed"),
    seeds: str = typer.Option("0", "--seeds", help="training seeds of every round, a comma list"),
    validation_shapes: str = typer.Option(
        "2,3,4,5,6,7,8", "--validation-shapes", help="the shapes rounds are scored on (kept apart from the tests)"
    ),
    steps: int = typer.Option(300, "--steps", min=1, help="evaluation steps per shape"),
    settings: list[str] = typer.Option(
        [], "--set", help="a TrainConfig field for every round's training, KEY=VALUE (JSON value)"
    ),
    max_episodes: int | None = typer.Option(
        None, "--max-episodes", min=1, help="budget: training episodes over all rounds and seeds"
    ),
    max_seconds: float | None = typer.Option(
        None, "--max-seconds", min=1.0, help="budget: wall-clock seconds of this invocation (checked between steps)"
    ),
    base_url: str | None = BaseUrlOpt,
    answer_dir: Path | None = AnswerDirOpt,
    model: str | None = ModelOpt,
    replay: bool = ReplayOpt,
    cache_dir: Path | None = CacheDirOpt,
    timeout: float = TimeoutOpt,
    max_tokens: int | None = MaxTokensOpt,
    llm_max_seconds: float = typer.Option(
        1200.0, "--llm-max-seconds", min=1.0, help="wall-clock budget of one revision's LLM requests (s)"
    ),
    max_context: int | None = MaxContextOpt,
    retries: int = RetriesOpt,
    no_stream: bool = NoStreamOpt,
    temperature: float = TemperatureOpt,
    max_requests: int = typer.Option(60, "--max-requests", min=1, help="budget: live LLM requests"),
    max_total_tokens: int | None = typer.Option(None, "--max-total-tokens", min=1, help="budget: LLM tokens"),
    trained: list[Path] = typer.Option(
        [], "--trained", help="a finished run of round 0's bundle with these settings (one per seed): not trained again"
    ),
    workers: int = typer.Option(1, "--workers", min=1, help="training runs at once (one process each)"),
    threads: int = typer.Option(1, "--threads", min=1, help="torch threads per run"),
    json_out: bool = JsonOpt,
) -> None:
    """Reflection: train a generated bundle, measure it, send the measurements to the LLM, check its revised
    functions, and again, for --rounds rounds; the best round by the validation score wins."""
    from lamarl.cli.common import parse_set, shape_names
    from lamarl.cli.progress import LLMProgress
    from lamarl.experiments.reflect import ReflectConfig, check_reflection, open_reflection, run_reflection
    from lamarl.functions.bundle import read_meta, resolve_bundle
    from lamarl.llm.pipeline import GenerationOptions
    from lamarl.llm.recording import open_client
    from lamarl.llm.tasks import get_task

    set_threads("cpu", threads)
    try:
        seed_list = tuple(int(s) for s in seeds.split(",") if s.strip())
    except ValueError:
        raise ConfigError(f"--seeds must be a comma list of integers, got {seeds!r}") from None
    top, task_fields = parse_set(settings)
    if task_fields:
        top["task"] = task_fields
    cfg = ReflectConfig(
        rounds=rounds,
        episodes=episodes,
        seeds=seed_list,
        validation_shapes=tuple(shape_names([validation_shapes])),
        steps=steps,
        train=top,
        max_episodes=max_episodes,
        max_seconds=max_seconds,
    )
    start = resolve_bundle(generation)
    meta = read_meta(start)
    check_reflection(cfg, start, trained)
    check_llm_options(base_url, out, cache_dir, answer_dir)
    cfg = open_reflection(out, cfg, start)  # before the client writes its log there
    definition = get_task(meta.task)
    options = GenerationOptions(
        mode=meta.mode, temperature=temperature, max_tokens=max_tokens, max_seconds=llm_max_seconds
    )
    client = open_client(
        model or "",
        out,
        base_url=base_url,
        answer_dir=answer_dir,
        timeout_s=timeout,
        replay=replay,
        cache_dir=cache_dir,
        max_requests=max_requests,
        max_tokens=max_total_tokens,
        max_context=max_context,
        retries=retries,
        stream=not no_stream,
    )
    log = lambda line: stderr.print(f"[reflect] {line}", markup=False, highlight=False)
    with LLMProgress(stderr) as progress:
        summary = run_reflection(
            client,
            definition,
            generation,
            out,
            cfg,
            options,
            log=log,
            progress=progress,
            workers=workers,
            threads=threads,
            trained=tuple(trained),
        )
    if json_out:
        emit_json({**summary, "out": str(out)})
        return
    for r in summary["rounds"]:
        v = r["validation"]
        stderr.print(
            f"round {r['round']}: score {r['score']:.4f}  M1 {v['m1_mean']:.3f}  M2 {v['m2_mean']:.1f}  "
            f"pairs once assembled {v['collisions_per_step_last_100']:.4f}",
            markup=False,
            highlight=False,
        )
    if summary["stopped"]:
        stderr.print(f"stopped: {summary['stopped']}", markup=False, highlight=False)
    stderr.print(
        f"best: round {summary['best_round']} ({summary['best_bundle']}); summary {out / 'summary.json'}",
        markup=False,
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    app.command("reflect")(reflect)
