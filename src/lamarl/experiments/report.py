"""One markdown page from experiment directories: Table I and Fig. 5 (``table1`` or ``compare``), Fig. 6 and
the SE table (``prior-ablation``), Table II (``prompt-ablation``), each with the commands that produced it
and the machine it ran on.

An experiment directory says what it is by its files (:func:`kind_of`); its commands come from
``provenance.jsonl`` (one line per invocation, written by :func:`record_invocation`) or, for ``compare``, from
its table. Figures are copied next to the page, so the page and its folder can be committed as they are.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

from lamarl.errors import ConfigError
from lamarl.runs import append_jsonl

PROVENANCE = "provenance.jsonl"
#: section order and titles, as the paper orders its results
TITLES = {
    "table1": "Table I: the methods on the letters",
    "compare": "Table I: the methods on the letters (existing policies)",
    "prior-ablation": "Ablation 1 (Fig. 6): with and without the prior policy",
    "prompt-ablation": "Table II: prompt parts and function-generation success",
}
FIGURES = {"table1": ("fig5.png",), "compare": ("fig5.png",), "prior-ablation": ("fig6.png",), "prompt-ablation": ()}


def record_invocation(directory: Path) -> None:
    """Append how this invocation was started (command, commit, version, machine, time) to the
    experiment's ``provenance.jsonl``; a resumed experiment lists every command that worked on it."""
    import time

    from lamarl.provenance import machine, provenance

    append_jsonl(
        Path(directory) / PROVENANCE,
        {**provenance(), "machine": machine(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")},
    )


def open_experiment(out: Path, config, what: str) -> Path:
    """The experiment directory ``out`` for the pydantic ``config``: created, or resumed when it holds the
    same settings (other settings are refused: a rerun must not mix two experiments); the invocation is
    recorded (:func:`record_invocation`)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    saved = out / "config.json"
    if saved.is_file() and json.loads(saved.read_text()) != json.loads(config.model_dump_json()):
        raise ConfigError(f"{out} holds a {what} with other settings; use another -o")
    saved.write_text(config.model_dump_json(indent=2))
    record_invocation(out)
    return out


def kind_of(directory: Path) -> str:
    """``table1``, ``prior-ablation``, ``prompt-ablation`` or ``compare``, read from the directory's files."""
    directory = Path(directory)
    config = directory / "config.json"
    if config.is_file():
        doc = json.loads(config.read_text(encoding="utf-8"))
        if "identity" in doc:
            return "prompt-ablation"
        if "tolerance" in doc and "window" in doc:
            return "prior-ablation"
        if "methods" in doc and "expert_pairs" in doc:
            return "table1"
    table = directory / "table.json"
    if table.is_file() and "command" in json.loads(table.read_text(encoding="utf-8")):
        return "compare"
    raise ConfigError(
        f"{directory} is not an experiment directory (no table1, prior-ablation, prompt-ablation or compare results)"
    )


def _commands(directory: Path, kind: str) -> list[dict]:
    path = directory / PROVENANCE
    if path.is_file():
        return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]
    if kind == "compare":
        return [{"command": json.loads((directory / "table.json").read_text(encoding="utf-8"))["command"]}]
    return []


def _demote(markdown: str) -> str:
    """Headings of an embedded table one level below the section's."""
    return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 1) + " ", markdown, flags=re.MULTILINE)


def write_report(directories: list[Path], out: Path) -> Path:
    """``out/README.md`` with one section per directory (in the paper's order) and its figures."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    entries = sorted(((kind_of(d), Path(d)) for d in directories), key=lambda e: list(TITLES).index(e[0]))
    lines = [
        "# Results",
        "",
        "Written by `lamarl experiment report " + " ".join(str(d) for d in directories) + f" -o {out}`.",
        "Each section gives the commands that produced it and the machine it ran on.",
        "",
    ]
    for index, (kind, directory) in enumerate(entries, 1):
        table = directory / "table.md"
        if not table.is_file():
            raise ConfigError(f"{directory} has no table.md yet: finish the experiment first (rerun its command)")
        lines += [f"## {TITLES[kind]}", "", f"From `{directory}`."]
        commands = _commands(directory, kind)
        if commands:
            lines.append("")
            for c in commands:
                where = f" on {c['machine']}" if c.get("machine") else ""
                when = f", {c['started']}" if c.get("started") else ""
                commit = f", commit {c['git_commit'][:10]}" if c.get("git_commit") else ""
                lines.append(f"- `{c.get('command') or 'from the Python API'}`{where}{when}{commit}")
        lines += ["", _demote(table.read_text(encoding="utf-8")).rstrip(), ""]
        for figure in FIGURES[kind]:
            source = directory / figure
            if source.is_file():
                target = out / f"{index}-{kind}-{figure}"
                shutil.copyfile(source, target)
                lines += [f"![{kind} {figure}]({target.name})", ""]
    page = out / "README.md"
    page.write_text("\n".join(lines), encoding="utf-8")
    return page
