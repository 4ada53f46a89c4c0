"""Reflection: training results back into the next generation (Eureka-style; neither the paper nor the
authors' code has it).

Round 0 is a generated bundle. Each round trains its bundle (``episodes`` per seed, the ``tuned`` preset
unless ``train`` says otherwise, the same for every round), evaluates the trained actors and the prior alone
on the *validation* shapes, scores the round, and, until ``rounds`` revisions are made, sends the LLM one
request built from measurements only (:func:`feedback`), whose reply goes through the checks, repairs and
review of ``lamarl generate`` (:meth:`lamarl.llm.pipeline.FunctionGenerator.revise`).

The validation shapes are the digits 2-8, which no table of lamarl reports; the test shapes (the 26 letters,
"+" and the unseen star, ring, arrow and zigzag) are never seen by a round. The score of a round is

    score = M1 - 0.001 * M2 - 0.1 * P

averaged over the seeds and both protocols on the validation shapes, with M1 the mean coverage, M2 the mean
Voronoi uniformity and P the colliding pairs per step over the last 100 steps of each shape (the assembled
swarm). 0.001 * M2 makes Mean-shift's M2 of about 11 worth 0.011 of coverage, and 0.1 * P makes 0.1 pair per
step once assembled worth 0.01: a round gains by covering more only where it does not collide or scatter for
it. The best round is the highest score.

Everything is a file under the output directory, written once: a rerun of the same command resumes where it
stopped (training runs resume, evaluated rounds are read back, recorded LLM replies are answered from the
cache, so ``--replay`` reruns the whole reflection offline).
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import ConfigError, LamarlError, check_output

VALIDATION_SHAPES: tuple[str, ...] = ("2", "3", "4", "5", "6", "7", "8")
PROTOCOLS: tuple[str, ...] = ("sequential", "per-shape")
SCORE_FORMULA = "M1 - 0.001 * M2 - 0.1 * pairs_last_100 (means over seeds, protocols and validation shapes)"


class ReflectionError(LamarlError):
    """Reflection stopped (a budget, a failed revision); every finished round stays on disk."""


class ReflectConfig(BaseModel):
    """One reflection run (``lamarl reflect``); saved as ``reflect.json`` and checked when resumed."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    rounds: int = Field(3, ge=0, le=20, description="revisions after round 0")
    episodes: int = Field(1000, ge=1, description="training episodes per round and seed")
    seeds: tuple[int, ...] = Field((0,), min_length=1, description="training seeds of every round")
    validation_shapes: tuple[str, ...] = Field(VALIDATION_SHAPES, min_length=1)
    steps: int = Field(300, ge=1, description="evaluation steps per shape")
    eval_seed: int = Field(0, description="seed of the evaluation starts")
    train: dict = Field(default_factory=dict, description="TrainConfig fields on top of the preset, every round")
    max_episodes: int | None = Field(None, ge=1, description="budget: training episodes over all rounds and seeds")
    max_seconds: float | None = Field(None, gt=0, description="budget: wall-clock seconds of this invocation")
    feedback: int = Field(
        2,
        ge=1,
        le=2,
        description="feedback message version: 2 states the metric's collision distance beside the functions' "
        "r_avoid; 1 (runs recorded before it) does not",
    )


# ---------------------------------------------------------------------------------------------- measuring
class _Probe:
    """Wraps the evaluated controller and the reward: the actor's distance from the prior (state before each
    step) and how often each named condition holds (state after it, where the training reward is taken)."""

    def __init__(self, actor, prior, reward, conditions: dict) -> None:
        self.actor, self.prior, self.reward, self.conditions = actor, prior, reward, conditions
        self.counts = {name: 0.0 for name in conditions}
        self.reward_sum = self.robot_steps = 0.0
        self.distance_sum = self.prior_norm_sum = self.actor_norm_sum = 0.0
        self.acted = 0.0

    def act(self, task):
        action = self.actor(task)
        if self.prior is not None and self.prior is not self.actor:
            prior = self.prior(task)
            self.distance_sum += float((action - prior).norm(dim=-1).sum())
            self.prior_norm_sum += float(prior.norm(dim=-1).sum())
            self.actor_norm_sum += float(action.norm(dim=-1).sum())
            self.acted += action.shape[0] * action.shape[1]
        return action

    def reward_fn(self, task) -> torch.Tensor:
        value = self.reward(task)
        self.reward_sum += float(value.float().sum())
        self.robot_steps += value.numel()
        for name, bundle in self.conditions.items():
            self.counts[name] += float(bundle.reward(task).float().sum())
        return value

    def summary(self) -> dict:
        n = max(self.robot_steps, 1.0)
        doc = {"reward_rate": self.reward_sum / n, "conditions": {k: v / n for k, v in self.counts.items()}}
        if self.acted:
            doc["distance_from_prior"] = self.distance_sum / self.acted
            doc["prior_norm"] = self.prior_norm_sum / self.acted
            doc["actor_norm"] = self.actor_norm_sum / self.acted
        return doc


