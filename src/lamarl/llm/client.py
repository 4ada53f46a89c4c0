"""LLM clients: one small interface and two implementations (the recorder every call goes through is in
:mod:`lamarl.llm.recording`).

* :class:`OpenAICompatibleClient` talks to any OpenAI-compatible server (OpenAI, vLLM, Ollama, llama.cpp's
  server, LM Studio) through the ``openai`` SDK, with an explicit timeout and bounded retries with backoff
  on 429/5xx/timeouts/connection errors. The SDK's own retries are off so that every attempt is ours to
  count and the loop provably ends.
* :class:`ScriptedClient` replays scripted replies (strings, callables, exceptions): the fake for tests.
A cache key is the SHA-256 of the canonical JSON of what determines a reply: model, messages, sampling
options and ``sample`` (which tells repeated samples of one prompt apart). The server address and the API
key are not part of it: a model name identifies the model, and replay needs no server.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import LamarlError

DEFAULT_BASE_URL = "https://api.openai.com/v1"


# ---------------------------------------------------------------------------------------------- errors
class LLMError(LamarlError):
    """Base class of the errors of talking to an LLM server."""


class LLMUnreachable(LLMError):
    """The server cannot be reached (connection refused, DNS, TLS) after the allowed retries."""


class LLMAuthError(LLMError):
    """The server rejected the API key (401/403), or no key is set where one is needed."""


class LLMRequestError(LLMError):
    """The server refused the request itself (400/404/422): wrong model name, unsupported option, ..."""


class LLMTimeout(LLMError):
    """No reply within the timeout, after the allowed retries."""


class LLMServerError(LLMError):
    """The server kept answering 429 or 5xx, or sent an unusable reply, after the allowed retries."""


class BudgetExceeded(LLMError):
    """The request or token budget of this session is spent."""


class ReplayMiss(LLMError):
    """Replay mode and the cache holds no reply for this request."""


class ScriptExhausted(LLMError):
    """A scripted client was asked for more replies than its script holds."""


# ---------------------------------------------------------------------------------------------- data
Message = dict  # {"role": "system" | "user" | "assistant", "content": str}


@dataclass(frozen=True)
class ModelProfile:
    """What a model accepts. Reasoning models (o1, o3, ...) take no temperature and count output tokens
    with ``max_completion_tokens``; early ones also reject the system role."""

    name: str
    temperature: bool = True
    token_param: Literal["max_tokens", "max_completion_tokens"] = "max_tokens"
    system_role: bool = True


CHAT_PROFILE = ModelProfile("chat")
REASONING_PROFILE = ModelProfile("reasoning", temperature=False, token_param="max_completion_tokens")
LEGACY_REASONING_PROFILE = ModelProfile(
    "reasoning-no-system", temperature=False, token_param="max_completion_tokens", system_role=False
)
_PROFILE_RULES: tuple[tuple[str, ModelProfile], ...] = (
    (r"^(openai/)?o1-(preview|mini)", LEGACY_REASONING_PROFILE),
    (r"^(openai/)?(o\d|gpt-5)", REASONING_PROFILE),
)


def profile_for(model: str) -> ModelProfile:
    """The profile of a model name (first matching rule; any other model is a plain chat model)."""
    for pattern, profile in _PROFILE_RULES:
        if re.match(pattern, model):
            return profile
    return CHAT_PROFILE


def canonical_json(value) -> str:
    return json.dumps(value, sort_keys=True, ensure_ascii=False, separators=(",", ":"))


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def prompt_hash(messages: Sequence[Message]) -> str:
    """SHA-256 of the canonical JSON of the messages (what the bundle's provenance records)."""
    return sha256_text(canonical_json([dict(m) for m in messages]))


@dataclass(frozen=True)
class ChatRequest:
    """One chat completion request. ``sample`` tells independent samples of one prompt apart (trials) and
    ``attempt`` re-asks of the same messages; both are part of the cache key but not sent. ``tag`` names
    the pipeline stage in logs and is not part of the key."""

    model: str
    messages: tuple[Message, ...]
    temperature: float | None = None
    max_tokens: int | None = None
    seed: int | None = None
    sample: int = 0
    attempt: int = 0
    tag: str = ""

    def options(self) -> dict:
        return {"temperature": self.temperature, "max_tokens": self.max_tokens, "seed": self.seed}

    def key(self) -> str:
        body = {
            "model": self.model,
            "messages": [dict(m) for m in self.messages],
            "options": self.options(),
            "sample": self.sample,
        }
        if self.attempt:  # a re-ask of the same messages (official protocol) must not hit the first reply
            body["attempt"] = self.attempt
        return sha256_text(canonical_json(body))


@dataclass
class ChatReply:
    text: str
    model: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    finish_reason: str | None = None
    latency_s: float = 0.0
    attempts: int = 1
    system_fingerprint: str | None = None
    cached: bool = False

    @property
    def total_tokens(self) -> int:
        return self.prompt_tokens + self.completion_tokens

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(d: dict) -> ChatReply:
        return ChatReply(**{k: d[k] for k in ChatReply.__dataclass_fields__ if k in d})


class LLMClient(Protocol):
    """The one interface the pipeline uses: a request in, a reply out, or an :class:`LLMError`."""

    model: str

    def complete(self, request: ChatRequest) -> ChatReply: ...


# ---------------------------------------------------------------------------------------------- OpenAI-compatible
class RetryPolicy(BaseModel):
    """Bounded retries: at most ``max_attempts`` tries; delay ``base * 2**n`` (capped, 0-25 % jitter), or the
    server's ``Retry-After`` when it is at most ``retry_after_cap`` seconds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    max_attempts: int = Field(4, ge=1)
    base_delay_s: float = Field(0.5, ge=0)
    max_delay_s: float = Field(8.0, ge=0)
    retry_after_cap_s: float = Field(30.0, ge=0)

    def delay(self, attempt: int, retry_after: float | None, rng: random.Random) -> float:
        if retry_after is not None and 0 <= retry_after <= self.retry_after_cap_s:
            return retry_after
        return min(self.max_delay_s, self.base_delay_s * 2**attempt) * (1 + 0.25 * rng.random())


def _retry_after(exc) -> float | None:
    response = getattr(exc, "response", None)
    if response is None:
        return None
    headers = response.headers
    try:
        if "retry-after-ms" in headers:
            return float(headers["retry-after-ms"]) / 1000.0
        if "retry-after" in headers:
            return float(headers["retry-after"])
    except ValueError:
        return None
    return None


class OpenAICompatibleClient:
    """Chat completions against an OpenAI-compatible server.

    ``base_url`` defaults to ``$OPENAI_BASE_URL``, then OpenAI's; ``api_key`` to ``$OPENAI_API_KEY``. Local
    servers ignore the key, so a placeholder is sent when none is set and the server is not OpenAI's.
    """

    def __init__(
        self,
        model: str,
        *,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout_s: float = 120.0,
        retry: RetryPolicy = RetryPolicy(),
        profile: ModelProfile | None = None,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        import openai

        self.model = model
        self.base_url = (base_url or os.environ.get("OPENAI_BASE_URL") or DEFAULT_BASE_URL).rstrip("/")
        key = api_key or os.environ.get("OPENAI_API_KEY")
        if not key:
            if self.base_url == DEFAULT_BASE_URL:
                raise LLMAuthError("OPENAI_API_KEY is not set (needed for api.openai.com; local servers need none)")
            key = "not-needed"
        if timeout_s <= 0:
            raise LLMRequestError(f"timeout must be > 0 s, got {timeout_s}")
        self.timeout_s = timeout_s
        self.retry = retry
        self.profile = profile or profile_for(model)
        self._sleep = sleep
        self._rng = random.Random(0)
        self._openai = openai
        self._client = openai.OpenAI(
            base_url=self.base_url,
            api_key=key,
            timeout=openai.Timeout(timeout_s, connect=min(10.0, timeout_s)),
            max_retries=0,
        )

    def _payload(self, request: ChatRequest) -> dict:
        messages = [dict(m) for m in request.messages]
        if not self.profile.system_role:
            system = "\n\n".join(m["content"] for m in messages if m["role"] == "system")
            messages = [m for m in messages if m["role"] != "system"]
            if system and messages:
                messages[0] = {"role": messages[0]["role"], "content": system + "\n\n" + messages[0]["content"]}
        payload: dict = {"model": request.model, "messages": messages}
        if request.temperature is not None and self.profile.temperature:
            payload["temperature"] = request.temperature
        if request.max_tokens is not None:
            payload[self.profile.token_param] = request.max_tokens
        if request.seed is not None:
            payload["seed"] = request.seed
        return payload

    def complete(self, request: ChatRequest) -> ChatReply:
        oa = self._openai
        payload = self._payload(request)
        last: Exception | None = None
        for attempt in range(self.retry.max_attempts):
            t0 = time.perf_counter()
            try:
                completion = self._client.chat.completions.create(**payload)
            except (oa.AuthenticationError, oa.PermissionDeniedError) as exc:
                raise LLMAuthError(
                    f"{self.base_url} rejected the API key ({exc.status_code}): {_api_message(exc)}; "
                    "check OPENAI_API_KEY"
                ) from None
            except (oa.BadRequestError, oa.NotFoundError, oa.UnprocessableEntityError) as exc:
                raise LLMRequestError(
                    f"{self.base_url} refused the request for model {request.model!r} ({exc.status_code}): "
                    f"{_api_message(exc)}"
                ) from None
            except oa.APITimeoutError as exc:
                last = exc
            except oa.APIConnectionError as exc:
                last = exc
            except oa.APIStatusError as exc:
                if exc.status_code not in (408, 409, 429) and exc.status_code < 500:
                    raise LLMRequestError(f"{self.base_url} answered {exc.status_code}: {_api_message(exc)}") from None
                last = exc
            except (oa.APIResponseValidationError, ValueError) as exc:  # ValueError: a body that is not JSON
                last = exc
            else:
                reply = self._reply(completion, time.perf_counter() - t0, attempt + 1)
                if reply is not None:
                    return reply
                last = LLMServerError("the reply has no choices")
            if attempt + 1 < self.retry.max_attempts:
                self._sleep(self.retry.delay(attempt, _retry_after(last), self._rng))
        raise self._final_error(last, request)

    def _reply(self, completion, latency: float, attempts: int) -> ChatReply | None:
        choices = getattr(completion, "choices", None)
        if not choices:
            return None
        choice = choices[0]
        usage = getattr(completion, "usage", None)
        return ChatReply(
            text=(choice.message.content or "") if choice.message is not None else "",
            model=getattr(completion, "model", None) or self.model,
            prompt_tokens=int(getattr(usage, "prompt_tokens", 0) or 0),
            completion_tokens=int(getattr(usage, "completion_tokens", 0) or 0),
            finish_reason=choice.finish_reason,
            latency_s=latency,
            attempts=attempts,
            system_fingerprint=getattr(completion, "system_fingerprint", None),
        )

    def _final_error(self, last: Exception | None, request: ChatRequest) -> LLMError:
        oa = self._openai
        n = self.retry.max_attempts
        if isinstance(last, oa.APITimeoutError):
            return LLMTimeout(f"no reply from {self.base_url} within {self.timeout_s:g} s ({n} attempts)")
        if isinstance(last, oa.APIConnectionError):
            cause = last.__cause__ or last
            return LLMUnreachable(f"cannot reach {self.base_url} ({n} attempts): {cause}")
        if isinstance(last, oa.APIStatusError):
            return LLMServerError(
                f"{self.base_url} kept answering {last.status_code} ({n} attempts): {_api_message(last)}"
            )
        return LLMServerError(f"{self.base_url} sent an unusable reply for {request.model!r} ({n} attempts): {last}")


def _api_message(exc) -> str:
    body = getattr(exc, "body", None)
    if isinstance(body, dict):
        err = body.get("error", body)
        if isinstance(err, dict) and err.get("message"):
            return str(err["message"])
    return str(getattr(exc, "message", exc))


# ---------------------------------------------------------------------------------------------- scripted
Scripted = str | Exception | Callable[[ChatRequest], "str | Exception"]


class ScriptedClient:
    """Replies from a script, in order: a string is the reply text, an exception is raised, a callable maps
    the request to either. A single callable may serve every request (``responder=``)."""

    def __init__(
        self,
        script: Iterable[Scripted] = (),
        *,
        responder: Callable[[ChatRequest], str | Exception] | None = None,
        model: str = "scripted",
    ) -> None:
        self.model = model
        self._script = list(script)
        self._responder = responder
        self._lock = threading.Lock()
        self.requests: list[ChatRequest] = []

    def complete(self, request: ChatRequest) -> ChatReply:
        with self._lock:
            self.requests.append(request)
            if self._script:
                item = self._script.pop(0)
            elif self._responder is not None:
                item = self._responder
            else:
                raise ScriptExhausted(
                    f"scripted client has no reply left for request {len(self.requests)} ({request.tag})"
                )
        if callable(item) and not isinstance(item, Exception):
            item = item(request)
        if isinstance(item, Exception):
            raise item
        prompt_chars = sum(len(m["content"]) for m in request.messages)
        return ChatReply(text=item, model=self.model, prompt_tokens=prompt_chars // 4, completion_tokens=len(item) // 4)
