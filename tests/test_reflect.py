"""Reflection end to end against a scripted server: tiny training rounds, the real checks and evaluation.

A reply that gets worse is measured and not kept as the best; a reply that fails the checks is repaired;
a timeout in round 2 stops with one line and the rerun resumes from the rounds on disk; a replay reruns
everything offline. Also: the conditions of a reward by name."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from llm_server import ScriptedServer, delay, review_reply
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.functions.bundle import read_sources, resolve_bundle
from lamarl.functions.conditions import ConditionsError, condition_names, condition_reward_source

POLICY, REWARD = read_sources(resolve_bundle("paper"))
PLAN = '```json\n{"basic_skills": ["enter", "avoid", "sync"], "key_sub_goals": ["in region", "no collision"]}\n```'

CONDITIONS_REWARD = """def reward_conditions():
    p, _ = get_robot_position_and_velocity()
    p = np.asarray(p, dtype=float)
    inside = np.asarray(is_within_target_region(), dtype=bool)
    nbr_p, _, nmask = get_neighbor_position_and_velocity()
    dist = np.linalg.norm(p[:, :, None, :] - np.asarray(nbr_p, dtype=float), axis=-1)
    collide = np.any(np.asarray(nmask, dtype=bool) & (dist < 2.0 * r_avoid), axis=-1)
    return {"in_region": inside, "no_collision": ~collide}


def compute_reward():
    c = reward_conditions()
    return (c["in_region"] & c["no_collision"]).astype(np.float32)
"""
#: a prior that drives every robot into the arena's corner: the actor, pulled to it by a large prior weight,
#: covers nothing and collides, far worse than the paper's prior
CORNER_POLICY = """def robot_policy():
    p, _ = get_robot_position_and_velocity()
    return np.ones_like(np.asarray(p, dtype=float))
