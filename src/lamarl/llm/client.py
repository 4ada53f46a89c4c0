"""LLM clients: one small interface and two implementations (the recorder every call goes through is in
:mod:`lamarl.llm.recording`).

* :class:`OpenAICompatibleClient` talks to any OpenAI-compatible server (OpenAI, vLLM, Ollama, llama.cpp's
  server, LM Studio) through the ``openai`` SDK. It streams by default: a silence longer than the timeout,
  the request's wall-clock limit or a reply running past its token budget closes the stream, so the server
  sees the client leave and stops generating (llama.cpp keeps generating a non-streamed request nobody
  waits for). Retries are bounded and explicit; a timeout is retried only when the stream was closed and
  the time left allows a whole new attempt. The SDK's own retries are off so that every attempt is ours
  to count; the work of failed attempts is reported (:class:`Abandoned`).
* :class:`ScriptedClient` replays scripted replies (strings, callables, exceptions): the fake for tests.
A cache key is the SHA-256 of the canonical JSON of what determines a reply: model, messages, sampling
options, ``sample`` (which tells repeated samples of one prompt apart) and, when known, the server's
identity (its address and what it reports about the model: a local server answers to any alias).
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
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import LamarlError

DEFAULT_BASE_URL = "https://api.openai.com/v1"


# ---------------------------------------------------------------------------------------------- errors
@dataclass
class Abandoned:
    """Work a server did for attempts that produced no usable reply: requests, the tokens received before
    giving up (streamed chunks, so an estimate when the server reports none) and seconds waited."""

    requests: int = 0
    tokens: int = 0
    seconds: float = 0.0

    def add(self, other: Abandoned) -> None:
        self.requests += other.requests
        self.tokens += other.tokens
        self.seconds += other.seconds


class LLMError(LamarlError):
    """Base class of the errors of talking to an LLM server; ``abandoned`` is the work of its attempts."""

    abandoned: Abandoned | None = None


class LLMUnreachable(LLMError):
    """The server cannot be reached (connection refused, DNS, TLS) after the allowed retries."""


class LLMAuthError(LLMError):
    """The server rejected the API key (401/403), or no key is set where one is needed."""


class LLMRequestError(LLMError):
    """The server refused the request itself (400/404/422): wrong model name, unsupported option, ..."""


class LLMContextError(LLMRequestError):
    """The prompt plus the completion budget does not fit the model's context (found before sending, or the
    server said so)."""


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
    ``attempt`` re-asks of the same messages; both are part of the cache key but not sent. ``server`` (the
    server's identity, set by the recorder) is part of the key when known. ``tag`` names the pipeline
    stage in logs, ``timeout_s`` is the most this request may take, retries included (the generation's
    time left), and ``progress(tokens, seconds)`` is called as chunks arrive; none of these three is part
    of the key."""

    model: str
    messages: tuple[Message, ...]
    temperature: float | None = None
    max_tokens: int | None = None
    seed: int | None = None
    sample: int = 0
    attempt: int = 0
    tag: str = ""
    server: str = ""
    timeout_s: float | None = None
    progress: Callable[[int, float], None] | None = field(default=None, compare=False, repr=False)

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
        if self.server:
            body["server"] = self.server
        return sha256_text(canonical_json(body))


@dataclass
class ChatReply:
    text: str
    model: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    finish_reason: str | None = None
    latency_s: float = 0.0  # from the first attempt's start to this reply, backoff included
    attempts: int = 1
    system_fingerprint: str | None = None
    cached: bool = False
    tokens_estimated: bool = False  # the server reported no usage: completion tokens are streamed chunks
    abandoned_requests: int = 0  # failed attempts before this reply
    abandoned_tokens: int = 0
    abandoned_s: float = 0.0
    key: str | None = None  # the cache key it was recorded under (set by the recorder)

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

    max_attempts: int = Field(2, ge=1)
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


#: the fields of a ``/models`` entry that identify the weights served (OpenAI, vLLM, llama.cpp, Ollama)
_IDENTITY_FIELDS = ("id", "owned_by", "root", "parent", "max_model_len", "meta")
#: words of the servers' "prompt too long" errors (OpenAI, vLLM, llama.cpp, Ollama, LM Studio)
_CONTEXT_WORDS = ("context length", "context size", "context window", "maximum context", "n_ctx", "too many tokens")
#: a reply may run this many chunks past its token budget before the client closes it (servers that count
#: a few tokens differently from chunks stop by themselves first)
_BUDGET_SLACK = 16


