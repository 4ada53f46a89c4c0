"""LLM generation against servers that misbehave the way real ones do: a reply that never ends, a reply cut
at its budget, a prompt longer than the context, a model swapped behind its alias, a slow first byte.
Every case must end quickly, with one error naming the stage, with the work it cost counted."""

from __future__ import annotations

import json
import time

import pytest
import typer
from llm_server import (
    ScriptedServer,
    analysis_reply,
    code_reply,
    cut,
    delay,
    endless,
    error_event,
    keep_alive,
    official_reply,
    official_review_reply,
    review_reply,
    status,
)
from typer.testing import CliRunner

from lamarl.functions.bundle import read_meta, sample_snapshots
from lamarl.functions.safety import Limits
from lamarl.llm.client import (
    ChatRequest,
    LLMContextError,
    LLMServerError,
    LLMTimeout,
    OpenAICompatibleClient,
    RetryPolicy,
)
from lamarl.llm.parse import ReplyFormatError, extract_python
from lamarl.llm.pipeline import STAGE_MAX_TOKENS, GenerationOptions, SandboxChecker, generate
from lamarl.llm.recording import MIN_COMPLETION, RecordingClient, open_client
from lamarl.llm.tasks import ASSEMBLY

FAST = RetryPolicy(max_attempts=2, base_delay_s=0.01, max_delay_s=0.02)


@pytest.fixture(scope="module")
def checker():
    return SandboxChecker(
        snapshots=sample_snapshots(2, 0), limits=Limits(wall_seconds=10.0, cpu_seconds=2.0)
    )  # wall time is loose: CI shares its cores


def request(max_tokens=None, **kw) -> ChatRequest:
    return ChatRequest(model="m", messages=({"role": "user", "content": "hi"},), max_tokens=max_tokens, **kw)


def recorder(srv, out, timeout_s=5.0, retry=FAST, **kw) -> RecordingClient:
    inner = OpenAICompatibleClient("m", base_url=srv.url, timeout_s=timeout_s, retry=retry)
    return RecordingClient(inner, log_path=out / "llm" / "requests.jsonl", cache_dir=out / "llm" / "cache", **kw)


def events(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def wait_for(predicate, seconds=5.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# ---------------------------------------------------------------------------------------------- the client
def test_an_endless_reply_is_cut_at_its_budget_and_the_server_sees_the_client_leave():
    with ScriptedServer([endless(0.002)]) as srv:
        t0 = time.monotonic()
        reply = OpenAICompatibleClient("m", base_url=srv.url, timeout_s=5, retry=FAST).complete(request(50))
        assert time.monotonic() - t0 < 5
        assert reply.finish_reason == "length" and 50 <= reply.completion_tokens <= 80
        assert wait_for(lambda: srv.disconnects), "the server kept streaming to nobody"


def test_a_request_past_its_time_limit_is_closed_and_its_work_counted(tmp_path):
    with ScriptedServer([endless(0.05)]) as srv:
        client = recorder(srv, tmp_path)
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout, match="time limit") as info:
            client.complete(request(10_000, timeout_s=0.6))
        assert time.monotonic() - t0 < 3
        assert wait_for(lambda: srv.disconnects)
        assert len(srv.requests) == 1  # a timeout at the end of the time limit is not retried
    abandoned = info.value.abandoned
    assert abandoned.requests == 1 and abandoned.tokens > 0 and abandoned.seconds > 0.4
    spent = client.budget.usage()
    assert spent["abandoned_requests"] == 1 and spent["abandoned_tokens"] == abandoned.tokens
    log = events(tmp_path / "llm" / "requests.jsonl")
    assert log[-1]["event"] == "error" and log[-1]["abandoned"]["tokens"] == abandoned.tokens


def test_keep_alive_comments_do_not_outlast_the_time_limit():
    with ScriptedServer([keep_alive(30)]) as srv:
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout, match="time limit"):
            OpenAICompatibleClient("m", base_url=srv.url, timeout_s=5, retry=FAST).complete(request(timeout_s=1.0))
        assert time.monotonic() - t0 < 3


