"""The LLM client against a scripted OpenAI-compatible server on 127.0.0.1, through the real ``openai`` SDK:
payloads per model profile, bounded retries, clear errors, the log, the cache, replay and the budget."""

from __future__ import annotations

import json
import socket

import pytest
from llm_server import ScriptedServer, delay, raw, status

from lamarl.errors import LamarlError
from lamarl.llm.client import (
    BudgetExceeded,
    ChatRequest,
    LLMAuthError,
    LLMRequestError,
    LLMServerError,
    LLMTimeout,
    LLMUnreachable,
    OpenAICompatibleClient,
    ReplayMiss,
    RetryPolicy,
    ScriptedClient,
    ScriptExhausted,
    profile_for,
)
from lamarl.llm.recording import Budget, RecordingClient, open_client

FAST = RetryPolicy(max_attempts=3, base_delay_s=0.01, max_delay_s=0.02)


def request(text: str = "hi", model: str = "test-model", **kw) -> ChatRequest:
    return ChatRequest(
        model=model, messages=({"role": "system", "content": "S"}, {"role": "user", "content": text}), **kw
    )


def client(srv: ScriptedServer, model: str = "test-model", **kw) -> OpenAICompatibleClient:
    kw.setdefault("retry", FAST)
    kw.setdefault("timeout_s", 5.0)
    return OpenAICompatibleClient(model, base_url=srv.url, api_key="test-key", **kw)


