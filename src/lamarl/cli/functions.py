"""``lamarl functions list|new|check``: the bundles the learner and the LLM pipeline exchange."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.console import Console

from lamarl.cli.common import JsonOpt, emit_json

functions_app = typer.Typer(
    help="Function bundles: prior policy (policy.py) + sparse reward (reward.py) + bundle.json."
)


@functions_app.command("list")
def list_bundles(json_out: bool = JsonOpt) -> None:
    """Bundles shipped with the package."""
    from lamarl.functions.bundle import BUNDLED_DIR, bundled_names, read_meta

    rows = []
    for name in bundled_names():
        meta = read_meta(BUNDLED_DIR / name)
        rows.append(
            {
                "name": name,
                "mode": meta.mode,
                "has_prior": (BUNDLED_DIR / name / "policy.py").is_file(),
                "basic_skills": meta.basic_skills,
                "key_sub_goals": meta.key_sub_goals,
                "source": meta.provenance.get("source"),
            }
        )
    if json_out:
        emit_json({"bundles": rows})
        return
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        kind = "prior + reward" if r["has_prior"] else "reward only"
        typer.echo(f"{r['name']:{width}s} {r['mode']:8s} {kind:15s} {r['source']}")


@functions_app.command("new")
def new(
    directory: Path = typer.Argument(..., help="new bundle directory"),
    source: str = typer.Option("paper", "--from", help="bundle to copy (a bundled name or a directory)"),
    json_out: bool = JsonOpt,
) -> None:
    """Copy a bundle to start writing your own functions."""
    from lamarl.errors import check_output
    from lamarl.functions.bundle import copy_bundle

    check_output(directory, "DIRECTORY", directory=True)
    path = copy_bundle(source, directory)
    if json_out:
        emit_json({"directory": str(path), "from": source, "files": sorted(f.name for f in path.iterdir())})
        return
    typer.echo(f"created {path} from {source}; edit policy.py / reward.py, then: lamarl functions check {path}")


@functions_app.command("check")
def check(
    bundle: str = typer.Argument(..., help="bundle directory or bundled name"),
    states: int = typer.Option(8, "--states", min=2, help="sampled simulator states to run the functions on"),
    seed: int = typer.Option(0, "--seed"),
    json_out: bool = JsonOpt,
) -> None:
    """Validate a bundle (static checks + sandboxed run on sampled states); exit 0 only if it passes."""
    from lamarl.functions.bundle import check_bundle, resolve_bundle

    resolve_bundle(bundle)  # no such bundle is a wrong argument (exit 2), not a failed check (exit 1)
    verdict = check_bundle(bundle, n_states=states, seed=seed)
    if json_out:
        emit_json(verdict.to_dict())
    else:
        console = Console()
        status = "[green]PASS[/green]" if verdict.ok else "[red]FAIL[/red]"
        console.print(f"{status} {verdict.path} (mode {verdict.mode})")
        for reason in verdict.reasons:
            console.print(f"  - {reason}")
        if verdict.layers:
            console.print(f"  protection layers: {', '.join(verdict.layers)}")
        for kind, stats in verdict.stats.items():
            if stats:
                console.print(
                    f"  {kind}: "
                    + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in stats.items())
                )
    if not verdict.ok:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.add_typer(functions_app, name="functions")