def test_an_error_event_inside_the_stream_is_a_server_error(tmp_path):
    with ScriptedServer([error_event("the slot was cancelled")] * 2) as srv:
        client = recorder(srv, tmp_path)
        with pytest.raises(LLMServerError, match="mid-reply: the slot was cancelled") as info:
            client.complete(request())
    assert info.value.abandoned.requests == 2  # retried once, both counted
    assert events(tmp_path / "llm" / "requests.jsonl")[-1]["event"] == "error"


def test_a_slow_first_byte_within_the_timeout_is_waited_for_and_beyond_it_retried_once():
    with ScriptedServer([delay(0.4, "late but fine")]) as srv:
        seen = []
        reply = OpenAICompatibleClient("m", base_url=srv.url, timeout_s=2, retry=FAST).complete(
            request(progress=lambda tokens, seconds: seen.append(tokens))
        )
    assert reply.text == "late but fine" and seen and seen[-1] == 3
    with ScriptedServer([delay(3, "too late"), delay(3, "too late"), "never asked"]) as srv:
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout, match="silent for 0.3 s") as info:
            OpenAICompatibleClient("m", base_url=srv.url, timeout_s=0.3, retry=FAST).complete(request())
        assert time.monotonic() - t0 < 2.5 and len(srv.requests) == 2
    assert info.value.abandoned.requests == 2


def test_latency_covers_every_attempt():
    with ScriptedServer([status(429, retry_after=0.3), "ok"]) as srv:
        reply = OpenAICompatibleClient("m", base_url=srv.url, timeout_s=2, retry=FAST).complete(request())
    assert reply.attempts == 2 and reply.latency_s >= 0.3 and reply.abandoned_requests == 1


def test_an_unstreamed_timeout_is_not_retried():
    with ScriptedServer([delay(2, "late"), "never asked"]) as srv:
        client = OpenAICompatibleClient("m", base_url=srv.url, timeout_s=0.3, retry=FAST, stream=False)
        with pytest.raises(LLMTimeout):
            client.complete(request())
        assert len(srv.requests) == 1


def test_a_prompt_the_server_finds_too_long_is_a_context_error():
    message = "the request exceeds the available context size, try increasing it"
    with ScriptedServer([status(400, message)]) as srv:
        with pytest.raises(LLMContextError, match="context size"):
            OpenAICompatibleClient("m", base_url=srv.url, retry=FAST).complete(request())
        assert len(srv.requests) == 1


def test_a_prompt_that_cannot_fit_is_not_sent_and_a_large_budget_is_shrunk(tmp_path):
    with ScriptedServer(["short"]) as srv:
        client = recorder(srv, tmp_path, max_context=MIN_COMPLETION + 100)
        with pytest.raises(LLMContextError, match="not sent.*context"):
            client.complete(ChatRequest(model="m", messages=({"role": "user", "content": "x" * 3000},), max_tokens=500))
        assert srv.requests == []
        client.complete(request(max_tokens=100_000))
        assert srv.requests[0]["max_tokens"] <= MIN_COMPLETION + 100


def test_the_server_identity_is_part_of_the_cache_key(tmp_path):
    with ScriptedServer(["from model a", "from model b"]) as srv:
        srv.model_id = "gguf-a"
        assert recorder(srv, tmp_path).complete(request()).text == "from model a"
        assert recorder(srv, tmp_path).complete(request()).cached  # same server, same model: cached
        srv.model_id = "gguf-b"  # another model behind the same alias
        reply = recorder(srv, tmp_path).complete(request())
        assert not reply.cached and reply.text == "from model b"
    servers = json.loads((tmp_path / "llm" / "cache" / "servers.json").read_text())
    assert [i["reported"]["id"] for i in servers["m"]] == ["gguf-a", "gguf-b"]  # both kept: a shared cache
    cache = tmp_path / "llm" / "cache"
    replay = RecordingClient(None, log_path=tmp_path / "r.jsonl", cache_dir=cache, model="m", mode="replay")
    assert replay.complete(request()).text == "from model b"  # the newest recording first