def _evaluate(make_actor, prior, reward, conditions, config, cfg: ReflectConfig, protocol: str) -> dict:
    """One controller on the validation shapes in one protocol: per-shape results, their average, the probe."""
    from lamarl.evaluate import average_row, evaluate_sequence, evaluate_shapes

    probe = _Probe(None, prior, reward, conditions)
    make = lambda task: (setattr(probe, "actor", make_actor(task)), probe.act)[1]
    shapes = list(cfg.validation_shapes)
    kwargs = dict(seed=cfg.eval_seed, reward_fn=probe.reward_fn if reward is not None else None)
    if protocol == "sequential":
        results, _, _ = evaluate_sequence(make, shapes, config, steps_per_shape=cfg.steps, **kwargs)
    else:
        results, _ = evaluate_shapes(make, shapes, config, steps=cfg.steps, **kwargs)
    rows = results + [average_row(results)]
    return {"results": [r.to_dict() for r in rows], **probe.summary()}


def _score(avg: dict) -> float:
    return avg["m1_mean"] - 0.001 * avg["m2_mean"] - 0.1 * avg["collisions_per_step_last_100"]


def evaluate_round(round_dir: Path, cfg: ReflectConfig, run_dirs: list[Path]) -> dict:
    """``eval.json`` of a round: each seed's trained actor and the prior alone, both protocols, the
    conditions and the distance from the prior, the training logs' reward and validation curves, the score."""
    from lamarl.functions.bundle import load_bundle
    from lamarl.functions.conditions import condition_bundles
    from lamarl.learn.policy_file import ActorController, load_policy_file
    from lamarl.learn.run_log import read_eval_log, read_rows
    from lamarl.methods import make_controller
    from lamarl.tasks.assembly import AssemblyConfig

    bundle = load_bundle(round_dir / "bundle")
    conditions = {
        n: load_bundle(p) for n, p in condition_bundles(round_dir / "bundle", round_dir / "conditions").items()
    }
    prior = bundle.prior_action if bundle.has_prior else None
    doc: dict = {"bundle": str(round_dir / "bundle"), "conditions": list(conditions), "seeds": {}}
    run_cfg = json.loads((run_dirs[0] / "config.json").read_text())
    doc["training"] = {
        "alpha": run_cfg["alpha"],
        "episode_length": run_cfg["episode_length"],
        "eval_shapes": run_cfg["eval_shapes"],
        "n_robots": run_cfg["task"]["n_robots"],
        "dt": run_cfg["task"]["physics"]["dt"],
        "r_avoid": run_cfg["task"]["r_avoid"],
        "function_r_avoid": run_cfg["task"].get("function_r_avoid") or run_cfg["task"]["r_avoid"],
        "reward_r_avoid": run_cfg["task"].get("reward_r_avoid"),
    }
    config = None
    for run in run_dirs:
        actor, header = load_policy_file(run / "policy.pt")
        controller = ActorController(actor)
        config = AssemblyConfig.model_validate(header["task"]).model_copy(update={"areas": None})
        seed_doc = {
            protocol: _evaluate(lambda task, c=controller: c, prior, bundle.reward, conditions, config, cfg, protocol)
            for protocol in PROTOCOLS
        }
        progress = read_rows(run / "progress.csv")
        seed_doc["reward_over_training"] = [
            [int(r["episode"]), float(r["reward_mean"])] for r in progress if r.get("reward_mean")
        ]
        seed_doc["conditions_over_training"] = {
            name: [[int(r["episode"]), float(r[f"cond/{name}"])] for r in progress if r.get(f"cond/{name}")]
            for name in conditions
        }
        seed_doc["validation_curve"] = [
            {k: row[k] for k in ("episode", "mean/m1", "mean/m2", "mean/pairs_last_100") if k in row}
            for row in read_eval_log(run)
        ]
        seed_doc["best"] = header.get("best") or header.get("checkpoint")
        doc["seeds"][run.name] = seed_doc
    if bundle.has_prior:
        prior_controller = make_controller("prior", bundle)
        doc["prior_alone"] = {
            protocol: _evaluate(lambda task: prior_controller, None, bundle.reward, conditions, config, cfg, protocol)
            for protocol in PROTOCOLS
        }
    avgs = [s[p]["results"][-1] for s in doc["seeds"].values() for p in PROTOCOLS]
    doc["validation"] = {
        k: sum(a[k] for a in avgs) / len(avgs)
        for k in ("m1_mean", "m2_mean", "collisions_per_step", "collisions_per_step_last_100")
    }
    doc["score"] = _score(doc["validation"])
    return doc


