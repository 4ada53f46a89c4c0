"""Expert demonstrations for AIRL: a controller's (o, a, o') over time, in the learner's observation layout.

The paper collects 1.5 x 10^6 (o, a) pairs from Mean-shift. The expert's action is its active force, which
already lies in the action range: Mean-shift's force is clipped to [-1, 1] N per component (the actuator
limit), and an action of the learner *is* that force, so the mapping is the identity. The authors' code
collected with the rule controller instead; ``controller`` chooses (docs/authors_code.md, "AIRL").

Layout of a directory: ``experts.json`` (what was collected, by which command, with which seed) and
``chunk_00000.npz``, ... Each chunk is one seeded batch of ``envs`` episodes of ``episode_length`` steps,
stored as observation frames ``[T + 1, envs * n_robots, obs_dim]`` (float32, compressed) and actions
``[T, envs * n_robots, 2]``: the next observation of row (t, k) is frame t + 1, so no frame is stored twice.
Chunk c is seeded with ``seed + c``: an interrupted collection resumes at its first missing chunk and ends
with the same data as an uninterrupted one.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import ConfigError, LamarlError

META = "experts.json"


class ExpertDataError(LamarlError):
    """An expert directory is missing, incomplete, corrupt or does not match the learner."""


class ExpertSpec(BaseModel):
    """What a directory holds; ``task`` is the :class:`~lamarl.tasks.assembly.AssemblyConfig` it ran."""

    model_config = ConfigDict(extra="forbid")

    controller: str = "meanshift"
    pairs: int = Field(1_500_000, ge=1, description="(o, a) pairs to collect (the paper: 1.5e6)")
    envs: int = Field(8, ge=1, description="episodes per chunk (simulated in parallel)")
    episode_length: int = Field(200, ge=1)
    seed: int = 0
    task: dict
    command: str = ""

    @property
    def rows_per_chunk(self) -> int:
        return self.envs * self.task["n_robots"] * self.episode_length

    @property
    def chunks(self) -> int:
        return math.ceil(self.pairs / self.rows_per_chunk)


def _comparable(spec: ExpertSpec) -> dict:
    """The spec without its command, its task as a config validated again: a collection written before a task
    field existed holds that field's default, and still resumes."""
    from lamarl.tasks.assembly import AssemblyConfig

    data = spec.model_dump(exclude={"command"})
    data["task"] = AssemblyConfig.model_validate(spec.task).model_dump()
    return data


def _chunk_path(directory: Path, index: int) -> Path:
    return directory / f"chunk_{index:05d}.npz"


def collect_experts(
    directory: Path, spec: ExpertSpec, *, progress: Callable[[int, int], None] | None = None
) -> ExpertSpec:
    """Collect (or resume collecting) ``spec`` into ``directory``; returns the spec on disk."""
    from lamarl.methods import make_controller
    from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta = directory / META
    if meta.is_file():
        on_disk = ExpertSpec.model_validate_json(meta.read_text())
        if _comparable(on_disk) != _comparable(spec):
            raise ConfigError(
                f"{directory} holds another collection ({on_disk.controller}, {on_disk.pairs} pairs, "
                f"seed {on_disk.seed}); use another -o"
            )
        spec = on_disk
    else:
        meta.write_text(spec.model_dump_json(indent=2))
    config = AssemblyConfig.model_validate({**spec.task, "max_steps": None})
    controller = make_controller(spec.controller)
    for index in range(spec.chunks):
        path = _chunk_path(directory, index)
        if not path.is_file():
            task = AssemblyTask(config, n_envs=spec.envs)
            obs, _ = task.reset(seed=spec.seed + index)
            frames, actions = [obs], []
            for _ in range(spec.episode_length):
                act = controller(task).clamp(-1.0, 1.0)
                obs, _, _, _, _ = task.step(act)
                frames.append(obs)
                actions.append(act)
            rows = spec.envs * config.n_robots
            tmp = path.with_name(path.name + ".tmp.npz")
            np.savez_compressed(
                tmp,
                frames=torch.stack(frames).reshape(spec.episode_length + 1, rows, -1).numpy(),
                actions=torch.stack(actions).reshape(spec.episode_length, rows, 2).numpy(),
            )
            tmp.replace(path)  # a chunk is on disk complete or not at all
        if progress:
            progress(index + 1, spec.chunks)
    return spec


class ExpertData:
    """All chunks of a directory in memory, sampled uniformly over (chunk, step, robot) rows."""

    def __init__(self, directory: Path, device: str = "cpu") -> None:
        directory = Path(directory)
        meta = directory / META
        if not meta.is_file():
            raise ExpertDataError(
                f"{str(directory)!r} holds no expert data (no {META}); collect it with 'lamarl experts collect'"
            )
        self.spec = ExpertSpec.model_validate_json(meta.read_text())
        frames, actions = [], []
        for index in range(self.spec.chunks):
            path = _chunk_path(directory, index)
            if not path.is_file():
                raise ExpertDataError(
                    f"{directory} is incomplete ({index} of {self.spec.chunks} chunks); "
                    f"finish it with the command in {META}"
                )
            try:
                with np.load(path) as data:
                    frames.append(torch.from_numpy(data["frames"]))
                    actions.append(torch.from_numpy(data["actions"]))
            except Exception as exc:  # torn or foreign file
                raise ExpertDataError(f"{path}: unreadable ({type(exc).__name__})") from None
        self.frames = torch.stack(frames).to(device)  # [C, T + 1, R, obs_dim]
        self.actions = torch.stack(actions).to(device)  # [C, T, R, 2]
        self.obs_dim = self.frames.shape[-1]

    def __len__(self) -> int:
        return self.actions.shape[0] * self.actions.shape[1] * self.actions.shape[2]

    def sample(self, batch_size: int, generator: torch.Generator):
        """``(obs, act, next_obs, done, log_pi)`` of ``batch_size`` rows; the expert's log pi is 0."""
        C, T, R = self.actions.shape[:3]
        flat = torch.randint(C * T * R, (batch_size,), generator=generator, device=generator.device)
        flat = flat.to(self.frames.device)
        c, rest = flat // (T * R), flat % (T * R)
        t, r = rest // R, rest % R
        zeros = torch.zeros(batch_size, device=self.frames.device)
        return self.frames[c, t, r], self.actions[c, t, r], self.frames[c, t + 1, r], zeros, zeros


def expert_spec(
    task_config, *, controller: str, pairs: int, envs: int, episode_length: int, seed: int, command: str
) -> ExpertSpec:
    return ExpertSpec(
        controller=controller,
        pairs=pairs,
        envs=envs,
        episode_length=episode_length,
        seed=seed,
        task=json.loads(task_config.model_dump_json()),
        command=command,
    )