class _Stop(Exception):
    """Internal: the client closed a stream (``why``: "deadline" or "budget")."""

    def __init__(self, why: str) -> None:
        self.why = why


class _Failure(Exception):
    """Internal: one failed attempt; ``retry`` says whether another attempt may help."""

    def __init__(self, error: Exception, retry: bool) -> None:
        self.error, self.retry = error, retry


class OpenAICompatibleClient:
    """Chat completions against an OpenAI-compatible server.

    ``base_url`` defaults to ``$OPENAI_BASE_URL``, then OpenAI's; ``api_key`` to ``$OPENAI_API_KEY``. Local
    servers ignore the key, so a placeholder is sent when none is set and the server is not OpenAI's.
    ``timeout_s`` is the longest silence: waiting for the first chunk, or between two (the whole reply when
    ``stream`` is off). A request's own ``timeout_s`` bounds it overall.
    """

    def __init__(
        self,
        model: str,
        *,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout_s: float = 45.0,
        retry: RetryPolicy = RetryPolicy(),
        profile: ModelProfile | None = None,
        stream: bool = True,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if base_url is None:
            base_url, source = os.environ.get("OPENAI_BASE_URL") or DEFAULT_BASE_URL, "$OPENAI_BASE_URL"
        else:
            source = "--base-url"
        check_base_url(base_url, source)  # before the SDK's import, which takes seconds
        import openai

        self.model = model
        self.base_url = base_url.rstrip("/")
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
        self.stream = stream
        self._key = key
        self._sleep = sleep
        self._rng = random.Random(0)
        self._openai = openai
        self._transport_errors = _transport_errors()
        self._client = openai.OpenAI(
            base_url=self.base_url,
            api_key=key,
            timeout=openai.Timeout(timeout_s, connect=min(10.0, timeout_s)),
            max_retries=0,
        )

    # ------------------------------------------------------------------ what the server says about itself
    def describe_server(self) -> dict:
        """The server's identity for the cache key and the provenance, and its context length when it
        reports one: ``{"base_url", "model", "reported": {...} | None, "context": int | None}``. Reads
        ``/models`` (the model's entry, minus volatile fields) and llama.cpp's ``/props``; either may be
        missing (a short timeout, never an error)."""
        entry = self._get_json(self.base_url + "/models")
        reported = None
        if isinstance(entry, dict) and isinstance(entry.get("data"), list):
            models = [m for m in entry["data"] if isinstance(m, dict)]
            match = [m for m in models if m.get("id") == self.model] or (models if len(models) == 1 else [])
            if match:  # what names the weights; not vLLM's per-request permission ids or the time
                reported = {k: v for k, v in match[0].items() if k in _IDENTITY_FIELDS}
        props = self._get_json(re.sub(r"/v1$", "", self.base_url) + "/props")
        if isinstance(props, dict) and reported is not None:
            path = props.get("model_path")
            if isinstance(path, str):
                reported["model_path"] = path
        return {
            "base_url": self.base_url,
            "model": self.model,
            "reported": reported,
            "context": _context_length(reported, props),
        }

    def _get_json(self, url: str):
        import urllib.request

        if self.base_url == DEFAULT_BASE_URL and url.endswith("/props"):
            return None
        request = urllib.request.Request(url, headers={"Authorization": f"Bearer {self._key}"})
        try:
            with urllib.request.urlopen(request, timeout=min(5.0, self.timeout_s)) as response:  # noqa: S310
                return json.loads(response.read(1 << 20) or b"null")
        except Exception:  # OSError, ValueError, http.client.HTTPException: the server says nothing usable
            return None

    # ------------------------------------------------------------------ a request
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
        payload = self._payload(request)
        start = time.perf_counter()
        deadline = start + request.timeout_s if request.timeout_s is not None else None
        abandoned = Abandoned()
        failure: _Failure | None = None
        for attempt in range(self.retry.max_attempts):
            t0 = time.perf_counter()
            silence = self.timeout_s if deadline is None else min(self.timeout_s, deadline - t0)
            if silence <= 0:
                break
            counter = [0]  # chunks received by this attempt
            try:
                reply = self._attempt(payload, request, silence, deadline, counter)
            except _Failure as exc:
                failure = exc
                abandoned.add(Abandoned(1, counter[0], time.perf_counter() - t0))
            except LLMError as exc:  # refused outright (key, request, context): earlier attempts still cost
                abandoned.add(Abandoned(1, counter[0], time.perf_counter() - t0))
                exc.abandoned = abandoned
                raise
            else:
                reply.attempts = attempt + 1
                reply.latency_s = time.perf_counter() - start
                reply.abandoned_requests, reply.abandoned_tokens = abandoned.requests, abandoned.tokens
                reply.abandoned_s = abandoned.seconds
                return reply
            if not failure.retry or attempt + 1 == self.retry.max_attempts:
                break
            pause = self.retry.delay(attempt, _retry_after(failure.error), self._rng)
            if deadline is not None and time.perf_counter() + pause + min(self.timeout_s, 1.0) > deadline:
                break  # no time left for another attempt
            self._sleep(pause)
        out_of_time = deadline is not None and time.perf_counter() >= deadline - 0.05
        error = self._final_error(failure.error if failure else None, request, abandoned, out_of_time)
        error.abandoned = abandoned
        raise error

    def _attempt(self, payload: dict, request: ChatRequest, silence: float, deadline, counter: list) -> ChatReply:
        """One try; raises :class:`_Failure` (a user error such as a bad key raises at once)."""
        oa = self._openai
        timeout = oa.Timeout(silence, connect=min(10.0, silence))
        try:
            if not self.stream:
                completion = self._client.chat.completions.create(**payload, timeout=timeout)
                reply = self._reply(completion)
                if reply is None:
                    raise _Failure(LLMServerError("the reply has no choices"), retry=True)
                return reply
            stream = self._client.chat.completions.create(
                **payload, stream=True, stream_options={"include_usage": True}, timeout=timeout
            )
            return self._read_stream(stream, request, deadline, counter)
        except (oa.AuthenticationError, oa.PermissionDeniedError) as exc:
            raise LLMAuthError(
                f"{self.base_url} rejected the API key ({exc.status_code}): {_api_message(exc)}; check OPENAI_API_KEY"
            ) from None
        except (oa.BadRequestError, oa.NotFoundError, oa.UnprocessableEntityError) as exc:
            message = _api_message(exc)
            if any(w in message.lower() for w in _CONTEXT_WORDS):
                raise LLMContextError(
                    f"{self.base_url} refused the request for model {request.model!r} as too long for its context "
                    f"({exc.status_code}): {message}; pass --max-context with the server's context size, so "
                    "requests are fitted to it before they are sent"
                ) from None
            raise LLMRequestError(
                f"{self.base_url} refused the request for model {request.model!r} ({exc.status_code}): {message}"
            ) from None
        except _Stop as stop:  # we closed the stream: the server stops generating
            raise _Failure(LLMTimeout(stop.why), retry=False) from None
        except oa.APITimeoutError as exc:
            raise _Failure(exc, retry=self.stream) from None  # unstreamed, the server may still be busy with it
        except oa.APIConnectionError as exc:
            raise _Failure(exc, retry=True) from None
        except oa.APIStatusError as exc:
            if exc.status_code not in (408, 409, 429) and exc.status_code < 500:
                raise LLMRequestError(f"{self.base_url} answered {exc.status_code}: {_api_message(exc)}") from None
            raise _Failure(exc, retry=True) from None
        except (oa.APIResponseValidationError, ValueError) as exc:  # ValueError: a body that is not JSON
            raise _Failure(exc, retry=True) from None
        except oa.APIError as exc:  # an error event inside the stream (llama.cpp, vLLM send them mid-reply)
            raise _Failure(
                LLMServerError(f"{self.base_url} sent an error mid-reply: {_api_message(exc)}"), True
            ) from None
        except self._transport_errors as exc:  # raised while iterating a stream (the SDK wraps only the start)
            if "timeout" in type(exc).__name__.lower():
                raise _Failure(_Silence(), retry=True) from None
            dropped = LLMServerError(f"{self.base_url} dropped the connection mid-reply ({type(exc).__name__}: {exc})")
            raise _Failure(dropped, retry=True) from None

    def _read_stream(self, stream, request: ChatRequest, deadline, counter: list) -> ChatReply:
        parts: list[str] = []
        finish = model = fingerprint = usage = None
        t0 = time.perf_counter()
        budget = request.max_tokens
        # the time limit holds even when nothing arrives to check it against (keep-alive comments, a trickle):
        # a watchdog closes the stream at the deadline and the blocked read fails
        watchdog = None
        if deadline is not None:
            watchdog = threading.Timer(max(0.0, deadline - t0), stream.close)
            watchdog.daemon = True
            watchdog.start()
        try:
            for chunk in stream:
                model = getattr(chunk, "model", None) or model
                fingerprint = getattr(chunk, "system_fingerprint", None) or fingerprint
                if getattr(chunk, "usage", None) is not None:
                    usage = chunk.usage
                for choice in getattr(chunk, "choices", None) or ():
                    delta = getattr(choice, "delta", None)
                    text = getattr(delta, "content", None) if delta is not None else None
                    if text:
                        parts.append(text)
                        counter[0] += 1
                    finish = getattr(choice, "finish_reason", None) or finish
                if request.progress is not None:
                    request.progress(counter[0], time.perf_counter() - t0)
                if budget is not None and counter[0] >= budget + _BUDGET_SLACK:
                    finish = "length"  # the server ignores the budget: cut it here, as it should have
                    break
                if deadline is not None and time.perf_counter() > deadline:
                    raise _Stop(f"the request's time limit ran out after {counter[0]} streamed chunks")
        except Exception:
            if deadline is not None and time.perf_counter() >= deadline - 0.01:  # the watchdog closed it
                raise _Stop(f"the request's time limit ran out after {counter[0]} streamed chunks") from None
            raise
        finally:
            if watchdog is not None:
                watchdog.cancel()
            stream.close()
        if deadline is not None and time.perf_counter() >= deadline and finish is None:  # closed by the watchdog
            raise _Stop(f"the request's time limit ran out after {counter[0]} streamed chunks")
        if not parts and finish is None and usage is None:
            raise _Failure(
                LLMServerError(f"{self.base_url} sent an unusable reply: the stream ended without content"), retry=True
            )
        return ChatReply(
            text="".join(parts),
            model=model or self.model,
            prompt_tokens=int(getattr(usage, "prompt_tokens", 0) or 0),
            completion_tokens=int(getattr(usage, "completion_tokens", 0) or 0) or counter[0],
            finish_reason=finish,
            system_fingerprint=fingerprint,
            tokens_estimated=usage is None,
        )

    def _reply(self, completion) -> ChatReply | None:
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
            system_fingerprint=getattr(completion, "system_fingerprint", None),
        )

    def _final_error(self, last: Exception | None, request: ChatRequest, abandoned: Abandoned, limited: bool):
        oa = self._openai
        n = abandoned.requests
        tries = f"{n} attempt{'s' if n != 1 else ''}"
        if isinstance(last, LLMError):
            if isinstance(last, LLMTimeout):
                return LLMTimeout(f"{last} ({tries}; the stream was closed, so the server stops generating)")
            return type(last)(f"{last} ({tries})")
        if last is None or (limited and isinstance(last, oa.APITimeoutError | _Silence)):
            return LLMTimeout(f"no reply from {self.base_url} within the request's time limit ({tries})")
        if isinstance(last, oa.APITimeoutError | _Silence):
            return LLMTimeout(f"{self.base_url} was silent for {self.timeout_s:g} s ({tries}; --timeout sets it)")
        if isinstance(last, oa.APIConnectionError) or isinstance(last, self._transport_errors):
            cause = last.__cause__ or last
            return LLMUnreachable(f"cannot reach {self.base_url} ({tries}): {cause}")
        if isinstance(last, oa.APIStatusError):
            return LLMServerError(f"{self.base_url} kept answering {last.status_code} ({tries}): {_api_message(last)}")
        return LLMServerError(f"{self.base_url} sent an unusable reply for {request.model!r} ({tries}): {last}")


