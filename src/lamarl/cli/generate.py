"""``lamarl generate``: LLM-aided function generation into a bundle directory (any OpenAI-compatible server).

The bundle directory is also the run directory: ``policy.py``, ``reward.py``, ``bundle.json`` (what
``lamarl train --functions DIR`` reads) plus ``llm/requests.jsonl`` (every request and reply),
``llm/rounds.jsonl`` (this run's stages and repair rounds) and ``llm/cache/`` (the replies, so
``--replay`` reruns the generation offline and identically; a replay writes its own log and transcript
under ``llm/replays/<time>/``, leaving the recorded ones as they were).

Every request is bounded: a completion budget per stage (``--max-tokens``), a silence limit
(``--timeout``), the generation's wall clock (``--max-seconds``) and the model's context (``--max-context``
or what the server reports). Progress goes to stderr; ``--json`` prints a document on failure too.
"""

from __future__ import annotations

from pathlib import Path

import typer

from lamarl.cli.common import JsonOpt, emit_json, stderr
from lamarl.runs import default_run_dir

ModelOpt = typer.Option(None, "--model", envvar="LAMARL_LLM_MODEL", help="model name (or $LAMARL_LLM_MODEL)")
BaseUrlOpt = typer.Option(
    None,
    "--base-url",
    help="OpenAI-compatible endpoint, e.g. http://localhost:8000/v1 (default $OPENAI_BASE_URL, else OpenAI)",
)
AnswerDirOpt = typer.Option(
    None,
    "--answer-dir",
    help="no server: write each request to DIR/request-N.md (and .json) and wait for DIR/reply-N.md, "
    "for a model behind a chat window or a person (waits as long as --max-seconds allows)",
)
ReplayOpt = typer.Option(False, "--replay", help="answer every request from the cache (offline); a miss is an error")
CacheDirOpt = typer.Option(None, "--cache-dir", help="reply cache (default <out>/llm/cache)")
TimeoutOpt = typer.Option(
    45.0, "--timeout", min=0.1, help="longest silence (s): waiting for the first token, or between two"
)
MaxTokensOpt = typer.Option(
    None, "--max-tokens", min=1, help="completion budget of every request (default per stage: 1536-4096 tokens)"
)
MaxSecondsOpt = typer.Option(1200.0, "--max-seconds", min=1.0, help="wall-clock budget of one generation (s)")
MaxContextOpt = typer.Option(
    None, "--max-context", min=256, help="the model's context in tokens (default: what the server reports)"
)
RetriesOpt = typer.Option(
    1, "--retries", min=0, max=10, help="further attempts after a failed one (a timeout only if time allows)"
)
NoStreamOpt = typer.Option(
    False, "--no-stream", help="ask for whole replies (a server that cannot stream; a timeout cannot stop it)"
)
TemperatureOpt = typer.Option(1.0, "--temperature", min=0.0, help="sampling temperature, sent explicitly")
LLMSeedOpt = typer.Option(0, "--seed", min=0, help="sampling seed sent to the server (plus the sample index)")


