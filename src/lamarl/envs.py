"""The shape-assembly task as a PettingZoo ``ParallelEnv``: one swarm, one agent per robot.

The batched ``[E, N, ...]`` :class:`~lamarl.tasks.assembly.AssemblyTask` stays the native interface for
training code (thousands of robots per step in one call); this wrapper is for code written against
PettingZoo's API (``pip install 'lamarl[pettingzoo]'``)::

    env = lamarl.envs.parallel_env(shape="R", n_robots=30)
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {agent: env.action_space(agent).sample() for agent in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

Agents are ``robot_0 ... robot_{N-1}``. An observation is the robot's local observation vector (the
layout of ``obs_layout``), an action its active force in [-1, 1]² N, the reward the function bundle's
sparse reward (default: the paper's). Episodes end by truncation after ``max_steps`` steps; the task never
terminates. ``state()`` is the global state: every robot's position and velocity, ``[N, 4]`` flattened.
``render()`` draws the shape and the robots (``rgb_array``: an ``HxWx3`` uint8 frame).
"""

from __future__ import annotations

import functools
import math

import numpy as np
import torch

from lamarl.errors import ConfigError

ENV_ID = "lamarl/assembly-v0"

try:  # PettingZoo is an optional extra; the rest of lamarl does not need it
    from gymnasium import spaces
    from pettingzoo import ParallelEnv
except ImportError:  # pragma: no cover - exercised only without the extra
    ParallelEnv = object  # type: ignore[assignment,misc]
    spaces = None


