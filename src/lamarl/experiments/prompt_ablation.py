"""The prompt ablation (the paper's Table II): function-generation success with the full prompt, without
the basic APIs (1), without the CoT (2), and without both, over N trials each.

Each trial is one generation (:mod:`lamarl.llm.pipeline`, ``sample`` = the trial index, so every trial is
an independent sample with its own cache key) judged automatically by :class:`lamarl.functions.judge.Judge`:
a trial succeeds when it produced a bundle and that bundle is behaviourally consistent with the
reference. The paper ran the authors' protocol (one generation call, one review call), so that is the
default here; ``protocol="stages"`` measures our pipeline with its repair loop instead.

Layout of ``out_dir``: ``config.json``, ``results.jsonl`` (one line per finished trial, appended as trials
finish; a rerun skips what it lists), ``lost.jsonl`` (trials lost to a server error or their time budget,
with the work they cost; a rerun retries them), ``trials/<condition>/<trial>/`` (bundle and transcript),
``llm/requests.jsonl`` and ``llm/cache/`` (shared by all trials), ``table.md`` and ``table.json``.

Generation runs in ``concurrency`` threads (the LLM calls dominate); judging runs in the calling thread,
where the in-process call guard (SIGALRM) works.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from lamarl.errors import ConfigError
from lamarl.llm.client import LLMClient, LLMServerError, LLMTimeout
from lamarl.llm.parse import AST_LOCK
from lamarl.llm.pipeline import Checker, GenerationOptions, GenerationResult, SandboxChecker, generate
from lamarl.llm.tasks import TaskDefinition, get_task
from lamarl.runs import append_jsonl
from lamarl.tables import markdown

#: condition -> (no_cot, no_api), in the column order of Table II
CONDITIONS: dict[str, tuple[bool, bool]] = {
    "full": (False, False),
    "no_api": (False, True),
    "no_cot": (True, False),
    "no_api_no_cot": (True, True),
}
LABELS = {
    "full": "Full prompt",
    "no_api": "(1) no basic APIs",
    "no_cot": "(2) no CoT",
    "no_api_no_cot": "(1) and (2)",
}
#: Table II of the paper (o1-preview, 200 trials each)
PAPER_SUCCESS = {"full": 0.685, "no_api": 0.025, "no_cot": 0.40, "no_api_no_cot": 0.01}
#: errors that lose one trial (it is retried by the next run); any other LLM error stops the run
TRANSIENT_ERRORS = (LLMTimeout, LLMServerError)


class AblationConfig(BaseModel):
    """One prompt ablation (Table II): trials per condition, the protocol, the model and its prices."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    model: str
    trials: int = Field(200, ge=1, description="trials per condition (the paper: 200)")
    concurrency: int = Field(8, ge=1, le=64, description="generations in flight at once")
    protocol: Literal["stages", "official"] = "official"
    max_repairs: int = Field(2, ge=0, le=10)
    conditions: tuple[str, ...] = tuple(CONDITIONS)
    temperature: float | None = Field(1.0, ge=0, description="sent with every request (the authors': 1)")
    seed: int = Field(0, ge=0, description="sampling seed: seed + trial")
    max_tokens: int | None = Field(None, ge=1, description="completion budget per request (None: per stage)")
    max_seconds: float = Field(1200.0, gt=0, description="wall-clock budget of one trial (s)")
    task: str = "assembly"
    price_prompt_per_mtok: float | None = Field(None, description="USD per million prompt tokens (cost column)")
    price_completion_per_mtok: float | None = None

    @field_validator("conditions")
    @classmethod
    def _known_conditions(cls, conditions: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [c for c in conditions if c not in CONDITIONS]
        if unknown or not conditions:
            raise ConfigError(f"unknown conditions {unknown}; choose from {', '.join(CONDITIONS)}")
        return conditions

    def identity(self) -> dict:
        """What must not change when a run is resumed."""
        return {
            "model": self.model,
            "protocol": self.protocol,
            "max_repairs": self.max_repairs,
            "temperature": self.temperature,
            "seed": self.seed,
            "max_tokens": self.max_tokens,
            "task": self.task,
        }

    def max_requests(self) -> int:
        """Upper bound of LLM calls of the whole run (the default budget)."""
        k = self.max_repairs + 1  # asks per stage
        per_trial = 2 * k if self.protocol == "official" else k + k * (k + 1)  # analysis; rounds x (code + reviews)
        return self.trials * len(self.conditions) * per_trial


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for z = 1.96); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass
class ConditionRow:
    condition: str
    label: str
    trials: int
    successes: int
    success_rate: float | None  # None: no trial of this condition finished
    ci_low: float | None
    ci_high: float | None
    generated: int  # trials that produced a checked bundle
    review_passed: int  # trials whose LLM review accepted both functions
    prompt_tokens: int
    completion_tokens: int
    cost_usd: float | None
    paper_success_rate: float | None
    lost: int = 0  # trials lost (server errors, time budget); not in ``trials``
    abandoned_requests: int = 0  # requests given up (timeouts, dropped streams), finished and lost trials
    abandoned_tokens: int = 0
    abandoned_seconds: float = 0.0