def generate(
    task: str = typer.Option("assembly", "--task", help="task definition (lamarl.llm.tasks)"),
    base_url: str | None = BaseUrlOpt,
    answer_dir: Path | None = AnswerDirOpt,
    model: str | None = ModelOpt,
    out: Path | None = typer.Option(
        None, "-o", "--out", help="bundle directory (default runs/<task>__generate__<sample>__<time>)"
    ),
    protocol: str = typer.Option(
        "stages", "--protocol", help="stages (four stages + repairs) | official (the authors' two calls)"
    ),
    no_cot: bool = typer.Option(False, "--no-cot", help="ablation: drop the chain-of-thought questions"),
    no_api: bool = typer.Option(False, "--no-api", help="ablation: drop the basic-API section"),
    review: str = typer.Option(
        "llm", "--review", help="llm | human (show functions and review, ask accept/reject/edit/repair)"
    ),
    max_repairs: int = typer.Option(2, "--max-repairs", min=0, max=10, help="repair rounds K"),
    mode: str | None = typer.Option(None, "--mode", help="robot | batched (default: the task's)"),
    sample: int = typer.Option(0, "--sample", min=0, help="sample index: another value asks for a fresh sample"),
    temperature: float = TemperatureOpt,
    seed: int = LLMSeedOpt,
    replay: bool = ReplayOpt,
    cache_dir: Path | None = CacheDirOpt,
    timeout: float = TimeoutOpt,
    max_tokens: int | None = MaxTokensOpt,
    max_seconds: float = MaxSecondsOpt,
    max_context: int | None = MaxContextOpt,
    retries: int = RetriesOpt,
    no_stream: bool = NoStreamOpt,
    max_requests: int = typer.Option(20, "--max-requests", min=1, help="budget: live requests"),
    max_total_tokens: int | None = typer.Option(None, "--max-total-tokens", min=1, help="budget: tokens"),
    json_out: bool = JsonOpt,
) -> None:
    """Generate a prior policy and a sparse reward with an LLM, check them, write a function bundle."""
    from lamarl.cli.progress import LLMProgress
    from lamarl.errors import LamarlError
    from lamarl.llm.pipeline import FunctionGenerator, GenerationFailed, GenerationOptions
    from lamarl.llm.recording import open_client
    from lamarl.llm.tasks import get_task

    check_llm_options(base_url, out, cache_dir, answer_dir)
    definition = get_task(task)
    options = GenerationOptions(
        protocol=protocol,
        no_cot=no_cot,
        no_api=no_api,
        review=review,
        max_repairs=max_repairs,
        mode=mode,
        sample=sample,
        temperature=temperature,
        seed=seed,
        max_tokens=max_tokens,
        max_seconds=max_seconds,
    )
    out = out or default_run_dir(task, "generate", sample)
    failure_doc = {"status": "aborted", "stage": None, "out": str(out)}
    try:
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
    except LamarlError as exc:
        if json_out:
            emit_json({**failure_doc, "error": f"{type(exc).__name__}: {exc}"})
        raise
    human = None
    if review == "human":
        from lamarl.cli.review import TerminalReviewer

        human = TerminalReviewer()
    transcript = client.log_path.parent / "rounds.jsonl" if replay else None
    files = {"log": str(client.log_path)}
    with LLMProgress(stderr) as progress:
        generator = FunctionGenerator(client, definition, options, human=human, progress=progress)
        try:
            result = generator.run(out, transcript=transcript)
        except LamarlError as exc:
            partial = getattr(exc, "result", None)
            if json_out:
                doc = partial.to_dict() if partial is not None else {**failure_doc, "error": str(exc)}
                emit_json({**doc, "budget": client.budget.usage(), **files})
            raise
    doc = {**result.to_dict(), "budget": client.budget.usage(), **files}
    if json_out:
        emit_json(doc)
    elif result.ok:
        verdict = result.review or {}
        stderr.print(
            f"[green]bundle written[/green] {result.bundle_dir} after {result.rounds} round(s); "
            f"review: policy {verdict.get('policy_ok')}, reward {verdict.get('reward_ok')} ({verdict.get('reviewer')})"
        )
        stderr.print(f"next: lamarl functions check {result.bundle_dir}; lamarl train --functions {result.bundle_dir}")
    if not result.ok:
        raise GenerationFailed(
            f"{describe_stage(result.stage)}: {result.failure} (transcript: {result.transcript}; log: {client.log_path})"
        )


def check_llm_options(
    base_url: str | None, out: Path | None, cache_dir: Path | None, answer_dir: Path | None = None
) -> None:
    """The server's address and the folders a generation writes, refused before any request rather than
    after the first reply."""
    from lamarl.errors import ConfigError, check_output
    from lamarl.llm.client import check_base_url

    if answer_dir is not None:
        if base_url is not None:
            raise ConfigError("give either --base-url (a server) or --answer-dir (replies written to files), not both")
        check_output(answer_dir, "--answer-dir", directory=True)

    if base_url is not None:
        check_base_url(base_url)
    if out is not None:
        check_output(out, "-o/--out", directory=True)
    if cache_dir is not None:
        check_output(cache_dir, "--cache-dir", directory=True)


def describe_stage(tag: str | None) -> str:
    from lamarl.llm.pipeline import stage_name

    return "generation failed" if tag is None else f"generation failed at {stage_name(tag)}"


def register(app: typer.Typer) -> None:
    app.command("generate")(generate)
