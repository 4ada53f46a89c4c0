"""Training runs: vectorised rollouts, MADDPG updates, logs, periodic evaluation, atomic checkpoints, resume.

Episodes mean what they mean in the paper: one episode = one swarm for ``episode_length`` steps. With
``envs`` parallel environments one rollout yields ``envs`` episodes, and is followed by
``updates_per_episode * envs`` gradient steps, so the update-to-data ratio (20 updates of 512 rows per
6000 collected rows, the authors' schedule) does not depend on ``envs``.

Checkpoints keep networks, target networks, optimisers, counters, the noise schedule position and
every generator state. The replay buffer is *not* kept (it is ~0.3-1 GB); a resumed run refills it from
fresh rollouts before updating again, so a resumed run completes the same episodes but is not
bit-identical to an uninterrupted one.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Callable, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from lamarl.errors import ConfigError, LamarlError, torch_load_problem
from lamarl.learn.buffer import ReplayBuffer
from lamarl.learn.maddpg import MADDPG
from lamarl.learn.policy_file import ActorController, PolicyError, atomic_torch_save, save_policy
from lamarl.provenance import provenance
from lamarl.shapes import LETTERS
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

Method = Literal["lamarl", "no-prior", "mdr"]
Preset = Literal["paper", "official", "tuned"]
METHODS: tuple[str, ...] = ("lamarl", "no-prior", "mdr")


class TrainingError(LamarlError):
    """Training stopped: NaN loss, failing generated function, ... (the run directory keeps everything)."""


class TrainingInterrupted(TrainingError):
    """Ctrl-C: a checkpoint was saved and the message says how to resume."""

    exit_code = 130


def claim_run_dir(path: Path, cfg: "TrainConfig", *, unique: bool = False) -> Path:
    """Create ``path`` and write its ``config.json`` exclusively, so two runs can never share a directory.

    A directory that already holds a run is refused (or, with ``unique``, ``path-2``, ``path-3``, ... is
    tried), since writing into it would overwrite its policy and interleave its logs."""
    for n in range(1, 10_000):
        candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
        candidate.mkdir(parents=True, exist_ok=True)
        try:
            with open(candidate / "config.json", "x") as fh:
                fh.write(cfg.model_dump_json(indent=2))
            return candidate
        except FileExistsError:
            if not unique:
                raise ConfigError(
                    f"{str(candidate)!r} already holds a training run; continue it with "
                    f"'lamarl train --resume {candidate}' or choose another --out"
                ) from None
    raise ConfigError(f"no free run directory next to {str(path)!r}")


class TrainConfig(BaseModel):
    """One training run. ``preset`` fills the fields the user did not set (see :data:`PRESETS`)."""

    model_config = ConfigDict(extra="forbid")

    method: Method = "lamarl"
    functions: str | None = Field(None, description="bundle: reward (and prior); default paper, or mdr for mdr")
    preset: Preset = "tuned"
    episodes: int = Field(3000, ge=1, description="training episodes (one swarm x episode_length steps)")
    episode_length: int = Field(200, ge=1)
    envs: int = Field(8, ge=1, description="environments simulated in parallel")
    batch_size: int = Field(512, ge=1)
    hidden: int = Field(180, ge=1)
    layers: int = Field(3, ge=1)
    lr_actor: float = Field(1e-4, gt=0)
    lr_critic: float = Field(1e-3, gt=0)
    gamma: float | None = Field(None, ge=0, le=1)
    tau: float = Field(0.01, gt=0, le=1)
    alpha: float | None = Field(None, ge=0, description="prior weight in the actor loss")
    prior_mask: bool | None = None
    epsilon: float | None = Field(None, ge=0, le=1, description="P(whole swarm acts uniformly at random) per step")
    noise_start: float | None = Field(None, ge=0, description="Gaussian exploration std at episode 0")
    noise_end: float | None = Field(None, ge=0, description="floor of the exploration std")
    noise_decay: float | None = Field(
        None, ge=0, description="std decrease per episode (official: 0.9/3000 = 3e-4, floor reached at ~1334)"
    )
    alpha_warmup: float | None = Field(
        None, ge=0, description="prior weight during the first alpha_warmup_updates updates (official: 0.15)"
    )
    alpha_warmup_updates: int | None = Field(None, ge=0, description="updates that use alpha_warmup (official: 20)")
    updates_per_episode: int = Field(20, ge=0)
    buffer_rows: int = Field(600_000, ge=1)
    obs_layout: Literal["paper", "official"] | None = None
    function_margin: float | None = Field(
        None, gt=0, description="the generated prior and reward get r_avoid x this (a safety margin; tuned: 1.3, "
        "i.e. 0.13 m at the default 0.1 m); unset: the task's r_avoid. An explicit task.function_r_avoid wins",
    )
    precision: Literal["fp32", "bf16"] = Field("fp32", description="bf16: autocast matmuls in the updates (faster)")
    seed: int = 0
    device: str = "cpu"
    eval_every: int = Field(100, ge=1, description="evaluate every this many episodes")
    eval_shapes: tuple[str, ...] = ("R", "L", "T")
    eval_steps: int = Field(200, ge=1)
    checkpoint_every: int = Field(50, ge=1, description="checkpoint every this many episodes")
    task: AssemblyConfig | None = None

    @model_validator(mode="after")
    def _fill(self) -> "TrainConfig":
        for key, value in PRESETS[self.preset].items():
            if getattr(self, key) is None:
                setattr(self, key, value)
        if self.functions is None:
            self.functions = "mdr" if self.method == "mdr" else "paper"
        if self.method != "lamarl":
            self.alpha = self.alpha_warmup = 0.0
        if self.method == "lamarl" and self.alpha == 0:
            raise ConfigError("method 'lamarl' needs alpha > 0 (use --method no-prior for alpha = 0)")
        if self.task is None:
            self.task = AssemblyConfig(obs_layout=self.obs_layout, shapes=LETTERS, max_steps=self.episode_length)
        update = {"obs_layout": self.obs_layout, "max_steps": self.episode_length}
        if self.function_margin is not None and self.task.function_r_avoid is None:  # scales with any r_avoid
            update["function_r_avoid"] = round(self.function_margin * self.task.r_avoid, 12)
        self.task = self.task.model_copy(update=update)
        if self.buffer_rows < self.batch_size:
            raise ConfigError(f"buffer_rows ({self.buffer_rows}) must be >= batch_size ({self.batch_size})")
        return self


#: Field values the two presets set (a user's explicit value wins).
PRESETS: dict[str, dict] = {
    # The paper's stated values (Comparison Experiments). The prior weight alpha is not stated; we use
    # the authors' effective weight (0.03 on a per-component MSE = 0.015 on the squared norm).
    # "exploration rate 0.6" is read as epsilon (whole-swarm random steps), "noise scale 0.1" as the
    # Gaussian noise std.
    "paper": dict(
        gamma=0.99, alpha=0.015, alpha_warmup=0.015, alpha_warmup_updates=0, prior_mask=False, epsilon=0.6,
        noise_start=0.1, noise_end=0.1, noise_decay=0.0, obs_layout="paper",
    ),
    # The authors' code (docs/authors_code.md, "Training"): gamma 0.95, epsilon 0.1, noise 0.9 decreasing
    # by 0.9/3000 per episode to a floor of 0.5 (reached at episode ~1334), prior weight 0.3 x MSE for
    # the 20 updates after the first episode and 0.03 x MSE afterwards (= 0.15 and 0.015 on the squared
    # norm), the near-zero prior mask, 192-number observation.
    "official": dict(
        gamma=0.95, alpha=0.015, alpha_warmup=0.15, alpha_warmup_updates=20, prior_mask=True, epsilon=0.1,
        noise_start=0.9, noise_end=0.5, noise_decay=0.9 / 3000, obs_layout="official",
    ),
}


# The authors' code with the two changes of docs/study_collisions.md, which make the policy collision-free:
# a prior weight of 0.15 on ||a - a_prior||^2 (ten times the authors' 0.015; the paper does not state it)
# and a safety margin in the generated functions, which are given 1.3 r_avoid (0.13 m, Mean-shift's equality
# value for the default shapes), while collisions are still counted at 2 r_avoid.
PRESETS["tuned"] = {**PRESETS["official"], "alpha": 0.15, "function_margin": 1.3}


def noise_at(cfg: TrainConfig, episode: int) -> float:
    """The authors' schedule: ``max(noise_end, noise_start - noise_decay * episode)``."""
    return max(cfg.noise_end, cfg.noise_start - cfg.noise_decay * episode)


