"""A deployment rehearsal: the exported policy run the way robots run it, in the simulator.

Each robot is one :class:`lamarl.deploy.RobotRuntime` (numpy + onnxruntime, as on the robot). At every step
the simulator hands each robot only its raw sensing: its own position and velocity, the positions and
velocities of the robots within ``r_sense + r_avoid`` of it (the farthest a robot occupying a sensed cell
can be) whose messages it received, and the target's cells. The robot builds its own observation and
computes its own force. Under :mod:`lamarl.faults` the sensing is the faulty one, and a missed message hides
the sender from the receiver entirely, cell occupancy included.

:class:`OnnxController` runs the same ONNX file the batched way (the simulator's observations, one call for
the swarm): :func:`agreement` tells where the two part.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lamarl.deploy import DeployError, RobotRuntime
from lamarl.errors import ConfigError


class RehearsalController:
    """A controller of one swarm of ``RobotRuntime`` s (one per robot of each env), fed raw sensing."""

    def __init__(self, onnx_path: str | Path, n_envs: int, n_robots: int, seed: int = 0) -> None:
        first = RobotRuntime(onnx_path, seed=seed)
        self.metadata = first.metadata
        self.runtimes = [[first if e == i == 0 else RobotRuntime(onnx_path, seed=seed + e * n_robots + i)
                          for i in range(n_robots)] for e in range(n_envs)]  # fmt: skip
        self.reach = first.r_sense + first.r_avoid

    def __call__(self, task) -> torch.Tensor:
        s = task.state
        E, N = s.n_envs, s.n_robots
        if E != len(self.runtimes) or N != len(self.runtimes[0]):
            raise ConfigError(
                f"the rehearsal has {len(self.runtimes)} x {len(self.runtimes[0])} robots, the task {E} x {N}"
            )
        pos, vel = s.position.cpu().numpy(), s.velocity.cpu().numpy()
        heard = getattr(task, "received", None)
        heard = None if heard is None else heard.cpu().numpy()
        action = np.zeros((E, N, 2), dtype=np.float32)
        for e in range(E):
            cells = s.cells[e][s.cell_valid[e]].cpu().numpy()
            l_cell = float(s.l_cell[e])
            d = np.sqrt(((pos[e][:, None, :] - pos[e][None, :, :]) ** 2).sum(-1))
            for i in range(N):
                seen = d[i] <= self.reach
                seen[i] = False
                if heard is not None:
                    seen &= heard[e, i]
                action[e, i] = self.runtimes[e][i].act(pos[e, i], vel[e, i], pos[e][seen], vel[e][seen], cells, l_cell)
        return torch.as_tensor(action, device=s.device)


class OnnxController:
    """The ONNX actor on the simulator's batched observations: what ``lamarl eval`` does, through onnxruntime."""

    def __init__(self, onnx_path: str | Path) -> None:
        self.runtime = RobotRuntime(onnx_path)

    def __call__(self, task) -> torch.Tensor:
        obs = task.observation()
        E, N, D = obs.shape
        out = self.runtime.act_batch(obs.reshape(E * N, D).cpu().numpy())
        return torch.as_tensor(out, device=obs.device).reshape(E, N, -1)


@dataclass(frozen=True)
class Agreement:
    """Where the rehearsal and the batched run part: positions within ``tolerance`` (m) for the first
    ``steps_equal`` steps; the largest M1 difference over those steps; the largest position gap at the end."""

    tolerance: float
    steps_equal: int
    steps: int
    max_m1_difference_while_equal: float
    max_position_gap_final: float

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def agreement(rehearsed, batched, tolerance: float = 1e-3) -> Agreement:
    """Compare two recorded :class:`lamarl.evaluate.Rollout` s of the same seed (positions recorded)."""
    if rehearsed.positions is None or batched.positions is None:
        raise ValueError("both rollouts must record positions")
    gap = (rehearsed.positions - batched.positions).abs().amax(dim=(1, 2, 3))[1:]  # [T], after each step
    apart = (gap > tolerance).nonzero().flatten()
    equal = int(apart[0]) if apart.numel() else int(gap.numel())
    m1 = (rehearsed.coverage[:equal] - batched.coverage[:equal]).abs()
    return Agreement(
        tolerance=tolerance,
        steps_equal=equal,
        steps=int(gap.numel()),
        max_m1_difference_while_equal=float(m1.max()) if m1.numel() else 0.0,
        max_position_gap_final=float(gap[-1]) if gap.numel() else 0.0,
    )


#: the task fields an ONNX export carries (lamarl.learn.onnx_export): what a robot builds its observation with
SWARM_FIELDS = ("n_robots", "r_avoid", "r_sense", "n_hn", "n_hc", "obs_layout")


def task_config_of(onnx_path: str | Path | None, *, trained=None):
    """The :class:`~lamarl.tasks.assembly.AssemblyConfig` to rehearse a policy on: the swarm its ONNX export
    (or its training config ``trained``) names, robots, radii, observation sizes and layout, with the
    density rule's sizes."""
    from lamarl.tasks.assembly import AssemblyConfig

    if trained is not None:
        m = trained.model_dump()
    else:
        try:
            m = RobotRuntime(onnx_path).metadata
        except DeployError as exc:
            raise ConfigError(str(exc)) from None
    return AssemblyConfig(**{k: m[k] for k in SWARM_FIELDS if k in m})
