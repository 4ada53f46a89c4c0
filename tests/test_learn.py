"""MADDPG learner, training runs (determinism, resume after kill -9, guards) and the train/eval CLI."""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from conftest import TINY
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.learn.buffer import Batch, ReplayBuffer
from lamarl.learn.config import alpha_at, noise_at, preset_values
from lamarl.learn.maddpg import MADDPG
from lamarl.learn.policy_file import PolicyError, load_policy_file
from lamarl.learn.train import TrainConfig, Trainer, TrainingError, config_from_run

runner = CliRunner()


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
    batch = Batch(
        torch.randn(n, 8), torch.zeros(n, 2), torch.full((n, 2), 0.7), torch.zeros(n), torch.randn(n, 8), torch.zeros(n)
    )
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
    tuned = tiny()  # the default
    assert tuned.preset == "tuned" and (tuned.alpha, tuned.gamma, tuned.noise_start) == (0.25, 0.95, 0.9)
    assert (tuned.epsilon, tuned.alpha_warmup) == (0.6, 0.15)  # the paper's exploration rate, the authors' warm-up
    assert tuned.obs_norm and not official.obs_norm and not paper.obs_norm
    assert TrainConfig().episodes == 1000 and TrainConfig(preset="paper").episodes == 3000
    assert tuned.task.function_r_avoid == 0.13 and tuned.task.r_avoid == 0.1  # collisions still counted at 0.2 m
    assert official.task.function_r_avoid is None and official.alpha == 0.015
    from lamarl.tasks.assembly import AssemblyConfig

    robots = tiny(task=AssemblyConfig(n_robots=8, r_avoid=0.5, r_sense=0.9))  # the paper's real robots
    assert robots.task.function_r_avoid == 0.65  # the margin scales with r_avoid, never below it
    assert tuned.task.reward_r_avoid is None and tuned.task.rewards_r_avoid == 0.13  # the reward gets the prior's
    apart = tiny(reward_margin=1.0)  # the prior keeps its margin, the reward tests contact
    assert (apart.task.function_r_avoid, apart.task.reward_r_avoid) == (0.13, 0.1)
    assert apart.task.with_swarm(r_avoid=0.5).reward_r_avoid == pytest.approx(0.5)
    assert tuned.task.areas == (2.0, 2.4) and tuned.task.area == 1.6  # the density curriculum, round 15
    assert official.task.areas is None and paper.task.areas is None
    assert robots.task.areas == (pytest.approx(1.25 * robots.task.area), pytest.approx(1.5 * robots.task.area))
    assert TrainConfig(method="airl", experts="demos").task.areas is None  # its demonstrations are at 1.6
    assert TrainConfig(method="airl", experts="demos", area_scales=(1.5,)).task.areas == (2.4,)
    assert tiny(task=AssemblyConfig(scaling="height")).task.areas is None  # sized by height: no curriculum
    with pytest.raises(ConfigError, match="scaling='area'"):
        tiny(task=AssemblyConfig(scaling="height"), area_scales=(1.5,))
    for bad in ((), (0.0,), (1.5, -1.0)):
        with pytest.raises(ValueError, match="area_scales"):
            tiny(area_scales=bad)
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
    assert header["method"] == "lamarl" and actor.obs_dim == 192  # default preset: tuned (official layout)
    for name in ("config.json", "progress.csv", "eval.csv", "checkpoint.pt", "summary.json"):
        assert (tmp_path / "a" / name).is_file()


def test_training_under_faults_is_seeded_and_sees_the_swarm_as_sensed(tmp_path):
    """Domain randomisation (--set faults=...): the same seed gives the same run, the faults change what the
    learner sees, and the buffer holds the sensed observations while the reward reads the true swarm."""
    faults = {"position_noise": 0.05, "message_drop": 0.3, "control_period": 2, "dead_robots": 1}
    a = Trainer(tiny(seed=7, faults=faults), tmp_path / "a").run()
    b = Trainer(tiny(seed=7, faults=faults), tmp_path / "b").run()
    Trainer(tiny(seed=7), tmp_path / "plain").run()
    assert a["final_eval"] == b["final_eval"] and a["episodes_done"] == 4
    strip = lambda rows: [{k: v for k, v in r.items() if "second" not in k and "per_s" not in k} for r in rows]
    assert strip(read_csv(tmp_path / "a" / "progress.csv")) == strip(read_csv(tmp_path / "b" / "progress.csv"))
    assert strip(read_csv(tmp_path / "a" / "progress.csv")) != strip(read_csv(tmp_path / "plain" / "progress.csv"))
    noisy = Trainer(tiny(seed=7, faults={"position_noise": 0.05}), tmp_path / "c")
    clean = Trainer(tiny(seed=7), tmp_path / "d")
    noisy.rollout(), clean.rollout()
    first = noisy.task.n_envs * noisy.task.config.n_robots  # the first step's rows: the same start in both
    off = noisy.buffer.obs[:first, :2] - clean.buffer.obs[:first, :2]  # each robot's own sensed position
    assert 0.035 < float(off.std()) < 0.065
    assert TrainConfig().faults.any is False


def test_action_scale_bounds_exploration_and_the_policy_file(tmp_path):
    """A smaller actor range (a study factor) holds for the explored actions, the buffer and the saved
    policy; a range beyond the task's force is refused."""
    trainer = Trainer(tiny(action_scale=0.4), tmp_path / "s")
    obs, _ = trainer.task.reset(seed=0)
    for _ in range(20):
        act, _ = trainer._explore(obs, 0.9)
        assert act.abs().max() <= 0.4 and act.abs().max() > 0.3  # noise saturates at the bound
    trainer.run()
    rows = len(trainer.buffer)
    assert trainer.buffer.act[:rows].abs().max() <= 0.4 and trainer.buffer.prior[:rows].abs().max() <= 0.4
    actor, header = load_policy_file(tmp_path / "s" / "policy.pt")
    assert header["action_scale"] == 0.4 and actor.scale == 0.4
    wild = actor(torch.randn(64, actor.obs_dim) * 100)
    assert wild.abs().max() <= 0.4 + 1e-6
    assert wild.abs().max() > 0.39
    with pytest.raises(ValueError, match="action_scale"):
        TrainConfig(action_scale=1.5)
    with pytest.raises(ConfigError, match="action_scale must be 1"):
        TrainConfig(method="airl", experts=str(tmp_path), action_scale=0.5)


