"""Ablation 1 of the paper (Fig. 6 and its sample-efficiency numbers): LAMARL trained with and without the
prior policy, M2 per shape every K episodes, and the sample efficiency SE per shape.

SE of a shape = (episode at which M2 first converges without the prior) / (the same with it), as a
percentage; the paper reports 188.9 % for R (1360 / 720) and +185.9 % on average over the letters.

**The convergence rule** (:func:`converged_at`). M2 is noisy from one evaluation to the next (the swarm is
chaotic and the evaluation is a few hundred steps), so a raw "first time below a threshold" picks lucky
dips. The rule smooths M2 with a trailing moving average of ``window`` evaluations and calls the curve
converged at the first evaluation from which the average stays within ``tolerance`` (relative) of the
final value (the mean of the last ``window`` raw evaluations) for ``hold`` evaluations in a row. Defaults:
window 3, tolerance 15 %, hold 3. Late in training, M2 of a policy that no longer improves varies by about
10 % (relative std) between evaluations of the same shape (docs/prior_ablation.md measures it on the
runs), so a 3-point average varies by about 6 %: 15 % is two and a half of those, wide enough that noise
alone rarely breaks a converged curve, narrow enough that the descent (M2 falls several-fold) is not
taken for convergence. Holding 3 evaluations rules out a single crossing. A curve that settles only at
its last evaluations is "converged at the end"; one that never settles has no convergence episode
(``None``), and its SE is then a lower bound, reported as such.

Layout of ``out``: ``config.json``; ``runs/<lamarl|no-prior>__seed<s>/`` (training runs with eval.csv,
resumable); ``table.md``, ``table.json`` and ``fig6.png``. Rerunning the command resumes it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import ConfigError
from lamarl.tables import markdown

#: the two arms: with the prior (LAMARL) and without it (the same MADDPG, alpha = 0)
ARMS = ("lamarl", "no-prior")
#: the paper's sample efficiency for R and on average over the 26 letters (Fig. 6: SE is the ratio of the
#: convergence episodes, "for R, SE = 1360 / 720 = 188.9 %"; the text's "average increase of 185.9 %" is that
#: ratio averaged)
PAPER_SE = {"R": 1360 / 720, "average": 1.859}
#: The paper's Section IV-C: without the prior, "L" and "T" still collide after this many episodes.
PAPER_COLLIDE = {"shapes": ("L", "T"), "episodes": 4000}


class PriorAblationConfig(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")

    shapes: tuple[str, ...]
    seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = Field(3000, ge=1, description="training episodes per arm and seed")
    eval_every: int = Field(100, ge=1, description="evaluate M2 on every shape every this many episodes")
    eval_steps: int = Field(200, ge=1, description="steps of each evaluation")
    envs: int = Field(8, ge=1)
    window: int = Field(3, ge=1, description="convergence rule: moving-average window (evaluations)")
    tolerance: float = Field(0.15, gt=0, description="convergence rule: relative band around the final M2")
    hold: int = Field(3, ge=1, description="convergence rule: evaluations the average must stay in the band")
    train: dict = Field(default_factory=dict, description="further TrainConfig fields for every run")


def converged_at(
    episodes: Sequence[float], values: Sequence[float], *, window: int = 3, tolerance: float = 0.15, hold: int = 3
) -> float | None:
    """The first episode from which the trailing ``window``-average of ``values`` stays within
    ``tolerance`` x |final| of the final value for ``hold`` evaluations in a row (the final value: the mean
    of the last ``window`` values). ``None`` when it never does (too few evaluations, or still moving)."""
    n = len(values)
    if n != len(episodes):
        raise ValueError(f"{len(episodes)} episodes for {n} values")
    if n < window + hold - 1:
        return None
    final = sum(values[-window:]) / window
    band = tolerance * abs(final)
    smooth = [sum(values[k - window + 1 : k + 1]) / window for k in range(window - 1, n)]
    inside = [abs(s - final) <= band for s in smooth]
    for start in range(len(smooth) - hold + 1):
        if all(inside[start:]):  # stays inside to the end, for at least ``hold`` evaluations
            return float(episodes[start + window - 1])
    return None


def _fields(cfg: PriorAblationConfig, arm: str, seed: int) -> dict:
    return {
        **cfg.train,
        "method": arm,
        "episodes": cfg.episodes,
        "envs": cfg.envs,
        "seed": seed,
        "eval_every": cfg.eval_every,
        "eval_steps": cfg.eval_steps,
        "eval_shapes": list(cfg.shapes),
        "eval_envs": 1,  # the convergence band was set on one start's noise
    }


def run_prior_ablation(
    cfg: PriorAblationConfig,
    out: Path,
    log: Callable[[str], None] = lambda _: None,
    *,
    workers: int = 1,
    ray_address: str | None = None,
    threads: int = 1,
) -> dict:
    """Train both arms per seed as independent jobs (:mod:`lamarl.experiments.jobs`; finished runs are
    kept), then compute SE and write the table and Fig. 6."""
    from lamarl.experiments.jobs import Job, run_jobs
    from lamarl.experiments.report import open_experiment

    out = open_experiment(out, cfg, "prior ablation")
    runs = {(arm, seed): out / "runs" / f"{arm}__seed{seed}" for seed in cfg.seeds for arm in ARMS}
    jobs = [
        Job(
            f"train {arm}, seed {seed}",
            "lamarl.experiments.jobs:train_run",
            {"run_dir": str(run), "fields": _fields(cfg, arm, seed), "label": f"{arm} seed {seed}"},
        )
        for (arm, seed), run in runs.items()
    ]
    run_jobs(jobs, workers=workers, ray_address=ray_address, threads=threads, log=log)
    doc = analyse(cfg, runs)
    (out / "table.json").write_text(json.dumps(doc, indent=2))
    (out / "table.md").write_text(to_markdown(doc))
    plot_fig6(doc, out / "fig6.png")
    return doc


def analyse(cfg: PriorAblationConfig, runs: dict[tuple[str, int], Path]) -> dict:
    """Per shape and seed: both arms' M2 curves, their convergence episodes and SE; then the averages."""
    from lamarl.learn.run_log import read_eval_log

    rule = {"window": cfg.window, "tolerance": cfg.tolerance, "hold": cfg.hold}
    logs = {key: read_eval_log(path) for key, path in runs.items()}
    shapes: dict = {}
    for shape in cfg.shapes:
        name = _column(shape, logs)
        per_seed = []
        for seed in cfg.seeds:
            entry: dict = {"seed": seed}
            for arm in ARMS:
                rows = logs[(arm, seed)]
                episodes = [r["episode"] for r in rows]
                m2 = [r[f"{name}/m2"] for r in rows]
                entry[arm] = {
                    "episodes": episodes,
                    "m2": m2,
                    "converged_at": converged_at(episodes, m2, **rule),
                    "final_m2": m2[-1] if m2 else None,
                    "final_collisions": rows[-1].get(f"{name}/collisions") if rows else None,
                }
            entry["se"], entry["se_bound"] = _se(entry, cfg.episodes)
            per_seed.append(entry)
        ses = [e["se"] for e in per_seed if e["se"] is not None]
        shapes[name] = {
            "per_seed": per_seed,
            "se_mean": sum(ses) / len(ses) if ses else None,
            "any_bound": any(e["se_bound"] for e in per_seed),
        }
    means = [s["se_mean"] for s in shapes.values() if s["se_mean"] is not None]
    return {
        "config": json.loads(cfg.model_dump_json()),
        "shapes": shapes,
        "se_average": sum(means) / len(means) if means else None,
        "shapes_with_se": len(means),
        "paper": PAPER_SE,
        "collision_claim": collision_claim(shapes, cfg.episodes),
    }