def evaluate_reference(cfg: ReflectConfig, config) -> dict:
    """Mean-shift on the validation shapes, both protocols: the number the feedback compares with."""
    from lamarl.methods import make_controller

    meanshift = make_controller("meanshift")
    doc = {p: _evaluate(lambda task: meanshift, None, None, {}, config, cfg, p) for p in PROTOCOLS}
    doc["validation"] = {
        k: sum(doc[p]["results"][-1][k] for p in PROTOCOLS) / len(PROTOCOLS)
        for k in ("m1_mean", "m2_mean", "collisions_per_step", "collisions_per_step_last_100")
    }
    doc["score"] = _score(doc["validation"])
    return doc


# ---------------------------------------------------------------------------------------------- feedback
def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _place_shares(r: dict) -> str:
    total = r["collisions_entry"] + r["collisions_edge"] + r["collisions_interior"]
    if not total:
        return "none"
    return ", ".join(f"{name} {_pct(r[f'collisions_{name}'] / total)}" for name in ("entry", "edge", "interior"))


def _table(doc: dict) -> str:
    from lamarl.tables import markdown, rate

    rows = [
        [
            r["shape"],
            f"{r['m1_mean']:.3f}",
            f"{r['m2_mean']:.1f}",
            rate(r["collisions_per_step"]),
            f"{r['m1_last_100']:.3f}",
            f"{r['m2_last_100']:.1f}",
            rate(r["collisions_per_step_last_100"]),
            _place_shares(r),
        ]
        for r in doc["results"]
    ]
    header = ["shape", "M1", "M2", "pairs/step", "once assembled: M1", "M2", "pairs/step", "colliding pairs by place"]
    return markdown(header, rows)


def _curve(points: list, every: int) -> str:
    return ", ".join(f"{int(e)}: {v:.3f}" for e, v in points[:: max(1, every)])


