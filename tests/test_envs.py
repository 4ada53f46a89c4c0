"""The PettingZoo environment passes PettingZoo's own API, seed and render tests."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pettingzoo")
from pettingzoo.test import parallel_api_test, parallel_seed_test, render_test  # noqa: E402
from pettingzoo.utils.conversions import parallel_to_aec  # noqa: E402

from lamarl import envs  # noqa: E402
from lamarl.errors import ConfigError  # noqa: E402

SMALL = dict(shape="R", n_robots=8, max_steps=20)


def test_pettingzoo_parallel_api():
    parallel_api_test(envs.parallel_env(**SMALL), num_cycles=30)


def test_pettingzoo_seed_determinism():
    parallel_seed_test(lambda: envs.parallel_env(**SMALL), num_cycles=20)


def test_pettingzoo_render():
    render_test(lambda render_mode=None: parallel_to_aec(envs.parallel_env(render_mode=render_mode, **SMALL)))


def test_episode_contract_and_state():
    env = envs.make(envs.ENV_ID, **SMALL, render_mode="rgb_array", render_size=200)
    obs, infos = env.reset(seed=3)
    assert env.agents == [f"robot_{i}" for i in range(8)] and obs["robot_0"].dtype == np.float32
    assert obs["robot_0"].shape == env.observation_space("robot_0").shape and set(infos["robot_0"]) == {
        "in_region",
        "collision",
    }
    assert env.state().shape == env.state_space.shape
    frame = env.render()
    assert frame.shape == (200, 200, 3) and frame.dtype == np.uint8 and frame.std() > 0
    steps = 0
    while env.agents:
        _, rewards, terminations, truncations, _ = env.step({a: np.zeros(2) for a in env.agents})
        steps += 1
        assert set(rewards.values()) <= {0.0, 1.0}  # the paper's sparse reward
    assert steps == 20 and all(truncations.values()) and not any(terminations.values())
    with pytest.raises(ConfigError, match="reset"):
        env.step({})
    again, _ = env.reset(seed=3)
    assert all(np.array_equal(again[a], obs[a]) for a in obs)


def test_bad_arguments_are_clear():
    with pytest.raises(ConfigError, match="render_mode"):
        envs.parallel_env(**SMALL, render_mode="video")
    with pytest.raises(ConfigError, match="unknown environment"):
        envs.make("lamarl/assembly-v9")
    env = envs.parallel_env(**{**SMALL, "shape": ["R", "plus"]})
    with pytest.raises(ConfigError, match="options"):
        env.reset(seed=0, options={"shape": "Q"})
    for seed in range(5):  # the chosen shape at a pose that keeps it inside the walls
        env.reset(seed=seed, options={"shape": "plus"})
        s = env.task.state
        assert int(s.shape_index[0]) == 1
        assert s.cells[0][s.cell_valid[0]].abs().max() < env.task.config.physics.arena_half
    with pytest.raises(ConfigError, match="areas"):
        env.reset(seed=0, options={"shape": "R", "area": 2.0})
    with pytest.raises(ConfigError, match="needs options"):
        env.reset(seed=0, options={"area": env.task.config.area})


def test_reset_picks_the_area_of_a_curriculum():
    env = envs.parallel_env(**{**SMALL, "shape": ["R", "plus"], "areas": [1.2, 2.4]})
    cells = {}
    for area in (None, 1.2, 2.4):
        options = {"shape": "plus"} if area is None else {"shape": "plus", "area": area}
        env.reset(seed=0, options=options)
        s = env.task.state
        assert env.task.regions[int(s.shape_index[0])].name == "plus"
        cells[area] = int(s.cell_valid[0].sum())
    assert cells[None] == cells[1.2] < cells[2.4]  # the first area by default; the sparser shape has more cells