def collision_claim(shapes: dict, budget: int) -> dict:
    """The paper's statement that without the prior L and T still collide at the end of training, checked
    at this experiment's budget: per shape and arm, the colliding pairs of each seed's last evaluation.
    ``holds`` is None when neither shape was evaluated or no run without the prior has a number, else
    whether every such run still collides (the budget may be shorter than the paper's 4000 episodes: the
    page says so); ``evaluations_counted`` says how many (shape, seed) runs without the prior had a number."""
    found = {name: shapes[name] for name in PAPER_COLLIDE["shapes"] if name in shapes}
    per = {
        name: {arm: [_number(e[arm]["final_collisions"]) for e in s["per_seed"]] for arm in ARMS}
        for name, s in found.items()
    }
    ends = [c for arms in per.values() for c in arms["no-prior"] if c is not None]
    return {
        "paper_episodes": PAPER_COLLIDE["episodes"],
        "episodes": budget,
        "shapes": per,
        "evaluations_counted": len(ends),
        "holds": all(c > 0 for c in ends) if ends else None,
    }


def _number(value) -> float | None:
    """A logged count, or None when it is missing or NaN."""
    return None if value is None or (isinstance(value, float) and math.isnan(value)) else float(value)


def _column(shape: str, logs: dict) -> str:
    """The name a shape has in eval.csv (an image path is logged by its stem)."""
    first = next(iter(logs.values()))
    names = {k.split("/")[0] for k in (first[0] if first else {})}
    if shape in names:
        return shape
    stem = Path(shape).stem
    if stem in names:
        return stem
    raise ConfigError(f"shape {shape!r} is not in the runs' eval.csv (have {sorted(names - {'episode', 'mean'})})")