class AssemblyParallelEnv(ParallelEnv):
    """One swarm of the shape-assembly task behind PettingZoo's parallel API."""

    metadata = {"name": "lamarl_assembly_v0", "render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(
        self,
        shape: str | list[str] = "R",
        n_robots: int = 30,
        *,
        render_mode: str | None = None,
        functions: str | None = "paper",
        max_steps: int = 200,
        obs_layout: str = "official",
        randomize_pose: bool = True,
        render_size: int = 480,
        **task_options,
    ) -> None:
        if spaces is None:
            raise ConfigError("the PettingZoo environment needs pettingzoo: pip install 'lamarl[pettingzoo]'")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(
                f"render_mode must be one of {self.metadata['render_modes']} or None, got {render_mode!r}"
            )
        from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

        shapes = (shape,) if isinstance(shape, str) else tuple(shape)
        config = AssemblyConfig(
            n_robots=n_robots,
            shapes=shapes,
            max_steps=max_steps,
            obs_layout=obs_layout,
            randomize_pose=randomize_pose,
            **task_options,
        )
        reward_fn = None
        if functions is not None:
            from lamarl.functions.bundle import load_bundle

            bundle = load_bundle(functions)
            reward_fn = bundle.reward
        self.task = AssemblyTask(config, n_envs=1, reward_fn=reward_fn)
        self.render_mode = render_mode
        self.render_size = render_size
        self.possible_agents = [f"robot_{i}" for i in range(n_robots)]
        self.agents: list[str] = []
        self._index = {agent: i for i, agent in enumerate(self.possible_agents)}
        self._observation_space = spaces.Box(-np.inf, np.inf, (config.obs_dim,), np.float32)
        self._action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.state_space = spaces.Box(-np.inf, np.inf, (4 * n_robots,), np.float32)
        self._obs: np.ndarray | None = None
        self._seeded = False

    # ------------------------------------------------------------------ spaces
    @functools.cache  # noqa: B019 (one space object per agent, as PettingZoo recommends)
    def observation_space(self, agent: str):
        return self._observation_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str):
        return self._action_space

    # ------------------------------------------------------------------ the API
    def reset(self, seed: int | None = None, options: dict | None = None):
        """A new episode; ``seed`` reseeds the task's generator (unseeded: fresh entropy on the first reset,
        then the generator's continuation). ``options={"shape": name_or_index}`` picks the target shape;
        with a density curriculum (``areas=[...]``), ``"area"`` picks its area (default: the first)."""
        if seed is None and not self._seeded:
            seed = int(np.random.SeedSequence().entropy % (2**63))
        self._seeded = True
        obs, _ = self.task.reset(seed=seed)
        if options and ("shape" in options or "area" in options):
            index = self._region_index(options)
            reach = float(self.task._bank_offset[index])  # this shape's room in the arena
            offset = self.task.offset[0].clone().clamp(-reach, reach)
            self.task.set_target(index, float(self.task.rotation[0]), offset)
            obs = self.task.observation()
        self.agents = list(self.possible_agents)
        self._obs = obs[0].numpy()
        return self._per_agent(self._obs), self._infos()

    def _region_index(self, options: dict) -> int:
        """The task's region for ``options``: a shape by name or index, at ``options['area']`` if given."""
        names = [r.name for r in self.task.regions[: len(self.task.config.shapes)]]
        if "shape" not in options:
            raise ConfigError("options['area'] needs options['shape'] too")
        choice = options["shape"]
        shape = choice if isinstance(choice, int) else names.index(choice) if choice in names else -1
        if not 0 <= shape < len(names):
            raise ConfigError(f"options['shape'] must be one of {names} or an index, got {choice!r}")
        try:
            return self.task.region_index(shape, options.get("area"))
        except ConfigError as exc:
            raise ConfigError(f"options['area']: {exc}") from None

    def step(self, actions: dict):
        """Apply each live agent's force (a missing agent applies none)."""
        if not self.agents:
            raise ConfigError("step() after the episode ended: call reset()")
        force = np.zeros((len(self.possible_agents), 2), dtype=np.float32)
        for agent, action in actions.items():
            if agent not in self._index:
                raise ConfigError(f"unknown agent {agent!r}")
            force[self._index[agent]] = np.asarray(action, dtype=np.float32).reshape(2)
        obs, reward, terminated, truncated, _ = self.task.step(torch.from_numpy(force).unsqueeze(0))
        self._obs = obs[0].numpy()
        rewards = reward[0].numpy()
        done_t, done_f = bool(truncated[0]), bool(terminated[0])
        agents = self.agents
        observations = self._per_agent(self._obs, agents)
        result = (
            observations,
            {a: float(rewards[self._index[a]]) for a in agents},
            {a: done_f for a in agents},
            {a: done_t for a in agents},
            self._infos(agents),
        )
        if done_t or done_f:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return result

    def state(self) -> np.ndarray:
        s = self.task.state
        return torch.cat([s.position[0], s.velocity[0]], -1).reshape(-1).numpy().astype(np.float32)

    def render(self):
        if self.render_mode is None:
            return None
        frame = self._frame()
        if self.render_mode == "rgb_array":
            return frame
        import matplotlib.pyplot as plt

        if plt.get_backend().lower() != "agg":  # a display: show the frame; headless, human mode draws nothing
            plt.imshow(frame)
            plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def close(self) -> None:
        self._obs = None

    # ------------------------------------------------------------------ helpers
    def _per_agent(self, obs: np.ndarray, agents: list[str] | None = None) -> dict:
        return {a: obs[self._index[a]].copy() for a in (agents if agents is not None else self.agents)}

    def _infos(self, agents: list[str] | None = None) -> dict:
        p = self.task.perception
        inside, colliding = p.in_region[0].numpy(), p.collisions[0].numpy()
        return {
            a: {"in_region": bool(inside[self._index[a]]), "collision": bool(colliding[self._index[a]])}
            for a in (agents if agents is not None else self.agents)
        }

    def _frame(self) -> np.ndarray:
        """The shape's cells and the robots (disks of r_avoid, red when colliding) as ``HxWx3`` uint8."""
        import matplotlib

        matplotlib.use("Agg")
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        s = self.task.state
        size = self.render_size
        fig = Figure(figsize=(size / 100, size / 100), dpi=100)
        canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes((0, 0, 1, 1))
        half = self.task.config.physics.arena_half
        cells = s.cells[0][s.cell_valid[0]].numpy()
        ax.scatter(cells[:, 0], cells[:, 1], s=(size / 200) ** 2 * 2, c="#d0d0d0", marker="s", linewidths=0)
        pos = s.position[0].numpy()
        colliding = self.task.perception.collisions[0].numpy()
        points = (2 * s.r_avoid / (2 * half) * size) ** 2 * math.pi / 4 * 0.5
        ax.scatter(pos[:, 0], pos[:, 1], s=points, c=np.where(colliding, "crimson", "tab:blue"), linewidths=0)
        ax.set_xlim(-half, half)
        ax.set_ylim(-half, half)
        ax.set_aspect("equal")
        ax.axis("off")
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def parallel_env(**kwargs) -> AssemblyParallelEnv:
    """The PettingZoo parallel environment (see :class:`AssemblyParallelEnv` for the arguments)."""
    return AssemblyParallelEnv(**kwargs)


def env(**kwargs):
    """The same environment behind PettingZoo's AEC (turn-based) API."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))


#: versioned ids -> constructors (PettingZoo has no registry of its own)
REGISTRY = {ENV_ID: parallel_env}


def make(env_id: str, **kwargs) -> AssemblyParallelEnv:
    """``make("lamarl/assembly-v0", shape="R")``."""
    if env_id not in REGISTRY:
        raise ConfigError(f"unknown environment {env_id!r}; registered: {', '.join(REGISTRY)}")
    return REGISTRY[env_id](**kwargs)
