"""Table I in one command: train what each method needs, per seed, evaluate all from the same starts, aggregate.

Layout of ``out``: ``config.json``; ``runs/<method>__seed<s>/`` (one training run each, resumable);
``experts/seed<s>/`` (AIRL's demonstrations); ``eval/seed<s>.json`` (the per-seed table); ``table.md``,
``table.json`` and ``fig5.png`` (the paper's Fig. 5: the methods of the first seed on the sequential assembly
of ``figure_shapes``). Every step skips what is already on disk, so rerunning the command resumes it; the
aggregate is computed from the files only.

Per shape and method, a cell is the mean over seeds of the per-seed mean (std) over the steps, as the paper
reports it, and ``± h``: the half-width of the 95 % t-interval of the per-seed means across seeds (with
one seed there is no interval).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import ConfigError
from lamarl.learn.policy_file import SHIPPED
from lamarl.methods import CONTROLLERS, TRAINABLE
from lamarl.tables import markdown

#: the reported columns: (title, result key of the mean, of the std, better is higher)
COLUMNS = (
    ("coverage M1", "m1_mean", "m1_std", True),
    ("uniformity M2", "m2_mean", "m2_std", False),
    ("colliding pairs per step", "collisions_per_step", None, False),
)


class Table1Config(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    methods: tuple[str, ...] = ("lamarl", "meanshift", "mdr", "airl")
    seeds: tuple[int, ...] = (0, 1, 2)
    shapes: tuple[str, ...]
    protocol: Literal["per-shape", "sequential"] = "sequential"
    steps: int = Field(300, ge=1, description="evaluation steps per shape")
    episodes: int = Field(3000, ge=1, description="training budget of each trained method (the paper: 3000)")
    envs: int = Field(8, ge=1)
    expert_pairs: int = Field(1_500_000, ge=1, description="AIRL's demonstrations per seed (the paper: 1.5e6)")
    train: dict = Field(default_factory=dict, description="further TrainConfig fields for every training run")
    figure_shapes: tuple[str, ...] | None = Field(
        None, description="Fig. 5: the sequential assembly of these shapes (default: the first 6 of ``shapes``)"
    )

    def check(self) -> None:
        unknown = [
            m
            for m in self.methods
            if m not in TRAINABLE and m not in CONTROLLERS and not Path(m).exists() and m not in SHIPPED
        ]
        if unknown:
            raise ConfigError(
                f"unknown methods {unknown}; choose trainable ({', '.join(TRAINABLE)}), controllers "
                f"({', '.join(CONTROLLERS)}) or policies"
            )


def _train_fields(cfg: Table1Config, out: Path, method: str, seed: int) -> dict:
    fields = {**cfg.train, "method": method, "episodes": cfg.episodes, "envs": cfg.envs, "seed": seed}
    if TRAINABLE[method].needs_experts:
        fields["experts"] = str(out / "experts" / f"seed{seed}")
    return fields


def collect_seed_experts(out: str, config: dict, seed: int) -> str:
    """A job: AIRL's Mean-shift demonstrations for ``seed`` (resumable)."""
    from lamarl.learn.config import TrainConfig
    from lamarl.learn.experts import collect_experts, expert_spec

    cfg = Table1Config(**config)
    train_cfg = TrainConfig(**{**_train_fields(cfg, Path(out), "airl", seed), "experts": "-"})
    directory = Path(out) / "experts" / f"seed{seed}"
    spec = expert_spec(
        train_cfg.task,
        controller="meanshift",
        pairs=cfg.expert_pairs,
        envs=cfg.envs,
        episode_length=train_cfg.episode_length,
        seed=seed,
        command="lamarl experiment table1",
    )
    collect_experts(directory, spec)
    return str(directory)


def evaluate_seed(out: str, config: dict, seed: int) -> str:
    """A job: every method of ``seed`` on every shape from the same starts -> ``eval/seed<s>.json``."""
    from lamarl.experiments.compare import compare

    cfg = Table1Config(**config)
    path = Path(out) / "eval" / f"seed{seed}.json"
    refs = {m: str(Path(out) / "runs" / f"{m}__seed{seed}") if m in TRAINABLE else m for m in cfg.methods}
    table = compare(list(refs.values()), list(cfg.shapes), protocol=cfg.protocol, steps=cfg.steps, seed=seed)
    doc = {m: [r.to_dict() for r in table[ref]] for m, ref in refs.items()}
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2))
    tmp.replace(path)
    return str(path)


