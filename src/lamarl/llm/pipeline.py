"""LLM-aided function generation (the paper's Fig. 2a): instruction -> constraint analysis -> functions ->
review, with a bounded repair loop, ending in a function bundle with full provenance.

``protocol="stages"`` (default):

1. the structured prompt (environment, task, basic APIs, CoT questions) asks for the constraint analysis,
   answered as JSON and validated with :class:`ConstraintAnalysis`;
2. the same conversation asks for ``robot_policy`` and ``compute_reward``;
3. the code is checked: reply format, static validation and a sandboxed run on sampled states
   (:class:`SandboxChecker`);
4. a fresh conversation reviews it (JSON :class:`ReviewVerdict`), and the verdict is acted on.

Every problem of 3 and 4 goes back to the model as a repair round, at most ``max_repairs`` times; each
round is logged. ``review="human"`` shows the functions and the LLM's review and asks to accept, reject,
edit or send back for repair.

``protocol="official"`` reproduces the authors' two calls (docs/authors_code.md#llm-pipeline) and their reply format, with
their defects fixed where they are not protocol: JSON is read with ``json.loads``, a reply without the
required blocks is asked again at most ``max_repairs`` times (the authors retried 5 times, then forever),
there is no shared state between runs. As in their code, the review verdict is recorded but not acted on,
and invalid code is not sent back.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, model_validator

from lamarl.errors import ConfigError, LamarlError
from lamarl.functions.api import ENTRY_POINTS, Mode, api_names
from lamarl.llm import prompts
from lamarl.llm.client import ChatReply, ChatRequest, LLMClient, Message, prompt_hash
from lamarl.llm.parse import ReplyFormatError, drop_stubs, extract_python, split_functions
from lamarl.llm.recording import Usage
from lamarl.llm.replies import (
    ConstraintAnalysis,
    FunctionPlan,
    ReviewVerdict,
    parse_analysis,
    parse_official_plan,
    parse_official_review,
    parse_plan,
    parse_review,
)
from lamarl.llm.tasks import TaskDefinition
from lamarl.runs import append_jsonl

MAX_HUMAN_EDITS = 5


class GenerationFailed(LamarlError):
    """No acceptable functions after the allowed repair rounds (the run directory keeps the transcript)."""


# ---------------------------------------------------------------------------------------------- checking
@dataclass(frozen=True)
class Problem:
    """One thing wrong with a candidate, phrased for the model (a repair prompt line)."""

    stage: Literal["format", "static", "runtime", "review", "human"]
    message: str
    file: str | None = None
    line: int | None = None

    def __str__(self) -> str:
        where = self.file or ""
        if self.line is not None:
            where += f" line {self.line}"
        return f"{where}: {self.message}" if where else self.message


class Checker(Protocol):
    """Static validation plus a run on sampled states; returns the problems found (empty: valid)."""

    def check(self, policy_source: str, reward_source: str, mode: Mode) -> list[Problem]: ...


class SandboxChecker:
    """The safe loader's checks (:mod:`lamarl.functions.safety`): static validation, then a sandboxed run
    on sampled states (``n_states`` from ``seed``, sampled once, so a replayed generation sees the same
    problems; or the given ``snapshots``)."""

    def __init__(self, n_states: int = 4, seed: int = 0, limits=None, config=None, snapshots=None) -> None:
        self.n_states, self.seed, self.limits, self.config = n_states, seed, limits, config
        self._snapshots = snapshots
        self._lock = threading.Lock()

    def snapshots(self):
        with self._lock:
            if self._snapshots is None:
                from lamarl.functions.bundle import sample_snapshots

                self._snapshots = sample_snapshots(self.n_states, self.seed, self.config)
            return self._snapshots

    def check(self, policy_source: str, reward_source: str, mode: Mode) -> list[Problem]:
        """The safe loader's verdict (it takes AST_LOCK itself, only while parsing)."""
        from lamarl.functions import safety

        problems: list[Problem] = []
        for source, filename, kind in ((policy_source, "policy.py", "policy"), (reward_source, "reward.py", "reward")):
            try:
                safety.validate_source(source, filename, mode, kind)
            except safety.FunctionError as exc:
                problems.append(_problem("static", exc, filename))
        if problems:
            return problems
        kwargs = {} if self.limits is None else {"limits": self.limits}
        report = safety.check_functions(policy_source, reward_source, mode, self.snapshots(), **kwargs)
        return [_problem("runtime", e, None) for e in report.errors]


