"""``lamarl export``: a trained policy as ONNX for a robot-side runtime (:mod:`lamarl.deploy`)."""

from __future__ import annotations

from pathlib import Path

import typer

from lamarl.cli.common import JsonOpt, emit_json, set_threads, stderr


def export(
    policy: str = typer.Argument(..., help="a run directory, a policy.pt or a shipped name (shipped, shipped-authors)"),
    out: Path = typer.Option(..., "-o", "--out", help="the .onnx file to write"),
    json_out: bool = JsonOpt,
) -> None:
    """Export the actor to ONNX (input obs [robots, obs_dim], output action [robots, 2], task metadata) and
    check it against torch with onnxruntime."""
    from lamarl.learn.onnx_export import export_onnx

    set_threads("cpu")
    doc = export_onnx(policy, out)
    if json_out:
        emit_json(doc)
    else:
        m = doc["metadata"]
        stderr.print(
            f"wrote {doc['path']}: obs [robots, {m['obs_dim']}] ({m['obs_layout']} layout) -> action [robots, 2]; "
            f"onnxruntime matches torch to {doc['max_abs_error']:.1e}",
            markup=False,
            highlight=False,
        )


def register(app: typer.Typer) -> None:
    app.command("export")(export)