@pytest.mark.parametrize("layout", ["paper", "official"])
def test_observation_normalisation_divides_by_physical_ranges_and_travels_in_the_policy_file(tmp_path, layout):
    """``obs_norm`` (the tuned preset's) feeds actor and critic observation / range (one range per component,
    in the task's layout); the saved policy divides the same way when loaded; without it no range is saved."""
    trainer = Trainer(tiny(obs_layout=layout), tmp_path / "n")  # on in the tuned preset
    task_cfg = trainer.cfg.task
    ranges = torch.tensor(task_cfg.observation_ranges())
    assert ranges.shape == (task_cfg.obs_dim,)
    obs, _ = trainer.task.reset(seed=0)
    assert (obs.abs() <= ranges * 1.0001).all()  # no component beyond its stated range
    assert obs.abs().amax((0, 1)).div(ranges).max() > 0.3  # and the ranges are not loose
    trainer.run()
    actor, header = load_policy_file(tmp_path / "n" / "policy.pt")
    assert header["obs_ranges"] == pytest.approx(ranges.tolist())
    plain = torch.nn.Sequential(*actor.net)  # the same weights without the division
    x = obs.reshape(-1, task_cfg.obs_dim)
    torch.testing.assert_close(actor(x), torch.tanh(plain(x / ranges)))
    torch.testing.assert_close(trainer.shipped_actor(x), actor(x))
    q = trainer.learner.critic
    torch.testing.assert_close(q(x, actor(x)), q.net(torch.cat([x / ranges, actor(x)], -1)).squeeze(-1))
    Trainer(tiny(obs_norm=False), tmp_path / "d").run()  # the paper's and the authors' raw observation
    raw_actor, raw_header = load_policy_file(tmp_path / "d" / "policy.pt")
    assert "obs_ranges" not in raw_header and "obs_ranges" not in raw_actor.state_dict()


class NaNRewardBundle:
    """Stands for a bundle whose reward went NaN at run time."""

    has_prior = False

    def reward(self, task):
        return torch.full((task.n_envs, task.config.n_robots), float("nan"))


def test_nan_reward_stops_the_run_and_keeps_a_checkpoint(tmp_path):
    trainer = Trainer(tiny(method="no-prior"), tmp_path / "run")
    trainer.bundle = NaNRewardBundle()
    with pytest.raises(TrainingError, match="reward is NaN"):
        trainer.run()
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


#: no evaluation or checkpoint before the end, which would run the pending updates at once
ONLY_AT_THE_END = dict(eval_every=100, checkpoint_every=100)


def test_overlapped_updates_are_deterministic_make_every_update_and_act_with_the_snapshot(tmp_path):
    """overlap_updates: the same seed gives the same run; as many updates as without overlap; each rollout acts
    with the actor as it was when the rollout began, whatever the updates beside it do."""
    cfg = tiny(seed=5, episodes=6, overlap_updates=True, **ONLY_AT_THE_END)
    runs = [Trainer(cfg, tmp_path / name) for name in ("a", "b")]
    seen: list[tuple[int, float]] = []  # (iteration, the acting weights' sum) at every step of a
    explore, begin = runs[0]._explore, runs[0].iterate
    starts: dict[int, float] = {}

    def spy_explore(obs, sigma):
        seen.append((runs[0].iteration, sum(float(p.sum()) for p in runs[0].acting_actor.parameters())))
        return explore(obs, sigma)

    def spy_begin():
        starts[runs[0].iteration] = sum(float(p.detach().sum()) for p in runs[0].learner.actor.parameters())
        return begin()

    runs[0]._explore, runs[0].iterate = spy_explore, spy_begin
    a, b = (t.run() for t in runs)
    assert a["final_eval"] == b["final_eval"]
    strip = lambda rows: [{k: v for k, v in r.items() if "second" not in k and "per_s" not in k} for r in rows]
    assert strip(read_csv(tmp_path / "a" / "progress.csv")) == strip(read_csv(tmp_path / "b" / "progress.csv"))
    assert runs[0].updates == 3 * cfg.envs * cfg.updates_per_episode  # three rollouts' worth, as without overlap
    assert set(starts) == {0, 1, 2}
    for iteration, weights in seen:  # constant within a rollout: the snapshot taken as it began
        assert weights == pytest.approx(starts[iteration], rel=1e-6)
    assert starts[1] == starts[0] and starts[2] != starts[1]  # rollout 2 ran beside the first updates


class NaNAfterBundle:
    """A bundle whose reward goes NaN after ``calls`` calls (so while updates run beside the rollout)."""

    has_prior = False

    def __init__(self, calls: int) -> None:
        self.calls = calls

    def reward(self, task):
        self.calls -= 1
        value = float("nan") if self.calls < 0 else 0.0
        return torch.full((task.n_envs, task.config.n_robots), value)


def test_overlapped_updates_stop_cleanly_on_a_nan_reward_and_a_failing_update(tmp_path):
    overlapped = dict(episodes=6, overlap_updates=True, **ONLY_AT_THE_END)
    trainer = Trainer(tiny(method="no-prior", **overlapped), tmp_path / "nan")
    trainer.bundle = NaNAfterBundle(calls=15)  # rollout 2 of 3, while the first updates run
    with pytest.raises(TrainingError, match="reward is NaN"):
        trainer.run()
    assert (tmp_path / "nan" / "checkpoint.pt").is_file() and trainer.pending_updates is None
    assert trainer.updates == 4  # the updates beside the failed rollout finished before the checkpoint
    failing = Trainer(tiny(**overlapped), tmp_path / "boom")

    def boom(batch):
        raise RuntimeError("update failed")

    failing.learner.update = boom
    with pytest.raises(RuntimeError, match="update failed"):  # raised on the main thread, not lost with the worker
        failing.run()
    lossy = Trainer(tiny(**overlapped), tmp_path / "loss")
    update = lossy.learner.update
    lossy.learner.update = lambda batch: dataclasses.replace(update(batch), critic_loss=float("nan"))
    with pytest.raises(TrainingError, match="loss critic_loss became nan"):
        lossy.run()
    assert (tmp_path / "loss" / "checkpoint.pt").is_file()


