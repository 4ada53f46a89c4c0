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
round is logged. A repair carries the task, the latest code and its problems, not the whole history, so
the conversation does not outgrow the model's context. Every request has a completion budget (the stage's
default, or ``max_tokens``); a reply cut at it is reported as cut and the repair asks for a shorter one.
The whole generation has a wall-clock budget (``max_seconds``); each request gets what is left of it. ``review="human"`` shows the functions and the LLM's review and asks to accept, reject,
edit or send back for repair.

``protocol="official"`` reproduces the authors' two calls (docs/authors_code.md#llm-pipeline) and their reply format, with
their defects fixed where they are not protocol: JSON is read with ``json.loads``, a reply without the
required blocks is asked again at most ``max_repairs`` times (the authors retried 5 times, then forever),
there is no shared state between runs. As in their code, the review verdict is recorded but not acted on,
and invalid code is not sent back.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, model_validator

from lamarl.errors import ConfigError, LamarlError
from lamarl.functions.api import ENTRY_POINTS, Mode, api_names
from lamarl.llm import prompts
from lamarl.llm.client import ChatReply, ChatRequest, LLMClient, LLMError, LLMTimeout, Message, prompt_hash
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
#: completion budget (tokens) of each stage's requests, unless ``max_tokens`` overrides them all: room for
#: the requested answer with its reasoning, not for a model that writes until the context is full
STAGE_MAX_TOKENS = {
    "analysis": 1536,
    "generation": 3072,
    "review": 1024,
    "official.generation": 4096,
    "official.review": 1024,
}
#: how much of an unusable previous reply a repair round carries back to the model
REPLY_ECHO_CHARS = 3000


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
    temperature: float | None = Field(
        1.0, ge=0, description="sent with every request (the authors': 1); None: not sent"
    )
    seed: int = Field(0, ge=0, description="sampling seed sent to the server: seed + sample")
    max_tokens: int | None = Field(None, ge=1, description="completion budget of every request; None: per stage")
    max_seconds: float = Field(1200.0, gt=0, description="wall-clock budget of the whole generation (s)")

    def budget(self, tag: str) -> int:
        """The completion budget of a request of stage ``tag`` ("generation.1", "official.review")."""
        stage = tag if tag.startswith("official.") else tag.split(".")[0]
        return self.max_tokens or STAGE_MAX_TOKENS[stage]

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
    rounds: int = 0  # generation rounds answered (the first and its repairs)
    stage: str | None = None  # the last stage asked (where a failure happened)
    error: str | None = None  # a server, budget or replay error that stopped the run
    prompt_hash: str | None = None
    prompt_parts: dict = field(default_factory=dict)
    usage: dict = field(default_factory=dict)
    transcript: str | None = None

    @property
    def status(self) -> str:
        return "ok" if self.ok else ("aborted" if self.error else "failed")

    def to_dict(self) -> dict:
        return {"status": self.status, **asdict(self)}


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
        progress: Callable[[dict], None] | None = None,
    ) -> None:
        self.client = client
        self.progress = progress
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
        self._start = time.monotonic()
        self._stage: str | None = None

    # ------------------------------------------------------------------ plumbing
    def _event(self, event: str, **data) -> None:
        if self._transcript is None:
            return
        append_jsonl(self._transcript, {"event": event, **data})

    def _emit(self, event: str, tag: str, **data) -> None:
        if self.progress is not None:
            self.progress({"event": event, "stage": tag, "elapsed": time.monotonic() - self._start, **data})

    def _ask(self, messages: list[Message], tag: str, attempt: int = 0) -> ChatReply:
        """One request within the time left; an LLM error leaves here naming its stage."""
        o = self.options
        self._stage = tag
        left = o.max_seconds - (time.monotonic() - self._start)
        if left <= 0:
            raise LLMTimeout(
                f"at {stage_name(tag)}: the generation's {o.max_seconds:g} s budget (--max-seconds) is spent"
            )
        request = ChatRequest(
            model=self.client.model,
            messages=tuple(dict(m) for m in messages),
            temperature=o.temperature,
            max_tokens=o.budget(tag),
            seed=o.seed + o.sample,
            sample=o.sample,
            attempt=attempt,
            tag=tag,
            timeout_s=left,
            progress=lambda tokens, seconds: self._emit("tokens", tag, tokens=tokens, seconds=seconds),
        )
        self._emit("request", tag)
        try:
            reply = self.client.complete(request)
        except LLMError as exc:
            self._usage.add_abandoned(exc.abandoned)
            exc.args = (f"at {stage_name(tag)}: {exc}",)
            raise
        self._usage.requests += 1
        self._usage.add(reply)
        self._emit("reply", tag, tokens=reply.completion_tokens, seconds=reply.latency_s, cached=reply.cached)
        self._event(
            "reply",
            tag=tag,
            key=reply.key or request.key(),
            cached=reply.cached,
            finish_reason=reply.finish_reason,
            latency_s=round(reply.latency_s, 3),
            text=reply.text,
        )
        return reply

    def _cut(self, reply: ChatReply, tag: str) -> str | None:
        """The problem of a reply that stopped at its budget (None when it ended by itself)."""
        if reply.finish_reason != "length":
            return None
        return f"the reply stopped at the {self.options.budget(tag):,}-token budget before it was complete"

    def _ask_parsed(self, messages: list[Message], tag: str, parse: Callable[[str], object]):
        """Ask, parse; on a format error ask again with the error (the request carries the prompt, the
        unusable reply and the problem, not earlier attempts), at most ``max_repairs`` times. On success
        ``messages`` is extended with the accepted reply."""
        problem = ""
        tail: list[Message] = []
        for attempt in range(self.options.max_repairs + 1):
            name = f"{tag}.{attempt}"
            reply = self._ask(messages + tail, name, attempt=attempt)  # a repeated repair is a new sample
            cut = self._cut(reply, name)
            try:
                if cut:
                    raise ReplyFormatError(cut)
                value = parse(reply.text)
            except ReplyFormatError as exc:
                problem = str(exc)
                self._event("format_error", tag=tag, attempt=attempt, problem=problem)
                if cut:
                    repair = prompts.length_repair_request(self.options.budget(name))
                    self._parts[prompts.REPAIR_LENGTH.name] = str(prompts.REPAIR_LENGTH.version)
                else:
                    repair = prompts.format_repair_request(problem)
                    self._parts[prompts.REPAIR_FORMAT.name] = str(prompts.REPAIR_FORMAT.version)
                tail = [{"role": "assistant", "content": _echo(reply.text)}, repair]
                continue
            messages.append({"role": "assistant", "content": reply.text})
            return value
        raise _Failed(f"the {tag} reply was unusable after {self.options.max_repairs} repairs: {problem}")

    def _sources(self, text: str) -> tuple[str, str, str]:
        """The code of a reply (one python block or several) and its policy and reward sources (split by
        function, shared helpers in both)."""
        source = drop_stubs(extract_python(text, self.entry_points), api_names(self.mode))
        parts = split_functions(source, self.entry_points)
        return source, parts["robot_policy"], parts["compute_reward"]

    # ------------------------------------------------------------------ entry point
    def run(self, out_dir: str | Path, *, transcript: str | Path | None = None) -> GenerationResult:
        """Generate into ``out_dir``: the bundle (policy.py, reward.py, bundle.json) when accepted, and
        ``llm/rounds.jsonl`` (this run's transcript; ``transcript`` puts it elsewhere, e.g. a replay's own
        folder) in any case. An LLM error is raised with the stage and the transcript in its message and
        the partial result (usage included) as its ``result``."""
        body = self._official if self.options.protocol == "official" else self._stages
        return self._start_run(out_dir, transcript, body)

    def _start_run(self, out_dir, transcript, body: Callable[[GenerationResult], None], event: str = "start"):
        out = Path(out_dir)
        (out / "llm").mkdir(parents=True, exist_ok=True)
        self._transcript = Path(transcript) if transcript is not None else out / "llm" / "rounds.jsonl"
        self._transcript.parent.mkdir(parents=True, exist_ok=True)
        self._start = time.monotonic()
        o = self.options
        result = GenerationResult(ok=False, task=self.task.name, mode=self.mode, options=o.model_dump())
        result.transcript = str(self._transcript)
        self._event(event, task=self.task.name, task_version=self.task.version, mode=self.mode, options=o.model_dump())
        try:
            body(result)
        except _Failed as exc:
            result.failure = str(exc)
        except LamarlError as exc:  # the server, the budget or the replay cache: a clear error for the caller
            result.stage, result.error = self._stage, f"{type(exc).__name__}: {exc}"
            result.usage = self._usage.as_dict()
            self._event("aborted", error=result.error, stage=self._stage, rounds=result.rounds, usage=result.usage)
            exc.args = (f"{exc} (transcript: {self._transcript})",)
            exc.result = result
            raise
        result.stage = self._stage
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
        self._generation_rounds(conversation, plan, result)

    def _generation_rounds(self, conversation: list[Message], plan: FunctionPlan | None, result) -> None:
        """Ask for the functions, check them, review them; repair rounds until accepted (``result`` filled)
        or ``max_repairs`` spent (:class:`_Failed`). ``plan`` None: the reply lists skills and sub-goals."""
        o = self.options
        tail: list[Message] = []  # a repair round: the latest reply and its problems
        for round_index in range(o.max_repairs + 1):
            tag = f"generation.{round_index}"
            reply = self._ask(conversation + tail, tag, attempt=round_index)  # a repeated repair is a new sample
            result.rounds = round_index + 1
            policy = reward = source = None
            problems: list[Problem] = []
            cut = self._cut(reply, tag)
            try:
                if cut:
                    raise ReplyFormatError(cut)
                source, policy, reward = self._sources(reply.text)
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
            echo = f"```python\n{source}```" if source is not None else _echo(reply.text)
            if cut:
                repair = prompts.length_repair_request(o.budget(tag))
                self._parts[prompts.REPAIR_LENGTH.name] = str(prompts.REPAIR_LENGTH.version)
            else:
                repair = prompts.repair_request([str(p) for p in problems])
                self._parts[prompts.REPAIR.name] = str(prompts.REPAIR.version)
            tail = [{"role": "assistant", "content": echo}, repair]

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

    # ------------------------------------------------------------------ reflection
    def revise(
        self,
        out_dir: str | Path,
        previous: tuple[str | None, str],
        plan: FunctionPlan,
        feedback: str,
        *,
        transcript: str | Path | None = None,
    ) -> GenerationResult:
        """Revised functions from training results (reflection): one self-contained request holding the
        structured prompt, the ``previous`` (policy, reward) sources with their ``plan``, and ``feedback``,
        then the checks, repairs and review of a generation. Written to ``out_dir`` as :meth:`run` does."""
        return self._start_run(
            out_dir, transcript, lambda result: self._revise(result, previous, plan, feedback), event="revise"
        )

    def _revise(self, result: GenerationResult, previous, plan: FunctionPlan, feedback: str) -> None:
        request = prompts.reflection_prompt(self.task, self.mode, previous, plan, feedback)
        self._parts.update(request.parts)
        self._prompt_hash = prompt_hash(request.messages)
        self._generation_rounds(list(request.messages), None, result)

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
            reply = self._ask(messages, tag, attempt=attempt)
            if on_attempt is not None:
                on_attempt(attempt)
            try:
                if self._cut(reply, tag):
                    raise ReplyFormatError(self._cut(reply, tag))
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
            "sampling": {"temperature": o.temperature, "seed": o.seed + o.sample},
            "max_tokens": {stage: o.budget(stage) for stage in STAGE_MAX_TOKENS},
            "max_seconds": o.max_seconds,
            "server": getattr(self.client, "server", None) or None,
            "max_context": getattr(self.client, "max_context", None),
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


def stage_name(tag: str) -> str:
    """A request tag as a person reads it: ``generation.1`` -> ``generation round 2``, ``analysis.0`` ->
    ``analysis``, ``review.1`` -> ``review, retry 1``."""
    stage, _, index = tag.rpartition(".")
    if not stage or not index.isdigit():
        return tag
    n = int(index)
    if stage == "generation":
        return f"generation round {n + 1}"
    return stage if n == 0 else f"{stage}, retry {n}"


def _echo(text: str) -> str:
    """An unusable reply as a repair round carries it back: its beginning, so the request stays small."""
    if len(text) <= REPLY_ECHO_CHARS:
        return text
    return text[:REPLY_ECHO_CHARS] + f"\n[... {len(text) - REPLY_ECHO_CHARS:,} more characters not repeated]"


def generate(
    client: LLMClient,
    task: TaskDefinition,
    out_dir: str | Path,
    options: GenerationOptions = GenerationOptions(),
    *,
    checker: Checker | None = None,
    human: HumanReviewer | None = None,
    progress: Callable[[dict], None] | None = None,
) -> GenerationResult:
    """Run one generation (see :class:`FunctionGenerator`)."""
    return FunctionGenerator(client, task, options, checker=checker, human=human, progress=progress).run(out_dir)