def _problem(stage, exc, filename) -> Problem:
    reason = getattr(exc, "reason", None) or str(exc)
    return Problem(
        stage,
        f"{type(exc).__name__}: {reason}",
        getattr(exc, "filename", None) or filename,
        getattr(exc, "line", None),
    )


# ---------------------------------------------------------------------------------------------- human review
@dataclass
class HumanDecision:
    action: Literal["accept", "reject", "edit", "repair"]
    policy_source: str | None = None
    reward_source: str | None = None
    comment: str = ""


class HumanReviewer(Protocol):
    def __call__(
        self, policy_source: str, reward_source: str, verdict: ReviewVerdict | None, problems: list[Problem]
    ) -> HumanDecision: ...


# ---------------------------------------------------------------------------------------------- options / result
class GenerationOptions(BaseModel):
    """How one generation runs."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    protocol: Literal["stages", "official"] = Field(
        "stages", description="four stages + repairs | the authors' two calls"
    )
    no_cot: bool = Field(False, description="ablation: drop the chain-of-thought questions")
    no_api: bool = Field(False, description="ablation: drop the basic-API section")
    review: Literal["llm", "human"] = "llm"
    max_repairs: int = Field(2, ge=0, le=10, description="repair rounds K (official: re-asks per call)")
    mode: Mode | None = Field(None, description="robot | batched; None: the task's API mode")
    sample: int = Field(0, ge=0, description="sample index: another value asks for a fresh sample")
    temperature: float | None = None
    max_tokens: int | None = None

    @model_validator(mode="after")
    def _human_review_needs_stages(self) -> GenerationOptions:
        if self.protocol == "official" and self.review == "human":
            raise ConfigError(
                "the official protocol reviews with the LLM only; use --protocol stages for --review human"
            )
        return self


@dataclass
class GenerationResult:
    ok: bool
    task: str
    mode: str
    options: dict
    bundle_dir: str | None = None
    failure: str | None = None
    policy_source: str | None = None
    reward_source: str | None = None
    basic_skills: list[str] = field(default_factory=list)
    key_sub_goals: list[str] = field(default_factory=list)
    review: dict | None = None
    rounds: int = 0
    prompt_hash: str | None = None
    prompt_parts: dict = field(default_factory=dict)
    usage: dict = field(default_factory=dict)
    transcript: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)


class _Failed(Exception):
    """Internal: ends a run with a failure reason."""


# ---------------------------------------------------------------------------------------------- the pipeline
class FunctionGenerator:
    """One generation run; per-run state only (safe to run many concurrently with a shared client)."""

    def __init__(
        self,
        client: LLMClient,
        task: TaskDefinition,
        options: GenerationOptions = GenerationOptions(),
        *,
        checker: Checker | None = None,
        human: HumanReviewer | None = None,
    ) -> None:
        self.client = client
        self.task = task
        self.options = options
        self.mode: Mode = options.mode or task.api_mode  # type: ignore[assignment]
        self.checker = checker or SandboxChecker()
        if options.review == "human" and human is None:
            raise ConfigError("review 'human' needs a reviewer (the command line passes its terminal reviewer)")
        self.human = human if options.review == "human" else None
        self.entry_points = tuple(ENTRY_POINTS[self.mode])
        self._usage = Usage()
        self._parts: dict[str, str] = {}
        self._transcript: Path | None = None
        self._prompt_hash: str | None = None

    # ------------------------------------------------------------------ plumbing
    def _event(self, event: str, **data) -> None:
        if self._transcript is None:
            return
        append_jsonl(self._transcript, {"event": event, **data})

    def _ask(self, messages: list[Message], tag: str, attempt: int = 0) -> ChatReply:
        o = self.options
        request = ChatRequest(
            model=self.client.model,
            messages=tuple(dict(m) for m in messages),
            temperature=o.temperature,
            max_tokens=o.max_tokens,
            sample=o.sample,
            attempt=attempt,
            tag=tag,
        )
        reply = self.client.complete(request)
        self._usage.requests += 1
        self._usage.add(reply)
        self._event("reply", tag=tag, key=request.key(), cached=reply.cached, text=reply.text)
        return reply

    def _ask_parsed(self, messages: list[Message], tag: str, parse: Callable[[str], object]):
        """Ask, parse; on a format error continue the conversation with the error, at most
        ``max_repairs`` times. ``messages`` is extended with the exchange."""
        problem = ""
        for attempt in range(self.options.max_repairs + 1):
            reply = self._ask(messages, f"{tag}.{attempt}")
            messages.append({"role": "assistant", "content": reply.text})
            try:
                return parse(reply.text)
            except ReplyFormatError as exc:
                problem = str(exc)
                self._event("format_error", tag=tag, attempt=attempt, problem=problem)
                messages.append(prompts.format_repair_request(problem))
                self._parts[prompts.REPAIR_FORMAT.name] = str(prompts.REPAIR_FORMAT.version)
        raise _Failed(f"the {tag} reply was unusable after {self.options.max_repairs} repairs: {problem}")

    def _sources(self, text: str) -> tuple[str, str, str]:
        """The code of a reply (one python block or several) and its policy and reward sources (split by
        function, shared helpers in both)."""
        source = drop_stubs(extract_python(text, self.entry_points), api_names(self.mode))
        parts = split_functions(source, self.entry_points)
        return source, parts["robot_policy"], parts["compute_reward"]

    # ------------------------------------------------------------------ entry point
    def run(self, out_dir: str | Path) -> GenerationResult:
        """Generate into ``out_dir``: the bundle (policy.py, reward.py, bundle.json) when accepted, and
        ``llm/rounds.jsonl`` (this run's transcript) in any case."""
        out = Path(out_dir)
        (out / "llm").mkdir(parents=True, exist_ok=True)
        self._transcript = out / "llm" / "rounds.jsonl"
        o = self.options
        result = GenerationResult(ok=False, task=self.task.name, mode=self.mode, options=o.model_dump())
        result.transcript = str(self._transcript)
        self._event(
            "start", task=self.task.name, task_version=self.task.version, mode=self.mode, options=o.model_dump()
        )
        try:
            if o.protocol == "official":
                self._official(result)
            else:
                self._stages(result)
        except _Failed as exc:
            result.failure = str(exc)
        except LamarlError as exc:  # the server, the budget or the replay cache: a clear error for the caller
            self._event(
                "aborted", error=f"{type(exc).__name__}: {exc}", rounds=result.rounds, usage=self._usage.as_dict()
            )
            raise
        result.usage = self._usage.as_dict()
        result.prompt_parts = dict(self._parts)
        result.prompt_hash = self._prompt_hash
        if result.failure is None:
            result.bundle_dir = str(self._write(out, result))
            result.ok = True
        self._event("result", ok=result.ok, failure=result.failure, rounds=result.rounds, usage=result.usage)
        return result

    # ------------------------------------------------------------------ stages protocol
    def _stages(self, result: GenerationResult) -> None:
        o = self.options
        opening = prompts.stages_opening(self.task, self.mode, no_cot=o.no_cot, no_api=o.no_api)
        self._parts.update(opening.parts)
        self._prompt_hash = prompt_hash(opening.messages)
        conversation = list(opening.messages)
        plan: FunctionPlan | None = None
        if not o.no_cot:
            analysis: ConstraintAnalysis = self._ask_parsed(conversation, "analysis", parse_analysis)
            plan = FunctionPlan(basic_skills=analysis.basic_skills, key_sub_goals=analysis.key_sub_goals)
            self._event("analysis", **analysis.model_dump())
            conversation.append(prompts.generation_request())
            self._parts[prompts.FORMAT_GENERATION.name] = str(prompts.FORMAT_GENERATION.version)
        for round_index in range(o.max_repairs + 1):
            result.rounds = round_index + 1
            reply = self._ask(conversation, f"generation.{round_index}")
            conversation.append({"role": "assistant", "content": reply.text})
            policy = reward = None
            problems: list[Problem] = []
            try:
                _, policy, reward = self._sources(reply.text)
                if plan is None:
                    plan = parse_plan(reply.text)
            except ReplyFormatError as exc:
                problems = [Problem("format", str(exc))]
            if not problems:
                problems = self.checker.check(policy, reward, self.mode)
            verdict = None
            if not problems:
                verdict, problems, accepted = self._review(plan, policy, reward, result)
                if accepted is not None:
                    policy, reward = accepted
                    result.policy_source, result.reward_source = policy, reward
                    result.basic_skills, result.key_sub_goals = plan.basic_skills, plan.key_sub_goals
                    self._event("round", round=round_index, problems=[], accepted=True)
                    return
            self._event(
                "round",
                round=round_index,
                policy=policy,
                reward=reward,
                problems=[asdict(p) for p in problems],
                review=verdict.model_dump() if verdict else None,
            )
            if round_index == o.max_repairs:
                summary = "; ".join(str(p) for p in problems[:5])
                raise _Failed(f"no acceptable functions after {o.max_repairs} repair rounds: {summary}")
            conversation.append(prompts.repair_request([str(p) for p in problems]))
            self._parts[prompts.REPAIR.name] = str(prompts.REPAIR.version)

    def _review(self, plan: FunctionPlan, policy: str, reward: str, result: GenerationResult):
        """LLM review, then (``review="human"``) the human's decision.

        Returns (verdict, problems, accepted sources or None)."""
        o = self.options
        review = prompts.review_prompt(
            plan.basic_skills, plan.key_sub_goals, policy, reward, self.mode, no_api=o.no_api
        )
        self._parts.update(review.parts)
        verdict: ReviewVerdict = self._ask_parsed(list(review.messages), "review", parse_review)
        self._event("review", **verdict.model_dump())
        result.review = {**verdict.model_dump(), "reviewer": "llm"}
        if self.human is None:
            if verdict.ok:
                return verdict, [], (policy, reward)
            return verdict, [Problem("review", f) for f in verdict.findings()], None
        problems: list[Problem] = []
        for _ in range(MAX_HUMAN_EDITS):
            decision = self.human(policy, reward, verdict, problems)
            self._event("human", action=decision.action, comment=decision.comment)
            if decision.action == "accept" and not problems:
                result.review = {**verdict.model_dump(), "reviewer": "human", "llm_verdict_ok": verdict.ok}
                return verdict, [], (policy, reward)
            if decision.action == "reject":
                raise _Failed("rejected by the human reviewer" + (f": {decision.comment}" if decision.comment else ""))
            if decision.action == "repair":
                found = [Problem("human", decision.comment)] if decision.comment else []
                return verdict, found + [Problem("review", f) for f in verdict.findings()], None
            if decision.action == "edit":
                policy = decision.policy_source or policy
                reward = decision.reward_source or reward
                problems = self.checker.check(policy, reward, self.mode)
                self._event("human_edit", policy=policy, reward=reward, problems=[asdict(p) for p in problems])
                if not problems:
                    result.review = {**verdict.model_dump(), "reviewer": "human (edited)", "llm_verdict_ok": verdict.ok}
                    return verdict, [], (policy, reward)
        raise _Failed(f"the human review ended after {MAX_HUMAN_EDITS} rounds without accepting valid functions")

    # ------------------------------------------------------------------ official protocol
    def _official(self, result: GenerationResult) -> None:
        o = self.options
        prompt = prompts.official_generation_prompt(self.task, self.mode, no_cot=o.no_cot, no_api=o.no_api)
        self._parts.update(prompt.parts)
        self._prompt_hash = prompt_hash(prompt.messages)
        code, policy, reward, plan = self._reask(
            prompt.messages,
            "official.generation",
            lambda text: (*self._sources(text), parse_official_plan(text)),
            "generation",
            on_attempt=lambda attempt: setattr(result, "rounds", attempt + 1),
        )
        result.policy_source, result.reward_source = policy, reward
        result.basic_skills, result.key_sub_goals = plan.basic_skills, plan.key_sub_goals
        problems = self.checker.check(policy, reward, self.mode)
        self._event("round", round=0, policy=policy, reward=reward, problems=[asdict(p) for p in problems])
        if problems:
            raise _Failed("the generated functions are invalid: " + "; ".join(str(p) for p in problems[:5]))
        review = prompts.official_review_prompt(plan.basic_skills, plan.key_sub_goals, code)
        self._parts.update(review.parts)
        verdict = self._reask(review.messages, "official.review", parse_official_review, "review")
        self._event("review", **verdict.model_dump())
        result.review = {**verdict.model_dump(), "reviewer": "llm (recorded, not acted on: official protocol)"}

    def _reask(self, messages, tag: str, parse: Callable[[str], object], what: str, on_attempt=None):
        """The official protocol's rule for an unusable reply: ask the same prompt again, with no feedback,
        at most ``max_repairs`` more times."""
        problem = None
        for attempt in range(self.options.max_repairs + 1):
            if on_attempt is not None:
                on_attempt(attempt)
            reply = self._ask(messages, tag, attempt=attempt)
            try:
                return parse(reply.text)
            except ReplyFormatError as exc:
                problem = str(exc)
                self._event("format_error", tag=tag, attempt=attempt, problem=problem)
        raise _Failed(f"the {what} reply was unusable in {self.options.max_repairs + 1} attempts: {problem}")

    # ------------------------------------------------------------------ output
    def _write(self, out: Path, result: GenerationResult) -> Path:
        from lamarl.functions.bundle import BundleMeta, write_bundle

        o = self.options
        review = result.review or {}
        provenance = {
            "author": "llm" if "edited" not in str(review.get("reviewer")) else "llm, edited by a human",
            "model": self.client.model,
            "base_url": getattr(self.client, "base_url", None),
            "prompt_hash": result.prompt_hash,
            "prompt_parts": result.prompt_parts,
            "review_verdict": {
                "policy_ok": review.get("policy_ok"),
                "reward_ok": review.get("reward_ok"),
                "reviewer": review.get("reviewer"),
                "findings": ReviewVerdict.model_validate(review).findings() if review else [],
            },
            "protocol": o.protocol,
            "ablation": {"no_cot": o.no_cot, "no_api": o.no_api},
            "task_version": self.task.version,
            "sample": o.sample,
            "rounds": result.rounds,
            "max_repairs": o.max_repairs,
            "usage": result.usage,
            "transcript": "llm/rounds.jsonl",
        }
        meta = BundleMeta(
            task=self.task.name,
            mode=self.mode,
            basic_skills=result.basic_skills,
            key_sub_goals=result.key_sub_goals,
            provenance=provenance,
        )
        return write_bundle(out, policy_source=result.policy_source, reward_source=result.reward_source, meta=meta)


def generate(
    client: LLMClient,
    task: TaskDefinition,
    out_dir: str | Path,
    options: GenerationOptions = GenerationOptions(),
    *,
    checker: Checker | None = None,
    human: HumanReviewer | None = None,
) -> GenerationResult:
    """Run one generation (see :class:`FunctionGenerator`)."""
    return FunctionGenerator(client, task, options, checker=checker, human=human).run(out_dir)
