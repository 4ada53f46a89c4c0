"""The recorder every LLM call goes through: a log, a cache, a budget.

:class:`RecordingClient` wraps any :class:`~lamarl.llm.client.LLMClient`: it appends every request and reply
(or error) to a JSONL log, keeps a content-addressed cache of replies (so ``mode="replay"`` reruns a past
generation offline and identically; a miss is an error), and enforces a budget on requests and tokens.
:func:`open_client` builds the usual stack for a run directory.

A cache key is the SHA-256 of the canonical JSON of what determines a reply: model, messages, sampling
options, ``sample`` (which tells repeated samples of one prompt apart) and the server's identity: its
address and what its ``/models`` reports about the model, recorded in ``<cache>/servers.json`` so that a
replay, which has no server, uses the identity of the run it replays. A local server answers to any
alias, so another model under the same alias is another key. The API key is not part of it.

Before a request goes out, the recorder checks that it fits the model's context (``max_context``, else
what the server reports): the completion budget is shrunk to what is left, and a prompt that leaves less
than :data:`MIN_COMPLETION` tokens is refused with :class:`LLMContextError` instead of being sent.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

from lamarl.llm.client import (
    Abandoned,
    AnswerDirClient,
    BudgetExceeded,
    ChatReply,
    ChatRequest,
    LLMClient,
    LLMContextError,
    LLMError,
    LLMRequestError,
    OpenAICompatibleClient,
    ReplayMiss,
    RetryPolicy,
    canonical_json,
    prompt_hash,
    sha256_text,
)
from lamarl.runs import append_jsonl

#: the smallest completion budget a request is sent with when the context is nearly full
MIN_COMPLETION = 256


@dataclass
class Usage:
    """Requests and tokens, as the run reports them (``generate --json``, the ablation table)."""

    requests: int = 0
    cached_requests: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    abandoned_requests: int = 0  # attempts that gave no reply (timeouts, dropped streams, 5xx)
    abandoned_tokens: int = 0  # what the server streamed for them before they were given up
    abandoned_seconds: float = 0.0

    def add(self, reply: ChatReply, *, count_cached_tokens: bool = True) -> None:
        """Count one reply; a cached reply's tokens count only with ``count_cached_tokens`` (a budget
        counts what the server spent, a transcript what the conversation holds)."""
        self.cached_requests += int(reply.cached)
        if count_cached_tokens or not reply.cached:
            self.prompt_tokens += reply.prompt_tokens
            self.completion_tokens += reply.completion_tokens
        if not reply.cached:
            self.add_abandoned(Abandoned(reply.abandoned_requests, reply.abandoned_tokens, reply.abandoned_s))

    def add_abandoned(self, abandoned: Abandoned | None) -> None:
        if abandoned is not None:
            self.abandoned_requests += abandoned.requests
            self.abandoned_tokens += abandoned.tokens
            self.abandoned_seconds += abandoned.seconds

    def as_dict(self) -> dict:
        return {
            "requests": self.requests,
            "cached_requests": self.cached_requests,
            "prompt_tokens": self.prompt_tokens,
            "completion_tokens": self.completion_tokens,
            "abandoned_requests": self.abandoned_requests,
            "abandoned_tokens": self.abandoned_tokens,
            "abandoned_seconds": round(self.abandoned_seconds, 3),
        }


@dataclass
class Budget:
    """Caps on live (not cached) requests and on their tokens; ``None`` means no cap. Thread-safe."""

    max_requests: int | None = None
    max_tokens: int | None = None
    spent: Usage = field(default_factory=Usage)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def acquire(self) -> None:
        with self._lock:
            if self.max_requests is not None and self.spent.requests >= self.max_requests:
                raise BudgetExceeded(f"request budget spent ({self.max_requests} requests)")
            tokens = self.spent.prompt_tokens + self.spent.completion_tokens + self.spent.abandoned_tokens
            if self.max_tokens is not None and tokens >= self.max_tokens:
                raise BudgetExceeded(f"token budget spent ({tokens} of {self.max_tokens} tokens)")
            self.spent.requests += 1

    def charge(self, reply: ChatReply) -> None:
        with self._lock:
            self.spent.add(reply, count_cached_tokens=False)

    def charge_abandoned(self, abandoned: Abandoned | None) -> None:
        with self._lock:
            self.spent.add_abandoned(abandoned)

    def usage(self) -> dict:
        with self._lock:
            return self.spent.as_dict()


CacheMode = Literal["cache", "refresh", "replay"]


class ReplyCache:
    """Content-addressed store: ``<dir>/<key[:2]>/<key>.json`` holding the request and the reply."""

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def _path(self, key: str) -> Path:
        return self.directory / key[:2] / f"{key}.json"

    def get(self, key: str) -> ChatReply | None:
        path = self._path(key)
        if not path.is_file():
            return None
        entry = json.loads(path.read_text(encoding="utf-8"))
        return ChatReply.from_dict(entry["reply"])

    def put(self, key: str, request: ChatRequest, reply: ChatReply) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        entry = {"key": key, "request": _request_record(request), "reply": reply.to_dict()}
        tmp = path.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
        tmp.write_text(canonical_json(entry), encoding="utf-8")
        os.replace(tmp, path)


def _request_record(request: ChatRequest) -> dict:
    return {
        "model": request.model,
        "messages": [dict(m) for m in request.messages],
        "options": request.options(),
        "sample": request.sample,
        "attempt": request.attempt,
    }


class RecordingClient:
    """Log, cache, replay and budget around a client (``inner`` may be ``None`` in replay mode).

    ``mode``: ``"cache"`` answers from the cache when it can and records what it fetches; ``"refresh"``
    always asks the server and records; ``"replay"`` answers only from the cache (a miss is
    :class:`ReplayMiss`). Every call, hit, miss and error is appended to ``log_path`` as one JSON line.
    """

    def __init__(
        self,
        inner: LLMClient | None,
        *,
        log_path: str | Path,
        cache_dir: str | Path | None = None,
        mode: CacheMode = "cache",
        budget: Budget | None = None,
        model: str | None = None,
        max_context: int | None = None,
    ) -> None:
        if mode == "replay" and cache_dir is None:
            raise LLMRequestError("replay needs a cache directory")
        if mode != "replay" and inner is None:
            raise LLMRequestError(f"mode {mode!r} needs a client")
        self.inner = inner
        self.model = model or (inner.model if inner is not None else "replay")
        self.mode = mode
        self.cache = ReplyCache(cache_dir) if cache_dir is not None else None
        self.budget = budget or Budget()
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self.base_url = getattr(inner, "base_url", None)
        self._flag_context = max_context
        # (identity, context) pairs a request may have been recorded under: when live, this server's
        # only; when replaying, every identity recorded for the model (newest first), then none (a
        # recording made before identities were kept)
        self._candidates = self._identities()
        self.server = self._candidates[0][0]
        self.base_url = self.base_url or self.server.get("base_url")
        self.max_context = self._candidates[0][1]

    def _identities(self) -> list[tuple[dict, int | None]]:
        servers = self.cache.directory / "servers.json" if self.cache is not None else None
        recorded: dict = json.loads(servers.read_text(encoding="utf-8")) if servers and servers.is_file() else {}
        known = recorded.get(self.model, [])
        known = [known] if isinstance(known, dict) else list(known)  # one identity per alias before 0.3
        context = lambda identity: self._flag_context or identity.get("max_context") or identity.get("context")
        if self.mode == "replay":
            return [(i, context(i)) for i in reversed(known)] + [({}, self._flag_context)]
        if not hasattr(self.inner, "describe_server"):
            return [({}, self._flag_context)]
        identity = self.inner.describe_server()
        identity["max_context"] = self._flag_context or identity.get("context")  # what requests are fitted to
        if servers is not None and identity not in known:  # kept beside the others: a shared cache serves all
            servers.parent.mkdir(parents=True, exist_ok=True)
            tmp = servers.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps({**recorded, self.model: [*known, identity]}, indent=2) + "\n", encoding="utf-8")
            os.replace(tmp, servers)
        return [(identity, identity["max_context"])]

    def _log(self, event: str, request: ChatRequest, key: str, **extra) -> None:
        record = {
            "event": event,
            "tag": request.tag,
            "key": key,
            "prompt_hash": prompt_hash(request.messages),
            "model": request.model,
            "base_url": self.base_url,
            "options": request.options(),
            "sample": request.sample,
            "attempt": request.attempt,
            "messages": [dict(m) for m in request.messages],
            **extra,
        }
        append_jsonl(self.log_path, record)

    def fit(self, request: ChatRequest, context: int | None = ...) -> ChatRequest:
        """The request with its completion budget shrunk to the context left, or :class:`LLMContextError`
        when the prompt leaves less than :data:`MIN_COMPLETION` tokens (nothing is sent)."""
        context = self.max_context if context is ... else context
        if not context:
            return request
        prompt = estimate_tokens(request.messages)
        room = context - prompt
        if room < (MIN_COMPLETION if request.max_tokens is None else min(MIN_COMPLETION, request.max_tokens)):
            raise LLMContextError(
                f"the request was not sent: its prompt is about {prompt:,} tokens, which leaves {max(room, 0):,} "
                f"of the model's {context:,}-token context for the reply (at least {MIN_COMPLETION} needed; "
                "--max-context sets the context)"
            )
        if request.max_tokens is None or request.max_tokens > room:
            return replace(request, max_tokens=room)
        return request

    def complete(self, request: ChatRequest) -> ChatReply:
        if self.cache is not None and self.mode != "refresh":
            first_miss = None
            for identity, context in self._candidates:
                try:
                    fitted = replace(self.fit(request, context), server=_server_key(identity))
                except LLMContextError:
                    if self.mode == "replay" and identity is not self._candidates[-1][0]:
                        continue  # that recording could not have sent it either; try the next
                    raise
                key = fitted.key()
                first_miss = first_miss or (fitted, key)
                hit = self.cache.get(key)
                if hit is not None:
                    hit.cached, hit.key = True, key
                    self.budget.charge(hit)
                    self._log("cache_hit", fitted, key, reply=hit.text, usage=_usage(hit))
                    return hit
            if self.mode == "replay":
                fitted, key = first_miss
                self._log("replay_miss", fitted, key)
                raise ReplayMiss(
                    f"no recorded reply for the {request.tag or 'LLM'} request {key[:12]} "
                    f"(model {request.model!r}) in {self.cache.directory}"
                )
        identity, context = self._candidates[0]
        request = replace(self.fit(request, context), server=_server_key(identity))
        key = request.key()
        t0 = time.perf_counter()
        try:
            self.budget.acquire()
            reply = self.inner.complete(request)
        except LLMError as exc:
            self.budget.charge_abandoned(exc.abandoned)
            abandoned = asdict(exc.abandoned) if exc.abandoned is not None else None
            self._log(
                "error",
                request,
                key,
                error=f"{type(exc).__name__}: {exc}",
                abandoned=abandoned,
                latency_s=round(time.perf_counter() - t0, 4),
            )
            raise
        reply.key = key
        self.budget.charge(reply)
        if self.cache is not None:
            self.cache.put(key, request, reply)
        self._log(
            "reply",
            request,
            key,
            reply=reply.text,
            usage=_usage(reply),
            latency_s=round(reply.latency_s, 4),
            attempts=reply.attempts,
            abandoned={
                "requests": reply.abandoned_requests,
                "tokens": reply.abandoned_tokens,
                "seconds": reply.abandoned_s,
            },
            finish_reason=reply.finish_reason,
            reply_model=reply.model,
            system_fingerprint=reply.system_fingerprint,
        )
        return reply


def estimate_tokens(messages) -> int:
    """A deliberately high estimate of a prompt's tokens (3 characters per token, code-heavy text, plus
    the chat template's few tokens per message): no tokenizer is needed, and an over-estimate only
    shrinks the completion budget."""
    return sum(math.ceil(len(m["content"]) / 3) + 8 for m in messages)


def _server_key(server: dict) -> str:
    """What of the identity is part of the cache key: the address and what the server reports (not the
    context, which only shapes the request through its budget)."""
    if not server:
        return ""
    return sha256_text(canonical_json({"base_url": server.get("base_url"), "reported": server.get("reported")}))


def _usage(reply: ChatReply) -> dict:
    return {"prompt_tokens": reply.prompt_tokens, "completion_tokens": reply.completion_tokens}


def open_client(
    model: str,
    run_dir: str | Path,
    *,
    base_url: str | None = None,
    api_key: str | None = None,
    timeout_s: float = 45.0,
    replay: bool = False,
    cache_dir: str | Path | None = None,
    max_requests: int | None = None,
    max_tokens: int | None = None,
    max_context: int | None = None,
    retries: int = 1,
    stream: bool = True,
    answer_dir: str | Path | None = None,
) -> RecordingClient:
    """The client the commands use: an OpenAI-compatible server (none when replaying) behind the
    recorder, logging to ``<run_dir>/llm/requests.jsonl`` (a replay to ``<run_dir>/llm/replays/<time>/``,
    so the recorded run's log stays as it was) and caching under ``cache_dir`` (default
    ``<run_dir>/llm/cache``). ``retries``: further attempts after a failed one (see the client)."""
    if answer_dir is not None:
        if base_url is not None:
            raise LLMRequestError(
                "give either --base-url (a server) or --answer-dir (replies written to files), not both"
            )
        model = model or "manual"
    if not model:
        raise LLMRequestError("no model given (--model or $LAMARL_LLM_MODEL)")
    run_dir = Path(run_dir)
    cache = Path(cache_dir) if cache_dir is not None else run_dir / "llm" / "cache"
    if replay and not cache.is_dir():
        raise ReplayMiss(f"replay needs recorded replies, and {cache} does not exist (pass --cache-dir)")
    inner = (
        None
        if replay
        else AnswerDirClient(answer_dir, model)
        if answer_dir is not None
        else OpenAICompatibleClient(
            model,
            base_url=base_url,
            api_key=api_key,
            timeout_s=timeout_s,
            retry=RetryPolicy(max_attempts=1 + retries),
            stream=stream,
        )
    )
    log_dir = run_dir / "llm"
    if replay:
        log_dir = log_dir / "replays" / time.strftime("%Y%m%d-%H%M%S")
        while log_dir.exists():
            log_dir = log_dir.with_name(log_dir.name + "+")
    return RecordingClient(
        inner,
        log_path=log_dir / "requests.jsonl",
        cache_dir=cache,
        mode="replay" if replay else "cache",
        budget=Budget(max_requests=max_requests, max_tokens=max_tokens),
        model=model,
        max_context=max_context,
    )