def test_a_budgetless_request_that_cannot_fit_is_refused_and_transcript_keys_match_the_log(tmp_path, checker):
    with ScriptedServer([]) as srv:
        client = recorder(srv, tmp_path / "a", max_context=MIN_COMPLETION + 10)
        with pytest.raises(LLMContextError):
            client.complete(ChatRequest(model="m", messages=({"role": "user", "content": "x" * 600},)))
        assert srv.requests == []
    with ScriptedServer([analysis_reply(), code_reply(), review_reply()]) as srv:
        out = tmp_path / "b"
        assert generate(recorder(srv, out, max_context=100_000), ASSEMBLY, out, checker=checker).ok
    logged = [e["key"] for e in events(out / "llm" / "requests.jsonl")]
    transcript = [e["key"] for e in events(out / "llm" / "rounds.jsonl") if e["event"] == "reply"]
    assert transcript == logged


# ---------------------------------------------------------------------------------------------- the pipeline
def test_a_cut_reply_is_reported_as_cut_and_the_repair_asks_for_a_shorter_one(tmp_path, checker):
    replies = [
        analysis_reply(),
        cut("```python\ndef robot_policy(robot_id):\n    x = (1 +"),
        code_reply(),
        review_reply(),
    ]
    with ScriptedServer(replies) as srv:
        result = generate(recorder(srv, tmp_path), ASSEMBLY, tmp_path, checker=checker)
    assert result.ok and result.rounds == 2
    repair = srv.requests[2]["messages"][-1]["content"]
    assert f"{STAGE_MAX_TOKENS['generation']:,}-token budget" in repair and "shorter" in repair
    rounds = [e for e in events(tmp_path / "llm" / "rounds.jsonl") if e["event"] == "round"]
    assert "stopped at the 3,072-token budget" in rounds[0]["problems"][0]["message"]


def test_cut_replies_end_the_run_with_the_cut_named(tmp_path, checker):
    with ScriptedServer([analysis_reply()] + [cut("I will now explain at length")] * 2) as srv:
        options = GenerationOptions(max_repairs=1, max_tokens=200)
        result = generate(recorder(srv, tmp_path), ASSEMBLY, tmp_path, options, checker=checker)
    assert not result.ok and "stopped at the 200-token budget" in result.failure
    assert all(body["max_tokens"] == 200 for body in srv.requests)


def test_repair_rounds_carry_the_latest_code_not_the_history(tmp_path, checker):
    bad = code_reply(reward="def compute_reward(robot_id):\n    return undefined_name\n")
    with ScriptedServer([analysis_reply(), bad, bad, bad]) as srv:
        result = generate(
            recorder(srv, tmp_path), ASSEMBLY, tmp_path, GenerationOptions(max_repairs=2), checker=checker
        )
    assert not result.ok and result.rounds == 3
    first, second, third = (srv.requests[i]["messages"] for i in (1, 2, 3))
    assert len(second) == len(first) + 2 and len(third) == len(second)  # task + latest reply + problems
    assert third[-2]["role"] == "assistant" and "undefined_name" in third[-2]["content"]


def test_a_timeout_names_its_stage_and_the_round_count_is_what_was_answered(tmp_path, checker):
    bad = code_reply(reward="def compute_reward(robot_id):\n    return undefined_name\n")
    with ScriptedServer([analysis_reply(), bad, delay(3, "late"), delay(3, "late")]) as srv:
        client = recorder(srv, tmp_path, timeout_s=0.3)
        with pytest.raises(LLMTimeout, match="at generation round 2.*transcript") as info:
            generate(client, ASSEMBLY, tmp_path, checker=checker)
    partial = info.value.result
    assert partial.rounds == 1 and partial.stage == "generation.1" and partial.usage["abandoned_requests"] == 2
    aborted = events(tmp_path / "llm" / "rounds.jsonl")[-1]
    assert aborted["event"] == "aborted" and aborted["rounds"] == 1


def test_the_generation_stops_at_its_wall_clock_budget(tmp_path, checker):
    with ScriptedServer([analysis_reply(), endless(0.05)]) as srv:
        t0 = time.monotonic()
        with pytest.raises(LLMTimeout, match="generation round 1"):
            generate(recorder(srv, tmp_path), ASSEMBLY, tmp_path, GenerationOptions(max_seconds=1.0), checker=checker)
        assert time.monotonic() - t0 < 4
        assert wait_for(lambda: srv.disconnects)


