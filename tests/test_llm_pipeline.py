"""The generation pipeline end to end: a scripted OpenAI-compatible server on 127.0.0.1, the real ``openai``
client, the real safe loader. Good replies give a valid bundle; every kind of bad reply gives the right
repair round or a clear error, and the logs keep everything. Also: prompts, reply parsing, the CLI."""

from __future__ import annotations

import json

import pytest
import typer
from llm_server import (
    ScriptedServer,
    analysis_reply,
    code_reply,
    delay,
    official_reply,
    official_review_reply,
    paper_sources,
    review_reply,
    status,
)
from pydantic import ValidationError
from typer.testing import CliRunner

from lamarl.errors import ConfigError
from lamarl.functions.api import render_api_section
from lamarl.functions.bundle import check_bundle, read_meta, sample_snapshots
from lamarl.functions.safety import Limits
from lamarl.llm import prompts
from lamarl.llm.client import LLMTimeout, OpenAICompatibleClient, ReplayMiss, RetryPolicy
from lamarl.llm.parse import (
    ReplyFormatError,
    as_bool,
    drop_stubs,
    extract_json,
    extract_python,
    fenced_blocks,
    split_functions,
    strip_think,
)
from lamarl.llm.pipeline import (
    GenerationFailed,
    GenerationOptions,
    HumanDecision,
    SandboxChecker,
    generate,
    parse_official_review,
)
from lamarl.llm.recording import RecordingClient
from lamarl.llm.tasks import ASSEMBLY, get_task

ENTRIES = ("robot_policy", "compute_reward")
HALLUCINATED = """def robot_policy(robot_id):
    return np.clip(get_swarm_centroid(robot_id), -1.0, 1.0)
"""
HOSTILE = """def compute_reward(robot_id):
    classes = ().__class__.__bases__[0].__subclasses__()
    return 0
"""
LOOPING = """def compute_reward(robot_id):
    while True:
        pass
"""


@pytest.fixture(scope="module")
def checker():
    return SandboxChecker(
        snapshots=sample_snapshots(2, 0), limits=Limits(wall_seconds=10.0, cpu_seconds=2.0)
    )  # wall time is loose: CI shares its cores


def run(srv, tmp_path, checker, options=GenerationOptions(), human=None, name="out", timeout_s=5.0, **retry):
    out = tmp_path / name
    inner = OpenAICompatibleClient(
        "test-model", base_url=srv.url, timeout_s=timeout_s, retry=RetryPolicy(base_delay_s=0.01, **retry)
    )
    client = RecordingClient(inner, log_path=out / "llm" / "requests.jsonl", cache_dir=out / "llm" / "cache")
    return generate(client, ASSEMBLY, out, options, checker=checker, human=human), out