def log_events(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_reply_usage_and_payload():
    with ScriptedServer(["hello there"]) as srv:
        reply = client(srv).complete(request(temperature=0.3, max_tokens=50, seed=7))
    assert reply.text == "hello there"
    assert reply.prompt_tokens == 100 and reply.completion_tokens > 0 and reply.attempts == 1
    body = srv.requests[0]
    assert body["model"] == "test-model" and body["temperature"] == 0.3
    assert body["max_tokens"] == 50 and body["seed"] == 7
    assert [m["role"] for m in body["messages"]] == ["system", "user"]
    assert srv.headers[0]["authorization"] == "Bearer test-key"


def test_reasoning_model_profile():
    assert profile_for("o1-preview").system_role is False
    assert profile_for("o3-mini").temperature is False and profile_for("gpt-4o").temperature is True
    with ScriptedServer(["ok"]) as srv:
        client(srv, model="o1-preview").complete(request(model="o1-preview", temperature=0.3, max_tokens=50))
    body = srv.requests[0]
    assert "temperature" not in body and "max_tokens" not in body
    assert body["max_completion_tokens"] == 50
    assert [m["role"] for m in body["messages"]] == ["user"] and body["messages"][0]["content"].startswith("S\n\n")


def test_429_then_success_honours_retry_after():
    with ScriptedServer([status(429, retry_after=0.05), "after the rate limit"]) as srv:
        reply = client(srv).complete(request())
    assert reply.text == "after the rate limit" and reply.attempts == 2
    assert len(srv.requests) == 2


def test_5xx_retries_are_bounded():
    with ScriptedServer([status(500), status(502), status(503), "never reached"]) as srv:
        with pytest.raises(LLMServerError, match="kept answering 503"):
            client(srv).complete(request())
    assert len(srv.requests) == FAST.max_attempts


def test_timeout_is_a_clear_bounded_error():
    fast = RetryPolicy(max_attempts=2, base_delay_s=0.01)
    with ScriptedServer([delay(1.0, "late"), delay(1.0, "late")]) as srv:
        with pytest.raises(LLMTimeout, match="silent for 0.3 s"):
            client(srv, timeout_s=0.3, retry=fast).complete(request())
        assert len(srv.requests) == 2


def test_unreachable_server():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    c = OpenAICompatibleClient("m", base_url=f"http://127.0.0.1:{port}/v1", retry=FAST, timeout_s=1.0)
    with pytest.raises(LLMUnreachable, match="cannot reach"):
        c.complete(request())


def test_wrong_key_is_not_retried():
    with ScriptedServer(["unused"], api_key="right") as srv:
        with pytest.raises(LLMAuthError, match="rejected the API key"):
            client(srv).complete(request())
    assert len(srv.requests) == 1


def test_refused_request_and_unusable_bodies():
    with ScriptedServer(
        [
            status(404, "model not found"),
            raw("<html>proxy error</html>"),
            raw('{"choices": []}'),
            raw('{"choices": []}'),
            raw('{"choices": []}'),
        ]
    ) as srv:
        c = client(srv, retry=RetryPolicy(max_attempts=1), stream=False)
        with pytest.raises(LLMRequestError, match="model not found"):
            c.complete(request())
        with pytest.raises(LLMServerError, match="unusable"):
            c.complete(request())
        with pytest.raises(LLMServerError, match="no choices"):
            c.complete(request())
    assert issubclass(LLMServerError, LamarlError)


def test_environment_variables(monkeypatch):
    with ScriptedServer(["from env"], api_key="env-key") as srv:
        monkeypatch.setenv("OPENAI_BASE_URL", srv.url)
        monkeypatch.setenv("OPENAI_API_KEY", "env-key")
        reply = OpenAICompatibleClient("m", retry=FAST).complete(request())
    assert reply.text == "from env"
    monkeypatch.delenv("OPENAI_BASE_URL")
    monkeypatch.delenv("OPENAI_API_KEY")
    with pytest.raises(LLMAuthError, match="OPENAI_API_KEY"):
        OpenAICompatibleClient("gpt-4o")


def test_cache_log_and_replay(tmp_path):
    log, cache = tmp_path / "requests.jsonl", tmp_path / "cache"
    with ScriptedServer(["first reply"]) as srv:
        rec = RecordingClient(client(srv), log_path=log, cache_dir=cache)
        a = rec.complete(request(tag="stage-a"))
        b = rec.complete(request(tag="another tag, same key"))
        assert len(srv.requests) == 1
    assert a.text == b.text == "first reply" and b.cached and not a.cached
    replay = RecordingClient(None, log_path=log, cache_dir=cache, mode="replay", model="test-model")
    assert replay.complete(request()).text == "first reply"
    with pytest.raises(ReplayMiss, match="no recorded reply"):
        replay.complete(request("a prompt never sent"))
    with pytest.raises(ReplayMiss):
        replay.complete(request(sample=1))  # another sample of the same prompt is another request
    events = log_events(log)
    assert [e["event"] for e in events] == ["reply", "cache_hit", "cache_hit", "replay_miss", "replay_miss"]
    first = events[0]
    assert first["reply"] == "first reply" and first["usage"]["prompt_tokens"] == 100
    assert first["messages"][1]["content"] == "hi" and len(first["prompt_hash"]) == 64
    assert first["latency_s"] >= 0 and first["model"] == "test-model" and "test-key" not in log.read_text()


def test_errors_are_logged(tmp_path):
    log = tmp_path / "requests.jsonl"
    with ScriptedServer([status(503), status(503), status(503)]) as srv:
        rec = RecordingClient(client(srv), log_path=log, cache_dir=tmp_path / "cache")
        with pytest.raises(LLMServerError):
            rec.complete(request())
    (event,) = log_events(log)
    assert event["event"] == "error" and "LLMServerError" in event["error"]


def test_budget_caps_requests_and_tokens(tmp_path):
    scripted = ScriptedClient(["a" * 400, "b", "c"])
    rec = RecordingClient(scripted, log_path=tmp_path / "log.jsonl", budget=Budget(max_requests=2))
    rec.complete(request("1"))
    rec.complete(request("2"))
    with pytest.raises(BudgetExceeded, match="request budget"):
        rec.complete(request("3"))
    rec = RecordingClient(
        ScriptedClient(["a" * 400, "b"]), log_path=tmp_path / "log2.jsonl", budget=Budget(max_tokens=50)
    )
    rec.complete(request("1"))
    with pytest.raises(BudgetExceeded, match="token budget"):
        rec.complete(request("2"))


def test_scripted_client():
    fake = ScriptedClient(["one", RuntimeError("boom"), lambda r: r.messages[-1]["content"].upper()])
    assert fake.complete(request()).text == "one"
    with pytest.raises(RuntimeError, match="boom"):
        fake.complete(request())
    assert fake.complete(request("shout")).text == "SHOUT"
    with pytest.raises(ScriptExhausted):
        fake.complete(request())
    echo = ScriptedClient(responder=lambda r: f"#{len(r.messages)}")
    assert echo.complete(request()).text == "#2" and len(echo.requests) == 1


def test_cache_key():
    base = request()
    assert base.key() == request(tag="other").key()
    assert (
        len(
            {
                base.key(),
                request(sample=1).key(),
                request(attempt=1).key(),
                request(temperature=0.5).key(),
                request(model="other").key(),
                request("other").key(),
            }
        )
        == 6
    )


def test_open_client(tmp_path):
    with pytest.raises(LLMRequestError, match="no model"):
        open_client("", tmp_path)
    with pytest.raises(ReplayMiss, match="does not exist"):
        open_client("m", tmp_path, replay=True)
    with ScriptedServer(["x"]) as srv:
        rec = open_client("m", tmp_path, base_url=srv.url, max_requests=3)
        rec.complete(request(model="m"))
    assert (tmp_path / "llm" / "requests.jsonl").is_file() and (tmp_path / "llm" / "cache").is_dir()
    assert rec.budget.usage()["requests"] == 1
