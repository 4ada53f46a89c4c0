"""``lamarl experiment ...``: the paper's experiments as commands (``prompt-ablation`` = Table II)."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import Optional

import typer

from lamarl.cli.common import JsonOpt, emit_json, stderr
from lamarl.cli.generate import BaseUrlOpt, CacheDirOpt, ModelOpt, ReplayOpt, TimeoutOpt

experiment_app = typer.Typer(help="The paper's experiments (prompt-ablation: Table II).", no_args_is_help=True)


@experiment_app.command("prompt-ablation")
def prompt_ablation(
    model: Optional[str] = ModelOpt,
    base_url: Optional[str] = BaseUrlOpt,
    trials: int = typer.Option(200, "--trials", min=1, help="trials per condition"),
    concurrency: int = typer.Option(8, "--concurrency", min=1, max=64, help="generations in flight"),
    out: Optional[Path] = typer.Option(None, "-o", "--out", help="run directory (default runs/assembly__prompt-ablation__<time>); rerun to resume"),
    protocol: str = typer.Option("official", "--protocol", help="official (as the paper ran it) | stages (with repairs)"),
    max_repairs: int = typer.Option(2, "--max-repairs", min=0, max=10),
    conditions: str = typer.Option("full,no_api,no_cot,no_api_no_cot", "--conditions", help="comma-separated subset"),
    temperature: Optional[float] = typer.Option(None, "--temperature"),
    price_prompt: Optional[float] = typer.Option(None, "--price-prompt", help="USD per million prompt tokens (cost column)"),
    price_completion: Optional[float] = typer.Option(None, "--price-completion", help="USD per million completion tokens"),
    replay: bool = ReplayOpt,
    cache_dir: Optional[Path] = CacheDirOpt,
    timeout: float = TimeoutOpt,
    max_requests: Optional[int] = typer.Option(None, "--max-requests", min=1, help="budget of live requests (default: the run's upper bound)"),
    json_out: bool = JsonOpt,
) -> None:
    """Success rate of function generation with and without CoT / basic APIs, judged automatically."""
    from lamarl.experiments.prompt_ablation import AblationConfig, run_prompt_ablation
    from lamarl.llm.client import open_client

    config = AblationConfig(
        model=model or "",
        trials=trials,
        concurrency=concurrency,
        protocol=protocol,
        max_repairs=max_repairs,
        conditions=tuple(c.strip() for c in conditions.split(",") if c.strip()),
        temperature=temperature,
        price_prompt_per_mtok=price_prompt,
        price_completion_per_mtok=price_completion,
    )
    out = out or Path("runs") / f"assembly__prompt-ablation__{datetime.now().strftime('%Y%m%d-%H%M%S')}"
    client = open_client(
        config.model,
        out,
        base_url=base_url,
        timeout_s=timeout,
        replay=replay,
        cache_dir=cache_dir,
        max_requests=max_requests or config.max_requests(),
    )

    def progress(record: dict) -> None:
        mark = "ok" if record["success"] else ("judged: fail" if record["generated"] else "no bundle")
        stderr.print(f"{record['condition']:>14s} trial {record['trial']:4d}: {mark}")

    report = run_prompt_ablation(client, out, config, progress=None if json_out else progress)
    if json_out:
        emit_json(report.to_dict())
    else:
        typer.echo(report.markdown())
        stderr.print(f"tables: {report.files['markdown']}, {report.files['json']}")


def register(app: typer.Typer) -> None:
    app.add_typer(experiment_app, name="experiment")