def run_table1(
    cfg: Table1Config,
    out: Path,
    log: Callable[[str], None] = lambda _: None,
    *,
    workers: int = 1,
    ray_address: str | None = None,
    threads: int = 1,
) -> dict:
    """Collect, train, evaluate (each phase a set of independent jobs: :mod:`lamarl.experiments.jobs`)
    and aggregate from the files; returns the ``table.json`` document."""
    from lamarl.experiments.jobs import Job, run_jobs
    from lamarl.experiments.report import open_experiment

    cfg.check()
    out = open_experiment(out, cfg, "Table I run")
    (out / "eval").mkdir(exist_ok=True)
    config = json.loads(cfg.model_dump_json())
    todo = [s for s in cfg.seeds if not (out / "eval" / f"seed{s}.json").is_file()]
    # the longest runs first (AIRL trains a discriminator too), so a pool is not left waiting on one at the end
    trained = sorted((m for m in cfg.methods if m in TRAINABLE), key=lambda m: not TRAINABLE[m].needs_experts)
    here = __name__
    phases = [
        [
            Job(f"experts, seed {s}", f"{here}:collect_seed_experts", {"out": str(out), "config": config, "seed": s})
            for s in todo
            if any(TRAINABLE[m].needs_experts for m in trained)
        ],
        [
            Job(
                f"train {m}, seed {s}",
                "lamarl.experiments.jobs:train_run",
                {
                    "run_dir": str(out / "runs" / f"{m}__seed{s}"),
                    "fields": _train_fields(cfg, out, m, s),
                    "label": f"{m} seed {s}",
                },
            )
            for s in todo
            for m in trained
        ],
        [
            Job(f"evaluate seed {s}", f"{here}:evaluate_seed", {"out": str(out), "config": config, "seed": s})
            for s in todo
        ],
    ]
    for jobs in phases:
        run_jobs(jobs, workers=workers, ray_address=ray_address, threads=threads, log=log)
    doc = aggregate(cfg, [json.loads((out / "eval" / f"seed{s}.json").read_text()) for s in cfg.seeds])
    (out / "table.json").write_text(json.dumps(doc, indent=2))
    (out / "table.md").write_text(to_markdown(doc))
    if not (out / "fig5.png").is_file():
        seed = cfg.seeds[0]
        refs = {m: str(out / "runs" / f"{m}__seed{seed}") if m in TRAINABLE else m for m in cfg.methods}
        log("drawing Fig. 5")
        draw_fig5(refs, list(cfg.figure_shapes or cfg.shapes[:6]), cfg.steps, seed, out / "fig5.png")
    return doc


def draw_fig5(refs: dict[str, str], shapes: list[str], steps: int, seed: int, path: Path) -> Path:
    """Every method on the sequential assembly of ``shapes`` (one swarm, ``steps`` per shape, the
    evaluation's start for ``seed``), drawn by :func:`lamarl.viz.plot_assembly_grid`."""
    from lamarl.evaluate import evaluate_sequence
    from lamarl.methods import resolve
    from lamarl.tasks.assembly import AssemblyConfig
    from lamarl.viz import assembly_title, plot_assembly_grid, trajectory_row

    rows = []
    for name, ref in refs.items():
        make, config = resolve(ref)
        config = (config or AssemblyConfig()).model_copy(update={"max_steps": None})
        results, run, task = evaluate_sequence(make, shapes, config, steps_per_shape=steps, seed=seed, record=True)
        rows.append(trajectory_row(name, [(run, task.regions)], steps, task.config.r_avoid, results))
    names = [segment[-1] for segment in rows[0].segments]
    title = assembly_title(list(refs), names, steps, sequential=True, seed=seed)
    return plot_assembly_grid(rows, path, title=title)


def t_half_width(values: list[float]) -> float | None:
    """Half-width of the 95 % t-interval of the mean of ``values`` (None for fewer than 2)."""
    from scipy import stats

    n = len(values)
    if n < 2:
        return None
    mean = sum(values) / n
    sd = math.sqrt(sum((v - mean) ** 2 for v in values) / (n - 1))
    return float(stats.t.ppf(0.975, n - 1) * sd / math.sqrt(n))


def aggregate(cfg: Table1Config, per_seed: list[dict]) -> dict:
    """``{"rows": {shape: {method: {column: {mean, std, ci}}}}}`` over the seeds' tables."""
    shapes = [r["shape"] for r in per_seed[0][cfg.methods[0]]]
    rows: dict = {}
    for i, shape in enumerate(shapes):
        rows[shape] = {}
        for method in cfg.methods:
            cells = {}
            for title, key, std_key, _ in COLUMNS:
                values = [seed[method][i][key] for seed in per_seed]
                stds = [seed[method][i][std_key] for seed in per_seed] if std_key else None
                cells[title] = {
                    "mean": sum(values) / len(values),
                    "std": sum(stds) / len(stds) if stds else None,
                    "ci95": t_half_width(values),
                    "per_seed": values,
                }
            rows[shape][method] = cells
    return {"config": json.loads(cfg.model_dump_json()), "rows": rows}


def _cell(c: dict, bold: bool) -> str:
    text = f"{c['mean']:.3g}" + (f" ({c['std']:.2g})" if c["std"] is not None else "")
    text += f" ± {c['ci95']:.2g}" if c["ci95"] is not None else ""
    return f"**{text}**" if bold else text


def to_markdown(doc: dict) -> str:
    """One table per column, methods side by side, the best mean of each row in bold, then the paper's."""
    from lamarl.experiments.compare import paper_table_markdown
    from lamarl.provenance import machine

    cfg = doc["config"]
    methods = cfg["methods"]
    lines = [
        f"Produced by `lamarl experiment table1` ({cfg['protocol']} protocol, seeds {cfg['seeds']}, "
        f"{cfg['episodes']} training episodes, {cfg['steps']} steps per shape) on {machine()}.",
        "",
        "Cells: mean (std) over the steps, averaged over the seeds, ± the 95 % t-interval across seeds.",
        "A trained method is evaluated with its run's `policy.pt`: with `keep_best` (the `tuned` preset) the actor "
        "of its best periodic evaluation (`summary.json`: `best_eval`), else its last actor.",
        "",
    ]
    for title, _, _, higher in COLUMNS:
        rows = []
        for shape, by_method in doc["rows"].items():
            means = [by_method[m][title]["mean"] for m in methods]
            best = max(means) if higher else min(means)
            rows.append([shape, *(_cell(by_method[m][title], by_method[m][title]["mean"] == best) for m in methods)])
        lines += [f"### {title}", "", markdown(["shape", *methods], rows)]
    lines.append(paper_table_markdown())
    return "\n".join(lines)
