"""MADDPG learner, training runs (determinism, resume after kill -9, guards) and the train/eval CLI."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.learn.buffer import Batch, ReplayBuffer
from lamarl.learn.maddpg import MADDPG
from lamarl.learn.policy import PolicyError, load_policy_file
from lamarl.learn.train import Trainer, TrainConfig, TrainingError

runner = CliRunner()
TINY = dict(episodes=4, envs=2, episode_length=10, batch_size=32, updates_per_episode=2, eval_every=4,
            eval_steps=10, eval_shapes=("R",), buffer_rows=4000, checkpoint_every=2)


def tiny(**kw) -> TrainConfig:
    return TrainConfig(**{**TINY, **kw})


def read_csv(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_buffer_samples_only_filled_rows():
    buf = ReplayBuffer(100, obs_dim=3)
    rows = 10
    obs = torch.arange(rows, dtype=torch.float32).unsqueeze(1).expand(rows, 3) + 1
    buf.push(obs, torch.zeros(rows, 2), torch.zeros(rows, 2), torch.ones(rows), obs, torch.zeros(rows))
    g = torch.Generator().manual_seed(0)
    batch = buf.sample(500, g)
    assert batch.obs.min() >= 1 and batch.obs.max() <= rows  # never an unwritten zero row
    assert len(set(batch.obs[:, 0].tolist())) == rows  # every filled row can be drawn
    for _ in range(12):  # wrap around: capacity is respected
        buf.push(obs, torch.zeros(rows, 2), torch.zeros(rows, 2), torch.ones(rows), obs, torch.zeros(rows))
    assert len(buf) == 100


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_prior_regulariser_pulls_the_actor_to_the_prior(precision):
    torch.manual_seed(0)
    n = 256
    batch = Batch(torch.randn(n, 8), torch.zeros(n, 2), torch.full((n, 2), 0.7), torch.zeros(n), torch.randn(n, 8), torch.zeros(n))
    with_prior = MADDPG(8, alpha=10.0, lr_actor=1e-3, precision=precision)
    gap = lambda m: (m.actor(batch.obs) - batch.prior).pow(2).sum(-1).mean().item()
    before = gap(with_prior)
    for _ in range(50):
        with_prior.update(batch)
    assert gap(with_prior) < 0.2 * before
    # the authors' mask drops rows whose prior is ~0: then the regulariser contributes nothing
    masked = MADDPG(8, alpha=10.0, prior_mask=True)
    stats = masked.update(batch._replace(prior=torch.zeros(n, 2)))
    assert stats.prior_loss == 0.0


def test_presets_and_methods():
    official = tiny(preset="official")
    assert (official.gamma, official.epsilon, official.noise_start, official.obs_layout) == (0.95, 0.1, 0.9, "official")
    assert official.task.obs_dim == 192
    paper = tiny(preset="paper")
    assert (paper.gamma, paper.epsilon, paper.noise_start, paper.task.obs_dim) == (0.99, 0.6, 0.1, 190)
    assert tiny(method="no-prior").alpha == 0.0
    mdr = tiny(method="mdr")
    assert mdr.functions == "mdr" and mdr.alpha == 0.0
    assert tiny(gamma=0.5).gamma == 0.5  # an explicit value beats the preset
    with pytest.raises(ConfigError, match="alpha > 0"):
        tiny(alpha=0.0)
    with pytest.raises(ValueError):
        tiny(unknown_field=1)


def test_training_is_deterministic(tmp_path):
    a = Trainer(tiny(seed=7), tmp_path / "a").run()
    b = Trainer(tiny(seed=7), tmp_path / "b").run()
    c = Trainer(tiny(seed=8), tmp_path / "c").run()
    assert a["episodes_done"] == 4
    assert a["final_eval"] == b["final_eval"]
    strip = lambda rows: [{k: v for k, v in r.items() if "second" not in k and "per_s" not in k} for r in rows]
    assert strip(read_csv(tmp_path / "a" / "progress.csv")) == strip(read_csv(tmp_path / "b" / "progress.csv"))
    assert a["final_eval"] != c["final_eval"]
    actor, header = load_policy_file(tmp_path / "a" / "policy.pt")
    assert header["method"] == "lamarl" and actor.obs_dim == 192  # default preset: official
    for name in ("config.json", "progress.csv", "eval.csv", "checkpoint.pt", "summary.json"):
        assert (tmp_path / "a" / name).is_file()


def test_nan_reward_stops_the_run_and_keeps_a_checkpoint(tmp_path):
    nan_reward = lambda obs, act, next_obs: torch.full(obs.shape[:2], float("nan"))
    trainer = Trainer(tiny(method="no-prior"), tmp_path / "run", reward_model=nan_reward)
    with pytest.raises(TrainingError, match="reward is NaN"):
        trainer.run()
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


def test_corrupt_checkpoint_is_reported_and_previous_one_used(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny(), run).run()
    (run / "checkpoint.pt").write_bytes(b"garbage")
    resumed = Trainer(tiny(), run)
    resumed.load_checkpoint()  # falls back to checkpoint.prev.pt
    assert resumed.episode == 2
    assert "unreadable" in (run / "events.log").read_text()
    (run / "checkpoint.prev.pt").write_bytes(b"garbage too")
    with pytest.raises(PolicyError, match="no readable checkpoint"):
        Trainer(tiny(), run).load_checkpoint()
    (run / "policy.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(PolicyError, match="corrupt"):
        load_policy_file(run / "policy.pt")


def test_kill_and_resume_finishes_all_episodes(tmp_path):
    run = tmp_path / "run"
    cmd = [sys.executable, "-m", "lamarl", "train", "--episodes", "24", "--envs", "1", "--episode-length", "20",
           "--batch-size", "32", "--updates-per-episode", "2", "--checkpoint-every", "1", "--eval-every", "100",
           "--seed", "3", "--out", str(run), "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoint.prev.pt").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run / "checkpoint.pt").exists() or (run / "checkpoint.prev.pt").exists(), proc.stderr.read().decode()[-2000:]
    assert not (run / "policy.pt").exists()  # it was really interrupted
    result = subprocess.run([sys.executable, "-m", "lamarl", "train", "--resume", str(run), "--json"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["episodes_done"] == 24
    episodes = [int(r["episode"]) for r in read_csv(run / "progress.csv")]
    assert episodes[-1] == 24


def test_cli_errors_are_one_line(tmp_path):
    result = subprocess.run([sys.executable, "-m", "lamarl", "train", "--method", "ppo", "--out", str(tmp_path / "x")],
                            capture_output=True, text=True)
    assert result.returncode == 2
    assert result.stderr.strip() == "error: unknown method 'ppo'; choose one of lamarl, no-prior, mdr"
    result = subprocess.run([sys.executable, "-m", "lamarl", "train", "--functions", str(tmp_path / "nope"),
                             "--out", str(tmp_path / "never")], capture_output=True, text=True)
    assert result.returncode == 2 and "no function bundle" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "never").exists()  # a refused run leaves no empty run directory behind
    result = subprocess.run([sys.executable, "-m", "lamarl", "eval", str(tmp_path / "nothing.pt"), "--shapes", "R"],
                            capture_output=True, text=True)
    assert result.returncode == 2 and "does not exist" in result.stderr


def test_eval_cli_policy_and_controller(tmp_path):
    Trainer(tiny(), tmp_path / "run").run()
    result = runner.invoke(app, ["eval", str(tmp_path / "run"), "--shapes", "R,plus", "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [r["shape"] for r in doc["results"]] == ["R", "plus", "Avg"]
    result = runner.invoke(app, ["eval", "--controller", "meanshift", "--shapes", "R", "--steps", "5", "--json"])
    assert result.exit_code == 0 and json.loads(result.stdout)["results"][0]["shape"] == "R"


def test_generated_function_failing_at_run_time_stops_cleanly(tmp_path):
    """Code that passes validation (batches of 4 envs) but returns inf with 3 envs: a clear error, a checkpoint."""
    from lamarl.functions.bundle import read_meta, resolve_bundle, write_bundle

    src = resolve_bundle("paper")
    reward = (src / "reward.py").read_text().replace(
        "    return (in_region & no_collision & at_interior).astype(np.float64)",
        "    if position.shape[0] == 3:\n        return position[..., 0] / 0.0\n"
        "    return (in_region & no_collision & at_interior).astype(np.float64)",
    )
    bundle = write_bundle(tmp_path / "fragile", policy_source=(src / "policy.py").read_text(), reward_source=reward,
                          meta=read_meta(src))
    trainer = Trainer(tiny(functions=str(bundle), envs=3), tmp_path / "run")
    with pytest.raises(TrainingError, match="failed at episode"):
        trainer.run()
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


@pytest.mark.parametrize("name", ["shipped", "shipped-authors"])
def test_shipped_policies_load_and_evaluate(name):
    result = runner.invoke(app, ["eval", name, "--shapes", "O", "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["results"][0]["shape"] == "O"