def events(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def last_user(srv, i) -> str:
    return srv.user_messages(i)[-1]


# ---------------------------------------------------------------------------------------------- prompts
def test_prompt_parts_and_ablations():
    full = prompts.stages_opening(ASSEMBLY, "robot", no_cot=False, no_api=False)
    text = full.messages[1]["content"]
    assert render_api_section("robot") in text
    assert "interior of those unoccupied cells" in text and "1. What constraints" in text
    assert {"environment.assembly", "task.assembly", "cot.general", "cot.assembly", "api.robot"} <= set(full.parts)
    no_cot = prompts.stages_opening(ASSEMBLY, "robot", no_cot=True, no_api=False).messages[1]["content"]
    assert "1. What constraints" not in no_cot and '"basic_skills"' in no_cot
    no_api = prompts.stages_opening(ASSEMBLY, "batched", no_cot=False, no_api=True)
    assert "get_neighbor_id_list" not in no_api.messages[1]["content"] and "api.batched" not in no_api.parts
    official = prompts.official_generation_prompt(ASSEMBLY, "robot", no_cot=False, no_api=False).messages[0]["content"]
    assert "### Reasoning" in official and "def compute_reward(robot_id)" in official
    assert "key_task_sub_goal" in official and "basic_capabilities" in official and "5. Inside the region" in official
    with pytest.raises(ConfigError, match="unknown task"):
        get_task("bridging")


def test_options_are_validated():
    with pytest.raises(ValidationError, match="protocol"):
        GenerationOptions(protocol="magic")
    with pytest.raises(ConfigError, match="official protocol"):
        GenerationOptions(protocol="official", review="human")
    with pytest.raises(ValidationError, match="max_repairs"):
        GenerationOptions(max_repairs=-1)
    with pytest.raises(ValidationError, match="extra"):
        GenerationOptions(max_repair=1)  # a misspelt option is refused, not ignored


# ---------------------------------------------------------------------------------------------- parsing
def test_think_and_fences():
    assert strip_think("<think>x = 1</think>answer") == "answer"
    assert strip_think("reasoning only the server kept</think>answer") == "answer"
    assert strip_think("answer<think>cut off") == "answer"
    blocks = fenced_blocks("a\n```Python title\nx = 1\n```\n~~~json\n{}\n~~~\n```py\nunclosed = 2\n")
    assert [(b.lang, b.body.strip(), b.closed) for b in blocks] == [
        ("python", "x = 1", True),
        ("json", "{}", True),
        ("py", "unclosed = 2", False),
    ]


def test_extract_python_variants():
    p, r = paper_sources()
    two_blocks = f"```python\nimport numpy as np\n{p}```\ntext\n```python\n{r}```"
    source = extract_python(two_blocks, ENTRIES)
    assert "import" not in source and "def robot_policy" in source and "def compute_reward" in source
    bare = f"Sure:\n{p}\n{r}\n```"  # a closing fence without an opening one
    assert "def compute_reward" in extract_python(bare, ENTRIES)
    with pytest.raises(ReplyFormatError, match="no Python code"):
        extract_python("I cannot help with that.", ENTRIES)
    with pytest.raises(ReplyFormatError, match="does not define robot_policy"):
        extract_python("```python\ndef policy(i):\n    return 0\n```", ENTRIES)
    with pytest.raises(ReplyFormatError, match="does not parse"):
        extract_python("```python\ndef robot_policy(i)\n    return 0\n```", ENTRIES)


def test_split_functions_keeps_helpers_and_last_definition():
    src = (
        "GAIN = 2.0\n\ndef helper(x):\n    return GAIN * x\n\ndef robot_policy(i):\n    return 0\n\n"
        "def compute_reward(i):\n    return helper(1)\n\ndef robot_policy(i):\n    return helper(i)\n"
    )
    parts = split_functions(src, ENTRIES)
    assert "compute_reward" not in parts["robot_policy"] and "return helper(i)" in parts["robot_policy"]
    assert "return 0" not in parts["robot_policy"] and "GAIN = 2.0" in parts["robot_policy"]
    assert "robot_policy" not in parts["compute_reward"] and "def helper" in parts["compute_reward"]
    stubbed = drop_stubs(
        'def is_within_target_region(i):\n    """stub"""\n\ndef f():\n    return 1\n', ["is_within_target_region"]
    )
    assert "is_within_target_region" not in stubbed and "def f" in stubbed


def test_extract_json_never_evaluates():
    assert extract_json('text {"a": 1} more', ("a",)) == {"a": 1}
    assert extract_json('```json\n{"b": [1, 2]}\n```\n{"a": 0}', ("b",)) == {"b": [1, 2]}
    with pytest.raises(ReplyFormatError, match="no valid JSON"):
        extract_json("```json\n{'a': __import__('os').getcwd()}\n```", ("a",))
    with pytest.raises(ReplyFormatError, match="without the keys a"):
        extract_json('{"b": 1}', ("a",))
    assert as_bool("True") is True and as_bool("false.") is False and as_bool("maybe") is None
    with pytest.raises(ReplyFormatError, match="lacks"):
        parse_official_review('{"review_output": [{"is_policy_function_ok": "true"}]}')


# ---------------------------------------------------------------------------------------------- stages protocol
def test_good_replies_give_a_valid_bundle_and_replay_reproduces_it(tmp_path, checker):
    with ScriptedServer([analysis_reply(), code_reply(think=True), review_reply()]) as srv:
        result, out = run(srv, tmp_path, checker)
    assert result.ok and result.rounds == 1 and result.failure is None
    assert check_bundle(out, n_states=2).ok
    meta = read_meta(out)
    assert meta.mode == "robot" and meta.key_sub_goals[0] == "within the target region"
    prov = meta.provenance
    assert (
        prov["model"] == "test-model" and prov["protocol"] == "stages" and prov["review_verdict"]["policy_ok"] is True
    )
    assert prov["ablation"] == {"no_cot": False, "no_api": False} and len(prov["prompt_hash"]) == 64
    assert prov["prompt_parts"]["api.robot"] == prompts.api_part("robot").version
    assert "<think>" not in (out / "policy.py").read_text()
    assert [e["tag"] for e in events(out / "llm" / "requests.jsonl")] == ["analysis.0", "generation.0", "review.0"]
    assert "Now write the functions" in last_user(srv, 1)
    replay = RecordingClient(
        None, log_path=tmp_path / "replay.jsonl", cache_dir=out / "llm" / "cache", mode="replay", model="test-model"
    )
    again = generate(replay, ASSEMBLY, tmp_path / "again", checker=checker)
    assert again.ok and again.prompt_hash == result.prompt_hash
    for name in ("policy.py", "reward.py"):
        assert (tmp_path / "again" / name).read_text() == (out / name).read_text()
    with pytest.raises(ReplayMiss):
        generate(replay, ASSEMBLY, tmp_path / "other", GenerationOptions(sample=1), checker=checker)


@pytest.mark.parametrize(
    "bad_reply, feedback",
    [
        ("I would rather describe the idea in words.", "contains no Python code"),
        (
            "```python\ndef policy(robot_id):\n    return np.zeros(2)\n\ndef reward(robot_id):\n    return 0\n```",
            "does not define robot_policy, compute_reward",
        ),
        ("```python\ndef robot_policy(robot_id)\n    return np.zeros(2)\n```", "does not parse"),
        (code_reply(policy=HALLUCINATED), "get_swarm_centroid"),
        (code_reply(reward=HOSTILE), "UnsafeCode"),
        (code_reply(reward=LOOPING), "Timeout"),
    ],
    ids=["no-code", "wrong-names", "syntax-error", "hallucinated-api", "hostile", "infinite-loop"],
)
def test_bad_code_gets_a_repair_round(tmp_path, checker, bad_reply, feedback):
    with ScriptedServer([analysis_reply(), bad_reply, code_reply(), review_reply()]) as srv:
        result, out = run(srv, tmp_path, checker)
    assert result.ok and result.rounds == 2
    repair = last_user(srv, 2)
    assert "have these problems" in repair and feedback in repair
    rounds = [e for e in events(out / "llm" / "rounds.jsonl") if e["event"] == "round"]
    assert feedback in json.dumps(rounds[0]["problems"]) and rounds[1]["accepted"]


def test_malformed_analysis_json_is_sent_back(tmp_path, checker):
    broken = '```json\n{"constraints": [{"name": "x", "kind": "basic"}], "basic_skills": ["a"], "key_sub_goals": ["b"],}\n```'
    wrong_schema = '```json\n{"constraints": [], "basic_skills": [], "key_sub_goals": ["b"]}\n```'
    with ScriptedServer([broken, wrong_schema, analysis_reply(), code_reply(), review_reply()]) as srv:
        result, _ = run(srv, tmp_path, checker)
    assert result.ok
    assert "no valid JSON" in last_user(srv, 1) and "could not be used" in last_user(srv, 1)
    assert "does not match the requested form" in last_user(srv, 2)


def test_a_false_review_is_acted_on(tmp_path, checker):
    fixed = paper_sources()[1].replace("no_collision = True", "no_collision = True  # checked below")
    with ScriptedServer(
        [
            analysis_reply(),
            code_reply(),
            review_reply(reward_ok=False, issue="no collision check"),
            code_reply(reward=fixed),
            '{"policy_ok": "true", "reward_ok": "true"}',
        ]
    ) as srv:
        result, out = run(srv, tmp_path, checker)
    assert result.ok and result.rounds == 2
    repair = last_user(srv, 3)
    assert "compute_reward does not check the sub-goal: no collision" in repair and "no collision check" in repair
    assert read_meta(out).provenance["review_verdict"]["reward_ok"] is True


def test_repairs_run_out_with_nothing_lost(tmp_path, checker):
    replies = [analysis_reply(), "no code 1", "no code 2", "no code 3"]
    with ScriptedServer(replies) as srv:
        result, out = run(srv, tmp_path, checker, GenerationOptions(max_repairs=2))
    assert not result.ok and "after 2 repair rounds" in result.failure and result.rounds == 3
    assert not (out / "bundle.json").exists()
    logged = [e["reply"] for e in events(out / "llm" / "requests.jsonl")]
    assert logged == replies
    assert len([e for e in events(out / "llm" / "rounds.jsonl") if e["event"] == "round"]) == 3


def test_no_cot_skips_analysis_and_reads_the_plan(tmp_path, checker):
    plan = '```json\n{"basic_skills": ["attraction"], "key_sub_goals": ["in region"]}\n```'
    with ScriptedServer([code_reply(), code_reply() + plan, review_reply()]) as srv:
        result, out = run(srv, tmp_path, checker, GenerationOptions(no_cot=True))
    assert result.ok and result.rounds == 2 and "basic_skills" in last_user(srv, 1)
    meta = read_meta(out)
    assert meta.basic_skills == ["attraction"] and meta.provenance["ablation"]["no_cot"] is True


def test_rate_limit_then_success_and_timeout(tmp_path, checker):
    with ScriptedServer(
        [status(429, retry_after=0.01), analysis_reply(), status(503), code_reply(), review_reply()]
    ) as srv:
        result, out = run(srv, tmp_path, checker)
    assert result.ok and len(srv.requests) == 5
    with ScriptedServer([analysis_reply()] + [delay(1.0, "late")] * 2) as srv:
        with pytest.raises(LLMTimeout):
            run(srv, tmp_path, checker, name="slow", timeout_s=0.3, max_attempts=2)
    log = events(tmp_path / "slow" / "llm" / "requests.jsonl")
    assert [e["event"] for e in log] == ["reply", "error"] and "LLMTimeout" in log[1]["error"]
    assert events(tmp_path / "slow" / "llm" / "rounds.jsonl")[-1]["event"] == "aborted"


class Reviewer:
    def __init__(self, *decisions):
        self.decisions = list(decisions)
        self.seen = []

    def __call__(self, policy, reward, verdict, problems):
        self.seen.append((policy, verdict, [str(p) for p in problems]))
        return self.decisions.pop(0)


def test_human_review(tmp_path, checker):
    opts = GenerationOptions(review="human")
    good = [analysis_reply(), code_reply(), review_reply(policy_ok=False)]
    with ScriptedServer(good) as srv:
        result, _ = run(
            srv, tmp_path, checker, opts, human=Reviewer(HumanDecision("reject", comment="not today")), name="r"
        )
    assert not result.ok and "not today" in result.failure
    policy, reward = paper_sources()
    edited = policy.replace("2.0 * offset / distance", "1.5 * offset / distance")
    human = Reviewer(
        HumanDecision("edit", policy_source="def robot_policy(robot_id):\n    return nope\n"),
        HumanDecision("edit", policy_source=edited),
    )
    with ScriptedServer(good) as srv:
        result, out = run(srv, tmp_path, checker, opts, human=human, name="e")
    assert result.ok and "1.5 * offset" in (out / "policy.py").read_text()
    assert human.seen[0][1].policy_ok is False and "nope" in human.seen[1][2][0]
    prov = read_meta(out).provenance
    assert prov["author"] == "llm, edited by a human" and prov["review_verdict"]["reviewer"] == "human (edited)"
    human = Reviewer(HumanDecision("repair", comment="use a gain of 1"), HumanDecision("accept"))
    with ScriptedServer(good + [code_reply(policy=edited), review_reply()]) as srv:
        result, _ = run(srv, tmp_path, checker, opts, human=human, name="p")
    assert result.ok and result.rounds == 2 and "use a gain of 1" in last_user(srv, 3)


# ---------------------------------------------------------------------------------------------- official protocol
def test_official_protocol(tmp_path, checker):
    opts = GenerationOptions(protocol="official")
    with ScriptedServer([official_reply(), official_review_reply(reward_ok="false")]) as srv:
        result, out = run(srv, tmp_path, checker, opts)
    assert result.ok and check_bundle(out, n_states=2).ok
    assert "def compute_reward" not in (out / "policy.py").read_text()
    assert "def robot_policy" not in (out / "reward.py").read_text()
    verdict = read_meta(out).provenance["review_verdict"]
    assert verdict["reward_ok"] is False and "not acted on" in verdict["reviewer"]
    assert len(srv.requests) == 2 and "### Reasoning" in last_user(srv, 0) and "review_output" in last_user(srv, 1)
    assert read_meta(out).basic_skills[0] == "movement towards the target region"
    python_literal = official_reply().replace('{"key_task_sub_goal"', "{'key_task_sub_goal'")
    with ScriptedServer([python_literal, official_reply(), "not json", official_review_reply()]) as srv:
        result, out = run(srv, tmp_path, checker, opts, name="retry")
    assert result.ok and len(srv.requests) == 4
    assert srv.requests[0]["messages"] == srv.requests[1]["messages"]  # re-asked, not appended to
    with ScriptedServer([official_reply(reward=LOOPING), "unused"]) as srv:
        result, out = run(srv, tmp_path, checker, opts, name="invalid")
    assert not result.ok and "Timeout" in result.failure and len(srv.requests) == 1


# ---------------------------------------------------------------------------------------------- CLI
def test_generate_command(tmp_path):
    from lamarl.cli.generate import register

    app = typer.Typer()
    register(app)
    app.command("noop")(lambda: None)  # a second command keeps "generate" a sub-command
    out = tmp_path / "bundle"
    with ScriptedServer([analysis_reply(), code_reply(), review_reply()]) as srv:
        res = CliRunner().invoke(app, ["generate", "--base-url", srv.url, "--model", "m", "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["ok"] and doc["bundle_dir"] == str(out) and doc["budget"]["requests"] == 3
    res = CliRunner().invoke(app, ["generate", "--replay", "--model", "m", "-o", str(out), "--json"])
    assert res.exit_code == 0 and json.loads(res.stdout)["usage"]["cached_requests"] == 3
    res = CliRunner().invoke(app, ["generate", "--replay", "--model", "other-model", "-o", str(out)])
    assert isinstance(res.exception, ReplayMiss)
    with ScriptedServer(["no code"] * 3) as srv:
        res = CliRunner().invoke(
            app,
            [
                "generate",
                "--base-url",
                srv.url,
                "--model",
                "m",
                "-o",
                str(tmp_path / "f"),
                "--no-cot",
                "--max-repairs",
                "1",
            ],
        )
    assert isinstance(res.exception, GenerationFailed) and "no acceptable functions" in str(res.exception)


# ---------------------------------------------------------------------------------------------- answered by hand
def _answer(directory, replies, stop):
    """A person at the folder: answers request-N.md with reply-N.md (written, then renamed) in order."""
    import time as _time

    n = 0
    while not stop.is_set() and n < len(replies):
        if (directory / f"request-{n + 1}.md").is_file():
            n += 1
            tmp = directory / f"reply-{n}.tmp"
            tmp.write_text(replies[n - 1])
            tmp.rename(directory / f"reply-{n}.md")
        _time.sleep(0.05)


@pytest.mark.slow
def test_answer_dir_generates_from_replies_written_to_files_and_reuses_them(tmp_path):
    import threading

    from lamarl.cli import app as cli_app

    answers, out = tmp_path / "answers", tmp_path / "bundle"
    stop = threading.Event()
    person = threading.Thread(target=_answer, args=(answers, [analysis_reply(), code_reply(), review_reply()], stop))
    person.start()
    try:
        args = ["generate", "--answer-dir", str(answers), "-o", str(out), "--mode", "robot", "--json"]
        result = CliRunner().invoke(cli_app, args)
    finally:
        stop.set()
        person.join()
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["status"] == "ok" and doc["usage"]["requests"] == 3
    first = (answers / "request-1.md").read_text()
    assert "## system" in first and "## user" in first and "reply-1.md" in first
    assert json.loads((answers / "request-1.json").read_text())["messages"][0]["role"] == "system"
    provenance = read_meta(out).provenance
    assert provenance["model"] == "manual" and provenance["server"]["base_url"] == "answer-dir"
    # the same requests again (another bundle folder, so no reply cache): the answered files serve them
    again = CliRunner().invoke(
        cli_app,
        ["generate", "--answer-dir", str(answers), "-o", str(tmp_path / "again"), "--mode", "robot", "--json"],
    )
    assert again.exit_code == 0, again.output
    assert json.loads(again.stdout)["status"] == "ok"
    assert sorted(p.name for p in answers.glob("request-*.json")) == [f"request-{i}.json" for i in (1, 2, 3)]


def test_answer_dir_waits_no_longer_than_the_generation_may(tmp_path):
    from lamarl.llm.client import AnswerDirClient, ChatRequest

    client = AnswerDirClient(tmp_path / "a")
    request = ChatRequest(
        model="manual", messages=({"role": "user", "content": "hi"},), tag="analysis.0", timeout_s=0.3
    )
    with pytest.raises(LLMTimeout, match="reply-1.md"):
        client.complete(request)
    (tmp_path / "a" / "reply-1.md").write_text("hello")  # answered late: the same request keeps its number
    assert client.complete(request).text == "hello"
    assert not (tmp_path / "a" / "request-2.json").exists()