def feedback(round_index: int, doc: dict, reference: dict, history: list[dict], cfg: ReflectConfig) -> str:
    """The reflection message of a round: measurements only, in markdown."""
    setup = doc.get("training", {})
    lines = [
        f"Round {round_index}: the functions below were used to train the swarm with multi-agent RL (MADDPG with "
        "parameters shared by the robots; the actor maximises Q - alpha * ||a - a_prior||^2, a_prior being "
        f"robot_policy's force, alpha {setup.get('alpha', '?')}; the critic learns from compute_reward) for "
        f"{cfg.episodes} episodes per seed (seeds {', '.join(str(s) for s in cfg.seeds)}; an episode is "
        f"{setup.get('n_robots', '?')} robots for {setup.get('episode_length', '?')} steps of "
        f"{setup.get('dt', '?')} s on a randomly drawn letter). The trained actor was then evaluated for "
        f"{cfg.steps} steps per shape on the validation shapes {', '.join(cfg.validation_shapes)} (digits, drawn "
        "like the letters), in two protocols: sequential (one swarm assembles the shapes in turn) and per-shape "
        "(each shape from a random start).",
        "M1: coverage, the fraction of the shape's cells covered by some robot's disk (higher is better). M2: "
        "variance of the number of cells in each robot's Voronoi region (lower is better: a uniform swarm). "
        "Pairs/step: colliding pairs per step (lower is better). Once assembled: over the last 100 steps of each "
        "shape. Colliding pairs by place: entry (a robot of the pair outside the shape), edge (on the shape's "
        "outermost ring of cells), interior.",
    ]
    if cfg.feedback >= 2 and "r_avoid" in setup:
        lines.append(_distances(setup))
    seeds = doc["seeds"]
    for name, s in seeds.items():
        for protocol in PROTOCOLS:
            lines += ["", f"### Trained policy, {name}, {protocol}", "", _table(s[protocol])]
    lines += ["", "### How often the reward and its conditions held (trained policy, fraction of robot-steps)", ""]
    for name, s in seeds.items():
        for protocol in PROTOCOLS:
            part = s[protocol]
            conds = ", ".join(f"{k} {_pct(v)}" for k, v in part["conditions"].items())
            lines.append(
                f"- {name}, {protocol}: reward 1 at {_pct(part['reward_rate'])}"
                + (f"; conditions: {conds}" if conds else "; the reward names no conditions (reward_conditions)")
            )
        curve = s["reward_over_training"]
        lines.append(
            f"- {name}, over training (episode: fraction of robot-steps with reward 1): "
            + _curve(curve, max(1, len(curve) // 10))
        )
        for condition, points in s.get("conditions_over_training", {}).items():
            lines.append(
                f"- {name}, condition {condition} over training (episode: fraction of robot-steps it held): "
                + _curve(points, max(1, len(points) // 10))
            )
    if "prior_alone" in doc:
        for protocol in PROTOCOLS:
            part = doc["prior_alone"][protocol]
            conds = ", ".join(f"{k} {_pct(v)}" for k, v in part["conditions"].items())
            lines += ["", f"### The prior policy alone (no learning), {protocol}", "", _table(part)]
            lines.append(f"Reward 1 at {_pct(part['reward_rate'])}" + (f"; conditions: {conds}" if conds else ""))
    lines += ["", "### How far the trained actor moved from the prior (mean over robot-steps)", ""]
    for name, s in seeds.items():
        for protocol in PROTOCOLS:
            part = s[protocol]
            if "distance_from_prior" in part:
                lines.append(
                    f"- {name}, {protocol}: |a - a_prior| {part['distance_from_prior']:.3f}, |a_prior| "
                    f"{part['prior_norm']:.3f}, |a| {part['actor_norm']:.3f} (forces in [-1, 1] per component)"
                )
    shapes = ", ".join(setup.get("eval_shapes", ())) or "its validation letters"
    lines += ["", f"### Validation during training (the learner's own periodic evaluation on {shapes})", ""]
    for name, s in seeds.items():
        points = s["validation_curve"]
        step = max(1, len(points) // 10)
        lines.append(
            f"- {name}: "
            + "; ".join(
                f"episode {int(p['episode'])}: M1 {p['mean/m1']:.3f}, M2 {p['mean/m2']:.1f}, pairs once assembled "
                f"{p.get('mean/pairs_last_100', float('nan')):.3f}"
                for p in points[::step]
            )
        )
    ref = reference["validation"]
    lines += [
        "",
        "### The hand-designed reference controller (Mean-shift) on the same shapes and starts",
        "",
        f"M1 {ref['m1_mean']:.3f}, M2 {ref['m2_mean']:.1f}, pairs/step {ref['collisions_per_step']:.3f}, once "
        f"assembled {ref['collisions_per_step_last_100']:.4f} (means over both protocols).",
        "",
        f"### Scores ({SCORE_FORMULA})",
        "",
    ]
    for h in history:
        v = h["validation"]
        lines.append(
            f"- round {h['round']}: score {h['score']:.4f} (M1 {v['m1_mean']:.3f}, M2 {v['m2_mean']:.1f}, "
            f"pairs once assembled {v['collisions_per_step_last_100']:.4f})"
        )
    lines.append(f"- Mean-shift: score {reference['score']:.4f}")
    return "\n".join(lines) + "\n"


def _distances(setup: dict) -> str:
    """The two collision distances of a round, which differ under a safety margin: the metric's and the functions'."""
    metric, functions = setup["r_avoid"], setup["function_r_avoid"]
    reward = setup.get("reward_r_avoid") or functions
    text = (
        f"Distances: the metrics count a collision when two robots are closer than 2 x {metric:g} m = "
        f"{2 * metric:g} m (and M1 counts a cell as covered within {metric:g} m of a robot). The functions are "
        f"given r_avoid = {functions:g} m"
    )
    if functions != metric:
        text += f" ({functions / metric:.2f} times the metric's: a safety margin)"
    if reward != functions:
        text += f"; the reward is given r_avoid = {reward:g} m"
    return text + "."


# ---------------------------------------------------------------------------------------------- the loop
def _write_json(path: Path, doc: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    tmp.replace(path)


def check_reflection(cfg: ReflectConfig, start: Path, trained=()) -> None:
    """Every setting, before anything runs or is written: the training fields, the validation shapes, the
    handed-in runs."""
    from lamarl.errors import validation_message
    from lamarl.learn.config import TrainConfig

    try:
        train = [TrainConfig(**_train_fields(cfg, start, seed)) for seed in cfg.seeds]
    except ValueError as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"invalid --set {validation_message(exc)}") from None
    train[0].validation_task.check_shapes(list(cfg.validation_shapes))
    for run in trained:
        if not (Path(run) / "policy.pt").is_file():
            raise ConfigError(f"--trained {str(run)!r}: not a finished training run (no policy.pt)")


def open_reflection(out: Path, cfg: ReflectConfig, start: Path) -> ReflectConfig:
    """Create the output directory, or check that it holds this reflection (then it resumes). Returns the
    reflection's settings: a resumed run keeps the feedback version it was recorded with (1 for runs recorded
    before version 2), unless ``cfg`` sets one explicitly."""
    meta = out / "reflect.json"
    doc = {"config": cfg.model_dump(mode="json"), "start": str(start)}
    if meta.is_file():
        on_disk = json.loads(meta.read_text())
        saved = {"feedback": 1, **on_disk.get("config", {})}
        wanted = dict(doc["config"])
        if "feedback" not in cfg.model_fields_set:
            wanted["feedback"] = saved["feedback"]
        if saved != wanted:
            raise ConfigError(
                f"{out} holds another reflection ({on_disk.get('config')}); rerun it with the same settings to "
                "resume, or choose another -o"
            )
        return ReflectConfig.model_validate(saved)
    check_output(out, "-o/--out", directory=True)
    if out.exists() and any(out.iterdir()):
        raise ConfigError(f"{out} exists and holds no reflection; choose another -o")
    out.mkdir(parents=True, exist_ok=True)
    _write_json(meta, doc)
    return cfg


def _train_fields(cfg: ReflectConfig, bundle: Path, seed: int) -> dict:
    return {**cfg.train, "functions": str(bundle), "episodes": cfg.episodes, "seed": seed}


def run_reflection(
    client,
    task_definition,
    start: str | Path,
    out: str | Path,
    cfg: ReflectConfig,
    options=None,
    *,
    log: Callable[[str], None] = lambda _: None,
    progress=None,
    workers: int = 1,
    threads: int = 1,
    trained: tuple[str | Path, ...] = (),
) -> dict:
    """Run (or resume) the reflection; returns ``summary.json``'s document. ``trained``: run directories of
    round 0's bundle already trained with this reflection's settings, used instead of training it again."""
    from lamarl.experiments.jobs import Job, run_jobs
    from lamarl.functions.bundle import read_meta, read_sources, resolve_bundle
    from lamarl.llm.pipeline import FunctionGenerator, GenerationOptions
    from lamarl.llm.replies import FunctionPlan

    began = time.monotonic()
    start_dir, out = resolve_bundle(start), Path(out)
    meta = read_meta(start_dir)
    if meta.task != task_definition.name:
        raise ConfigError(f"{start_dir} is a bundle for task {meta.task!r}, not {task_definition.name!r}")
    check_reflection(cfg, start_dir, trained)
    cfg = open_reflection(out, cfg, start_dir)
    first = out / "round-0" / "bundle"
    if not (first / "bundle.json").is_file():
        first.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(start_dir, first, ignore=shutil.ignore_patterns("llm"), dirs_exist_ok=True)
    for run in trained:
        _adopt(Path(run), first, out / "round-0" / "train", cfg)
    options = options or GenerationOptions(mode=meta.mode)
    history: list[dict] = []
    reference = None
    spent = 0
    stop_reason = None
    for index in range(cfg.rounds + 1):
        round_dir = out / f"round-{index}"
        bundle = round_dir / "bundle"
        if not (bundle / "bundle.json").is_file():
            break  # the revision that would make it has not happened (the loop below makes it)
        eval_path = round_dir / "eval.json"
        if not eval_path.is_file():
            runs = [round_dir / "train" / f"seed{s}" for s in cfg.seeds]
            todo = [r for r in runs if not (r / "policy.pt").is_file()]
            need = cfg.episodes * len(todo)
            spent += cfg.episodes * (len(runs) - len(todo))
            if cfg.max_episodes is not None and spent + need > cfg.max_episodes:
                stop_reason = f"the episode budget ({cfg.max_episodes}) does not allow round {index}'s training"
                break
            if cfg.max_seconds is not None and time.monotonic() - began > cfg.max_seconds:
                stop_reason = f"the time budget ({cfg.max_seconds:g} s) is spent before round {index}"
                break
            log(f"round {index}: training {len(todo)} run(s) of {cfg.episodes} episodes")
            run_jobs(
                [
                    Job(
                        f"round {index}, seed {s}",
                        "lamarl.experiments.jobs:train_run",
                        {
                            "run_dir": str(r),
                            "fields": _train_fields(cfg, bundle, s),
                            "label": f"round {index} seed {s}",
                        },
                    )
                    for s, r in zip(cfg.seeds, runs)
                    if r in todo
                ],
                workers=workers,
                threads=threads,
                log=log,
            )
            spent += need
            log(f"round {index}: evaluating on {', '.join(cfg.validation_shapes)}")
            doc = evaluate_round(round_dir, cfg, runs)
            doc["round"] = index
            _write_json(eval_path, doc)
        else:
            spent += cfg.episodes * len(cfg.seeds)
        doc = json.loads(eval_path.read_text())
        history.append({"round": index, "score": doc["score"], "validation": doc["validation"]})
        log(
            f"round {index}: score {doc['score']:.4f} (M1 {doc['validation']['m1_mean']:.3f}, M2 "
            f"{doc['validation']['m2_mean']:.1f}, pairs once assembled {doc['validation']['collisions_per_step_last_100']:.4f})"
        )
        if index == cfg.rounds:
            break
        if reference is None:
            ref_path = out / "reference.json"
            if not ref_path.is_file():
                from lamarl.learn.policy_file import load_policy_file
                from lamarl.tasks.assembly import AssemblyConfig

                _, header = load_policy_file(round_dir / "train" / f"seed{cfg.seeds[0]}" / "policy.pt")
                config = AssemblyConfig.model_validate(header["task"]).model_copy(update={"areas": None})
                _write_json(ref_path, evaluate_reference(cfg, config))
            reference = json.loads(ref_path.read_text())
        text = feedback(index, doc, reference, history, cfg)
        (round_dir / "feedback.md").write_text(text)
        nxt = out / f"round-{index + 1}" / "bundle"
        if (nxt / "bundle.json").is_file():
            continue
        if cfg.max_seconds is not None and time.monotonic() - began > cfg.max_seconds:
            stop_reason = f"the time budget ({cfg.max_seconds:g} s) is spent before revision {index + 1}"
            break
        log(f"round {index}: asking for revised functions")
        bundle_meta = read_meta(bundle)
        policy, reward = read_sources(bundle)
        plan = FunctionPlan(
            basic_skills=bundle_meta.basic_skills or ["(not listed)"],
            key_sub_goals=bundle_meta.key_sub_goals or ["(not listed)"],
        )
        generator = FunctionGenerator(client, task_definition, options, checker=ReflectionChecker(), progress=progress)
        try:
            result = generator.revise(nxt, (policy, reward), plan, text)
        except LamarlError as exc:  # the server, a budget, a replay miss: rounds 0..index stay, a rerun resumes
            exc.args = (f"revision {index + 1} (from round {index}'s feedback): {exc}; rerun the command to resume",)
            raise
        if not result.ok:
            raise ReflectionError(
                f"revision {index + 1} failed: {result.failure} (transcript: {result.transcript}); rounds 0-{index} are "
                "kept, and rerunning the command asks again"
            )
        _mark_revision(nxt, index)
    best = max(history, key=lambda h: h["score"]) if history else None
    summary = {
        "start": str(start_dir),
        "config": cfg.model_dump(mode="json"),
        "score_formula": SCORE_FORMULA,
        "rounds": history,
        "best_round": best["round"] if best else None,
        "best_bundle": str(out / f"round-{best['round']}" / "bundle") if best else None,
        "reference": reference["validation"] if reference else None,
        "stopped": stop_reason,
        "usage": getattr(getattr(client, "budget", None), "usage", lambda: None)(),
    }
    _write_json(out / "summary.json", summary)
    return summary


def _adopt(run: Path, bundle: Path, train_dir: Path, cfg: ReflectConfig) -> None:
    """Copy a finished training run of round 0 into the reflection, once its settings and functions are
    checked to be this reflection's (only the bundle's path may differ)."""
    from lamarl.functions.bundle import read_sources, resolve_bundle
    from lamarl.learn.config import TrainConfig

    if not (run / "policy.pt").is_file() or not (run / "config.json").is_file():
        raise ConfigError(f"--trained {run}: not a finished training run (no policy.pt or config.json)")
    given = TrainConfig.model_validate_json((run / "config.json").read_text())
    if given.seed not in cfg.seeds:
        raise ConfigError(f"--trained {run}: seed {given.seed} is not one of --seeds {list(cfg.seeds)}")
    target = train_dir / f"seed{given.seed}"
    if (target / "policy.pt").is_file():
        return
    wanted = TrainConfig(**_train_fields(cfg, bundle, given.seed))
    differ = [
        k
        for k in TrainConfig.model_fields
        if k not in ("functions", "condition_every") and getattr(given, k) != getattr(wanted, k)
    ]
    if differ:
        raise ConfigError(f"--trained {run}: trained with other settings than this reflection's ({', '.join(differ)})")
    if read_sources(resolve_bundle(given.functions)) != read_sources(bundle):
        raise ConfigError(f"--trained {run}: trained on other functions ({given.functions}) than round 0's")
    shutil.copytree(run, target)


def _mark_revision(bundle: Path, previous_round: int) -> None:
    """The revised bundle's provenance says it is a reflection's, and of which round."""
    meta_path = bundle / "bundle.json"
    doc = json.loads(meta_path.read_text())
    doc["provenance"]["reflection"] = {
        "from_round": previous_round,
        "feedback": f"../../round-{previous_round}/feedback.md",
    }
    meta_path.write_text(json.dumps(doc, indent=2) + "\n")


class ReflectionChecker:
    """The generation's checks, plus what a revision must have: ``reward_conditions`` with readable names,
    whose conjunction runs in the sandbox as a reward of the right shape."""

    def __init__(self) -> None:
        from lamarl.llm.pipeline import SandboxChecker

        self.inner = SandboxChecker()

    def check(self, policy_source: str, reward_source: str, mode) -> list:
        from lamarl.functions.conditions import ConditionsError, condition_names, condition_reward_source
        from lamarl.llm.pipeline import Problem

        problems = self.inner.check(policy_source, reward_source, mode)
        if problems:
            return problems
        try:
            names = condition_names(reward_source)
        except ConditionsError as exc:
            return [Problem("static", str(exc), "reward.py")]
        if not names:
            return [
                Problem(
                    "static", "reward.py defines no reward_conditions: one named condition per sub-goal", "reward.py"
                )
            ]
        derived = condition_reward_source(reward_source, None, mode)
        return [
            Problem("runtime", f"reward_conditions, as a reward (all conditions at once): {p.message}", "reward.py")
            for p in self.inner.check(policy_source, derived, mode)
        ]