def _se(entry: dict, budget: int) -> tuple[float | None, bool]:
    """SE and whether it is a lower bound (no convergence without the prior within the budget)."""
    with_prior, without = entry["lamarl"]["converged_at"], entry["no-prior"]["converged_at"]
    if with_prior is None or with_prior <= 0:
        return None, False
    if without is None:
        return budget / with_prior, True
    return without / with_prior, False


def _fmt_se(value: float | None, bound: bool) -> str:
    if value is None:
        return "n/a (no convergence with the prior)"
    return (">= " if bound else "") + f"{100 * value:.1f} %"


def to_markdown(doc: dict) -> str:
    from lamarl.provenance import machine

    cfg = doc["config"]
    rows = []
    for name, s in doc["shapes"].items():
        for e in s["per_seed"]:
            lam, nop = e["lamarl"], e["no-prior"]
            conv = lambda c: "-" if c is None else f"{c:.0f}"
            rows.append(
                [
                    name,
                    str(e["seed"]),
                    conv(lam["converged_at"]),
                    conv(nop["converged_at"]),
                    _fmt_se(e["se"], e["se_bound"]),
                    f"{lam['final_m2']:.1f}" if lam["final_m2"] is not None else "-",
                    f"{nop['final_m2']:.1f}" if nop["final_m2"] is not None else "-",
                    _collisions(lam["final_collisions"]),
                    _collisions(nop["final_collisions"]),
                ]
            )
    header = [
        "shape",
        "seed",
        "M2 converged at (with prior)",
        "(without)",
        "SE",
        "final M2 (with)",
        "(without)",
        "collisions at the end (with)",
        "(without)",
    ]
    average = doc["se_average"]
    lines = [
        f"Produced by `lamarl experiment prior-ablation` (seeds {cfg['seeds']}, {cfg['episodes']} episodes per arm, "
        f"M2 on every shape every {cfg['eval_every']} episodes, {cfg['eval_steps']} steps) on {machine()}.",
        "",
        f"Convergence rule: the trailing {cfg['window']}-evaluation average of M2 stays within "
        f"{100 * cfg['tolerance']:.0f} % of the final value for at least {cfg['hold']} evaluations, to the end. "
        "SE = convergence episode without the prior / with it; '>=' when the run without the prior never converged "
        "(the budget is then used as its episode). With a window of "
        f"{cfg['window']} evaluations every {cfg['eval_every']} episodes, no curve converges before evaluation "
        f"number {cfg['window']}: a run with the prior that converges there may have converged earlier, so its SE "
        "is then a lower bound.",
        "",
        f"**Average SE over {doc['shapes_with_se']} shapes: "
        + ("n/a" if average is None else f"{100 * average:.1f} %")
        + f"** (the paper: {100 * PAPER_SE['average']:.1f} % on average, {100 * PAPER_SE['R']:.1f} % for R).",
        "",
        markdown(header, rows),
        "Collisions at the end: colliding pairs summed over the steps of the run's last evaluation.",
        *_claim_lines(doc.get("collision_claim")),
    ]
    return "\n".join(lines) + "\n"