def alpha_at(cfg: TrainConfig, update: int) -> float:
    """Prior weight of gradient step ``update`` (0-based): the warm-up weight first, then ``alpha``."""
    if cfg.alpha == 0:
        return 0.0
    return cfg.alpha_warmup if update < cfg.alpha_warmup_updates else cfg.alpha


class Trainer:
    """Builds task, bundle, learner and buffer from a config; ``run()`` trains, ``resume`` continues."""

    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: Path,
        *,
        reward_model: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor] | None = None,
        progress: Callable[[int, int, dict], None] | None = None,
        resuming: bool = False,
        unique: bool = False,
    ) -> None:
        """A new run claims ``run_dir`` (refused when it already holds a run; with ``unique`` the next free
        ``run_dir-2``, ``-3``, ... is taken instead); ``resuming`` reopens an existing run (see :meth:`resume`)."""
        from lamarl.functions.bundle import load_bundle

        self.cfg, self.run_dir, self.progress = cfg, Path(run_dir), progress
        if cfg.device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("--device cuda requested but CUDA is not available")
        self.bundle = load_bundle(cfg.functions)
        if cfg.method == "lamarl" and not self.bundle.has_prior:
            raise ConfigError(f"method 'lamarl' needs a bundle with a prior policy; {self.bundle.describe()} has none")
        if not resuming:  # only once the inputs are known to be valid
            self.run_dir = claim_run_dir(self.run_dir, cfg, unique=unique)
        self.reward_model = reward_model
        torch.manual_seed(cfg.seed)  # network initialisation only; all sampling uses explicit generators
        self.task = AssemblyTask(cfg.task, n_envs=cfg.envs, device=cfg.device)
        obs_dim = cfg.task.obs_dim
        self.learner = MADDPG(
            obs_dim, 2, hidden=cfg.hidden, layers=cfg.layers, lr_actor=cfg.lr_actor, lr_critic=cfg.lr_critic,
            gamma=cfg.gamma, tau=cfg.tau, alpha=cfg.alpha, prior_mask=cfg.prior_mask, precision=cfg.precision,
            device=cfg.device,
        )
        self.buffer = ReplayBuffer(cfg.buffer_rows, obs_dim, 2, device=cfg.device)
        self.generator = torch.Generator(device=cfg.device)
        self.generator.manual_seed(cfg.seed + 1)
        self.episode = 0
        self.iteration = 0
        self.updates = 0
        self.wall_seconds = 0.0
        self.timing = {"simulation": 0.0, "functions": 0.0, "policy": 0.0, "updates": 0.0, "evaluation": 0.0}
        self.last_eval: dict = {}
        self._seeded = False

    # ------------------------------------------------------------------ persistence
    @property
    def checkpoint_path(self) -> Path:
        return self.run_dir / "checkpoint.pt"

    def save_checkpoint(self) -> None:
        state = {
            "learner": self.learner.state_dict(),
            "episode": self.episode,
            "iteration": self.iteration,
            "updates": self.updates,
            "wall_seconds": self.wall_seconds,
            "timing": self.timing,
            "last_eval": self.last_eval,
            "task_generator": self.task.generator.get_state(),
            "generator": self.generator.get_state(),
            "torch_rng": torch.get_rng_state(),
            "config": self.cfg.model_dump_json(),
        }
        # new file complete on disk first; then last -> prev, new -> last (a crash in between leaves prev)
        fresh = self.run_dir / "checkpoint.new.pt"
        atomic_torch_save(state, fresh)
        if self.checkpoint_path.exists():
            self.checkpoint_path.replace(self.run_dir / "checkpoint.prev.pt")
        fresh.replace(self.checkpoint_path)

    @classmethod
    def resume(cls, run_dir: Path, *, episodes: int | None = None, **kwargs) -> "Trainer":
        """Reopen a run from its ``config.json`` and newest readable checkpoint (from scratch if it has none)."""
        cfg = config_from_run(run_dir)
        if episodes is not None:
            cfg = cfg.model_copy(update={"episodes": episodes})
        trainer = cls(cfg, run_dir, resuming=True, **kwargs)
        trainer.load_checkpoint()
        return trainer

    def load_checkpoint(self) -> None:
        """Restore the newest readable checkpoint; a run killed before its first one restarts from episode 0.

        ``progress.csv`` and ``eval.csv`` are cut back to the restored episode, so no row appears twice."""
        errors = []
        candidates = [p for p in (self.checkpoint_path, self.run_dir / "checkpoint.prev.pt") if p.exists()]
        if not candidates:
            self.log_event("no checkpoint yet: the run restarts from episode 0")
            self._truncate_logs()
            return
        for path in candidates:
            try:
                state = torch.load(path, map_location=self.cfg.device, weights_only=True)
                self.learner.load_state_dict(state["learner"])
            except Exception as exc:
                errors.append(f"{path.name}: {torch_load_problem(exc)}")
                continue
            self.episode, self.iteration = int(state["episode"]), int(state["iteration"])
            self.updates = int(state.get("updates", self.iteration * self.cfg.updates_per_episode * self.cfg.envs))
            self.wall_seconds = float(state["wall_seconds"])
            self.timing.update(state["timing"])
            self.last_eval = state["last_eval"]
            self.task.generator.set_state(state["task_generator"])
            self.generator.set_state(state["generator"])
            torch.set_rng_state(state["torch_rng"])
            self._seeded = True
            if errors:
                self.log_event(f"resumed from {path.name}; newer checkpoint unreadable: {errors[0]}")
            self._truncate_logs()
            return
        raise PolicyError(f"no readable checkpoint in {str(self.run_dir)!r}: " + "; ".join(errors))

    def _truncate_logs(self) -> None:
        """Drop the log rows written after the restored episode (they are produced again)."""
        for name in ("progress.csv", "eval.csv"):
            path = self.run_dir / name
            if not path.is_file():
                continue
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if not rows:
                continue
            kept = [rows[0]] + [r for r in rows[1:] if r and float(r[0]) <= self.episode]
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "w", newline="") as fh:
                csv.writer(fh).writerows(kept)
            tmp.replace(path)

    def log_event(self, message: str) -> None:
        with open(self.run_dir / "events.log", "a") as fh:
            fh.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {message}\n")

    def _csv(self, name: str, row: dict) -> None:
        path = self.run_dir / name
        new = not path.exists()
        with open(path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(row))
            if new:
                writer.writeheader()
            writer.writerow(row)

    # ------------------------------------------------------------------ pieces of one iteration
    def _rewards(self, obs, act, next_obs) -> torch.Tensor:
        if self.reward_model is not None:
            return self.reward_model(obs, act, next_obs)
        return self.bundle.reward(self.task)

    def _guard(self, name: str, value: torch.Tensor) -> torch.Tensor:
        if not torch.isfinite(value).all():
            self.save_checkpoint()
            raise TrainingError(
                f"{name} is NaN/inf at episode {self.episode}; stopped after saving the last good state in "
                f"{self.run_dir} (lower the learning rates or check the function bundle)"
            )
        return value

    def rollout(self) -> dict:
        """``envs`` episodes with exploration; every robot-step goes into the buffer."""
        cfg, task = self.cfg, self.task
        t0 = time.perf_counter()
        obs, _ = task.reset(seed=cfg.seed if not self._seeded else None)
        self._seeded = True
        self.timing["simulation"] += time.perf_counter() - t0
        sigma = noise_at(cfg, self.episode)
        use_prior = cfg.alpha > 0
        E, N = task.n_envs, task.config.n_robots
        total_reward = 0.0
        for _ in range(cfg.episode_length):
            t0 = time.perf_counter()
            prior = self.bundle.prior_action(task) if use_prior else torch.zeros(E, N, 2, device=task.device)
            t1 = time.perf_counter()
            with torch.no_grad():
                act = self.learner.actor(obs)
            noise = torch.randn(act.shape, generator=self.generator, device=task.device) * sigma
            act = (act + noise).clamp(-1.0, 1.0)
            random_swarm = torch.rand(E, 1, 1, generator=self.generator, device=task.device) < cfg.epsilon
            uniform = torch.rand(act.shape, generator=self.generator, device=task.device) * 2.0 - 1.0
            act = torch.where(random_swarm, uniform, act)
            t2 = time.perf_counter()
            next_obs, _, _, _, _ = task.step(act)
            t3 = time.perf_counter()
            reward = self._guard("reward", self._rewards(obs, act, next_obs))
            self._guard("prior action", prior)
            t4 = time.perf_counter()
            self.buffer.push(
                obs.reshape(E * N, -1), act.reshape(E * N, 2), prior.reshape(E * N, 2), reward.reshape(E * N),
                next_obs.reshape(E * N, -1), torch.zeros(E * N, device=task.device),
            )
            total_reward += float(reward.mean())
            obs = next_obs
            self.timing["functions"] += (t1 - t0) + (t4 - t3)
            self.timing["policy"] += t2 - t1
            self.timing["simulation"] += (t3 - t2) + (time.perf_counter() - t4)
        return {"reward_mean": total_reward / cfg.episode_length, "noise": sigma}

    def train_steps(self) -> dict:
        cfg = self.cfg
        if len(self.buffer) < cfg.batch_size or cfg.updates_per_episode == 0:
            return {}
        t0 = time.perf_counter()
        stats = None
        sums = {"critic_loss": 0.0, "actor_loss": 0.0, "q_mean": 0.0, "prior_loss": 0.0}
        n = cfg.updates_per_episode * cfg.envs
        for _ in range(n):
            self.learner.alpha = alpha_at(cfg, self.updates)
            stats = self.learner.update(self.buffer.sample(cfg.batch_size, self.generator))
            self.updates += 1
            for k in sums:
                sums[k] += getattr(stats, k)
        out = {k: v / n for k, v in sums.items()}
        for k, v in out.items():
            if not math.isfinite(v):
                self.save_checkpoint()
                raise TrainingError(
                    f"loss {k} became {v} at episode {self.episode}; stopped, checkpoint saved in {self.run_dir}"
                )
        self.timing["updates"] += time.perf_counter() - t0
        return out

    def evaluate(self) -> dict:
        from lamarl.evaluate import evaluate_shapes

        t0 = time.perf_counter()
        controller = ActorController(self.learner.actor)
        eval_cfg = self.cfg.task.model_copy(update={"max_steps": None})
        results, _ = evaluate_shapes(
            lambda task: controller, self.cfg.eval_shapes, eval_cfg, steps=self.cfg.eval_steps, seed=12345,
            device=self.cfg.device,
        )
        self.timing["evaluation"] += time.perf_counter() - t0
        out = {"episode": self.episode}
        for r in results:
            out[f"{r.shape}/m1"] = r.m1_mean
            out[f"{r.shape}/m2"] = r.m2_mean
            out[f"{r.shape}/m2_official"] = r.m2_official_mean
            out[f"{r.shape}/collisions"] = r.collisions
        out["mean/m1"] = sum(r.m1_mean for r in results) / len(results)
        out["mean/m2"] = sum(r.m2_mean for r in results) / len(results)
        out["mean/collisions"] = sum(r.collisions for r in results) / len(results)
        return out

    # ------------------------------------------------------------------ the loop
    def _guarded_rollout(self) -> dict:
        """A rollout; a generated function that fails at run time stops the run after a checkpoint."""
        from lamarl.functions.sandbox import FunctionError

        try:
            return self.rollout()
        except FunctionError as exc:
            self.save_checkpoint()
            raise TrainingError(
                f"function bundle {self.cfg.functions!r} failed at episode {self.episode}: {exc}; "
                f"checkpoint saved in {self.run_dir}"
            ) from None

    def run(self) -> dict:
        cfg = self.cfg
        (self.run_dir / "config.json").write_text(cfg.model_dump_json(indent=2))
        writer = _summary_writer(self.run_dir / "tb")
        try:
            while self.episode < cfg.episodes:
                t0 = time.perf_counter()
                roll = self._guarded_rollout()
                losses = self.train_steps()
                before = self.episode
                self.episode += cfg.envs
                self.iteration += 1
                dt = time.perf_counter() - t0
                self.wall_seconds += dt
                steps_per_s = cfg.envs * cfg.episode_length / dt
                row = {"episode": self.episode, "wall_seconds": round(self.wall_seconds, 3), "steps_per_s": steps_per_s,
                       "robot_steps_per_s": steps_per_s * cfg.task.n_robots, **roll,
                       **{k: losses.get(k, float("nan")) for k in ("critic_loss", "actor_loss", "q_mean", "prior_loss")}}
                self._csv("progress.csv", row)
                if writer:
                    writer.add_scalar("train/reward_mean", roll["reward_mean"], self.episode)
                    writer.add_scalar("train/noise", roll["noise"], self.episode)
                    writer.add_scalar("train/steps_per_s", steps_per_s, self.episode)
                    for k, v in losses.items():
                        writer.add_scalar(f"loss/{k}", v, self.episode)
                if self.episode // cfg.eval_every > before // cfg.eval_every or self.episode >= cfg.episodes:
                    self.last_eval = self.evaluate()
                    self._csv("eval.csv", self.last_eval)
                    if writer:
                        for k, v in self.last_eval.items():
                            if k != "episode":
                                writer.add_scalar(f"eval/{k}", v, self.episode)
                if self.episode // cfg.checkpoint_every > before // cfg.checkpoint_every or self.episode >= cfg.episodes:
                    self.save_checkpoint()
                if self.progress:
                    self.progress(self.episode, cfg.episodes, {**row, **self.last_eval})
        except KeyboardInterrupt:
            self.save_checkpoint()
            self.log_event(f"interrupted at episode {self.episode}; checkpoint saved")
            raise TrainingInterrupted(
                f"interrupted at episode {self.episode}/{cfg.episodes}; checkpoint saved. "
                f"Continue with: lamarl train --resume {self.run_dir}"
            ) from None
        finally:
            if writer:
                writer.close()
        save_policy(self.run_dir / "policy.pt", self.learner.actor, {
            "hidden": cfg.hidden, "layers": cfg.layers, "obs_layout": cfg.obs_layout, "method": cfg.method,
            "functions": cfg.functions, "preset": cfg.preset, "episodes": self.episode, "seed": cfg.seed,
            "task": json.loads(cfg.task.model_dump_json()), **provenance(),
        })
        summary = self.summary()
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def summary(self) -> dict:
        return {
            "run_dir": str(self.run_dir),
            "method": self.cfg.method,
            "preset": self.cfg.preset,
            "functions": self.cfg.functions,
            "episodes_done": self.episode,
            "wall_seconds": self.wall_seconds,
            "seconds_per_episode": self.wall_seconds / max(self.episode, 1),
            "timing_seconds": self.timing,
            "final_eval": self.last_eval,
        }


def _summary_writer(path: Path):
    """TensorBoard writer when the tensorboard package is installed (CSV logs are always written)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(path))


def config_from_run(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise PolicyError(f"{str(run_dir)!r} is not a training run directory (no config.json)")
    try:
        return TrainConfig.model_validate_json(path.read_text())
    except Exception as exc:
        raise PolicyError(f"{path}: unreadable run config ({type(exc).__name__})") from None
