"""The task contract (lamarl.tasks.base) over every task and every controller.

Every task (today: the assembly task in both observation layouts) must match its declared spaces, reset
some envs without touching the others, repeat itself for one seed and show its state through a read-only
view. Every controller (Mean-shift, rule, random, the prior of a batched and of a per-robot bundle, a
learned actor) must return finite forces of the action space's shape and leave the state as it found it.
"""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lamarl.controllers import MeanShiftController, RandomController, RuleController
from lamarl.functions.bundle import load_bundle
from lamarl.learn.networks import Actor
from lamarl.learn.policy_file import ActorController
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask
from lamarl.tasks.base import StateView, Task

E = 3  # envs per task: enough for a partial reset that leaves some envs alone

TASKS = {
    "assembly-paper": lambda: AssemblyTask(AssemblyConfig(shapes=("R", "plus"), max_steps=4), n_envs=E),
    "assembly-official": lambda: AssemblyTask(
        AssemblyConfig(shapes=("R", "plus"), max_steps=4, obs_layout="official"), n_envs=E
    ),
    # a large swarm's robot pairs (a neighbour list) and grid sensing, at a size a test affords
    "assembly-list": lambda: AssemblyTask(
        AssemblyConfig(shapes=("R", "plus"), max_steps=4), n_envs=E, pairs="list", sensing="grid"
    ),
}


def _actor(task):
    torch.manual_seed(0)
    return ActorController(Actor(task.observation_space.shape[-1]))


CONTROLLERS = {
    "meanshift": lambda task: MeanShiftController(),
    "rule": lambda task: RuleController(),
    "random": lambda task: RandomController(),
    "prior-batched": lambda task: load_bundle("paper", validate=False).prior_action,
    "prior-robot": lambda task: load_bundle("paper-robot", validate=False).prior_action,
    "actor": _actor,
}


#: What a controller may touch (controllers/base.py): the view, the observation, the random stream.
CONTROLLER_READS = {"state", "observation", "generator", "n_envs", "device", "observation_space", "action_space"}


class ContractOnly:
    """A task seen through what a controller may read: reaching past it (``task.pos``) or writing fails."""

    def __init__(self, task: Task) -> None:
        object.__setattr__(self, "_task", task)

    def __getattr__(self, name: str):
        if name not in CONTROLLER_READS:
            raise AttributeError(f"a controller read task.{name}, which is not part of the contract")
        return getattr(object.__getattribute__(self, "_task"), name)

    def __setattr__(self, name: str, value) -> None:
        raise AttributeError(f"a controller wrote task.{name}")


@pytest.fixture(params=list(TASKS))
def factory(request):
    return TASKS[request.param]


@pytest.fixture
def task(factory) -> Task:
    return factory()


def _tensors(state: StateView) -> dict[str, torch.Tensor]:
    """Every tensor a view exposes, its perception's included."""
    out = {f.name: getattr(state, f.name) for f in dataclasses.fields(state) if torch.is_tensor(getattr(state, f.name))}
    p = state.perception
    out.update({f"perception.{name}": t for name, t in p.tensors().items()})
    return {k: v for k, v in out.items() if v is not None}  # pair_ids: None for the pair matrix


def _clone(state: StateView) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in _tensors(state).items()}


def _changed(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], envs) -> list[str]:
    return [k for k in a if not torch.equal(a[k][envs], b[k][envs])]


# ---------------------------------------------------------------------------------------------- tasks
def test_task_implements_the_protocol(task):
    assert isinstance(task, Task)
    assert isinstance(task.metadata, dict) and task.metadata["name"]
    assert task.action_space.shape == (E, task.state.n_robots, 2)
    assert (task.action_space.low, task.action_space.high) == (-1.0, 1.0)


def test_reset_and_step_match_the_spaces(task):
    obs, info = task.reset(seed=0)
    assert task.observation_space.contains(obs) and torch.isfinite(obs).all()
    assert isinstance(info, dict)
    for _ in range(4):
        action = torch.rand(task.action_space.shape, generator=task.generator) * 2 - 1
        assert task.action_space.contains(action)
        obs, reward, terminated, truncated, info = task.step(action)
        assert task.observation_space.contains(obs) and torch.isfinite(obs).all()
        assert reward.shape == (E, task.state.n_robots) and reward.dtype == torch.float32
        assert terminated.shape == truncated.shape == (E,)
        assert terminated.dtype == truncated.dtype == torch.bool
    assert truncated.all()  # max_steps = 4
    torch.testing.assert_close(obs, task.observation(), rtol=0, atol=0)


@pytest.mark.parametrize("env_index", [[0, 2], torch.tensor([True, False, True])])
def test_partial_reset_leaves_the_other_envs_alone(task, env_index):
    task.reset(seed=0)
    for _ in range(2):
        task.step(RandomController()(task))
    before = _clone(task.state)
    obs, _ = task.reset(env_index=env_index)
    after = _clone(task.state)
    assert not _changed(before, after, [1])  # env 1: state and perception untouched
    assert _changed(before, after, [0, 2])  # the reset envs were re-drawn
    assert task.state.elapsed.tolist() == [0, 2, 0]
    assert task.observation_space.contains(obs)
    torch.testing.assert_close(obs, task.observation(), rtol=0, atol=0)


def test_one_seed_one_run(factory):
    def run():
        t = factory()
        obs = [t.reset(seed=7)[0]]
        ctrl = RandomController()
        obs += [t.step(ctrl(t))[0] for _ in range(3)]
        return torch.stack(obs)

    torch.testing.assert_close(run(), run(), rtol=0, atol=0)


def test_the_state_view_is_read_only_and_current(task):
    obs, _ = task.reset(seed=0)
    state = task.state
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.position = torch.zeros_like(state.position)
    with pytest.raises(dataclasses.FrozenInstanceError):
        state.perception.in_region = ~state.perception.in_region
    assert (state.n_envs, state.device) == (E, torch.device("cpu"))
    torch.testing.assert_close(obs[..., 0:2], state.position, rtol=0, atol=0)
    torch.testing.assert_close(obs[..., 2:4], state.velocity, rtol=0, atol=0)
    obs = task.step(torch.zeros(task.action_space.shape))[0]
    torch.testing.assert_close(obs[..., 0:2], task.state.position, rtol=0, atol=0)


# ---------------------------------------------------------------------------------------------- controllers
@pytest.mark.parametrize("name", list(CONTROLLERS))
def test_controller_acts_in_the_action_space_and_mutates_nothing(task, name):
    task.reset(seed=1)
    controller = CONTROLLERS[name](task)
    for _ in range(3):
        state = task.state
        values = _clone(state)
        versions = {k: v._version for k, v in _tensors(state).items()}  # any in-place write bumps these
        action = controller(ContractOnly(task))
        assert action.shape == task.action_space.shape and action.dtype == torch.float32
        assert torch.isfinite(action).all() and task.action_space.contains(action)
        assert {k: v._version for k, v in _tensors(task.state).items()} == versions
        assert not _changed(values, _clone(task.state), slice(None))
        task.step(action)