def check_base_url(url: str, source: str = "--base-url") -> None:
    """Refuse a server address that is no http(s) URL with a host before any request (the SDK and urllib
    would fail on it later, with a traceback or a retried "connection error")."""
    from urllib.parse import urlsplit

    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018  a port that is no number raises here
    except ValueError:
        parts = None
    if parts is None or parts.scheme not in ("http", "https") or not parts.hostname:
        raise LLMRequestError(
            f"{source} must be an http(s) URL with a host, e.g. http://localhost:8000/v1; got {url!r}"
        )


class _Silence(Exception):
    """Internal: a stream stopped sending for longer than the timeout."""


def _transport_errors() -> tuple[type[Exception], ...]:
    """The HTTP library's transport errors (the SDK raises them raw while a stream is being read)."""
    import importlib

    for name in ("httpx2", "httpx"):
        try:
            return (importlib.import_module(name).TransportError,)
        except (ImportError, AttributeError):
            continue
    return ()


def _context_length(reported: dict | None, props) -> int | None:
    """The context length a server reports: llama.cpp's ``/props``, else vLLM's ``max_model_len`` or the
    ``context_length`` / ``context_window`` of other servers' model entries."""
    if isinstance(props, dict):
        settings = props.get("default_generation_settings")
        n_ctx = settings.get("n_ctx") if isinstance(settings, dict) else None
        if isinstance(n_ctx, int) and n_ctx > 0:
            return n_ctx
    for key in ("max_model_len", "context_length", "context_window", "max_context_length"):
        value = (reported or {}).get(key)
        if isinstance(value, int) and value > 0:
            return value
    return None


