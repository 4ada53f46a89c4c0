"""The README's tour, as a newcomer would type it: every command parses as written, and each command that needs
no server and no long experiment runs, in order, with tiny sizes (fewer steps, episodes, shapes), in a
scratch folder that holds the files the tour assumes (my_shape.png, run.yaml): the first line of each, and
every training line (each trains another way: resume, config file, MDR, AIRL from the collected experts)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest
from PIL import Image, ImageDraw
from typer.main import get_command
from typer.testing import CliRunner

from lamarl.cli import app

README = Path(__file__).resolve().parents[1] / "README.md"
#: parsed, not run: they need an LLM server (tested against scripted servers elsewhere) or train many runs
NOT_RUN = ("generate", "reflect", "experiment prompt-ablation", "experiment table1", "experiment prior-ablation")
TINY_TRAIN = ["--episodes", "2", "--eval-every", "2", "--set", "episode_length=5", "--set", "envs=1"]
TINY_TRAIN += ["--set", "updates_per_episode=1", "--set", "batch_size=16", "--set", "eval_steps=5"]
TINY_TRAIN += ["--set", 'eval_shapes=["R"]', "--set", "eval_envs=1"]


def tour() -> list[list[str]]:
    text = README.read_text()
    block = text[text.index("## A tour of the CLI") :]
    block = block[block.index("```bash") + len("```bash") : block.index("```\n", block.index("```bash") + 7)]
    lines = [re.sub(r"\s+#.*$", "", line).strip() for line in block.splitlines()]
    return [shlex.split(line)[1:] for line in lines if line.startswith("lamarl ")]


def command_of(args: list[str]) -> tuple[str, object, list[str]]:
    """The leaf command an argument list names, and the arguments left for it."""
    command, path = get_command(app), []
    while hasattr(command, "commands"):  # a group
        path.append(args[0])
        command, args = command.commands[args[0]], args[1:]
    return " ".join(path), command, args


def tiny(name: str, args: list[str]) -> list[str]:
    """The same command at a size a test can afford."""
    out, skip = [], False
    for i, arg in enumerate(args):
        if skip:
            skip = False
            continue
        nxt = args[i + 1] if i + 1 < len(args) else None
        if arg in ("--steps", "--episodes", "--pairs", "--trials") and nxt is not None:
            out += [arg, {"--pairs": "300", "--episodes": "2"}.get(arg, "3")]
            skip = True
        elif arg == "--shapes" and nxt is not None and ("A..Z" in nxt or nxt.count(",") > 3):
            out += [arg, "R"]
            skip = True
        else:
            out.append(arg)
    if name == "train" and "--resume" not in args:
        if "--episodes" in out:  # TINY_TRAIN gives the episodes
            i = out.index("--episodes")
            out = out[:i] + out[i + 2 :]
        out += TINY_TRAIN
    if name in ("eval", "simulate", "demo", "experiment compare", "deploy rehearse", "experiment robustness") and (
        "--steps" not in out
    ):
        out += ["--steps", "3"]
    return out


def test_every_tour_command_parses_as_written():
    commands = tour()
    assert len(commands) > 20
    for args in commands:
        name, command, rest = command_of(args)
        command.make_context(f"lamarl {name}", list(rest))  # unknown options, bad types and arity raise here


@pytest.mark.slow
def test_the_tour_runs_with_tiny_sizes(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    shape = Image.new("L", (200, 200), 255)
    ImageDraw.Draw(shape).ellipse((20, 20, 180, 180), fill=0)
    shape.save("my_shape.png")
    Path("run.yaml").write_text("episodes: 2\neval_every: 2\nepisode_length: 5\nenvs: 1\nupdates_per_episode: 1\n")
    ran = []
    for args in tour():
        name, _, _ = command_of(args)
        if name.startswith(NOT_RUN) or (name == "experiment curves" and not Path(args[2]).exists()):
            continue
        if name in ran and name not in ("train", "functions new", "functions check"):
            continue  # one line of each command runs (the parse test covers every line's options)
        argv = tiny(name, args)
        if name == "train" and "--resume" in argv:
            argv += ["--episodes", "3"]  # one more episode than the tiny run had
        result = CliRunner().invoke(app, argv)
        assert result.exit_code == 0, f"lamarl {' '.join(argv)}\n{result.output}"
        if "airl" in argv:  # the experts were collected on R alone: training on A..Z is warned about
            assert "warning: the experts in experts never assembled A, B" in result.output, result.output
        ran.append(name)
    for expected in ("shapes render", "simulate", "functions check", "train", "experts collect", "eval", "export"):
        assert expected in ran, expected
