"""The faults of real robots (lamarl.faults): each does what its docstring says, the same seed gives the
same faults, and no fault at all changes nothing."""

from __future__ import annotations

import json
import math

import pytest
import torch
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.controllers.meanshift import MeanShiftController
from lamarl.evaluate import evaluate_shapes, rollout
from lamarl.faults import FaultConfig, Faults
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

CFG = AssemblyConfig(shapes=("R",), max_steps=None).with_swarm(n_robots=8, r_avoid=0.25, r_sense=0.9)


class Recorder:
    """A controller that keeps what it was shown and answers a fixed force per robot and step."""

    def __init__(self, force=None):
        self.seen, self.calls, self.force = [], 0, force

    def __call__(self, task):
        s = task.state
        self.seen.append((s.position.clone(), s.velocity.clone(), s.perception, getattr(task, "received", None)))
        self.calls += 1
        if self.force is not None:
            return self.force(self.calls, s)
        return torch.zeros(s.n_envs, s.n_robots, 2)


def _task(seed=0, n_envs=2):
    task = AssemblyTask(CFG, n_envs=n_envs)
    task.reset(seed=seed)
    return task


def _run(config, controller, steps=30, seed=0):
    task = _task()
    wrapped = Faults(config, seed=seed)(controller)
    truth = []
    for _ in range(steps):
        truth.append((task.pos.clone(), task.vel.clone()))
        action = wrapped(task)
        task.step(action)
    return task, truth


def test_no_fault_is_the_plain_rollout_bit_for_bit():
    a, b = _task(), _task()
    plain = rollout(a, MeanShiftController(), 40)
    faulty = rollout(b, Faults(FaultConfig())(MeanShiftController()), 40)
    assert torch.equal(plain.coverage, faulty.coverage) and torch.equal(a.pos, b.pos)


def test_position_noise_has_the_stated_sigma_and_is_shared_by_every_robot():
    rec = Recorder()
    _, truth = _run(FaultConfig(position_noise=0.05), rec, steps=200)
    errors = torch.stack([seen[0] - true[0] for seen, true in zip(rec.seen, truth)])
    assert errors.std().item() == pytest.approx(0.05, rel=0.05)
    assert abs(errors.mean().item()) < 0.005
    # one estimate per robot and step: the observation's neighbour offsets are differences of those estimates
    pos, _, perception, _ = rec.seen[-1]
    i, k = 0, 0
    j = int(perception.neighbor_ids[0, i, k])
    if j >= 0:
        assert (perception.pair_dist[0, i, j] - (pos[0, i] - pos[0, j]).norm()).abs() < 1e-5


def test_velocity_noise_leaves_positions_alone():
    rec = Recorder()
    _, truth = _run(FaultConfig(velocity_noise=0.1), rec, steps=100)
    assert all(torch.equal(seen[0], true[0]) for seen, true in zip(rec.seen, truth))
    errors = torch.stack([seen[1] - true[1] for seen, true in zip(rec.seen, truth)])
    assert errors.std().item() == pytest.approx(0.1, rel=0.08)


@pytest.mark.parametrize("delay", [1, 3])
def test_sensing_delay_shows_the_state_k_steps_old(delay):
    rec = Recorder(force=lambda n, s: torch.full((s.n_envs, s.n_robots, 2), 0.5))
    _, truth = _run(FaultConfig(sensing_delay=delay), rec, steps=20)
    for t in range(20):
        assert torch.equal(rec.seen[t][0], truth[max(t - delay, 0)][0])


def test_message_drop_hides_that_fraction_of_neighbours_from_the_receiver():
    rec = Recorder()
    _run(FaultConfig(message_drop=0.3), rec, steps=60)
    heard = torch.stack([r[3] for r in rec.seen])
    off_diagonal = ~torch.eye(CFG.n_robots, dtype=torch.bool)
    assert (~heard[..., off_diagonal]).float().mean().item() == pytest.approx(0.3, abs=0.03)
    assert not torch.equal(heard[..., 0, 1], heard[..., 1, 0])  # not symmetric: i may hear j while j misses i
    for _, _, p, h in rec.seen:
        ids = p.neighbor_ids
        valid = ids >= 0
        listened = torch.gather(h, 2, ids.clamp_min(0))
        assert bool(listened[valid].all())  # no neighbour slot holds a robot whose message was lost
        assert bool(p.pair_dist[~h].isinf().all())  # nor does any pair term


def test_mean_shift_reads_the_pairs_without_the_lost_messages():
    """Mean-shift's avoidance and consensus take their pairs from pairs_within: the masked distances."""
    from lamarl.controllers.terms import pairs_within

    task = _task()
    seen = []
    Faults(FaultConfig(message_drop=0.5))(lambda t: seen.append(t) or torch.zeros(2, CFG.n_robots, 2))(task)
    ids, dist = pairs_within(seen[0].state, 2.0 * CFG.r_sense)
    assert ids is None and bool(dist[~seen[0].received].isinf().all())


