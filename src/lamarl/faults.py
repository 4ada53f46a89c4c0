"""What real robots do to a controller: noisy and late sensing, lost messages, a slower control loop, late
actuation, a robot that dies. Any controller (Mean-shift, a prior, a learned actor, the robot runtime of
:mod:`lamarl.rehearsal`) runs under the same faults, so that their degradation can be compared.

:class:`Faults` wraps a controller. At every simulation step it builds the swarm *as the robots sense it*,
a :class:`SensedTask` whose positions and velocities are the faulty estimates, gives that to the controller,
and passes the controller's force through the actuation faults to the real task. The metrics read the real
task. Each fault, with its model (docs/real_robots.md has the table):

* ``position_noise`` σ (m): each robot's position estimate is the true one plus N(0, σ²) per axis, drawn
  afresh every step; every robot reads the same estimate of a robot (a broadcast localisation, as a motion
  capture system or each robot's own odometry shared by radio). The robot's own position is the same estimate.
* ``velocity_noise`` σ (m/s): the same for velocities.
* ``sensing_delay`` k (steps): what the robots sense is the state k simulation steps old; the target shape
  is known at once.
* ``message_drop`` p: every step, each robot misses each other robot's message with probability p,
  independently (robot i may hear j while j misses i). A missed robot is absent from the receiver's
  neighbours: from the observation's neighbour slots and from every pair term a controller reads (Mean-shift's
  avoidance and consensus). Cell occupancy, which the simulator derives from everyone's positions, is kept
  (the rehearsal, where each robot builds its own occupancy, hides a missed robot from it too).
* ``control_period`` m (steps): the controller runs every m-th step and its force is held in between (2: half
  the simulation's 10 Hz).
* ``actuation_delay`` k (steps): the force applied is the one commanded k steps earlier (none before).
* ``dead_robots`` n, ``dead_after`` t (steps): from step t on, n robots chosen at random per env stop where
  they are: they do not move, whatever the forces, and still count in the metrics (the others must not hit them).

Every random draw comes from the wrapper's own generator, seeded by ``seed``: a fault-free wrapper gives the
controller exactly the task's own numbers, and the same seed gives the same faults.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable

import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.sim.neighbours import neighbours_in_list, neighbours_in_pair_matrix
from lamarl.tasks.assembly import AssemblyTask


class FaultConfig(BaseModel):
    """The faults of an evaluation or a rehearsal; the defaults are none."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    position_noise: float = Field(0.0, ge=0, allow_inf_nan=False, description="position noise σ (m)")
    velocity_noise: float = Field(0.0, ge=0, allow_inf_nan=False, description="velocity noise σ (m/s)")
    sensing_delay: int = Field(0, ge=0, le=1000, description="sensing delay (simulation steps of 0.1 s)")
    message_drop: float = Field(0.0, ge=0, lt=1, description="probability that a neighbour's message is lost")
    control_period: int = Field(1, ge=1, le=1000, description="control every m-th step, force held between")
    actuation_delay: int = Field(0, ge=0, le=1000, description="actuation delay (simulation steps)")
    dead_robots: int = Field(0, ge=0, description="robots that stop moving")
    dead_after: int = Field(0, ge=0, description="the step at which they stop")

    @property
    def any(self) -> bool:
        return self != FaultConfig()

    def describe(self) -> str:
        """``position_noise=0.02, dead_robots=1`` (only what differs from no fault), or ``none``."""
        changed = {k: v for k, v in self.model_dump().items() if v != FaultConfig.model_fields[k].default}
        return ", ".join(f"{k}={v}" for k, v in changed.items()) or "none"


class SensedTask(AssemblyTask):
    """The swarm as the robots sense it: the real task's target, faulty positions and velocities, and the
    perception computed from them. ``received`` ``[E, N, N]`` (bool, or None for all): robot i heard robot j."""

    received: torch.Tensor | None = None


class Faults:
    """``Faults(config, seed)(controller)`` -> a controller that runs ``controller`` under the faults.

    One wrapper belongs to one rollout: it keeps the sensing history, the held and delayed forces and the
    dead robots of the task it is first called with."""

    def __init__(self, config: FaultConfig, seed: int = 0) -> None:
        self.config = config
        self.seed = seed

    def __call__(self, controller: Callable) -> Callable:
        injector = FaultInjector(self.config, self.seed)

        def run(task: AssemblyTask) -> torch.Tensor:
            sensed = injector.sense(task)
            return injector.actuate(controller(sensed) if injector.controls_now else None, task)

        return run