def _claim_lines(claim: dict | None) -> list[str]:
    """The check of the paper's statement on L and T, in words (nothing when it could not be checked)."""
    if not claim or claim["holds"] is None:
        return []
    mean = lambda xs: sum(xs) / len(xs) if xs else None
    parts = [
        f"{name}: {_collisions(mean([c for c in arms['no-prior'] if c is not None]))} without the prior, "
        f"{_collisions(mean([c for c in arms['lamarl'] if c is not None]))} with it"
        for name, arms in claim["shapes"].items()
    ]
    checked = " and ".join(claim["shapes"])
    verdict = "holds" if claim["holds"] else "does not hold (some seed's run without the prior no longer collides)"
    shorter = (
        f" (the paper's statement is about {claim['paper_episodes']} episodes; this budget is shorter)"
        if claim["episodes"] < claim["paper_episodes"]
        else ""
    )
    return [
        "",
        f"**The paper's statement that without the prior {checked} still collide at the end of training** "
        f"{verdict} after {claim['episodes']} episodes{shorter}, in {claim['evaluations_counted']} last evaluations "
        f"without the prior (shapes x seeds): colliding pairs summed over the steps of the last evaluation, mean over seeds, {'; '.join(parts)}.",
    ]


def _collisions(value) -> str:
    return "-" if _number(value) is None else f"{value:.0f}"


def plot_fig6(doc: dict, path: Path) -> Path:
    """The paper's Fig. 6: M2 against training episodes, with and without the prior, one panel per shape
    (seed-mean lines, dotted: each seed's convergence episode). What the y axis is goes in the title and a
    short "M2" on the left panels: a sentence as the figure's y label did not fit a row or two of panels."""
    from matplotlib.lines import Line2D

    from lamarl.viz import fit_width, plt, save_figure

    names = list(doc["shapes"])
    cols = min(6, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(
        rows,
        cols,
        figsize=(1.7 * cols + 0.4, 1.45 * rows + 0.9),
        dpi=150,
        squeeze=False,
        sharex=True,
        layout="constrained",
    )
    for ax in axes.flat[len(names) :]:
        ax.axis("off")
    colours = dict(zip(ARMS, ("tab:blue", "tab:orange")))
    for k, (ax, name) in enumerate(zip(axes.flat, names)):
        for arm in ARMS:
            curves = [e[arm] for e in doc["shapes"][name]["per_seed"]]
            length = min(len(c["m2"]) for c in curves)
            if length == 0:
                continue
            xs = curves[0]["episodes"][:length]
            ys = [sum(c["m2"][i] for c in curves) / len(curves) for i in range(length)]
            ax.plot(xs, ys, color=colours[arm], lw=1.0)
            for c in curves:
                if c["converged_at"] is not None:
                    ax.axvline(c["converged_at"], color=colours[arm], lw=0.8, ls=":")
        ax.set_title(name, fontsize=8, pad=2)
        ax.tick_params(labelsize=6.5, length=2, pad=1)
        ax.grid(alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("M2", fontsize=8)
        lowest = k >= len(names) - cols  # of its column: the shared x axis is labelled there only
        ax.xaxis.set_tick_params(labelbottom=lowest)
        ax.set_xlabel("training episode" if lowest else "", fontsize=7)
    legend = [
        Line2D([], [], color=colours["lamarl"], label="with the prior (LAMARL)"),
        Line2D([], [], color=colours["no-prior"], label="without the prior"),
        Line2D([], [], color="grey", lw=0.8, ls=":", label="M2 converged (one line per seed)"),
    ]
    fig.legend(handles=legend, loc="outside lower center", ncols=min(3, cols), fontsize=7, frameon=False)
    seeds = len(doc["config"]["seeds"])
    title = (
        f"Fig. 6: M2 (Voronoi variance, lower is more uniform) over training, with and without the prior, "
        f"mean of {seeds} seed{'s' * (seeds > 1)}"
    )
    fig.suptitle(fit_width(title, fig, 9), fontsize=9)
    return save_figure(fig, path)