"""


def revision(policy: str = POLICY, reward: str = CONDITIONS_REWARD) -> str:
    return f"Revised.\n\n```python\n{policy}\n\n{reward}```\n\n{PLAN}\n"


TINY = [
    "--episodes",
    "2",
    "--validation-shapes",
    "7",
    "--steps",
    "20",
    "--set",
    "episode_length=20",
    "--set",
    "envs=2",
    "--set",
    "updates_per_episode=20",
    "--set",
    "alpha=100",
    "--set",
    "alpha_warmup=100",
    "--set",
    "lr_actor=0.05",
    "--set",
    "batch_size=32",
    "--set",
    "eval_every=2",
    "--set",
    'eval_shapes=["R"]',
    "--set",
    "eval_steps=20",
]


def reflect(srv, out, *extra: str, replay: bool = False) -> subprocess.CompletedProcess:
    args = ["reflect", "paper", "-o", str(out), "--model", "m", "--timeout", "2", "--retries", "0", *TINY, *extra]
    args += ["--replay"] if replay else ["--base-url", srv.url if srv else "http://127.0.0.1:9/v1"]
    return subprocess.run(
        [sys.executable, "-m", "lamarl", *args, "--json"], capture_output=True, text=True, timeout=600
    )


def test_condition_names_are_read_without_running_code():
    assert condition_names(CONDITIONS_REWARD) == ["in_region", "no_collision"]
    assert condition_names(REWARD) == []
    with pytest.raises(ConditionsError, match="dict literal"):
        condition_names("def reward_conditions():\n    return dict(a=1)\n")
    derived = condition_reward_source(CONDITIONS_REWARD, "no_collision", "batched")
    assert derived.rstrip().endswith(
        """return np.asarray(reward_conditions()['no_collision'], dtype=bool).astype(np.float32)"""
    )


@pytest.mark.slow
def test_reflection_keeps_the_best_round_repairs_and_resumes_after_a_timeout(tmp_path):
    out = tmp_path / "reflect"
    missing_conditions = revision(reward=REWARD)  # passes the sandbox, but names no conditions
    script = [
        missing_conditions,  # round 1's revision fails the reflection's check ...
        revision(policy=CORNER_POLICY),  # ... its repair passes: a prior into the corner, which is worse
        review_reply(),
        delay(5.0, revision()),  # round 2's request: the server is silent past --timeout
    ]
    with ScriptedServer(script) as srv:
        first = reflect(srv, out, "--rounds", "2")
        assert first.returncode == 2, first.stderr
        errors = [line for line in first.stderr.splitlines() if line.startswith("error: ")]
        assert len(errors) == 1 and "revision 2" in errors[0], first.stderr
        assert "reward_conditions" in srv.user_messages(1)[-1]  # the repair named the problem
    assert (out / "round-1" / "eval.json").is_file() and not (out / "round-2" / "bundle" / "bundle.json").exists()
    feedback = (out / "round-0" / "feedback.md").read_text()
    assert "Mean-shift" in feedback and "entry" in feedback and "prior policy alone" in feedback
    assert "the reward names no conditions" in feedback  # round 0 (paper) has none
    round1 = (out / "round-1" / "feedback.md").read_text()
    assert "in_region" in round1 and "no_collision" in round1  # measured by name
    with ScriptedServer([revision(), review_reply()]) as srv:  # rerun: resumes at round 2's revision
        second = reflect(srv, out, "--rounds", "2")
        assert second.returncode == 0, second.stderr
        assert len(srv.requests) == 2
    summary = json.loads(second.stdout)
    scores = {r["round"]: r["score"] for r in summary["rounds"]}
    assert sorted(scores) == [0, 1, 2]
    assert scores[1] < scores[0]  # the corner prior got worse ...
    assert summary["best_round"] != 1  # ... and is not kept
    assert json.loads((out / "round-2" / "bundle" / "bundle.json").read_text())["provenance"]["reflection"]
    replayed = reflect(None, out, "--rounds", "2", replay=True)  # everything on disk or in the cache
    assert replayed.returncode == 0, replayed.stderr
    assert json.loads(replayed.stdout)["rounds"] == summary["rounds"]
    adopted = tmp_path / "adopted"  # round 0 already trained: handed in, checked, not trained again
    args = ["--rounds", "0", "--trained", str(out / "round-0" / "train" / "seed0")]
    again = reflect(None, adopted, *args)  # no request is sent: the unreachable server is never asked
    assert again.returncode == 0, again.stderr
    assert "training 0 run(s)" in again.stderr
    assert json.loads(again.stdout)["rounds"][0] == summary["rounds"][0]  # the same run, the same measurements


def test_a_reflection_directory_refuses_other_settings(tmp_path):
    out = tmp_path / "r"
    out.mkdir()
    (out / "reflect.json").write_text(json.dumps({"config": {"rounds": 9}, "start": "x"}))
    args = ["reflect", "paper", "-o", str(out), "--model", "m", "--base-url", "http://127.0.0.1:9/v1", *TINY]
    with pytest.raises(ConfigError, match="holds another reflection"):
        CliRunner().invoke(app, args, catch_exceptions=False)


def test_feedback_2_states_the_metric_distance_beside_the_functions_and_old_runs_resume_with_1(tmp_path):
    """The gap the model found in the first real run: under a safety margin the functions' r_avoid is not the
    metric's. Version 2 of the feedback says both; a run recorded before it resumes (and replays) with 1."""
    from pathlib import Path

    from lamarl.experiments.reflect import ReflectConfig, feedback, open_reflection

    record = Path(__file__).resolve().parents[1] / "docs" / "reflection" / "fb1"
    doc = json.loads((record / "round-2" / "eval.json").read_text())
    doc["training"].update(r_avoid=0.1, function_r_avoid=0.13, reward_r_avoid=None)
    reference = json.loads((record / "reference.json").read_text())
    history = [{"round": 2, "score": 0.37, "validation": doc["validation"]}]
    new = feedback(2, doc, reference, history, ReflectConfig(feedback=2))
    old = feedback(2, doc, reference, history, ReflectConfig(feedback=1))
    assert "closer than 2 x 0.1 m = 0.2 m" in new and "r_avoid = 0.13 m (1.30 times the metric's" in new
    assert "Distances:" not in old and new.replace(new.splitlines()[2] + "\n", "") == old
    saved = json.loads((record / "reflect.json").read_text())
    (tmp_path / "reflect.json").write_text(json.dumps(saved))
    resumed = open_reflection(tmp_path, ReflectConfig.model_validate(saved["config"]), Path(saved["start"]))
    assert resumed.feedback == 1
    with pytest.raises(ConfigError, match="holds another reflection"):
        open_reflection(tmp_path, ReflectConfig.model_validate({**saved["config"], "feedback": 2}), Path("x"))
