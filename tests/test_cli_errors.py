"""No user input reaches a traceback: every command, given a malformed value of any one of its parameters, is
refused before any work with one line (``error: ...``) and exit code 2.

The cases come from walking the click tree of :data:`lamarl.cli.app`, so a new option is covered as soon as
it exists, and a new command as soon as it has a baseline here (a small valid invocation, which
:func:`test_every_command_has_a_baseline` asks for). A case is the baseline with one parameter's value
replaced by a malformed one of its kind: a number ``abc``, ``-1`` (a float also ``nan``), a path under a
regular file (an input path also a missing one), an empty or ``,,`` list, an unknown name, a URL that is
none. The baselines run too, as controls: a baseline that fails would make its command's cases prove nothing.

Every invocation runs in a child forked from one warm driver process (this file run as a script) under a
hard time budget, so a value that slips through is a failure of seconds, not a 10-minute run.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import traceback
from pathlib import Path

import pytest

#: a small valid invocation of every command; ``{tmp}`` is a fresh directory per invocation, ``{file}`` a
#: regular file, ``{url}`` a server that accepts connections and never answers, ``{compare}`` a compare
#: experiment's directory, ``{run}`` a training run's
BASELINES: dict[str, list[str]] = {
    "simulate": ["--steps", "1"],
    "train": [
        "--episodes", "1", "--envs", "1", "--episode-length", "2", "--batch-size", "2", "--shapes", "R",
        "--out", "{tmp}/run",
    ],
    "eval": ["--controller", "meanshift", "--shapes", "R", "--steps", "1"],
    "export": ["shipped", "-o", "{tmp}/policy.onnx"],
    "deploy rehearse": ["shipped-real-robots", "--shapes", "T", "--steps", "1"],
    "generate": ["--model", "m", "--base-url", "{url}", "-o", "{tmp}/bundle"],
    "reflect": [
        "paper", "-o", "{tmp}/reflect", "--model", "m", "--base-url", "{url}", "--rounds", "0", "--episodes", "1",
    ],
    "demo": ["--steps", "1", "--no-gif", "--out", "{tmp}/demo"],
    "shapes list": [],
    "shapes info": ["R"],
    "shapes render": ["R", "-o", "{tmp}/r.png"],
    "functions list": [],
    "functions new": ["{tmp}/bundle"],
    "functions check": ["paper", "--states", "2"],
    "experts collect": ["-o", "{tmp}/experts", "--pairs", "4", "--envs", "1", "--episode-length", "2", "--shapes", "R"],
    "experiment prompt-ablation": [
        "--model", "m", "--base-url", "{url}", "--trials", "1", "--conditions", "full", "-o", "{tmp}/ablation",
    ],
    "experiment compare": ["--methods", "meanshift", "--shapes", "R", "--steps", "1", "-o", "{tmp}/compare"],
    "experiment table1": [
        "-o", "{tmp}/table1", "--methods", "meanshift", "--seeds", "0", "--shapes", "R", "--steps", "1",
    ],
    "experiment prior-ablation": [
        "-o", "{tmp}/prior", "--shapes", "R", "--seeds", "0", "--episodes", "1", "--eval-every", "1",
        "--eval-steps", "1", "--envs", "1",
    ],
    "experiment report": ["{compare}", "-o", "{tmp}/page"],
    "experiment robustness": [
        "--methods", "meanshift", "--shapes", "R", "--steps", "1", "--faults", "half control rate", "-o", "{tmp}/rob",
    ],
    "experiment curves": ["{run}", "-o", "{tmp}/curves.png"],
}  # fmt: skip
#: the baseline's parameters a case of this one leaves out, as they cannot be combined with it (None: all)
LEAVES_OUT: dict[tuple[str, str], set[str] | None] = {("eval", "policy"): {"controller"}, ("train", "resume"): None}
#: free text (a model's name, a run's label): the only values it must refuse
FREE_TEXT = {"--model": [""], "--labels": ["", ",,"]}
#: path parameters read as inputs: a missing one is malformed too, not only one under a regular file
INPUT_PATHS = {"--resume", "--config", "--experts", "--trained", "directories", "runs"}
#: numbers that may be negative
SIGNED = {"--seed"}
#: cases that slip through in code this change left to its owners (the file named): remove one once it is fixed
XFAIL: dict[str, str] = {}  # a case that still slips through: its label -> the file to fix
PARALLEL = 4  # children at once: most of a child's time is the fork and its exit, not CPU
BUDGET_S = 4.0  # per malformed invocation: a refusal takes well under a second
CONTROL_BUDGET_S = 2.0  # a baseline still running then has got past its checks


def _commands():
    """``(command path, click command)`` of every leaf command of the app."""
    from typer.main import get_command

    from lamarl.cli import app

    def walk(command, path):
        if hasattr(command, "commands"):
            for name, sub in command.commands.items():
                yield from walk(sub, (*path, name))
        else:
            yield " ".join(path), command

    return list(walk(get_command(app), ()))


def _is_argument(param) -> bool:
    return not param.opts[0].startswith("-")


def _label(param) -> str:
    return param.name.upper() if _is_argument(param) else param.opts[0]


def _kind(param) -> str:
    if getattr(param, "is_flag", False):
        return "flag"
    annotation = param.type_descriptor.annotation
    inner = getattr(annotation, "__args__", (annotation,))[0]  # list[Path] -> Path
    return {int: "int", float: "float", Path: "path"}.get(inner, "str")


def malformed_values(param) -> list[str]:
    """Values of ``param`` that must be refused whatever else the command line says."""
    name = param.name if _is_argument(param) else param.opts[0]
    kind = _kind(param)
    if kind == "flag":
        return []
    if kind in ("int", "float"):
        return ["abc"] + ([] if name in SIGNED else ["-1"]) + (["nan"] if kind == "float" else [])
    if kind == "path":
        return ["{file}/x"] + (["{tmp}/missing"] if name in INPUT_PATHS else [])
    if name in FREE_TEXT:
        return FREE_TEXT[name]
    values = ["", ",,", "nosuchname"]
    if "url" in name:
        values += ["ftp://localhost/v1", "http://"]
    if name == "--set":
        values.append("nosuchkey=1")
    return values


def _split(command, tokens: list[str]) -> tuple[list[str], list[tuple[str, list[str]]]]:
    """A baseline as (positional values, [(parameter name, its tokens)])."""
    takes = {}
    for p in command.params:
        for opt in [*p.opts, *getattr(p, "secondary_opts", [])]:
            if opt.startswith("-"):
                takes[opt] = (p.name, not getattr(p, "is_flag", False))
    positional, options, i = [], [], 0
    while i < len(tokens):
        if tokens[i] in takes:
            name, has_value = takes[tokens[i]]
            options.append((name, tokens[i : i + 1 + has_value]))
            i += 1 + has_value
        else:
            positional.append(tokens[i])
            i += 1
    return positional, options


def cases() -> list:
    """One ``pytest.param(argv, id="<command> <parameter>=<value>")`` per parameter and malformed value."""
    out = []
    for path, command in _commands():
        if path not in BASELINES:
            continue
        positional, options = _split(command, BASELINES[path])
        arguments = [p for p in command.params if _is_argument(p)]
        for param in command.params:
            left_out = LEAVES_OUT.get((path, param.name), set())
            kept = [ts for name, ts in options if left_out is not None and name not in left_out | {param.name}]
            for value in malformed_values(param):
                if _is_argument(param):
                    args, at = positional[:], arguments.index(param)
                    args[at : at + 1] = [value]  # an optional argument the baseline leaves out: appended
                    argv = [*args, *(t for ts in kept for t in ts)]
                else:
                    argv = [*(positional if left_out is not None else []), *(t for ts in kept for t in ts)]
                    argv += [param.opts[0], value]
                label = f"{path} {_label(param)}={value}"
                marks = [pytest.mark.xfail(reason=XFAIL[label], strict=True)] if label in XFAIL else []
                out.append(pytest.param([*path.split(), *argv], id=label, marks=marks))
    return out


def test_every_command_has_a_baseline():
    """A new command joins the malformed-value cases once it has a small valid invocation in BASELINES."""
    commands = {path for path, _ in _commands()}
    assert not commands - set(BASELINES), f"add a baseline for {sorted(commands - set(BASELINES))}"
    assert not set(BASELINES) - commands, f"baselines of no command: {sorted(set(BASELINES) - commands)}"
    assert set(XFAIL) <= {p.id for p in cases()}, "an XFAIL entry names no case"


@pytest.fixture(scope="module")
def outcomes(request, tmp_path_factory) -> dict[str, list]:
    """The selected cases and controls, run in one batch (see :func:`run_cli_cases`)."""
    batch = []
    for item in request.session.items:
        if getattr(item, "module", None) is sys.modules[__name__] and hasattr(item, "callspec"):
            argv, budget = item.callspec.params["argv"], BUDGET_S
            if item.originalname == "test_baseline_is_valid":
                budget = CONTROL_BUDGET_S
            batch.append((item.callspec.id, argv, budget))
    return run_cli_cases(batch, tmp_path_factory.mktemp("cli"))


@pytest.mark.slow
@pytest.mark.parametrize("argv", [pytest.param([*p.split(), *BASELINES[p]], id=p) for p in sorted(BASELINES)])
def test_baseline_is_valid(argv, outcomes, request):
    """Each baseline succeeds, or is still at work when its budget ends: it is past every check."""
    code, stderr, _ = outcomes[request.node.callspec.id]
    assert code in (0, None), f"the baseline {' '.join(argv)} failed (exit {code}):\n{stderr[-2000:]}"


@pytest.mark.slow
@pytest.mark.parametrize("argv", cases())
def test_malformed_value_is_refused(argv, outcomes, request):
    """One line on stderr, ``error: ...``, and exit code 2, within the budget."""
    code, stderr, seconds = outcomes[request.node.callspec.id]
    assert code is not None, f"still running after {BUDGET_S:g} s (the value was taken):\n{stderr[-2000:]}"
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (
        f"exit {code} after {seconds:.1f} s:\n{stderr[-2000:]}"
    )


# ------------------------------------------------------------------------- what the refusals say
def lamarl(argv: list[str], monkeypatch, capsys) -> tuple[int, str, str]:
    """``lamarl ARGV`` in this process (for invocations refused before any work): (exit code, stderr, stdout)."""
    from lamarl.cli import main

    monkeypatch.setattr(sys, "argv", ["lamarl", *argv])
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.err, captured.out


def one_line(code: int, stderr: str, stdout: str = "") -> str:
    lines = stderr.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), (code, stderr)
    return lines[0]


def test_a_url_that_is_none_is_named_with_its_option(monkeypatch, capsys, tmp_path):
    from lamarl.errors import LamarlError
    from lamarl.llm.client import OpenAICompatibleClient

    line = one_line(
        *lamarl(["generate", "--base-url", "notaurl", "--model", "m", "-o", str(tmp_path)], monkeypatch, capsys)
    )
    assert "--base-url" in line and "'notaurl'" in line and "http(s) URL with a host" in line
    monkeypatch.setenv("OPENAI_BASE_URL", "localhost:8000/v1")  # no scheme
    with pytest.raises(LamarlError, match=r"\$OPENAI_BASE_URL .* got 'localhost:8000/v1'"):
        OpenAICompatibleClient("m")
    assert OpenAICompatibleClient("m", base_url="http://[::1]:8000/v1/").base_url == "http://[::1]:8000/v1"


def test_resume_refuses_the_flags_it_cannot_honour(monkeypatch, capsys, tmp_path):
    argv = ["train", "--resume", str(tmp_path), "--seed", "9", "--set", "gamma=0.5", "--episodes", "5"]
    line = one_line(*lamarl(argv, monkeypatch, capsys))
    assert "cannot honour --seed, --set;" in line and "settings it started with" in line
    assert "it takes --episodes" in line
    # what it does honour gets past that check (to the run directory, which is none here)
    line = one_line(*lamarl(["train", "--resume", str(tmp_path), "--episodes", "5"], monkeypatch, capsys))
    assert "not a training run directory" in line


def test_a_swarm_too_large_for_the_shapes_is_told_the_largest_that_fits(monkeypatch, capsys):
    import re

    from lamarl.errors import ImageTooCoarse
    from lamarl.tasks.assembly import AssemblyConfig

    line = one_line(*lamarl(["simulate", "--robots", "100000", "--shape", "R", "--steps", "1"], monkeypatch, capsys))
    assert "100000 robots are too many" in line and "image (" not in line  # the swarm, not the letter
    largest = int(re.search(r"at most (\d+) robots fit", line).group(1))
    AssemblyConfig(n_robots=largest, shapes=("R",)).check_shapes(["R"])
    with pytest.raises(ImageTooCoarse):
        AssemblyConfig(n_robots=largest + 1, shapes=("R",)).check_shapes(["R"])
    # a size given explicitly is the user's: the shape's message says what its image resolves
    with pytest.raises(
        ImageTooCoarse, match=r"shape 'R': .* too coarse for cells of 0.056 m in a shape larger than [\d.]+ m\^2"
    ):
        AssemblyConfig(area=1e4).check_shapes(["R"])


def test_compare_checks_every_method_before_any_work(monkeypatch, capsys, tmp_path):
    import lamarl.experiments.compare as compare

    monkeypatch.setattr(compare, "evaluate_shapes", lambda *a, **k: pytest.fail("evaluated before the check"))
    argv = ["experiment", "compare", "--shapes", "R", "--steps", "1", "-o", str(tmp_path)]
    line = one_line(*lamarl([*argv, "--methods", "meanshift,foo"], monkeypatch, capsys))
    assert "unknown method 'foo'" in line
    line = one_line(*lamarl([*argv, "--methods", "meanshift,shiped"], monkeypatch, capsys))
    assert "'shiped'" in line and "meanshift, rule" in line and "shipped, shipped-authors" in line


def test_a_file_that_is_no_policy_says_so(monkeypatch, capsys, tmp_path):
    import torch

    from lamarl.learn.policy_file import PolicyError, load_policy_file

    text = tmp_path / "some.txt"
    text.write_text("not a policy\n")
    line = one_line(*lamarl(["eval", str(text), "--shapes", "R", "--steps", "1"], monkeypatch, capsys))
    assert "not a lamarl policy file (a torch checkpoint written by lamarl train)" in line
    other = tmp_path / "weights.pt"
    torch.save({"weights": torch.zeros(2)}, other)
    with pytest.raises(PolicyError, match="a torch file but not a lamarl policy"):
        load_policy_file(other)


def test_functions_check_stops_at_a_static_error(monkeypatch, capsys, tmp_path):
    """A bundle the AST rules refuse costs no sampled states and no sandboxed child; both files are reported."""
    import lamarl.functions.bundle as bundle
    import lamarl.functions.safety.check as check

    directory = bundle.copy_bundle("paper", tmp_path / "broken")
    for name in ("policy.py", "reward.py"):
        (directory / name).write_text((directory / name).read_text() + "\ndef broken(:\n")
    monkeypatch.setattr(bundle, "sample_snapshots", lambda *a, **k: pytest.fail("sampled states"))
    monkeypatch.setattr(check, "run_child", lambda *a, **k: pytest.fail("started the sandboxed child"))
    code, _, stdout = lamarl(["functions", "check", str(directory), "--json"], monkeypatch, capsys)
    doc = json.loads(stdout)
    assert code == 1 and not doc["ok"] and doc["layers"] == ["ast-allowlist"]
    assert [reason.split(":")[0] for reason in doc["reasons"]] == ["policy.py", "reward.py"]


# ------------------------------------------------------------------------------------------ the driver
def run_cli_cases(batch: list[tuple[str, list[str], float]], tmp_path: Path) -> dict[str, list]:
    """Run ``(id, argv, budget in s)`` cases through the driver (this file as a script): ``{id: [exit code or
    None if killed at its budget, stderr, seconds]}``."""
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("OPENAI_", "LAMARL_"))}
    request = json.dumps({"cases": batch, "work": str(work), "fill": _fixtures(tmp_path)})
    done = subprocess.run(
        [sys.executable, __file__],
        input=request,
        capture_output=True,
        text=True,
        timeout=120 + sum(b for _, _, b in batch) / 2,
        env=env,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def _fixtures(tmp_path: Path) -> dict[str, str]:
    """A regular file, a compare experiment's directory and a training run's, for the baselines."""
    regular = tmp_path / "regular.txt"
    regular.write_text("a regular file\n")
    compare = tmp_path / "compare"
    compare.mkdir()
    (compare / "table.json").write_text(json.dumps({"command": "lamarl experiment compare"}))
    (compare / "table.md").write_text("| shape | meanshift |\n|---|---|\n| R | 0.5 |\n")
    run = tmp_path / "run"
    run.mkdir()
    (run / "eval.csv").write_text("episode,mean/m1,mean/collisions\n1,0.1,3\n2,0.2,2\n")
    return {"{file}": str(regular), "{compare}": str(compare), "{run}": str(run)}


#: the modules the commands import when they run: each child would import them again (seconds apiece)
WARM_MODULES = (
    "lamarl.evaluate",
    "lamarl.viz",
    "lamarl.learn.train",
    "lamarl.learn.onnx_export",
    "lamarl.llm.pipeline",
    "openai",
    "lamarl.experiments.table1",
    "lamarl.experiments.prior_ablation",
    "lamarl.experiments.prompt_ablation",
    "lamarl.experiments.report",
    "scipy.spatial",
    "onnx",
    "onnxruntime",
)


def _drive() -> None:
    """Script mode: read ``{"cases": [[id, argv, budget], ...], "work": dir, "fill": {...}}`` on stdin, run
    every case in a forked child, two at a time, and print ``{id: [exit code or None if killed, stderr, s]}``."""
    request = json.load(sys.stdin)
    _warm()
    work = Path(request["work"])
    silent = socket.socket()  # accepts connections (into its backlog) and never answers
    silent.bind(("127.0.0.1", 0))
    silent.listen(256)
    fill = {"{url}": f"http://127.0.0.1:{silent.getsockname()[1]}/v1", **request["fill"]}
    pending = list(enumerate(request["cases"]))
    running: dict[int, tuple[str, float, float, Path]] = {}
    results = {}
    while pending or running:
        while pending and len(running) < PARALLEL:
            index, (case_id, argv, budget) = pending.pop(0)
            tmp = work / f"case{index}"
            tmp.mkdir()
            argv = [_fill(token, {**fill, "{tmp}": str(tmp)}) for token in argv]
            running[_fork(argv, tmp)] = (case_id, time.monotonic(), budget, tmp)
        time.sleep(0.005)
        for pid, (case_id, started, budget, tmp) in list(running.items()):
            done, status = os.waitpid(pid, os.WNOHANG)
            seconds = time.monotonic() - started
            if not done and seconds < budget:
                continue
            try:
                os.killpg(pid, signal.SIGKILL)  # the child, if still at work, and whatever it started
            except ProcessLookupError:
                pass
            if not done:
                os.waitpid(pid, 0)
            code = os.waitstatus_to_exitcode(status) if done else None
            results[case_id] = [code, (tmp / "stderr").read_text(), seconds]
            del running[pid]
    json.dump(results, sys.stdout)


def _warm() -> None:
    """What every child would do again: the heavy imports, the click tree, the built-in shapes."""
    import functools
    import gc
    import importlib

    import typer.main

    from lamarl.cli import app
    from lamarl.shapes import BUILTIN_SHAPES, get_shape

    for module in WARM_MODULES:
        try:
            importlib.import_module(module)
        except ImportError:  # an optional dependency: the commands that need it say so
            pass
    typer.main.get_command = functools.cache(typer.main.get_command)  # one tree, built here, for every child
    typer.main.get_command(app)
    for name in BUILTIN_SHAPES:
        get_shape(name)
    gc.freeze()  # the children's collections then leave the shared pages alone


def _fill(token: str, fill: dict[str, str]) -> str:
    for key, value in fill.items():
        token = token.replace(key, value)
    return token


def _fork(argv: list[str], tmp: Path) -> int:
    """Run ``lamarl ARGV`` in a child with its own process group, in ``tmp``, stdin empty, output to files."""
    pid = os.fork()
    if pid:
        return pid
    code = 1
    try:
        os.setpgid(0, 0)
        os.chdir(tmp)
        for target, (path, flags) in enumerate(
            (
                (os.devnull, os.O_RDONLY),
                (tmp / "stdout", os.O_WRONLY | os.O_CREAT),
                (tmp / "stderr", os.O_WRONLY | os.O_CREAT),
            )
        ):
            os.dup2(os.open(path, flags), target)
        from lamarl.cli import main

        sys.argv = ["lamarl", *argv]
        try:
            main()
            code = 0
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else int(exc.code is not None)
    except BaseException:
        traceback.print_exc()
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)


if __name__ == "__main__":
    _drive()
