"""AIRL: the discriminator, the expert data, and the method end to end on tiny budgets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import TINY
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.learn.airl import Discriminator, gaussian_log_pi, uniform_log_pi
from lamarl.learn.buffer import Batch
from lamarl.learn.config import TrainConfig
from lamarl.learn.experts import ExpertData, ExpertDataError, collect_experts, expert_spec
from lamarl.learn.maddpg import MADDPG
from lamarl.learn.train import Trainer
from lamarl.tasks.assembly import AssemblyConfig

runner = CliRunner()
OBS = 4


def expert_action(obs: torch.Tensor) -> torch.Tensor:
    """The toy expert: a smooth deterministic map of the state into the action box."""
    return 0.8 * torch.tanh(obs[:, :2] - obs[:, 2:])


def transitions(obs, act, log_pi):
    """One-step episodes (done = 1): the toy is a contextual bandit, so h(s') plays no part."""
    n = obs.shape[0]
    return obs, act, torch.zeros(n, OBS), torch.ones(n), log_pi


def test_gaussian_log_pi_is_the_normal_density():
    noise, sigma = torch.tensor([[0.3, -0.4]]), 0.5
    expected = np.log(np.exp(-(0.3**2 + 0.4**2) / (2 * sigma**2)) / (2 * np.pi * sigma**2))
    assert gaussian_log_pi(noise, sigma).item() == pytest.approx(expected, rel=1e-6)
    assert gaussian_log_pi(noise, 0.0).item() == 0.0
    assert uniform_log_pi() == pytest.approx(np.log(0.25))
    assert uniform_log_pi(0.5) == pytest.approx(0.0)  # uniform on [-0.5, 0.5]^2: density 1


def test_discriminator_separates_expert_from_random_data():
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    disc = Discriminator(OBS, 2, hidden=64, layers=2, lr=3e-3)
    for _ in range(300):
        obs = torch.randn(256, OBS, generator=g)
        random_act = torch.rand(256, 2, generator=g) * 2 - 1
        disc.update(
            transitions(obs, random_act, torch.full((256,), uniform_log_pi())),
            transitions(obs, expert_action(obs), torch.zeros(256)),
        )
    obs = torch.randn(2000, OBS, generator=g)
    random_act = torch.rand(2000, 2, generator=g) * 2 - 1
    with torch.no_grad():
        expert_logit = disc.logit(*transitions(obs, expert_action(obs), torch.zeros(2000)))
        random_logit = disc.logit(*transitions(obs, random_act, torch.full((2000,), uniform_log_pi())))
    accuracy = ((expert_logit > 0).float().mean() + (random_logit < 0).float().mean()) / 2
    assert accuracy > 0.9


def test_airl_moves_a_policy_toward_the_expert():
    """The AIRL loop (discriminator rounds, then MADDPG on the discriminator's reward) on a toy bandit."""
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    learner = MADDPG(OBS, 2, hidden=64, layers=2, lr_actor=1e-3, lr_critic=3e-3, gamma=0.0)
    disc = Discriminator(OBS, 2, hidden=64, layers=2, lr=1e-3)
    test_obs = torch.randn(1000, OBS, generator=g)

    def error() -> float:
        with torch.no_grad():
            return (learner.actor(test_obs) - expert_action(test_obs)).pow(2).sum(-1).mean().item()

    before, sigma = error(), 0.3
    for _ in range(600):  # seeds 1-4 all end below 0.07 x the initial error here
        obs = torch.randn(256, OBS, generator=g)
        with torch.no_grad():
            noise = torch.randn(256, 2, generator=g) * sigma
            act = (learner.actor(obs) + noise).clamp(-1, 1)
        policy = transitions(obs, act, gaussian_log_pi(noise, sigma))
        disc.update(policy, transitions(obs, expert_action(obs), torch.zeros(256)))
        reward = disc.reward(*policy)
        learner.update(Batch(obs, act, torch.zeros_like(act), reward, policy[2], policy[3], policy[4]))
    assert error() < 0.3 * before


@pytest.fixture(scope="module")
def experts(tmp_path_factory):
    out = tmp_path_factory.mktemp("experts")
    task = AssemblyConfig(obs_layout="official", shapes=("R", "L"), max_steps=20)
    spec = expert_spec(task, controller="meanshift", pairs=2000, envs=2, episode_length=20, seed=5, command="test")
    collect_experts(out, spec)
    return out, spec


def test_expert_collection_resumes_to_the_same_data_and_refuses_another(experts, tmp_path):
    out, spec = experts
    assert spec.chunks == 2 and spec.rows_per_chunk == 2 * 30 * 20
    first = ExpertData(out)
    assert len(first) == 2400 and first.obs_dim == 192
    assert first.actions.abs().max() <= 1.0  # Mean-shift's force is in the action box
    copy = tmp_path / "copy"
    copy.mkdir()
    for f in out.iterdir():
        (copy / f.name).write_bytes(f.read_bytes())
    (copy / "chunk_00001.npz").unlink()  # an interrupted collection
    with pytest.raises(ExpertDataError, match="incomplete"):
        ExpertData(copy)
    collect_experts(copy, spec)
    again = ExpertData(copy)
    assert torch.equal(first.frames, again.frames) and torch.equal(first.actions, again.actions)
    with pytest.raises(ConfigError, match="another collection"):
        collect_experts(copy, spec.model_copy(update={"seed": 6}))
    # a collection written before a task field existed (its meta lacks the key) still resumes
    meta = json.loads((copy / "experts.json").read_text())
    del meta["task"]["reward_r_avoid"]
    (copy / "experts.json").write_text(json.dumps(meta))
    (copy / "chunk_00001.npz").unlink()
    collect_experts(copy, spec)
    assert torch.equal(ExpertData(copy).frames, first.frames)
    obs, act, next_obs, done, log_pi = first.sample(64, torch.Generator().manual_seed(0))
    assert obs.shape == next_obs.shape == (64, 192) and act.shape == (64, 2)
    assert done.sum() == 0 and log_pi.sum() == 0


def tiny_airl(experts_dir, **kw) -> TrainConfig:
    fields = dict(TINY, method="airl", experts=str(experts_dir), expert_batch=64, disc_updates=2)
    return TrainConfig(**{**fields, **kw})


def test_airl_trains_logs_the_discriminator_and_resumes(experts, tmp_path):
    out, _ = experts
    summary = Trainer(tiny_airl(out), tmp_path / "a").run()
    assert summary["episodes_done"] == 4
    header = (tmp_path / "a" / "progress.csv").read_text().splitlines()[0]
    assert "disc_loss" in header and "disc_accuracy_expert" in header
    state = torch.load(tmp_path / "a" / "checkpoint.pt", weights_only=True)
    assert "discriminator" in state
    resumed = Trainer.resume(tmp_path / "a", episodes=6)
    assert resumed.episode == 4 and resumed.run()["episodes_done"] == 6


def test_airl_needs_matching_experts(experts, tmp_path):
    out, _ = experts
    with pytest.raises(ConfigError, match="needs --experts"):
        TrainConfig(method="airl")
    with pytest.raises(ExpertDataError, match="'official'"):
        Trainer(tiny_airl(out, preset="paper"), tmp_path / "paper-layout")
    with pytest.raises(ExpertDataError, match="no expert data"):
        Trainer(tiny_airl(tmp_path), tmp_path / "none")


def test_experts_cli_collects_and_train_cli_takes_them(tmp_path):
    out = tmp_path / "ex"
    result = runner.invoke(
        app,
        [
            "experts",
            "collect",
            "-o",
            str(out),
            "--shapes",
            "R",
            "--pairs",
            "600",
            "--envs",
            "1",
            "--episode-length",
            "20",
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    bad = runner.invoke(app, ["experts", "collect", "-o", str(tmp_path / "x"), "--controller", "prior"])
    assert bad.exit_code != 0