class FaultInjector:
    """The faults of one rollout as two calls per step, for a loop that is not a controller (training under
    faults): ``sense(task)`` gives the swarm as sensed (call it once per step, before acting), and
    ``actuate(command, task)`` the force the actuators apply (once per step, after ``sense``)."""

    def __init__(self, config: FaultConfig, seed: int = 0) -> None:
        self.config = config
        self.seed = seed
        self.task: AssemblyTask | None = None
        self.sensed: SensedTask | None = None
        self.history: deque = deque(maxlen=config.sensing_delay + 1)
        self.commands: deque = deque(maxlen=config.actuation_delay + 1)
        self.held: torch.Tensor | None = None
        self.steps = 0
        self.dead: torch.Tensor | None = None

    def _bind(self, task: AssemblyTask) -> None:
        if self.task is not None:
            if task is not self.task:
                raise RuntimeError("a fault injector serves one task: make one per rollout")
            return
        self.task = task
        self.generator = torch.Generator(device=task.device)
        self.generator.manual_seed(self.seed)
        cfg = self.config
        if cfg.dead_robots > task.config.n_robots:
            from lamarl.errors import ConfigError

            raise ConfigError(f"{cfg.dead_robots} dead robots but the swarm has {task.config.n_robots}")
        self.sensed = SensedTask(task.config, n_envs=task.n_envs, device=task.device)
        if cfg.dead_robots:
            keys = torch.rand(task.n_envs, task.config.n_robots, generator=self.generator, device=task.device)
            chosen = keys.argsort(-1)[:, : cfg.dead_robots]
            self.dead = torch.zeros_like(keys, dtype=torch.bool).scatter_(1, chosen, True)

    def sense(self, task: AssemblyTask) -> AssemblyTask:
        """The swarm as the robots sense it now: the task itself when nothing corrupts sensing."""
        self._bind(task)
        if self.dead is not None and self.steps >= self.config.dead_after:
            task.immobile = self.dead
        return self._sense(task)

    @property
    def controls_now(self) -> bool:
        """Whether this step is a control step (the controller runs; between them its force is held)."""
        return self.held is None or self.steps % self.config.control_period == 0

    def actuate(self, command: torch.Tensor | None, task: AssemblyTask) -> torch.Tensor:
        """The force applied this step, given the controller's ``command`` (read at control steps only: None
        between them)."""
        if self.controls_now:
            if command is None:
                raise ValueError("a control step needs the controller's command")
            self.held = command
        self.commands.append(self.held)
        applied = self.commands[0] if len(self.commands) == self.commands.maxlen else torch.zeros_like(self.held)
        if task.immobile is not None:
            applied = applied.masked_fill(task.immobile.unsqueeze(-1), 0.0)
        self.steps += 1
        return applied

    def _sense(self, task: AssemblyTask) -> AssemblyTask:
        """The task itself when nothing corrupts sensing, else its :class:`SensedTask`."""
        cfg = self.config
        self.history.append((task.pos.clone(), task.vel.clone()))
        corrupt = cfg.position_noise or cfg.velocity_noise or cfg.sensing_delay or cfg.message_drop
        if not corrupt:
            return task
        pos, vel = self.history[0]  # the oldest kept: sensing_delay steps old once the history is full
        if cfg.position_noise:
            pos = pos + cfg.position_noise * self._normal(pos)
        if cfg.velocity_noise:
            vel = vel + cfg.velocity_noise * self._normal(vel)
        s = self.sensed
        for name in ("cells", "cell_valid", "l_cell", "shape_index", "rotation", "offset", "elapsed", "lattice"):
            setattr(s, name, getattr(task, name))
        if task.lattice is not None:
            s.grid_world = task.grid_world
        s.pos, s.vel = pos, vel
        perception = s.perceive()
        s.received = None
        if cfg.message_drop:
            perception = self._drop(perception)
        s.perception = perception
        return s

    def _normal(self, like: torch.Tensor) -> torch.Tensor:
        return torch.randn(like.shape, generator=self.generator, device=like.device, dtype=like.dtype)

    def _drop(self, p):
        """The perception with each robot's missed messages taken out of its pairs and neighbours."""
        s, cfg = self.sensed, self.sensed.config
        E, N = s.n_envs, cfg.n_robots
        heard = torch.rand(E, N, N, generator=self.generator, device=s.device) >= self.config.message_drop
        s.received = heard
        contact = 2.0 * cfg.r_avoid
        if p.pair_ids is None:  # the pair matrix: slot j is robot j
            dist = p.pair_dist.masked_fill(~heard, math.inf)
            ids, mask, collide, n_pairs = neighbours_in_pair_matrix(dist, cfg.n_hn, cfg.r_sense, contact)
            pair_ids = None
        else:  # a neighbour list: nearest first again once the missed robots are out
            slot_heard = torch.gather(heard, 2, p.pair_ids.clamp_min(0)) & (p.pair_ids >= 0)
            dist, order = p.pair_dist.masked_fill(~slot_heard, math.inf).sort(-1, stable=True)
            pair_ids = torch.gather(p.pair_ids, 2, order).masked_fill(dist.isinf(), -1)
            ids, mask, collide, n_pairs = neighbours_in_list(pair_ids, dist, cfg.n_hn, cfg.r_sense, contact)
        return dataclasses.replace(
            p, pair_dist=dist, pair_ids=pair_ids, neighbor_ids=ids, neighbor_mask=mask, collisions=collide,
            n_collision_pairs=n_pairs,
        )  # fmt: skip
