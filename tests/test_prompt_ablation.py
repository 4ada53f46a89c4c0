"""The prompt-ablation harness (Table II) against a scripted server whose replies depend on the prompt:
the full prompt gets the reference functions, the no-API prompt hallucinated APIs, the no-CoT prompt a
reward without the collision check, and neither gets no code. Judged automatically, resumable, replayable."""

from __future__ import annotations

import json
import shutil

import pytest
import typer
from llm_server import ScriptedServer, official_reply, official_review_reply, paper_sources
from typer.testing import CliRunner

from lamarl.errors import ConfigError
from lamarl.experiments.prompt_ablation import AblationConfig, run_prompt_ablation, wilson_interval
from lamarl.functions.bundle import sample_snapshots
from lamarl.functions.judge import Judge, JudgeConfig
from lamarl.functions.safety import Limits
from lamarl.llm.client import BudgetExceeded, OpenAICompatibleClient, RetryPolicy
from lamarl.llm.pipeline import SandboxChecker
from lamarl.llm.recording import Budget, RecordingClient

NO_COLLISION_CHECK = paper_sources()[1].replace(
    "if in_region and no_collision and at_interior", "if in_region and at_interior"
)
HALLUCINATED = "def robot_policy(robot_id):\n    return np.clip(get_swarm_centroid(robot_id), -1.0, 1.0)\n"


def responder(body: dict):
    prompt = body["messages"][-1]["content"]
    if "review_output" in prompt:
        return official_review_reply()
    has_api, has_cot = "## Robot APIs" in prompt, "Work through the following considerations" in prompt
    if has_api and has_cot:
        return official_reply()
    if has_cot:
        return official_reply(policy=HALLUCINATED)
    if has_api:
        return official_reply(reward=NO_COLLISION_CHECK)
    return "### Reasoning\nI would not know which functions exist."


@pytest.fixture(scope="module")
def judge():
    return Judge("paper", JudgeConfig(closed_loop_steps=60, flips_per_goal=12))


@pytest.fixture(scope="module")
def checker():
    return SandboxChecker(
        snapshots=sample_snapshots(2, 0), limits=Limits(wall_seconds=10.0, cpu_seconds=2.0)
    )  # wall time is loose: CI shares its cores


CONFIG = AblationConfig(model="test-model", trials=2, concurrency=4, max_repairs=0)


def recorder(out, url=None, mode="cache", cache=None, **budget):
    inner = (
        None
        if url is None
        else OpenAICompatibleClient("test-model", base_url=url, timeout_s=5, retry=RetryPolicy(base_delay_s=0.01))
    )
    return RecordingClient(
        inner,
        log_path=out / "llm" / "requests.jsonl",
        cache_dir=cache or out / "llm" / "cache",
        mode=mode,
        budget=Budget(**budget),
        model="test-model",
    )


