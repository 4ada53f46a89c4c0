"""The recorded generations of a capable model (docs/generations/) replay offline into the bundled functions,
byte for byte: a change to the prompts or the pipeline that would change what those replies were answers to
shows here as a replay miss."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.functions.bundle import BUNDLED_DIR, read_meta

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