@dataclass
class AblationReport:
    rows: list[ConditionRow]
    config: dict
    incomplete: int = 0  # trials lost to transient errors in this run (a rerun retries them)
    out_dir: str = ""
    files: dict = field(default_factory=dict)

    @property
    def unfinished(self) -> int:
        """Trials of the configuration that have no result (lost, in this run or before)."""
        return sum(r.lost for r in self.rows)

    def to_dict(self) -> dict:
        return {
            "rows": [asdict(r) for r in self.rows],
            "config": self.config,
            "incomplete": self.incomplete,
            "unfinished": self.unfinished,
            "out_dir": self.out_dir,
            "files": self.files,
        }

    def markdown(self) -> str:
        lines = [
            f"Prompt ablation: {self.config['model']}, protocol {self.config['protocol']}, "
            "success judged automatically (lamarl.functions.judge); 95 % Wilson intervals.",
            "",
        ]
        header = [
            "case",
            "trials",
            "success",
            "95 % CI",
            "bundles",
            "review passed",
            "tokens (prompt / completion)",
            "abandoned (requests / tokens / s)",
            "lost trials",
            "cost (USD)",
            "paper",
        ]
        rows = []
        for r in self.rows:
            cost = "n/a" if r.cost_usd is None else f"{r.cost_usd:.2f}"
            paper = "" if r.paper_success_rate is None else f"{100 * r.paper_success_rate:.1f} %"
            abandoned = f"{r.abandoned_requests} / {r.abandoned_tokens:,} / {r.abandoned_seconds:.0f}"
            if r.success_rate is None:  # a lost trial is no result, not 0 %
                rows.append([r.label, "0", "no finished trial", "-", "-", "-", "-", abandoned, str(r.lost), "-", paper])
                continue
            rows.append(
                [
                    r.label,
                    str(r.trials),
                    f"{100 * r.success_rate:.1f} %",
                    f"{100 * r.ci_low:.1f}-{100 * r.ci_high:.1f} %",
                    str(r.generated),
                    str(r.review_passed),
                    f"{r.prompt_tokens:,} / {r.completion_tokens:,}",
                    abandoned,
                    str(r.lost),
                    cost,
                    paper,
                ]
            )
        lines.append(markdown(header, rows).rstrip("\n"))
        if self.incomplete:
            lines += [
                "",
                f"{self.incomplete} trial(s) lost to server errors or their time budget in this run (lost.jsonl); "
                "rerun the command to fill them in.",
            ]
        return "\n".join(lines) + "\n"


def _read_lost(path: Path) -> dict[tuple[str, int], list[dict]]:
    """Every lost attempt at a trial (a trial finished since still counts what its losses cost)."""
    lost: dict[tuple[str, int], list[dict]] = {}
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            lost.setdefault((rec["condition"], int(rec["trial"])), []).append(rec)
    return lost


def _read_results(path: Path) -> dict[tuple[str, int], dict]:
    done = {}
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a crash: that trial reruns
                continue
            done[(rec["condition"], int(rec["trial"]))] = rec
    return done


def _trial_record(condition: str, trial: int, result: GenerationResult, verdict) -> dict:
    review = result.review or {}
    return {
        "condition": condition,
        "trial": trial,
        "generated": result.ok,
        "failure": result.failure,
        "review_passed": bool(review.get("policy_ok")) and bool(review.get("reward_ok")),
        "success": bool(result.ok and verdict is not None and verdict.passed),
        "judge": verdict.to_dict() if verdict is not None else None,
        "rounds": result.rounds,
        "usage": result.usage,
        "bundle_dir": result.bundle_dir,
    }


def summarize(
    records: dict[tuple[str, int], dict], config: AblationConfig, lost: dict | None = None
) -> list[ConditionRow]:
    """One row per condition. Tokens and cost count the finished trials and the lost attempts: a trial
    lost to a timeout cost what the server generated for it."""
    rows = []
    lost = lost or {}
    for condition in config.conditions:
        recs = [r for (c, t), r in sorted(records.items()) if c == condition and t < config.trials]
        losses = [x for (c, t), xs in sorted(lost.items()) if c == condition and t < config.trials for x in xs]
        open_losses = {(c, t) for (c, t) in lost if c == condition and t < config.trials and (c, t) not in records}
        n = len(recs)
        k = sum(r["success"] for r in recs)
        lo, hi = wilson_interval(k, n) if n else (None, None)
        usages = [r["usage"] for r in recs] + [x["usage"] for x in losses]
        pt = sum(u.get("prompt_tokens", 0) for u in usages)
        ct = sum(u.get("completion_tokens", 0) for u in usages)
        cost = None
        if config.price_prompt_per_mtok is not None and config.price_completion_per_mtok is not None:
            cost = (pt * config.price_prompt_per_mtok + ct * config.price_completion_per_mtok) / 1e6
        rows.append(
            ConditionRow(
                condition=condition,
                label=LABELS[condition],
                trials=n,
                successes=k,
                success_rate=k / n if n else None,
                ci_low=lo,
                ci_high=hi,
                generated=sum(r["generated"] for r in recs),
                review_passed=sum(r["review_passed"] for r in recs),
                prompt_tokens=pt,
                completion_tokens=ct,
                cost_usd=cost,
                paper_success_rate=PAPER_SUCCESS.get(condition) if config.task == "assembly" else None,
                lost=len(open_losses),
                abandoned_requests=sum(u.get("abandoned_requests", 0) for u in usages),
                abandoned_tokens=sum(u.get("abandoned_tokens", 0) for u in usages),
                abandoned_seconds=round(sum(u.get("abandoned_seconds", 0.0) for u in usages), 1),
            )
        )
    return rows


