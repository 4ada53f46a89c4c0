"""The recorded generations of a capable model (docs/generations/) replay offline into the bundled functions,
byte for byte: a change to the prompts or the pipeline that would change what those replies were answers to
shows here as a replay miss."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.functions.bundle import BUNDLED_DIR, read_meta, resolve_bundle

RECORDED = Path(__file__).resolve().parents[1] / "docs" / "generations"


@pytest.mark.slow
@pytest.mark.parametrize("name", ["frontier-batched-1", "frontier-robot-1"])
def test_recorded_generation_replays_into_the_bundled_functions(name, tmp_path):
    bundled = BUNDLED_DIR / name
    meta = read_meta(bundled)
    server = meta.provenance["server"]
    out = tmp_path / name
    args = ["generate", "--replay", "--cache-dir", str(RECORDED / name / "llm" / "cache"), "-o", str(out)]
    args += ["--base-url", server["base_url"], "--model", server["model"], "--mode", meta.mode, "--json"]
    result = CliRunner().invoke(app, args, catch_exceptions=False)
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["status"] == "ok" and doc["usage"]["cached_requests"] == doc["usage"]["requests"] == 3
    for file in ("policy.py", "reward.py"):
        assert (out / file).read_bytes() == (bundled / file).read_bytes(), file
    assert meta.provenance["author"] == "llm" and meta.provenance["prompt_hash"] == doc["prompt_hash"]


@pytest.mark.slow
@pytest.mark.parametrize("k", [0, 1])
def test_recorded_reflection_round_replays_into_its_revision(tmp_path, k):
    """Round k's measurements give the feedback that was sent, byte for byte, and the cached reply to it goes
    through the checks (and repairs) into round k+1's functions, byte for byte; round 2's are the bundled
    frontier-batched-1-r2 (shipped-generated's functions)."""
    from lamarl.experiments.reflect import ReflectConfig, ReflectionChecker, feedback
    from lamarl.functions.bundle import read_sources
    from lamarl.llm.pipeline import FunctionGenerator, GenerationOptions
    from lamarl.llm.recording import open_client
    from lamarl.llm.replies import FunctionPlan
    from lamarl.llm.tasks import ASSEMBLY

    record = Path(__file__).resolve().parents[1] / "docs" / "reflection" / "fb1"
    cfg = ReflectConfig.model_validate({"feedback": 1, **json.loads((record / "reflect.json").read_text())["config"]})
    docs = [json.loads((record / f"round-{i}" / "eval.json").read_text()) for i in range(k + 1)]
    history = [{"round": i, "score": d["score"], "validation": d["validation"]} for i, d in enumerate(docs)]
    text = feedback(k, docs[k], json.loads((record / "reference.json").read_text()), history, cfg)
    assert text == (record / f"round-{k}" / "feedback.md").read_text()
    client = open_client("frontier-llm", tmp_path, replay=True, cache_dir=record / "llm" / "cache")
    meta = read_meta(record / f"round-{k}" / "bundle")
    plan = FunctionPlan(basic_skills=meta.basic_skills, key_sub_goals=meta.key_sub_goals)
    options = GenerationOptions(mode=meta.mode, max_seconds=7000)
    generator = FunctionGenerator(client, ASSEMBLY, options, checker=ReflectionChecker())
    result = generator.revise(tmp_path / "next", read_sources(record / f"round-{k}" / "bundle"), plan, text)
    assert result.ok, result.failure
    expected = [record / f"round-{k + 1}" / "bundle"] + ([resolve_bundle("frontier-batched-1-r2")] if k == 1 else [])
    for file in ("policy.py", "reward.py"):
        for directory in expected:
            assert (tmp_path / "next" / file).read_bytes() == (directory / file).read_bytes()
