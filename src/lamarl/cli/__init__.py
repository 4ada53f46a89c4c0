"""The ``lamarl`` command line: shapes, simulate, functions, train, eval, export, deploy, generate, reflect, demo,
experiment.

Every command has ``--help``; user errors print one line (``error: ...``) and exit with code 2;
``--json`` prints exactly one JSON document on stdout (progress goes to stderr).
"""

from __future__ import annotations

import sys

import typer
from pydantic import ValidationError

from lamarl.errors import LamarlError, validation_message

app = typer.Typer(
    name="lamarl",
    help="LAMARL: LLM-aided multi-agent RL for swarm shape assembly (reference implementation).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=None,  # help texts are plain: `pip install 'lamarl[video]'` and [robots, 2] stay as written
)


def _register_all() -> None:
    from lamarl.cli import (
        demo,
        deploy,
        evaluate,
        experiment,
        experts,
        export,
        functions,
        generate,
        reflect,
        shapes,
        simulate,
        train,
    )

    for command in (
        shapes,
        simulate,
        functions,
        experts,
        train,
        evaluate,
        export,
        deploy,
        generate,
        reflect,
        demo,
        experiment,
    ):
        command.register(app)


_register_all()


def _version(value: bool) -> None:
    if value:
        from lamarl import __version__

        typer.echo(f"lamarl {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="print the version and exit"
    ),
) -> None:
    """LAMARL: LLM-aided multi-agent RL for swarm shape assembly (reference implementation)."""


def main() -> None:
    """Console entry point: run the app, turning user errors into one line and exit code 2."""
    try:
        code = app(standalone_mode=False)  # click returns typer.Exit's code instead of exiting
    except typer.Exit as exc:
        raise SystemExit(exc.exit_code) from None
    except typer.TyperException as exc:  # bad option value, unknown option, missing argument
        print(f"error: {exc.format_message()}", file=sys.stderr)
        raise SystemExit(2) from None
    except (typer.Abort, EOFError):
        print("interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    except LamarlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(getattr(exc, "exit_code", 2)) from None
    except ValidationError as exc:  # a config model refused a value
        print(f"error: invalid value for {validation_message(exc)}", file=sys.stderr)
        raise SystemExit(2) from None
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    if isinstance(code, int) and code:
        raise SystemExit(code)