@pytest.mark.slow
def test_ablation_table_resume_and_replay(tmp_path, judge, checker):
    out = tmp_path / "run"
    with ScriptedServer(responder=responder) as srv:
        report = run_prompt_ablation(recorder(out, srv.url), out, CONFIG, judge=judge, checker=checker)
        sent = len(srv.requests)
        rows = {r.condition: r for r in report.rows}
        assert [rows[c].successes for c in ("full", "no_api", "no_cot", "no_api_no_cot")] == [2, 0, 0, 0]
        assert [rows[c].generated for c in ("full", "no_api", "no_cot", "no_api_no_cot")] == [2, 0, 2, 0]
        assert rows["full"].review_passed == 2 and rows["full"].trials == 2 and rows["full"].prompt_tokens > 0
        assert (rows["full"].ci_low, rows["full"].ci_high) == pytest.approx(wilson_interval(2, 2))
        assert rows["full"].paper_success_rate == 0.685 and rows["full"].cost_usd is None
        assert sent == 2 * 2 + 2 * 1 + 2 * 2 + 2 * 1  # bundles are reviewed; no bundle, no review
        table = (out / "table.md").read_text()
        assert "| Full prompt | 2 | 100.0 % |" in table and "(1) and (2)" in table
        assert json.loads((out / "table.json").read_text())["rows"][0]["successes"] == 2
        records = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
        no_cot = [r for r in records if r["condition"] == "no_cot"][0]
        assert no_cot["generated"] and not no_cot["success"] and "'collision' sub-goal" in json.dumps(no_cot["judge"])

        again = run_prompt_ablation(recorder(out, srv.url), out, CONFIG, judge=judge, checker=checker)
        assert len(srv.requests) == sent and again.to_dict()["rows"] == report.to_dict()["rows"]

        lines = (out / "results.jsonl").read_text().splitlines()
        (out / "results.jsonl").write_text("\n".join(lines[:-1]) + "\n" + lines[-1][:20])  # a crash mid-write
        resumed = run_prompt_ablation(recorder(out, srv.url), out, CONFIG, judge=judge, checker=checker)
        assert len(srv.requests) == sent and resumed.to_dict()["rows"] == report.to_dict()["rows"]

    replayed_dir = tmp_path / "replayed"
    replayed = run_prompt_ablation(
        recorder(replayed_dir, mode="replay", cache=out / "llm" / "cache"),
        replayed_dir,
        CONFIG,
        judge=judge,
        checker=checker,
    )
    assert replayed.to_dict()["rows"] == report.to_dict()["rows"]
    with pytest.raises(ConfigError, match="another --out"):
        run_prompt_ablation(recorder(out, mode="replay"), out, AblationConfig(model="other", trials=2), judge=judge)


def test_fatal_errors_stop_the_run_and_keep_finished_trials(tmp_path, judge, checker):
    out = tmp_path / "run"
    config = AblationConfig(model="test-model", trials=3, concurrency=1, max_repairs=0, conditions=("full",))
    with ScriptedServer(responder=responder) as srv:
        with pytest.raises(BudgetExceeded):
            run_prompt_ablation(recorder(out, srv.url, max_requests=3), out, config, judge=judge, checker=checker)
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["success"]
    assert "| Full prompt | 1 |" in (out / "table.md").read_text()


def test_a_run_stopped_before_any_trial_reports_no_result_not_zero_percent(tmp_path, judge, checker):
    out = tmp_path / "run"
    config = AblationConfig(model="test-model", trials=2, concurrency=1, max_repairs=0, conditions=("full",))
    with ScriptedServer(responder=responder) as srv:
        with pytest.raises(BudgetExceeded):
            run_prompt_ablation(recorder(out, srv.url, max_requests=1), out, config, judge=judge, checker=checker)
    table = (out / "table.md").read_text()
    assert "0.0 %" not in table.split("| paper |")[1] and "no finished trial" in table
    assert json.loads((out / "table.json").read_text())["rows"][0]["success_rate"] is None


def test_wilson_and_config():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ConfigError, match="conditions"):
        AblationConfig(model="m", conditions=("full", "no_brain"))
    assert AblationConfig(model="m", trials=200).max_requests() == 200 * 4 * 6


def test_prompt_ablation_command(tmp_path):
    from lamarl.cli.experiment import register

    app = typer.Typer()
    register(app)
    out = tmp_path / "cli"
    args = [
        "experiment",
        "prompt-ablation",
        "--model",
        "test-model",
        "--trials",
        "1",
        "--conditions",
        "full,no_api",
        "--max-repairs",
        "0",
        "--price-prompt",
        "1.0",
        "--price-completion",
        "2.0",
        "-o",
        str(out),
        "--json",
    ]
    with ScriptedServer(responder=responder) as srv:
        res = CliRunner().invoke(app, args + ["--base-url", srv.url])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert [(r["condition"], r["successes"]) for r in doc["rows"]] == [("full", 1), ("no_api", 0)]
    assert doc["rows"][0]["cost_usd"] > 0 and (out / "table.md").is_file()
    shutil.rmtree(out / "trials")
    (out / "results.jsonl").unlink()
    res = CliRunner().invoke(app, args + ["--replay"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["rows"] == doc["rows"]