def test_control_period_holds_the_force_between_control_steps():
    rec = Recorder(force=lambda n, s: torch.full((s.n_envs, s.n_robots, 2), 0.1 * n))
    task = _task()
    wrapped = Faults(FaultConfig(control_period=2))(rec)
    applied = []
    for _ in range(10):
        applied.append(wrapped(task)[0, 0, 0].item())
        task.step(torch.zeros(2, CFG.n_robots, 2))
    assert rec.calls == 5
    assert applied == pytest.approx([0.1, 0.1, 0.2, 0.2, 0.3, 0.3, 0.4, 0.4, 0.5, 0.5])


def test_actuation_delay_applies_the_command_of_k_steps_ago():
    rec = Recorder(force=lambda n, s: torch.full((s.n_envs, s.n_robots, 2), 0.1 * n))
    task = _task()
    wrapped = Faults(FaultConfig(actuation_delay=2))(rec)
    applied = [wrapped(task)[0, 0, 0].item() for _ in range(5)]
    assert applied == pytest.approx([0.0, 0.0, 0.1, 0.2, 0.3])


def test_dead_robots_stop_at_the_stated_step_and_stay_put():
    push = lambda n, s: torch.full((s.n_envs, s.n_robots, 2), 0.8)  # noqa: E731
    task, truth = _run(FaultConfig(dead_robots=2, dead_after=5), Recorder(force=push), steps=40)
    dead = task.immobile
    assert dead is not None and dead.sum(1).tolist() == [2, 2]
    at_death = truth[5][0]
    assert torch.equal(task.pos[dead], at_death[dead])
    assert bool((task.vel[dead] == 0).all())
    assert bool((task.pos[~dead] - at_death[~dead]).norm(dim=-1).gt(0.05).all())  # the others went on


def test_the_same_seed_gives_the_same_faults_and_another_seed_others():
    config = FaultConfig(position_noise=0.02, message_drop=0.1, dead_robots=1)
    results = [
        evaluate_shapes(lambda t: MeanShiftController(), ["R"], CFG, steps=40, seed=s, faults=config)[0][0]
        for s in (3, 3, 4)
    ]
    assert results[0].m1_mean == results[1].m1_mean and results[0].m2_mean == results[1].m2_mean
    assert results[0].m1_mean != results[2].m1_mean


def test_more_dead_robots_than_robots_is_refused():
    from lamarl.errors import ConfigError

    with pytest.raises(ConfigError, match="dead robots"):
        _run(FaultConfig(dead_robots=9), Recorder(), steps=1)


def test_eval_takes_every_fault_and_reports_them_in_its_json():
    result = CliRunner().invoke(
        app,
        ["eval", "--controller", "meanshift", "--setting", "real-robots", "--shapes", "T", "--steps", "20",
         "--position-noise", "0.02", "--sensing-delay", "1", "--message-drop", "0.1", "--control-period", "2",
         "--actuation-delay", "1", "--dead-robots", "1", "--dead-after", "5", "--velocity-noise", "0.01", "--json"],
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert doc["faults"] == {
        "position_noise": 0.02, "velocity_noise": 0.01, "sensing_delay": 1, "message_drop": 0.1,
        "control_period": 2, "actuation_delay": 1, "dead_robots": 1, "dead_after": 5,
    }  # fmt: skip
    assert 0.0 <= doc["results"][0]["m1_mean"] <= 1.0 and not math.isnan(doc["results"][0]["m2_mean"])


def test_robustness_measures_every_method_under_every_fault_and_resumes(tmp_path):
    from lamarl.errors import ConfigError
    from lamarl.experiments.robustness import fault_grid, resolve_for_setting, run_robustness

    swarm = {"n_robots": 8, "r_avoid": 0.25, "r_sense": 0.9}
    resolved = resolve_for_setting(["meanshift", "random"], ["T"], swarm)
    grid = {k: v for k, v in fault_grid(20).items() if k in ("none", "one dead robot", "messages lost 30 %")}
    seen = []
    doc = run_robustness(resolved, ["T"], tmp_path, faults=grid, steps=20, progress=lambda *a: seen.append(a))
    assert set(doc["results"]) == set(grid) and all(set(r) == {"meanshift", "random"} for r in doc["results"].values())
    assert not any(kept for *_, kept in seen)
    table = (tmp_path / "robustness.md").read_text()
    assert table.count("\n| ") == 1 + len(grid) and (tmp_path / "robustness.png").stat().st_size > 10_000
    seen.clear()
    again = run_robustness(resolved, ["T"], tmp_path, faults=grid, steps=20, progress=lambda *a: seen.append(a))
    assert all(kept for *_, kept in seen) and again["results"] == doc["results"]
    with pytest.raises(ConfigError, match="another protocol"):
        run_robustness(resolved, ["T"], tmp_path, faults=grid, steps=30)
    with pytest.raises(ConfigError, match="trained for 30 robots"):
        resolve_for_setting(["shipped"], ["T"], swarm)


def test_a_reset_brings_the_dead_robots_back():
    task, _ = _run(FaultConfig(dead_robots=1), Recorder(), steps=3)
    assert task.immobile is not None and bool(task.immobile.any())
    task.reset(seed=1, env_index=[0])
    assert not bool(task.immobile[0].any()) and bool(task.immobile[1].any())
    task.reset(seed=1)
    assert not bool(task.immobile.any())