def test_temperature_and_seed_are_sent_and_recorded(tmp_path, checker):
    with ScriptedServer([analysis_reply(), code_reply(), review_reply()]) as srv:
        result = generate(recorder(srv, tmp_path), ASSEMBLY, tmp_path, GenerationOptions(sample=3), checker=checker)
    assert result.ok
    assert {(b["temperature"], b["seed"]) for b in srv.requests} == {(1.0, 3)}
    provenance = read_meta(tmp_path).provenance
    assert provenance["sampling"] == {"temperature": 1.0, "seed": 3}
    assert provenance["max_tokens"]["generation"] == STAGE_MAX_TOKENS["generation"]
    assert provenance["server"]["base_url"] == srv.url


def test_a_syntax_error_is_reported_once():
    text = "```python\ndef robot_policy(robot_id):\n    return 0\n\ndef compute_reward(robot_id):\n    y = (1 +\n```"
    with pytest.raises(ReplyFormatError) as info:
        extract_python(text, ("robot_policy", "compute_reward"))
    assert str(info.value).count("was never closed") == 1


# ---------------------------------------------------------------------------------------------- the commands
def app() -> typer.Typer:
    from lamarl.cli.generate import register

    application = typer.Typer()
    register(application)
    application.command("noop")(lambda: None)
    return application


def test_generate_json_on_failure_and_a_replay_leaves_the_recording_alone(tmp_path):
    out = tmp_path / "bundle"
    base = ["generate", "--model", "m", "-o", str(out), "--json"]
    with ScriptedServer([analysis_reply(), delay(3, "late"), delay(3, "late")]) as srv:
        res = CliRunner().invoke(app(), [*base, "--base-url", srv.url, "--timeout", "0.3"])
    assert isinstance(res.exception, LLMTimeout) and "generation round 1" in str(res.exception)
    doc = json.loads(res.stdout)
    assert doc["status"] == "aborted" and doc["stage"] == "generation.0" and "LLMTimeout" in doc["error"]
    assert doc["transcript"].endswith("rounds.jsonl") and doc["usage"]["abandoned_requests"] == 2

    with ScriptedServer([analysis_reply(), code_reply(), review_reply()]) as srv:
        res = CliRunner().invoke(app(), [*base, "--base-url", srv.url])
    assert res.exit_code == 0, res.output
    recorded = (out / "llm" / "requests.jsonl").read_text(), (out / "llm" / "rounds.jsonl").read_text()
    res = CliRunner().invoke(app(), [*base, "--replay"])
    assert res.exit_code == 0, res.output
    assert ((out / "llm" / "requests.jsonl").read_text(), (out / "llm" / "rounds.jsonl").read_text()) == recorded
    replays = list((out / "llm" / "replays").glob("*/rounds.jsonl"))
    assert len(replays) == 1 and json.loads(res.stdout)["usage"]["cached_requests"] == 3


def test_defaults_end_a_silent_server_within_two_minutes():
    import inspect

    defaults = inspect.signature(open_client).parameters
    timeout, retries = defaults["timeout_s"].default, defaults["retries"].default
    assert timeout * (1 + retries) + RetryPolicy().max_delay_s < 120


def test_ablation_counts_abandoned_work_and_exits_non_zero_when_trials_are_lost(tmp_path):
    from lamarl.cli.experiment import experiment_app

    def responder(body):
        prompt = body["messages"][-1]["content"]
        if "review_output" in prompt:
            return official_review_reply()
        if body.get("seed") == 1:  # trial 1 never answers
            return delay(3, "late")
        return official_reply()

    out = tmp_path / "ablation"
    args = ["prompt-ablation", "--model", "m", "--trials", "2", "--concurrency", "1", "--conditions", "full"]
    with ScriptedServer(responder=responder) as srv:
        res = CliRunner().invoke(
            experiment_app, [*args, "--base-url", srv.url, "-o", str(out), "--timeout", "0.3", "--json"]
        )
    assert res.exit_code == 1, res.output
    doc = json.loads(res.stdout)
    row = doc["rows"][0]
    assert doc["unfinished"] == 1 and row["trials"] == 1 and row["lost"] == 1
    assert row["abandoned_requests"] == 2 and row["abandoned_seconds"] > 0.4
    lost = [json.loads(line) for line in (out / "lost.jsonl").read_text().splitlines()]
    assert lost[0]["trial"] == 1 and lost[0]["usage"]["abandoned_requests"] == 2
    assert "abandoned (requests / tokens / s)" in (out / "table.md").read_text()