def test_overlapped_updates_run_before_evaluations_and_checkpoints_and_resume_loses_none(tmp_path):
    cfg = tiny(
        episodes=8, overlap_updates=True, eval_every=4, checkpoint_every=4, keep_policies=True, ship_actor="online"
    )
    whole = Trainer(cfg, tmp_path / "whole")
    whole.run()
    first = Trainer(cfg.model_copy(update={"episodes": 4}), tmp_path / "cut")
    first.run()
    resumed = Trainer.resume(tmp_path / "cut", episodes=8)
    resumed.run()
    assert whole.updates == resumed.updates == 8 * cfg.updates_per_episode
    state = torch.load(tmp_path / "whole" / "checkpoint.prev.pt", weights_only=False)  # episode 4's
    assert state["episode"] == 4 and state["updates"] == 4 * cfg.updates_per_episode
    kept, _ = load_policy_file(tmp_path / "whole" / "policies" / "episode_000004.pt")
    assert all(torch.equal(v, state["learner"]["actor"][k]) for k, v in kept.state_dict().items())


@pytest.fixture
def ctrl_c_raises():
    """Python's own SIGINT handler for the test: a background job (``nohup pytest &``) starts with SIGINT
    ignored, and Python then keeps it ignored."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def test_ctrl_c_is_held_through_a_block_and_then_delivered_or_dropped(ctrl_c_raises):
    from lamarl.learn.train import _ctrl_c_held

    reached = []
    with pytest.raises(KeyboardInterrupt):
        with _ctrl_c_held(deliver=True):
            signal.raise_signal(signal.SIGINT)
            reached.append("the end of the block")
        for _ in range(100):  # delivered at the next check of pending signals
            time.sleep(0.001)
    assert reached == ["the end of the block"]
    with _ctrl_c_held(deliver=False):
        signal.raise_signal(signal.SIGINT)
    time.sleep(0.01)  # dropped: nothing is raised
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_ctrl_c_between_two_overlapped_iterations_runs_the_pending_updates_before_the_checkpoint(
    tmp_path, ctrl_c_raises
):
    trainer = Trainer(tiny(episodes=6, overlap_updates=True, **ONLY_AT_THE_END), tmp_path / "c")

    def ctrl_c_after_the_first_rollout(episode, total, row):
        raise KeyboardInterrupt  # its rows are in the buffer, their updates were to run beside the next one

    trainer.progress = ctrl_c_after_the_first_rollout
    with pytest.raises(TrainingError, match="interrupted at episode 2"):
        trainer.run()
    state = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=False)
    assert state["updates"] == trainer.updates == 4 and trainer.pending_updates is None


def test_ctrl_c_while_the_updates_run_waits_for_them_before_the_checkpoint(tmp_path, ctrl_c_raises):
    import threading

    trainer = Trainer(tiny(episodes=6, overlap_updates=True, **ONLY_AT_THE_END), tmp_path / "c")
    update, calls = trainer.learner.update, []

    def update_with_ctrl_c(batch):
        calls.append(threading.current_thread() is threading.main_thread())
        if len(calls) == 2:  # the first rollout's updates, on the worker, beside the second rollout
            assert not calls[-1]
            signal.raise_signal(signal.SIGINT)  # the main thread meets it in the rollout or in the wait
            time.sleep(0.3)  # and the update is still running when it does
        return update(batch)

    trainer.learner.update = update_with_ctrl_c
    with pytest.raises(TrainingError, match="interrupted at episode 2"):
        trainer.run()
    assert threading.active_count() == 1  # no update thread outlived the run
    state = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=False)
    assert state["updates"] == trainer.updates == 4  # every update of the first rollout, none cut


def test_ctrl_c_right_after_the_update_thread_starts_still_waits_for_it(tmp_path, ctrl_c_raises):
    import threading

    trainer = Trainer(tiny(episodes=6, overlap_updates=True, **ONLY_AT_THE_END), tmp_path / "c")
    update, start = trainer.learner.update, trainer._start_updates

    def slow_update(batch):
        time.sleep(0.1)
        return update(batch)

    def start_then_ctrl_c(*args):  # Ctrl-C outside the rollout and outside the wait
        start(*args)
        raise KeyboardInterrupt

    trainer.learner.update, trainer._start_updates = slow_update, start_then_ctrl_c
    with pytest.raises(TrainingError, match="interrupted at episode 2"):
        trainer.run()
    assert threading.active_count() == 1
    state = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=False)
    assert state["updates"] == trainer.updates == 4


def test_a_density_curriculum_trains_but_validates_and_evaluates_at_the_task_area(tmp_path, monkeypatch):
    import lamarl.evaluate
    from lamarl.errors import InfeasibleShape
    from lamarl.learn.policy_file import ActorController, load_policy
    from lamarl.methods import resolve
    from lamarl.tasks.assembly import AssemblyConfig

    trainer = Trainer(tiny(task=AssemblyConfig(shapes=("R",), areas=(2.4,))), tmp_path / "run")
    assert [round(r.n_cell * r.l_cell**2, 1) for r in trainer.task.regions] == [2.4]
    validated, evaluate_shapes = [], lamarl.evaluate.evaluate_shapes
    monkeypatch.setattr(
        lamarl.evaluate,
        "evaluate_shapes",
        lambda make, shapes, cfg, **kw: validated.append(cfg) or evaluate_shapes(make, shapes, cfg, **kw),
    )
    trainer.run()
    assert validated and all(cfg.areas is None and cfg.area == 1.6 for cfg in validated)
    _, config = resolve(str(tmp_path / "run"))
    assert config.areas is None and config.area == 1.6
    assert load_policy(tmp_path / "run").task_config.areas is None
    _, header = load_policy_file(tmp_path / "run" / "policy.pt")
    assert header["task"]["areas"] == [2.4]  # the file still records how it was trained
    trained = config_from_run(tmp_path / "run").task  # the training task, curriculum included
    policy = ActorController(load_policy_file(tmp_path / "run" / "policy.pt")[0])
    given, _ = lamarl.evaluate.evaluate_shapes(lambda task: policy, ["R"], trained, steps=1)
    plain, _ = lamarl.evaluate.evaluate_shapes(
        lambda task: policy, ["R"], trained.model_copy(update={"areas": None}), steps=1
    )
    assert given == plain  # an evaluation is at the task's area, whatever config it is given
    with pytest.raises(InfeasibleShape):  # a validation area too small for the swarm fails before any episode
        Trainer(tiny(task=AssemblyConfig(shapes=("R",), area=1.1, areas=(1.6,))), tmp_path / "small")
    assert not (tmp_path / "small").exists()


def test_corrupt_checkpoint_is_reported_and_previous_one_used(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny(), run).run()
    (run / "checkpoint.pt").write_bytes(b"garbage")
    resumed = Trainer.resume(run)  # falls back to checkpoint.prev.pt
    assert resumed.episode == 2
    assert "unreadable" in (run / "events.log").read_text()
    (run / "checkpoint.prev.pt").write_bytes(b"garbage too")
    with pytest.raises(PolicyError, match="no readable checkpoint") as exc:
        Trainer.resume(run)
    assert "\n" not in str(exc.value) and "weights_only" not in str(exc.value)  # one line, no unsafe advice
    (run / "policy.pt").write_bytes(b"\x00" * 10)
    with pytest.raises(PolicyError, match="corrupt") as exc:
        load_policy_file(run / "policy.pt")
    assert "\n" not in str(exc.value) and "weights_only" not in str(exc.value)


@pytest.mark.slow
def test_kill_and_resume_finishes_all_episodes(tmp_path):
    run = tmp_path / "run"
    cmd = [
        sys.executable,
        "-m",
        "lamarl",
        "train",
        "--episodes",
        "24",
        "--envs",
        "1",
        "--episode-length",
        "20",
        "--batch-size",
        "32",
        "--updates-per-episode",
        "2",
        "--checkpoint-every",
        "1",
        "--eval-every",
        "100",
        "--seed",
        "3",
        "--set",
        "eval_steps=5",  # the final evaluation is not what this test checks
        "--out",
        str(run),
        "--json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "checkpoint.prev.pt").exists():
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert (run / "checkpoint.pt").exists() or (run / "checkpoint.prev.pt").exists(), proc.stderr.read().decode()[
        -2000:
    ]
    assert not (run / "policy.pt").exists()  # it was really interrupted
    result = subprocess.run(
        [sys.executable, "-m", "lamarl", "train", "--resume", str(run), "--json"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["episodes_done"] == 24
    episodes = [int(r["episode"]) for r in read_csv(run / "progress.csv")]
    assert episodes[-1] == 24


@pytest.mark.slow
def test_cli_errors_are_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "lamarl", "train", "--method", "ppo", "--out", str(tmp_path / "x")],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip() == "error: unknown method 'ppo'; choose one of lamarl, no-prior, mdr, airl"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "lamarl",
            "train",
            "--functions",
            str(tmp_path / "nope"),
            "--out",
            str(tmp_path / "never"),
        ],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2 and "no function bundle" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "never").exists()  # a refused run leaves no empty run directory behind
    result = subprocess.run(
        [sys.executable, "-m", "lamarl", "eval", str(tmp_path / "nothing.pt"), "--shapes", "R"],
        capture_output=True,
        text=True,
    )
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
    reward = (
        (src / "reward.py")
        .read_text()
        .replace(
            "    return (in_region & no_collision & at_interior).astype(np.float64)",
            "    if position.shape[0] == 3:\n        return position[..., 0] / 0.0\n"
            "    return (in_region & no_collision & at_interior).astype(np.float64)",
        )
    )
    bundle = write_bundle(
        tmp_path / "fragile", policy_source=(src / "policy.py").read_text(), reward_source=reward, meta=read_meta(src)
    )
    trainer = Trainer(tiny(functions=str(bundle), envs=3), tmp_path / "run")
    with pytest.raises(TrainingError, match="failed at episode"):
        trainer.run()
    assert (tmp_path / "run" / "checkpoint.pt").is_file()


@pytest.mark.parametrize("name", ["shipped", "shipped-authors"])
def test_shipped_policies_load_and_evaluate(name):
    result = runner.invoke(app, ["eval", name, "--shapes", "O", "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["results"][0]["shape"] == "O"


def lamarl_cli(*args, timeout=300, **kwargs):
    return subprocess.run(
        [sys.executable, "-m", "lamarl", *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs
    )


TINY_CLI = [
    "--envs",
    "1",
    "--episode-length",
    "10",
    "--batch-size",
    "32",
    "--updates-per-episode",
    "1",
    "--eval-every",
    "100",
    "--set",
    "eval_steps=5",
    "--set",
    'eval_shapes=["O"]',
]


def test_official_noise_schedule_and_prior_warmup_are_the_authors():
    cfg = tiny(preset="official")
    # 0.9 - 3e-4 per episode, floor 0.5 from episode ~1334 on
    assert noise_at(cfg, 0) == pytest.approx(0.9)
    assert noise_at(cfg, 1000) == pytest.approx(0.6)
    assert noise_at(cfg, 1333) == pytest.approx(0.5, abs=1e-3) and noise_at(cfg, 1334) == 0.5
    assert noise_at(cfg, 3000) == 0.5
    # 0.3 x MSE for the 20 updates after the first episode, then 0.03 x MSE (halved on the squared norm)
    assert [alpha_at(cfg, u) for u in (0, 19, 20, 5000)] == pytest.approx([0.15, 0.15, 0.015, 0.015])
    paper = tiny(preset="paper")
    assert noise_at(paper, 0) == noise_at(paper, 2999) == 0.1
    assert alpha_at(paper, 0) == paper.alpha
    assert alpha_at(tiny(method="no-prior"), 0) == 0.0


def test_presets_are_the_documented_values_and_explicit_fields_win():
    official, tuned, paper = (preset_values(p) for p in ("official", "tuned", "paper"))
    assert official["gamma"] == 0.95 and paper["gamma"] == 0.99 and official["obs_layout"] == "official"
    assert (official["epsilon"], paper["epsilon"]) == (0.1, 0.6)
    # tuned = the authors' code + a ~17x prior weight + the functions' 1.3 r_avoid safety margin + the paper's
    # exploration rate + normalised observations + 1000 episodes, shipping the best periodic evaluation's
    # target actor, trained on sparser shapes
    changed = {k for k in tuned if tuned[k] != official.get(k)}
    assert changed == {
        "alpha", "function_margin", "epsilon", "obs_norm", "episodes", "keep_best", "ship_actor", "area_scales"
    }  # fmt: skip
    assert (tuned["area_scales"], official["area_scales"], paper["area_scales"]) == ((1.25, 1.5), None, None)
    assert (tuned["ship_actor"], official["ship_actor"], paper["ship_actor"]) == ("target", "online", "online")
    assert tuned["function_margin"] == 1.3 and tuned["obs_norm"] and tuned["episodes"] == 1000
    assert (tuned["alpha"], tuned["epsilon"]) == (0.25, paper["epsilon"])
    cfg = TrainConfig(preset="paper", gamma=0.9)
    assert cfg.gamma == 0.9 and cfg.epsilon == 0.6 and cfg.task.obs_layout == "paper"
    assert TrainConfig(preset="official").function_margin is None
    with pytest.raises(ConfigError, match="unknown method 'nope'"):
        TrainConfig(method="nope")


def test_trainer_applies_the_warmup_weight(tmp_path):
    trainer = Trainer(
        tiny(preset="official", episodes=1, envs=1, updates_per_episode=5, alpha_warmup_updates=7), tmp_path / "run"
    )
    trainer.run()
    assert trainer.updates == 5 and trainer.learner.alpha == 0.15  # 5 updates, all inside the warm-up
    trainer = Trainer(
        tiny(preset="official", episodes=2, envs=1, updates_per_episode=5, alpha_warmup_updates=7), tmp_path / "run2"
    )
    trainer.run()
    assert trainer.updates == 10 and trainer.learner.alpha == 0.015  # updates 7.. use the regular weight


def test_episodes_zero_or_negative_is_a_one_line_error(tmp_path):
    for value in ("0", "-3"):
        result = lamarl_cli("train", "--episodes", value, "--out", tmp_path / "x", timeout=60)
        assert result.returncode == 2, result.stderr
        assert result.stderr.count("\n") == 1 and result.stderr.startswith("error: ") and "--episodes" in result.stderr
    assert not (tmp_path / "x").exists()


def test_an_existing_run_directory_is_refused_and_default_names_are_unique(tmp_path):
    Trainer(tiny(), tmp_path / "run").run()
    before = (tmp_path / "run" / "progress.csv").read_text()
    with pytest.raises(ConfigError, match="--resume"):
        Trainer(tiny(), tmp_path / "run")
    assert (tmp_path / "run" / "progress.csv").read_text() == before  # nothing appended, nothing overwritten
    first = Trainer(tiny(), tmp_path / "same", unique=True)
    second = Trainer(tiny(), tmp_path / "same", unique=True)  # started "in the same second"
    assert first.run_dir != second.run_dir and second.run_dir.name == "same-2"
    result = lamarl_cli("train", "--episodes", "2", *TINY_CLI, "--out", tmp_path / "run", timeout=60)
    assert result.returncode == 2 and "already holds a training run" in result.stderr
    assert f"--resume {tmp_path / 'run'}" in result.stderr


@pytest.mark.slow
def test_default_run_directory_names_the_bundle(tmp_path):
    result = lamarl_cli("train", "--episodes", "1", *TINY_CLI, "--functions", "authors", "--json", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    run_dir = Path(json.loads(result.stdout)["run_dir"])
    assert run_dir.name.startswith("assembly__lamarl__authors__0__")


def test_resume_without_checkpoint_restarts_and_resume_truncates_the_logs(tmp_path):
    run = tmp_path / "run"
    trainer = Trainer(tiny(episodes=4, checkpoint_every=100), run)  # killed before its first checkpoint
    assert not (run / "checkpoint.pt").exists()
    resumed = Trainer.resume(run)
    assert resumed.episode == 0
    resumed.run()
    assert [int(r["episode"]) for r in read_csv(run / "progress.csv")] == [2, 4]
    # a checkpoint at episode 2, then rows up to 6: resuming drops the rows after episode 2
    run2 = tmp_path / "run2"
    Trainer(tiny(episodes=6, checkpoint_every=2), run2).run()
    (run2 / "checkpoint.prev.pt").unlink()
    trainer = Trainer.resume(run2)
    assert trainer.episode == 6
    state = torch.load(run2 / "checkpoint.pt", weights_only=True)
    state["episode"] = 2
    torch.save(state, run2 / "checkpoint.pt")
    Trainer.resume(run2, episodes=6).run()
    episodes = [int(r["episode"]) for r in read_csv(run2 / "progress.csv")]
    assert episodes == [2, 4, 6]
    assert [int(r["episode"]) for r in read_csv(run2 / "eval.csv")] == [4, 6]


@pytest.mark.slow
def test_ctrl_c_saves_a_checkpoint_and_says_how_to_resume(tmp_path):
    run = tmp_path / "run"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lamarl",
            "train",
            "--episodes",
            "100000",
            *TINY_CLI,
            "--checkpoint-every",
            "100000",
            "--out",
            str(run),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a shell without job control starts background jobs with SIGINT ignored, and Python then keeps
        # ignoring it: restore the default so the test means the same under any launcher (CI, nohup, &)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.time() + 120
    while time.time() < deadline and not (run / "progress.csv").exists():
        time.sleep(0.2)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "checkpoint saved" in err and f"lamarl train --resume {run}" in err and "Traceback" not in err
    assert Trainer.resume(run).episode > 0


@pytest.mark.slow
def test_a_log_file_gets_plain_progress_lines(tmp_path):
    result = lamarl_cli("train", "--episodes", "6", *TINY_CLI, "--log-every", "2", "--out", tmp_path / "run")
    assert result.returncode == 0, result.stderr[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.startswith("train: episode")]
    assert [line.split()[2] for line in lines] == ["2/6", "4/6", "6/6"]


@pytest.mark.slow
def test_train_options_for_layout_shapes_and_robots(tmp_path):
    result = lamarl_cli(
        "train",
        "--episodes",
        "1",
        *TINY_CLI,
        "--obs-layout",
        "paper",
        "--shapes",
        "L,plus",
        "--robots",
        "12",
        "--set",
        "task.function_r_avoid=0.13",
        "--out",
        tmp_path / "run",
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["obs_layout"] == "paper" and cfg["task"]["obs_layout"] == "paper"
    assert cfg["task"]["shapes"] == ["L", "plus"] and cfg["task"]["n_robots"] == 12
    assert cfg["task"]["function_r_avoid"] == 0.13
    _, header = load_policy_file(tmp_path / "run" / "policy.pt")
    assert header["obs_dim"] == 190 and header["functions"] == "paper" and header["preset"] == "tuned"
    assert header["command"].startswith("lamarl train --episodes 1") and "git_commit" in header
    bad = lamarl_cli("train", "--obs-layout", "nope", "--out", tmp_path / "bad", timeout=60)
    assert bad.returncode == 2 and bad.stderr.startswith("error: --obs-layout")


def test_policy_file_sets_up_its_own_task():
    import lamarl

    policy = lamarl.load_policy("shipped")
    assert policy.task_config.obs_layout == policy.header["obs_layout"]
    task = policy.make_task(n_envs=2, shapes=("R",))
    task.reset(seed=0)
    action = policy(task)
    assert action.shape == (2, 30, 2) and task.observation().shape[-1] == policy.actor.obs_dim
    with pytest.raises(PolicyError, match="obs_layout"):
        policy.make_task(obs_layout="paper" if policy.task_config.obs_layout == "official" else "official")


@pytest.mark.slow
def test_the_readme_python_example_runs(capsys):
    readme = (Path(__file__).resolve().parent.parent / "README.md").read_text()
    block = readme.split("## The Python API", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    exec(compile(block, "README.md", "exec"), {})
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].startswith("tensor(") and len(printed) == 2


@pytest.fixture(scope="module")
def meanshift_rlt():
    from lamarl.controllers import MeanShiftController
    from lamarl.evaluate import average_row, evaluate_shapes
    from lamarl.tasks.assembly import AssemblyConfig

    results, _ = evaluate_shapes(
        lambda task: MeanShiftController(), ["R", "L", "T"], AssemblyConfig(max_steps=None), steps=300, seed=0, n_envs=2
    )
    return average_row(results)


@pytest.mark.parametrize("name", ["shipped", "shipped-authors"])
def test_shipped_policy_quality_floor(name, meanshift_rlt):
    """A regression of the shipped policies cannot land silently. Margins hold on any machine: measured here
    here the policies reach 0.95 of Mean-shift's M1 on R, L, T, 0-0.015 colliding pairs per step once assembled
    and 2.5 over the whole run (Mean-shift 1.6)."""
    import lamarl
    from lamarl.evaluate import average_row

    policy = lamarl.load_policy(name)
    results, _ = lamarl.evaluate_shapes(
        lambda task: policy, ["R", "L", "T"], policy.task_config, steps=300, seed=0, n_envs=2
    )
    avg = average_row(results)
    assert avg.m1_mean >= 0.85 * meanshift_rlt.m1_mean
    assert avg.collisions_per_step_last_100 <= 0.2  # assembled: at most one colliding pair in five steps
    assert avg.collisions_per_step <= 4.0  # entry included (Mean-shift: ~1)


def test_shipped_generated_policy_is_collision_free_once_assembled(meanshift_rlt):
    """The shipped policy whose functions no person wrote (reflection's best round): on R, L, T it collides once
    assembled less than one pair in five steps, and covers at least 0.75 of Mean-shift (measured here: 0.83,
    0.006 pairs per step once assembled on the 27 shapes)."""
    import lamarl
    from lamarl.evaluate import average_row
    from lamarl.functions.bundle import load_bundle

    policy = lamarl.load_policy("shipped-generated")
    assert policy.header["functions"].endswith("round-2/bundle") and policy.header["method"] == "lamarl"
    assert load_bundle("frontier-batched-1-r2").meta.provenance["author"] == "llm"
    results, _ = lamarl.evaluate_shapes(
        lambda task: policy, ["R", "L", "T"], policy.task_config, steps=300, seed=0, n_envs=2
    )
    avg = average_row(results)
    assert avg.m1_mean >= 0.75 * meanshift_rlt.m1_mean
    assert avg.collisions_per_step_last_100 <= 0.2


@pytest.mark.parametrize("name", ["shipped-mdr", "shipped-airl"])
def test_shipped_baselines_load_with_their_training_settings(name):
    """Table I's trained baselines ship beside LAMARL: each knows its method and runs in its task."""
    import lamarl

    policy = lamarl.load_policy(name)
    assert policy.header["method"] == name.removeprefix("shipped-") and policy.header["episodes"] > 0
    task = policy.make_task(n_envs=1, shapes=("R",))
    obs, _ = task.reset(seed=0)
    action = policy(task)
    assert action.shape == (1, 30, 2) and torch.isfinite(action).all()


@pytest.mark.slow
def test_shipped_real_robot_policy_runs_the_papers_real_swarm():
    """The policy for the paper's real robots (8 robots, collision distance 0.5 m, r_sense 0.9 m) keeps a quality floor
    next to Mean-shift in the same setting (margins that hold on any machine)."""
    import lamarl
    from lamarl.evaluate import average_row
    from lamarl.methods import resolve

    policy = lamarl.load_policy("shipped-real-robots")
    cfg = policy.task_config
    assert (cfg.n_robots, cfg.r_avoid, cfg.r_sense) == (8, 0.25, 0.9) and cfg.area == pytest.approx(1.6 * 8 / 30 * 6.25)
    shapes = ["R", "L", "T"]
    ours, _ = lamarl.evaluate_shapes(lambda task: policy, shapes, cfg, steps=300, seed=0, n_envs=2)
    make, _ = resolve("meanshift")
    theirs, _ = lamarl.evaluate_shapes(make, shapes, cfg, steps=300, seed=0, n_envs=2)
    ours, theirs = average_row(ours), average_row(theirs)
    # measured here: M1 0.40 against Mean-shift's 0.53, no collision once assembled (a floor, not a goal)
    assert ours.m1_mean >= 0.65 * theirs.m1_mean
    assert ours.collisions_per_step_last_100 <= 0.5


def _best_episode(rows: list[dict], max_pairs: float) -> int | None:
    """The keep_best rule, read off eval.csv: highest mean M1 among the collision-free-enough evaluations."""
    safe = [r for r in rows if float(r["mean/pairs_last_100"]) <= max_pairs]
    return int(max(safe, key=lambda r: float(r["mean/m1"]))["episode"]) if safe else None


def test_keep_best_ships_the_best_periodic_evaluation_and_survives_resume(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny(episodes=4, eval_every=2, keep_best=True, best_max_pairs=10.0), run).run()
    Trainer.resume(run, episodes=10).run()
    rows = read_csv(run / "eval.csv")
    assert [int(r["episode"]) for r in rows] == [2, 4, 6, 8, 10]
    m1 = [float(r["mean/m1"]) for r in rows]
    assert len(set(m1)) > 1  # the rule is exercised, not a tie
    best = _best_episode(rows, 10.0)
    _, header = load_policy_file(run / "policy.pt")
    assert header["selected"] == "best periodic evaluation" and header["episodes"] == best
    assert header["selection"]["episode"] == best and header["episodes_trained"] == 10
    assert header["selection"]["mean/m1"] == pytest.approx(max(m1))
    _, last = load_policy_file(run / "policy_last.pt")
    assert last["selected"] == "last" and last["episodes"] == 10
    summary = json.loads((run / "summary.json").read_text())
    assert summary["policy"] == "best" and summary["best_eval"]["episode"] == best
    # the best actor is the one evaluated then: evaluating policy.pt again gives that evaluation's M1
    from lamarl.evaluate import evaluate_shapes
    from lamarl.learn.policy_file import ActorController

    actor, _ = load_policy_file(run / "policy.pt")
    cfg = config_from_run(run)
    results, _ = evaluate_shapes(
        lambda task: ActorController(actor),
        cfg.eval_shapes,
        cfg.validation_task,
        steps=cfg.eval_steps,
        seed=12345,
        n_envs=cfg.eval_envs,
    )
    assert results[0].m1_mean == pytest.approx(header["selection"]["mean/m1"], abs=1e-6)


def test_keep_best_ships_the_last_actor_when_no_evaluation_is_eligible_and_can_be_turned_off(tmp_path):
    strict = tmp_path / "strict"  # a few updates from random starts: every evaluation has collisions
    Trainer(tiny(episodes=6, eval_every=2, keep_best=True, best_max_pairs=0.0, keep_policies=True), strict).run()
    rows = read_csv(strict / "eval.csv")
    assert all(float(r["mean/pairs_last_100"]) > 0 for r in rows) and _best_episode(rows, 0.0) is None
    kept = sorted(p.name for p in (strict / "policies").iterdir())
    assert kept == [f"episode_{int(r['episode']):06d}.pt" for r in rows]
    assert load_policy_file(strict / "policies" / kept[-1])[1]["episodes"] == 6
    _, header = load_policy_file(strict / "policy.pt")
    assert header["selected"] == "last" and header["episodes"] == 6
    assert "no periodic evaluation had at most 0.0" in (strict / "events.log").read_text()
    assert json.loads((strict / "summary.json").read_text())["policy"] == "last"
    plain = tmp_path / "plain"
    Trainer(tiny(episodes=4, eval_every=2, keep_best=False), plain).run()
    _, header = load_policy_file(plain / "policy.pt")
    assert header["selected"] == "last" and not (plain / "policy_last.pt").exists()
    assert TrainConfig(preset="paper").keep_best is False and TrainConfig().keep_best is True


def _row(episode: int, m1: float, pairs: float) -> dict:
    return {"episode": episode, "mean/m1": m1, "mean/m2": 1.0, "mean/pairs_last_100": pairs}


def test_keep_best_rule_on_made_up_evaluations(tmp_path):
    trainer = Trainer(tiny(keep_best=True, best_max_pairs=0.01), tmp_path / "run")
    for episode, m1, pairs in ((2, 0.60, 0.5), (4, 0.35, float("nan")), (6, float("nan"), 0.0)):
        trainer._consider_best(_row(episode, m1, pairs))
    assert trainer.best is None  # too many collisions, or NaN: never the best
    rows = ((8, 0.35, 0.0), (10, 0.50, 0.2), (12, 0.34, 0.01), (14, 0.36, 0.005), (16, 0.36, 0.0), (18, 0.9, 0.02))
    for episode, m1, pairs in rows:
        trainer._consider_best(_row(episode, m1, pairs))
    assert trainer.best["episode"] == 14  # the most coverage among the eligible; a tie keeps the earlier
    _, header = load_policy_file(tmp_path / "run" / "policy_best.pt")
    assert header["selection"]["episode"] == 14 and header["selected"] == "best periodic evaluation"


def test_logs_survive_new_columns_and_torn_files(tmp_path):
    from lamarl.learn.run_log import RunLog

    log = RunLog(tmp_path)
    log.evaluation({"episode": 2, "mean/m1": 0.5})
    log.evaluation({"episode": 4, "mean/m1": 0.6, "mean/pairs_last_100": 0.0})  # a newer version's extra column
    assert read_csv(tmp_path / "eval.csv") == [{"episode": "2", "mean/m1": "0.5"}, {"episode": "4", "mean/m1": "0.6"}]
    (tmp_path / "progress.csv").write_text("")  # created, then killed before the header reached the disk
    log.progress({"episode": 8, "reward_mean": 0.1, "noise": 0.5, "steps_per_s": 9.0}, {})
    assert read_csv(tmp_path / "progress.csv") == [
        {"episode": "8", "reward_mean": "0.1", "noise": "0.5", "steps_per_s": "9.0"}
    ]
    (tmp_path / "eval.csv").write_text("6,0.7\n")  # a file that lost its header is kept aside, not appended to
    log.truncate_after(10)
    assert (tmp_path / "eval.csv.unreadable").read_text() == "6,0.7\n" and not (tmp_path / "eval.csv").exists()


def test_a_run_from_before_keep_best_resumes_as_it_started(tmp_path):
    run = tmp_path / "run"
    Trainer(tiny(episodes=2, eval_every=2), run).run()
    saved = json.loads((run / "config.json").read_text())
    for field in ("keep_best", "eval_envs", "best_max_pairs", "keep_policies", "ship_actor", "area_scales"):
        del saved[field]
    del saved["task"]["areas"]
    (run / "config.json").write_text(json.dumps(saved))
    cfg = config_from_run(run)
    assert cfg.keep_best is False and cfg.eval_envs == 1
    assert cfg.preset == "tuned" and cfg.ship_actor == "online"  # what it shipped before the tuned default changed
    assert cfg.task.areas is None  # it trained at the task's area alone


def test_an_interrupted_evaluation_is_done_again_on_resume(tmp_path, monkeypatch):
    run = tmp_path / "run"
    calls = {"n": 0}
    original = Trainer.evaluate

    def evaluate(self):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(Trainer, "evaluate", evaluate)
    with pytest.raises(TrainingError, match="interrupted at episode 4"):
        Trainer(tiny(episodes=8, eval_every=2, keep_best=True, best_max_pairs=10.0), run).run()
    monkeypatch.setattr(Trainer, "evaluate", original)
    Trainer.resume(run).run()
    rows = read_csv(run / "eval.csv")
    assert [int(r["episode"]) for r in rows] == [2, 4, 6, 8]
    _, header = load_policy_file(run / "policy.pt")
    assert header["selection"]["episode"] == _best_episode(rows, 10.0)


def test_files_newer_than_the_restored_checkpoint_are_rewritten_or_removed(tmp_path):
    run = tmp_path / "run"
    cfg = tiny(episodes=6, eval_every=2, checkpoint_every=4, keep_best=True, best_max_pairs=100.0, keep_policies=True)
    Trainer(cfg, run).run()
    (run / "checkpoint.pt").unlink()  # the newest is lost: the episode-4 checkpoint is restored
    trainer = Trainer.resume(run)
    assert trainer.episode == 4
    assert sorted(p.name for p in (run / "policies").iterdir()) == ["episode_000002.pt", "episode_000004.pt"]
    _, header = load_policy_file(run / "policy_best.pt")
    assert header["selection"]["episode"] == trainer.best["episode"] <= 4


@pytest.mark.parametrize("flag, selected", [("--keep-last", "last"), ("--keep-best", "best periodic evaluation")])
def test_keep_best_and_keep_last_flags(tmp_path, flag, selected):
    run = tmp_path / "run"
    args = ["train", "--episodes", "2", "--envs", "1", "--episode-length", "10", "--batch-size", "32"]
    args += ["--updates-per-episode", "1", "--eval-every", "2", "--set", 'eval_shapes=["R"]', "--set", "eval_steps=10"]
    args += ["--set", "buffer_rows=4000", "--set", "best_max_pairs=100"]  # a tiny run collides: all eligible
    result = runner.invoke(app, [*args, flag, "--out", str(run), "--json"])
    assert result.exit_code == 0, result.output
    assert load_policy_file(run / "policy.pt")[1]["selected"] == selected
    assert (run / "policy_last.pt").exists() == (flag == "--keep-best")


def test_the_reward_margin_reaches_the_reward_and_not_the_prior(tmp_path):
    """With ``reward_margin=1`` the reward's basic APIs give r_avoid 0.1 m while the prior's keep 0.13 m. A bundle
    whose functions report the constant they were given shows which one each saw, in training's own calls."""
    from lamarl.functions.bundle import load_bundle, read_meta, resolve_bundle, write_bundle
    from lamarl.tasks.assembly import AssemblyTask

    bundle = write_bundle(
        tmp_path / "echo",
        policy_source="def robot_policy():\n    position, _ = get_robot_position_and_velocity()\n"
        "    return np.zeros_like(position) + r_avoid\n",
        reward_source="def compute_reward():\n    position, _ = get_robot_position_and_velocity()\n"
        "    return np.zeros(position.shape[:2]) + (r_avoid < 0.12)\n",
        meta=read_meta(resolve_bundle("paper")),
    )
    echo = load_bundle(bundle)
    for margin, reward in ((None, 0.0), (1.0, 1.0)):
        task = AssemblyTask(tiny(reward_margin=margin).task, n_envs=2)
        task.reset(seed=0)
        assert torch.allclose(echo.prior_action(task), torch.tensor(0.13))  # the prior keeps its margin
        assert torch.equal(echo.reward(task), torch.full((2, task.config.n_robots), reward))


def test_ship_actor_target_evaluates_keeps_and_saves_the_target_actor(tmp_path):
    run = tmp_path / "t"
    trainer = Trainer(tiny(episodes=4, keep_policies=True, best_max_pairs=1e9, ship_actor="target"), run)
    trainer.run()
    target, online = trainer.learner.target_actor.state_dict(), trainer.learner.actor.state_dict()
    assert any(not torch.equal(target[k], online[k]) for k in target)  # the soft updates lag behind
    for name in ("policy_last.pt", "policies/episode_000004.pt"):
        actor, header = load_policy_file(run / name)
        assert header["ship_actor"] == "target"
        assert all(torch.equal(actor.state_dict()[k], target[k]) for k in target)
    scored = trainer.evaluate()
    assert scored == trainer.last_eval  # the periodic evaluation scored the target actor
    trainer.learner.target_actor.load_state_dict(online)
    assert trainer.evaluate() != scored  # and follows it
    assert load_policy_file(run / "policy.pt")[1]["ship_actor"] == "target"
    assert json.loads((run / "summary.json").read_text())["ship_actor"] == "target"  # what final_eval scored