def _api_message(exc) -> str:
    body = getattr(exc, "body", None)
    if isinstance(body, dict):
        err = body.get("error", body)
        if isinstance(err, dict) and err.get("message"):
            return str(err["message"])
    return str(getattr(exc, "message", exc))


# ---------------------------------------------------------------------------------------------- answered by hand
class AnswerDirClient:
    """A model behind a chat window, or a person: each request becomes ``DIR/request-N.md`` (the messages to
    read or paste, with the reply's budget) and ``DIR/request-N.json`` (the raw request), and its reply is the
    text of ``DIR/reply-N.md`` once that file exists. Write the reply elsewhere and rename it into place, so
    that a half-written file is never read. Waiting is bounded by the request's own time (the generation's
    ``--max-seconds``); a request asked again (a rerun after a timeout) reuses its number and any reply already
    written. The server identity is fixed, so a rerun in another folder still hits the reply cache."""

    def __init__(self, directory: str | Path, model: str = "manual", *, poll_s: float = 0.5) -> None:
        self.directory = Path(directory)
        self.model = model or "manual"
        self.base_url = "answer-dir"
        self.poll_s = poll_s
        self._lock = threading.Lock()
        self.directory.mkdir(parents=True, exist_ok=True)

    def describe_server(self) -> dict:
        return {
            "base_url": self.base_url,
            "model": self.model,
            "reported": {"id": self.model, "owned_by": "answer-dir"},
            "context": None,
        }

    def _number(self, key: str, request: ChatRequest) -> int:
        """The request's number: that of an earlier identical request in the folder, else the next free one
        (its files written before anyone is told to answer it)."""
        with self._lock:
            numbers = []
            for path in self.directory.glob("request-*.json"):
                stem = path.stem.removeprefix("request-")
                if not stem.isdigit():
                    continue
                numbers.append(int(stem))
                try:
                    if json.loads(path.read_text(encoding="utf-8")).get("key") == key:
                        return int(stem)
                except (OSError, json.JSONDecodeError):
                    continue
            n = max(numbers, default=0) + 1
            raw = {
                "key": key,
                "model": self.model,
                "tag": request.tag,
                "max_tokens": request.max_tokens,
                "temperature": request.temperature,
                "messages": [dict(m) for m in request.messages],
            }
            (self.directory / f"request-{n}.json").write_text(json.dumps(raw, indent=1) + "\n", encoding="utf-8")
            (self.directory / f"request-{n}.md").write_text(_readable(n, request), encoding="utf-8")
            return n

    def complete(self, request: ChatRequest) -> ChatReply:
        key = request.key()
        n = self._number(key, request)
        reply = self.directory / f"reply-{n}.md"
        start = time.monotonic()
        limit = request.timeout_s
        while not reply.is_file():
            waited = time.monotonic() - start
            if limit is not None and waited >= limit:
                raise LLMTimeout(
                    f"no {reply} within {limit:.0f} s (the time left of --max-seconds); write it, then run the "
                    "command again: the answered requests are cached and this one keeps its number"
                )
            if request.progress is not None:
                request.progress(0, waited)
            time.sleep(self.poll_s)
        text = reply.read_text(encoding="utf-8")
        prompt_chars = sum(len(m["content"]) for m in request.messages)
        return ChatReply(
            text=text,
            model=self.model,
            prompt_tokens=prompt_chars // 4,
            completion_tokens=len(text) // 4,
            finish_reason="stop",
            latency_s=time.monotonic() - start,
            tokens_estimated=True,
        )


def _readable(n: int, request: ChatRequest) -> str:
    """A request as a person reads it: each message under its role, then what to write where."""
    parts = [f"# Request {n} ({request.tag or 'request'})", ""]
    for message in request.messages:
        parts += [f"## {message['role']}", "", message["content"].rstrip(), ""]
    budget = f", at most about {request.max_tokens:,} tokens" if request.max_tokens else ""
    parts += [
        "---",
        f"Answer as the assistant would, the next message only{budget}. Write it to reply-{n}.md in this folder "
        f"(write reply-{n}.tmp first, then rename it to reply-{n}.md).",
        "",
    ]
    return "\n".join(parts)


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