def run_prompt_ablation(
    client: LLMClient,
    out_dir: str | Path,
    config: AblationConfig,
    *,
    judge=None,
    checker: Checker | None = None,
    task: TaskDefinition | None = None,
    progress: Callable[[dict], None] | None = None,
    llm_progress: Callable[[dict, str], None] | None = None,
) -> AblationReport:
    """Run (or resume) the ablation and write ``table.md`` / ``table.json``; returns the report.
    ``progress(record)`` is called per finished trial, ``llm_progress(event, label)`` per LLM event."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    definition = task or get_task(config.task)
    config_path = out / "config.json"
    if config_path.is_file():
        previous = json.loads(config_path.read_text(encoding="utf-8"))
        if previous.get("identity") != config.identity():
            raise ConfigError(
                f"{out} holds a run with {previous.get('identity')}; this run has {config.identity()}: use another --out"
            )
    config_path.write_text(json.dumps({"identity": config.identity(), "config": config.model_dump()}, indent=2) + "\n")
    from lamarl.experiments.report import record_invocation

    record_invocation(out)
    results_path = out / "results.jsonl"
    lost_path = out / "lost.jsonl"
    records = _read_results(results_path)
    lost = _read_lost(lost_path)
    todo = [(c, t) for c in config.conditions for t in range(config.trials) if (c, t) not in records]
    if judge is None:
        from lamarl.functions.judge import Judge

        judge = Judge(definition.reference_bundle)
    checker = checker or SandboxChecker()

    def one(condition: str, trial: int) -> GenerationResult:
        no_cot, no_api = CONDITIONS[condition]
        options = GenerationOptions(
            protocol=config.protocol,
            no_cot=no_cot,
            no_api=no_api,
            max_repairs=config.max_repairs,
            sample=trial,
            temperature=config.temperature,
            seed=config.seed,
            max_tokens=config.max_tokens,
            max_seconds=config.max_seconds,
        )
        trial_dir = out / "trials" / condition / f"{trial:04d}"
        if trial_dir.exists():  # left by an interrupted run: start this trial afresh (replies are cached)
            shutil.rmtree(trial_dir)
        label = f"{condition} trial {trial}"
        events = None if llm_progress is None else (lambda event: llm_progress(event, label))
        return generate(client, definition, trial_dir, options, checker=checker, progress=events)

    incomplete = 0
    with ThreadPoolExecutor(max_workers=config.concurrency) as pool:
        pending: dict[Future, tuple[str, int]] = {}
        queue = list(todo)
        try:
            while queue or pending:
                while queue and len(pending) < config.concurrency:
                    condition, trial = queue.pop(0)
                    pending[pool.submit(one, condition, trial)] = (condition, trial)
                finished, _ = wait(pending, return_when=FIRST_COMPLETED)
                for future in finished:
                    condition, trial = pending.pop(future)
                    try:
                        result = future.result()
                    except TRANSIENT_ERRORS as exc:
                        incomplete += 1
                        partial = getattr(exc, "result", None)
                        loss = {
                            "condition": condition,
                            "trial": trial,
                            "error": f"{type(exc).__name__}: {exc}",
                            "stage": getattr(partial, "stage", None),
                            "usage": getattr(partial, "usage", None) or {},
                        }
                        lost.setdefault((condition, trial), []).append(loss)
                        append_jsonl(lost_path, loss)
                        if progress:
                            progress({**loss, "lost": True})
                        continue
                    with AST_LOCK:  # compiling the candidate parses it beside the generating threads
                        verdict = judge.judge_bundle(result.bundle_dir) if result.ok else None
                    record = _trial_record(condition, trial, result, verdict)
                    records[(condition, trial)] = record
                    append_jsonl(results_path, record)
                    if progress:
                        progress(record)
        finally:
            for future in pending:
                future.cancel()
            report = _write_report(out, records, config, incomplete, lost)
    return report


def _write_report(out: Path, records: dict, config: AblationConfig, incomplete: int, lost: dict) -> AblationReport:
    report = AblationReport(summarize(records, config, lost), config.model_dump(), incomplete, str(out))
    report.files = {
        "markdown": str(out / "table.md"),
        "json": str(out / "table.json"),
        "results": str(out / "results.jsonl"),
        "lost": str(out / "lost.jsonl"),
    }
    (out / "table.md").write_text(report.markdown(), encoding="utf-8")
    (out / "table.json").write_text(json.dumps(report.to_dict(), indent=2) + "\n", encoding="utf-8")
    return report
