"""Training runs: vectorised rollouts, MADDPG updates, periodic evaluation, checkpoints, resume.

Episodes mean what they mean in the paper: one episode = one swarm for ``episode_length`` steps. With
``envs`` parallel environments one rollout yields ``envs`` episodes, and is followed by
``updates_per_episode * envs`` gradient steps, so the update-to-data ratio (20 updates of 512 rows per
6000 collected rows, the authors' schedule) does not depend on ``envs``.

Checkpoints keep networks, target networks, optimisers, counters, the noise schedule position and
every generator state. The replay buffer is *not* kept (it is ~0.3-1 GB); a resumed run refills it from
fresh rollouts before updating again, so a resumed run completes the same episodes but is not
bit-identical to an uninterrupted one.

The settings live in :mod:`lamarl.learn.config`, the logs in :mod:`lamarl.learn.run_log`, the checkpoint
files in :mod:`lamarl.learn.checkpoints`; :meth:`Trainer.run` is the loop, top to bottom.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import signal
import threading
import time
from collections.abc import Callable
from pathlib import Path

import torch

from lamarl.device import resolve_device
from lamarl.errors import ConfigError, LamarlError
from lamarl.faults import FaultInjector
from lamarl.learn.airl import gaussian_log_pi, uniform_log_pi
from lamarl.learn.buffer import ReplayBuffer
from lamarl.learn.checkpoints import Checkpointer
from lamarl.learn.config import TrainConfig, alpha_at, noise_at
from lamarl.learn.maddpg import MADDPG
from lamarl.learn.policy_file import ActorController, PolicyError, save_policy
from lamarl.learn.run_log import RunLog
from lamarl.provenance import provenance
from lamarl.runs import claim_run_dir
from lamarl.tasks.assembly import AssemblyTask

LOSSES = ("critic_loss", "actor_loss", "q_mean", "prior_loss")
#: what a kept best evaluation records (beside its actor's weights and provenance)
BEST_KEYS = ("episode", "mean/m1", "mean/m2", "mean/pairs_last_100")
DISCRIMINATOR_LOSSES = ("disc_loss", "disc_accuracy_policy", "disc_accuracy_expert")


class TrainingError(LamarlError):
    """Training stopped: NaN loss, failing generated function, ... (the run directory keeps everything)."""


class _Stopped(TrainingError):
    """A failure found inside an iteration: :meth:`Trainer.run` saves a checkpoint once no update is running,
    then raises it as a :class:`TrainingError`."""


class TrainingInterrupted(TrainingError):
    """Ctrl-C: a checkpoint was saved and the message says how to resume."""

    exit_code = 130


def _wait(worker: threading.Thread | None, finished: threading.Event) -> bool:
    """Wait for the update thread to finish, even through Ctrl-C, so that no checkpoint is written while it
    changes the networks; returns whether Ctrl-C came meanwhile. An event first, not ``Thread.join``: a join
    interrupted by Ctrl-C may report a running thread as stopped (CPython issue 90882). The join after it
    only lets the finished thread exit."""
    interrupted = False
    while True:
        try:  # the loop's tests inside too: a Ctrl-C may land anywhere in it
            if finished.is_set() and (worker is None or not worker.is_alive()):
                return interrupted
            finished.wait()
            if worker is not None:
                worker.join()
        except KeyboardInterrupt:
            interrupted = True


@contextlib.contextmanager
def _ctrl_c_held(deliver: bool):
    """Hold Ctrl-C until the block ends, so that it cannot cut the block in half (starting the update thread
    and noting it; waiting, updating and saving the checkpoint after an interrupt); then, with ``deliver``, let
    the held Ctrl-C through to the handler that was there before. Only the main thread receives signals: a
    no-op elsewhere."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous if previous is not None else signal.default_int_handler)
    if held and deliver:
        signal.raise_signal(signal.SIGINT)


def _mean_losses(a: dict, b: dict) -> dict:
    """Per key, the mean of two rounds of updates' mean losses (a key in one only keeps its value)."""
    return {k: (a[k] + b[k]) / 2 if k in a and k in b else a.get(k, b.get(k)) for k in a | b}


class Trainer:
    """Builds task, bundle, learner and buffer from a config; ``run()`` trains, ``resume`` continues."""

    def __init__(
        self,
        cfg: TrainConfig,
        run_dir: Path,
        *,
        progress: Callable[[int, int, dict], None] | None = None,
        resuming: bool = False,
        unique: bool = False,
    ) -> None:
        """A new run claims ``run_dir`` (refused when it already holds a run; with ``unique`` the next free
        ``run_dir-2``, ``-3``, ... is taken instead); ``resuming`` reopens an existing run (see :meth:`resume`)."""
        from lamarl.functions.bundle import load_bundle

        self.cfg, self.run_dir, self.progress = cfg, Path(run_dir), progress
        resolve_device(cfg.device)
        self.bundle = load_bundle(cfg.functions)
        if cfg.alpha > 0 and not self.bundle.has_prior:
            raise ConfigError(
                f"method {cfg.method!r} needs a bundle with a prior policy; {self.bundle.describe()} has none"
            )
        # the task checks the training areas; the validation's area is checked here, before any episode
        cfg.validation_task.check_shapes(cfg.eval_shapes)
        if not resuming:  # only once the inputs are known to be valid
            self.run_dir = claim_run_dir(self.run_dir, cfg.model_dump_json(indent=2), unique=unique)
        self.log = RunLog(self.run_dir)
        self.conditions = self._condition_bundles() if cfg.condition_every else {}
        self.checkpoints = Checkpointer(self.run_dir)
        # seeding: the network initialisation uses the global generator, all sampling explicit ones
        torch.manual_seed(cfg.seed)
        self.task = AssemblyTask(cfg.task, n_envs=cfg.envs, device=cfg.device)
        self.learner = MADDPG(
            cfg.task.obs_dim,
            2,
            hidden=cfg.hidden,
            layers=cfg.layers,
            action_scale=cfg.action_scale,
            lr_actor=cfg.lr_actor,
            lr_critic=cfg.lr_critic,
            gamma=cfg.gamma,
            tau=cfg.tau,
            alpha=cfg.alpha,
            prior_mask=cfg.prior_mask,
            precision=cfg.precision,
            obs_ranges=cfg.task.observation_ranges() if cfg.obs_norm else None,
            device=cfg.device,
        )
        self.buffer = ReplayBuffer(cfg.buffer_rows, cfg.task.obs_dim, 2, device=cfg.device)
        self.generator = torch.Generator(device=cfg.device)
        self.generator.manual_seed(cfg.seed + 1)
        # overlap_updates: the updates run beside the next rollout, so they draw from a generator of their
        # own (the two threads' draws would interleave otherwise), and the rollout acts with a copy of the actor
        self.update_generator, self.acting_actor = self.generator, self.learner.actor
        if cfg.overlap_updates:
            self.update_generator = torch.Generator(device=cfg.device)
            self.update_generator.manual_seed(cfg.seed + 2)
            self.acting_actor = copy.deepcopy(self.learner.actor).requires_grad_(False)
        #: overlap_updates: the first episode of the rollout in the buffer whose updates have not run yet
        self.pending_updates: int | None = None
        #: overlap_updates: the update thread running beside the rollout and its finished event, or None
        self._beside: tuple[threading.Thread, threading.Event] | None = None
        self.experts = self.discriminator = None
        #: what the command line should tell the user before the run starts (also in events.log)
        self.warnings: list[str] = []
        if cfg.experts:
            self._build_discriminator()
        self.loss_keys = LOSSES + (DISCRIMINATOR_LOSSES if self.discriminator is not None else ())
        self.episode = 0
        self.iteration = 0
        self.updates = 0
        self.wall_seconds = 0.0
        self.timing = {"simulation": 0.0, "functions": 0.0, "policy": 0.0, "updates": 0.0, "evaluation": 0.0}
        self.last_eval: dict = {}
        #: keep_best: the best periodic evaluation so far and its actor's weights (kept in the checkpoint)
        self.best: dict | None = None
        #: an evaluation is due for the present episode and not finished (an interrupt resumes with it)
        self.eval_due = False
        self._seeded = False

    # ------------------------------------------------------------------ the loop
    def run(self) -> dict:
        """Train until ``cfg.episodes``: rollout -> updates -> log -> evaluate -> checkpoint; then the policy."""
        cfg = self.cfg
        (self.run_dir / "config.json").write_text(cfg.model_dump_json(indent=2))
        with self.log:
            try:
                if self.eval_due:  # interrupted during the evaluation of the restored episode: redo it
                    self._periodic_evaluation()
                while self.episode < cfg.episodes:
                    t0 = time.perf_counter()
                    rollout, losses = self.iterate()
                    before = self.episode
                    self.episode += cfg.envs
                    self.iteration += 1
                    row = self._progress_row(rollout, losses, time.perf_counter() - t0)
                    self.log.progress(row, losses)
                    self.eval_due = self._crossed(before, cfg.eval_every)
                    if self.eval_due:
                        self._periodic_evaluation()
                    if self._crossed(before, cfg.checkpoint_every):
                        self.save_checkpoint()
                    if self.progress:
                        self.progress(self.episode, cfg.episodes, {**row, **self.last_eval})
            except _Stopped as stop:
                with _ctrl_c_held(deliver=False):
                    self._join_updates()
                    self.save_checkpoint()
                raise TrainingError(str(stop)) from None
            except KeyboardInterrupt:
                with _ctrl_c_held(deliver=False):  # a second Ctrl-C does not lose the checkpoint
                    self._join_updates()
                    if self.pending_updates is not None:  # rows in the buffer, their updates not yet run
                        first, self.pending_updates = self.pending_updates, None
                        self.train_steps(first)
                    self.save_checkpoint()
                    self.log.event(f"interrupted at episode {self.episode}; checkpoint saved")
                raise TrainingInterrupted(
                    f"interrupted at episode {self.episode}/{cfg.episodes}; checkpoint saved. "
                    f"Continue with: lamarl train --resume {self.run_dir}"
                ) from None
        if self.best is not None:  # keep_best: policy.pt is the best actor, policy_last.pt the last
            self._save_policy("policy_last.pt")
            self._save_policy("policy.pt", self.best)
        else:
            if self.cfg.keep_best:
                self.log.event(
                    f"keep_best: no periodic evaluation had at most {self.cfg.best_max_pairs} colliding pairs per "
                    "step over its last 100 steps; policy.pt is the last actor"
                )
            self._save_policy("policy.pt")
        summary = self.summary()
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _periodic_evaluation(self) -> None:
        """Evaluate, log, keep the best, keep the actor: one step that a resume redoes if it was cut."""
        self.last_eval = self.evaluate()
        self.log.evaluation(self.last_eval)
        self._consider_best(self.last_eval)
        if self.cfg.keep_policies:
            (self.run_dir / "policies").mkdir(exist_ok=True)
            self._save_policy(f"policies/episode_{self.episode:06d}.pt")
        self.eval_due = False

    def _crossed(self, before: int, every: int) -> bool:
        """True when the last rollout passed a multiple of ``every`` episodes, or ended the run."""
        return self.episode // every > before // every or self.episode >= self.cfg.episodes

    def _progress_row(self, rollout: dict, losses: dict, seconds: float) -> dict:
        self.wall_seconds += seconds
        steps_per_s = self.cfg.envs * self.cfg.episode_length / seconds
        return {
            "episode": self.episode,
            "wall_seconds": round(self.wall_seconds, 3),
            "steps_per_s": steps_per_s,
            "robot_steps_per_s": steps_per_s * self.cfg.task.n_robots,
            **rollout,
            **{k: losses.get(k, float("nan")) for k in self.loss_keys},
        }

    # ------------------------------------------------------------------ one iteration
    def rollout(self, staged: list | None = None) -> dict:
        """``envs`` episodes with exploration; every robot-step goes into the buffer, or (``staged``, while
        updates sample the buffer on another thread) into that list, to be pushed in order afterwards."""
        cfg, task = self.cfg, self.task
        t0 = time.perf_counter()
        obs, _ = task.reset(seed=cfg.seed if not self._seeded else None)
        self._seeded = True
        self.timing["simulation"] += time.perf_counter() - t0
        sigma = noise_at(cfg, self.episode)
        E, N = task.n_envs, task.config.n_robots
        total_reward = 0.0
        held = dict.fromkeys(self.conditions, 0.0)
        injector = None
        if cfg.faults.any:  # domain randomisation: a fresh draw of the faults every episode
            injector = FaultInjector(cfg.faults, seed=cfg.seed * 1_000_003 + self.episode)
            sensed = injector.sense(task)
            obs = sensed.observation()
        for step in range(cfg.episode_length):
            t0 = time.perf_counter()
            seen = task if injector is None else sensed
            prior = self.bundle.prior_action(seen) if cfg.alpha > 0 else torch.zeros(E, N, 2, device=task.device)
            t1 = time.perf_counter()
            act, log_pi = self._explore(obs, sigma)
            t2 = time.perf_counter()
            if injector is None:
                next_obs, _, _, _, _ = task.step(act)
            else:  # the transition the robots experience: the command in force, and what they sense next
                task.step(injector.actuate(act, task))
                act = injector.held
                sensed = injector.sense(task)
                next_obs = sensed.observation()
            t3 = time.perf_counter()
            reward = self._guard("reward", self.bundle.reward(task))
            # the actor is pulled towards the prior only as far as it can reach (a prior may ask for more)
            prior = self._guard("prior action", prior).clamp(-cfg.action_scale, cfg.action_scale)
            t4 = time.perf_counter()
            rows = (
                obs.reshape(E * N, -1),
                act.reshape(E * N, 2),
                prior.reshape(E * N, 2),
                reward.reshape(E * N),
                next_obs.reshape(E * N, -1),
                torch.zeros(E * N, device=task.device),
                None if log_pi is None else log_pi.reshape(E * N),
            )
            if staged is None:
                self.buffer.push(*rows)
            else:  # kept until the updates are done: a copy of the reward, which a bundle might reuse
                staged.append(rows[:3] + (rows[3].clone(),) + rows[4:])
            total_reward += float(reward.mean())
            if self.conditions and step % cfg.condition_every == 0:
                for name, condition in self.conditions.items():
                    held[name] += float(self._guard(f"condition {name}", condition.reward(task)).float().mean())
            obs = next_obs
            self.timing["functions"] += (t1 - t0) + (t4 - t3)
            self.timing["policy"] += t2 - t1
            self.timing["simulation"] += (t3 - t2) + (time.perf_counter() - t4)
        sampled = len(range(0, cfg.episode_length, cfg.condition_every)) if self.conditions else 1
        conditions = {f"cond/{name}": value / sampled for name, value in held.items()}
        return {"reward_mean": total_reward / cfg.episode_length, "noise": sigma, **conditions}

    def _condition_bundles(self) -> dict:
        """The reward's named sub-goal conditions as rewards of their own (:mod:`lamarl.functions.conditions`),
        validated like the bundle; {} when it names none."""
        from lamarl.functions.bundle import load_bundle
        from lamarl.functions.conditions import condition_bundles

        made = condition_bundles(self.bundle.path, self.run_dir / "conditions")
        return {name: load_bundle(path) for name, path in made.items()}

    def _explore(self, obs: torch.Tensor, sigma: float) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The authors' exploration: Gaussian noise of std ``sigma`` on the actor's action, clamped to the
        actor's range [-s, s] (s = action_scale, 1 by default); with probability epsilon per env and step the
        whole swarm acts uniformly at random in that range. Returns the action and, for AIRL only, its
        exploration log-density (log pi, before the clamp)."""
        E, s = obs.shape[0], self.cfg.action_scale
        with torch.no_grad():
            act = self.acting_actor(obs)
        noise = torch.randn(act.shape, generator=self.generator, device=act.device) * sigma
        act = (act + noise).clamp(-s, s)
        random_swarm = torch.rand(E, 1, 1, generator=self.generator, device=act.device) < self.cfg.epsilon
        uniform = (torch.rand(act.shape, generator=self.generator, device=act.device) * 2.0 - 1.0) * s
        log_pi = None
        if self.discriminator is not None:
            log_pi = torch.where(random_swarm[..., 0], uniform_log_pi(s), gaussian_log_pi(noise, sigma))
        return torch.where(random_swarm, uniform, act), log_pi

    def train_steps(self, first_episode: int) -> dict:
        """The updates of the rollout of episodes ``first_episode, ...``: ``updates_per_episode * envs`` MADDPG
        updates; mean losses (``{}`` while the buffer fills). It touches no generator but ``update_generator``,
        so that it may run beside a rollout (``overlap_updates``)."""
        cfg = self.cfg
        if len(self.buffer) < cfg.batch_size or cfg.updates_per_episode == 0:
            return {}
        t0 = time.perf_counter()
        out = self._discriminator_steps(first_episode) if self.discriminator is not None else {}
        sums = dict.fromkeys(LOSSES, 0.0)
        n = cfg.updates_per_episode * cfg.envs
        for _ in range(n):
            self.learner.alpha = alpha_at(cfg, self.updates)
            batch = self.buffer.sample(cfg.batch_size, self.update_generator)
            if self.discriminator is not None:  # AIRL: the current discriminator's reward, not the stored one
                batch = batch._replace(reward=self.discriminator.reward(*self._airl_view(batch)))
            stats = self.learner.update(batch)
            self.updates += 1
            for k in sums:
                sums[k] += getattr(stats, k)
        out.update({k: v / n for k, v in sums.items()})
        self.timing["updates"] += time.perf_counter() - t0
        return out

    def _checked(self, losses: dict, first_episode: int) -> dict:
        """The losses of the updates of the rollout from ``first_episode``; a NaN one stops the run."""
        for k, v in losses.items():
            if not math.isfinite(v):
                raise _Stopped(
                    f"loss {k} became {v} in the updates after the rollout of episode {first_episode}; stopped, "
                    f"checkpoint saved in {self.run_dir}"
                )
        return losses

    def iterate(self) -> tuple[dict, dict]:
        """One rollout of ``envs`` episodes and its updates (or, with ``overlap_updates``, the previous
        rollout's, beside it); the rollout's statistics and the updates' mean losses. The caller counts the
        episodes."""
        if self.cfg.overlap_updates:
            return self._overlapped_iteration()
        rollout = self._guarded_rollout()
        return rollout, self._checked(self.train_steps(self.episode), self.episode)

    def _overlapped_iteration(self) -> tuple[dict, dict]:
        """``overlap_updates``: this rollout on this thread, acting with the actor as it is now, while the
        previous rollout's updates run on another; then this rollout's rows go into the buffer. Before an
        evaluation, a checkpoint or the end of the run, this rollout's updates run too: what is evaluated,
        saved or shipped has had every update, and a resume loses none (the buffer is not in checkpoints)."""
        self.acting_actor.load_state_dict(self.learner.actor.state_dict())
        pending, staged, done = self.pending_updates, [], {}
        if pending is not None:
            self._start_updates(pending, done)
        try:
            rollout = self._guarded_rollout(staged)
        except BaseException:
            self._join_updates()
            if isinstance(done.get("losses"), BaseException):
                self.log.event(f"the updates beside the failed rollout failed too: {done['losses']!r}")
            raise
        if self._join_updates():
            raise KeyboardInterrupt
        losses = self._checked(self._result(done.get("losses", {})), pending)
        for rows in staged:
            self.buffer.push(*rows)
        self.pending_updates = self.episode
        if self._boundary_after_this_rollout():  # unmarked first: a Ctrl-C in them must not run them again
            first, self.pending_updates = self.episode, None
            losses = _mean_losses(losses, self._checked(self.train_steps(first), first))
        return rollout, losses

    def _boundary_after_this_rollout(self) -> bool:
        """An evaluation, a checkpoint or the end of the run follows the rollout now finishing."""
        before, after, cfg = self.episode, self.episode + self.cfg.envs, self.cfg
        return after >= cfg.episodes or any(after // k > before // k for k in (cfg.eval_every, cfg.checkpoint_every))

    def _start_updates(self, first_episode: int, done: dict) -> None:
        """train_steps(first_episode) on a worker thread; :meth:`_join_updates` waits for it."""
        finished = threading.Event()
        worker = threading.Thread(target=self._updates_beside, args=(first_episode, done, finished), daemon=True)
        with _ctrl_c_held(deliver=True):  # started and noted, or neither
            worker.start()
            self._beside = (worker, finished)

    def _join_updates(self) -> bool:
        """Wait for the updates beside the rollout, if any run; whether Ctrl-C came meanwhile. The run's
        failure and Ctrl-C paths call it too, so that no checkpoint is written beside a running update,
        wherever the interrupt landed."""
        if self._beside is None:
            return False
        interrupted = _wait(*self._beside)
        self._beside = self.pending_updates = None
        return interrupted

    def _updates_beside(self, first_episode: int, done: dict, finished: threading.Event) -> None:
        """train_steps on the worker thread; its exception, if any, is kept for the main thread to raise."""
        try:
            done["losses"] = self.train_steps(first_episode)
        except BaseException as exc:  # re-raised on the main thread by _result
            done["losses"] = exc
        finally:
            finished.set()

    @staticmethod
    def _result(value: dict | BaseException) -> dict:
        if isinstance(value, BaseException):
            raise value
        return value

    # ------------------------------------------------------------------ AIRL
    def _build_discriminator(self) -> None:
        from lamarl.learn.airl import Discriminator
        from lamarl.learn.experts import ExpertData, ExpertDataError

        cfg = self.cfg
        self.experts = ExpertData(Path(cfg.experts), device=cfg.device)
        layout = self.experts.spec.task.get("obs_layout")
        if self.experts.obs_dim != cfg.task.obs_dim or layout != cfg.task.obs_layout:
            raise ExpertDataError(
                f"expert observations are {layout!r} ({self.experts.obs_dim} numbers) but the learner uses "
                f"{cfg.task.obs_layout!r} ({cfg.task.obs_dim}); collect them with --obs-layout {cfg.task.obs_layout}"
            )
        seen = set(self.experts.spec.task.get("shapes") or ())
        unseen = [name for name in cfg.task.shapes if name not in seen]
        if unseen:
            message = (
                f"the experts in {cfg.experts} never assembled {', '.join(unseen)} (they show "
                f"{', '.join(sorted(seen))}), which training draws: the discriminator learns those shapes' reward "
                "from other shapes' demonstrations"
            )
            self.warnings.append(message)
            self.log.event(f"warning: {message}")
        self.discriminator = Discriminator(
            cfg.task.obs_dim,
            2,
            hidden=cfg.disc_hidden,
            layers=cfg.disc_layers,
            gamma=cfg.gamma,
            lr=cfg.lr_discriminator,
        ).to(cfg.device)

    @staticmethod
    def _airl_view(batch):
        return batch.obs, batch.act, batch.next_obs, batch.done, batch.log_pi

    def _discriminator_steps(self, first_episode: int) -> dict:
        """The authors' schedule: ``disc_updates`` updates for every episode of this rollout that is a
        multiple of ``disc_every``, each on ``batch_size`` policy rows and ``expert_batch`` expert rows."""
        cfg = self.cfg
        rounds = sum(1 for e in range(first_episode, first_episode + cfg.envs) if e % cfg.disc_every == 0)
        stats = [
            self.discriminator.update(
                self._airl_view(self.buffer.sample(cfg.batch_size, self.update_generator)),
                self.experts.sample(cfg.expert_batch, self.update_generator),
            )
            for _ in range(rounds * cfg.disc_updates)
        ]
        if not stats:
            return {}
        return {
            "disc_loss": sum(s.loss for s in stats) / len(stats),
            "disc_accuracy_policy": sum(s.accuracy_policy for s in stats) / len(stats),
            "disc_accuracy_expert": sum(s.accuracy_expert for s in stats) / len(stats),
        }

    def evaluate(self) -> dict:
        """The deterministic actor on ``eval_shapes`` from fixed starts (seed 12345): M1, M2, collisions."""
        from lamarl.evaluate import evaluate_shapes

        t0 = time.perf_counter()
        controller = ActorController(self.shipped_actor)
        results, _ = evaluate_shapes(
            lambda task: controller,
            self.cfg.eval_shapes,
            self.cfg.validation_task,
            steps=self.cfg.eval_steps,
            seed=12345,
            n_envs=self.cfg.eval_envs,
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
        out["mean/pairs_last_100"] = sum(r.collisions_per_step_last_100 for r in results) / len(results)
        return out

    @property
    def shipped_actor(self) -> torch.nn.Module:
        """The actor that is evaluated and saved (``ship_actor``): the online one or its target copy."""
        return self.learner.target_actor if self.cfg.ship_actor == "target" else self.learner.actor

    def _eligible(self, row: dict) -> bool:
        """keep_best considers an evaluation with at most best_max_pairs late collisions (a NaN never)."""
        pairs, m1 = row["mean/pairs_last_100"], row["mean/m1"]
        return not (math.isnan(pairs) or math.isnan(m1)) and pairs <= self.cfg.best_max_pairs

    def _consider_best(self, row: dict) -> None:
        """keep_best: remember the actor of an eligible evaluation that covers more than every earlier one
        (ties keep the earlier). With none eligible the run ships its last actor, as without keep_best."""
        if not self.cfg.keep_best or not self._eligible(row):
            return
        if self.best is not None and row["mean/m1"] <= self.best["mean/m1"]:
            return
        actor = {k: v.detach().clone() for k, v in self.shipped_actor.state_dict().items()}
        # provenance now: after a resume the command and commit that trained this actor are still the header's
        self.best = {**{k: row[k] for k in BEST_KEYS}, "actor": actor, "provenance": provenance()}
        self._save_policy("policy_best.pt", self.best)
        self.log.event(
            f"best periodic evaluation so far at episode {row['episode']}: mean M1 {row['mean/m1']:.4f}, "
            f"{row['mean/pairs_last_100']:.3f} colliding pairs per step over the last 100 steps"
        )

    def _guard(self, name: str, value: torch.Tensor) -> torch.Tensor:
        if not torch.isfinite(value).all():
            raise _Stopped(
                f"{name} is NaN/inf at episode {self.episode}; stopped after saving the last good state in "
                f"{self.run_dir} (lower the learning rates or check the function bundle)"
            )
        return value

    def _guarded_rollout(self, staged: list | None = None) -> dict:
        """A rollout; a generated function that fails at run time stops the run after a checkpoint."""
        from lamarl.functions.safety import FunctionError

        try:
            return self.rollout(staged)
        except FunctionError as exc:
            raise _Stopped(
                f"function bundle {self.cfg.functions!r} failed at episode {self.episode}: {exc}; "
                f"checkpoint saved in {self.run_dir}"
            ) from None

    # ------------------------------------------------------------------ persistence
    def save_checkpoint(self) -> None:
        self.checkpoints.save(
            {
                "learner": self.learner.state_dict(),
                "episode": self.episode,
                "iteration": self.iteration,
                "updates": self.updates,
                "wall_seconds": self.wall_seconds,
                "timing": self.timing,
                "last_eval": self.last_eval,
                "best": self.best,
                "eval_due": self.eval_due,
                "task_generator": self.task.generator.get_state(),
                "generator": self.generator.get_state(),
                **({"update_generator": self.update_generator.get_state()} if self.cfg.overlap_updates else {}),
                "torch_rng": torch.get_rng_state(),
                "config": self.cfg.model_dump_json(),
                **({"discriminator": self.discriminator.checkpoint()} if self.discriminator is not None else {}),
            }
        )

    def _restore(self, state: dict) -> None:
        self.learner.load_state_dict(state["learner"])
        if self.discriminator is not None:
            self.discriminator.restore(state["discriminator"])
        self.episode, self.iteration = int(state["episode"]), int(state["iteration"])
        self.updates = int(state["updates"])
        self.wall_seconds = float(state["wall_seconds"])
        self.timing.update(state["timing"])
        self.last_eval = state["last_eval"]
        self.best = state.get("best")
        self.eval_due = bool(state.get("eval_due", False))
        self.task.generator.set_state(state["task_generator"])
        self.generator.set_state(state["generator"])
        if self.cfg.overlap_updates and "update_generator" in state:
            self.update_generator.set_state(state["update_generator"])
        torch.set_rng_state(state["torch_rng"])
        self._seeded = True

    def load_checkpoint(self) -> None:
        """Restore the newest readable checkpoint; a run killed before its first one restarts from episode 0.

        ``progress.csv`` and ``eval.csv`` are cut back to the restored episode, so no row appears twice."""
        # on the CPU: generator states must be CPU tensors; load_state_dict copies to the parameters' device
        loaded = self.checkpoints.load(self._restore, map_location="cpu")
        if loaded is None:
            self.log.event("no checkpoint yet: the run restarts from episode 0")
        elif loaded[1]:
            self.log.event(f"resumed from {loaded[0].name}; newer checkpoint unreadable: {loaded[1][0]}")
        # an evaluation cut by the interrupt is done again: its row (if written) goes
        self.log.truncate_after(self.episode, evaluations_through=self.episode - 1 if self.eval_due else None)
        self._forget_newer_files()

    def _forget_newer_files(self) -> None:
        """After a restore: files written after the restored state (a kill between them and the checkpoint)
        would contradict the run, so policy_best.pt is rewritten from the restored best and newer kept
        actors go."""
        best_file = self.run_dir / "policy_best.pt"
        if self.best is not None:
            self._save_policy(best_file.name, self.best)
        else:
            best_file.unlink(missing_ok=True)
        for path in (self.run_dir / "policies").glob("episode_*.pt"):
            episode = int(path.stem.split("_")[-1])
            if episode > self.episode or (self.eval_due and episode == self.episode):
                path.unlink()

    @classmethod
    def resume(cls, run_dir: Path, *, episodes: int | None = None, **kwargs) -> Trainer:
        """Reopen a run from its ``config.json`` and newest readable checkpoint (from scratch if it has none)."""
        cfg = config_from_run(run_dir)
        if episodes is not None:
            cfg = cfg.model_copy(update={"episodes": episodes})
        trainer = cls(cfg, run_dir, resuming=True, **kwargs)
        trainer.load_checkpoint()
        return trainer

    def _save_policy(self, name: str, best: dict | None = None) -> None:
        """The actor as a policy file: the present one, or (``best``) that of the best periodic evaluation."""
        cfg = self.cfg
        actor = self.shipped_actor
        if best is not None:
            actor = copy.deepcopy(actor)
            actor.load_state_dict(best["actor"])
        selection, made_by = {"selected": "last"}, provenance()
        if best is not None:
            selection = {
                "selected": "best periodic evaluation",
                "selection": {k: best[k] for k in BEST_KEYS},
                "episodes_trained": self.episode,
            }
            made_by = best.get("provenance") or made_by
        save_policy(
            self.run_dir / name,
            actor,
            {
                "hidden": cfg.hidden,
                "layers": cfg.layers,
                "obs_layout": cfg.obs_layout,
                "method": cfg.method,
                "functions": cfg.functions,
                "preset": cfg.preset,
                "ship_actor": cfg.ship_actor,
                "episodes": best["episode"] if best is not None else self.episode,
                **selection,
                "seed": cfg.seed,
                "task": json.loads(cfg.task.model_dump_json()),
                **made_by,
            },
        )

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
            "policy": "best" if self.best is not None else "last",
            "ship_actor": self.cfg.ship_actor,
            "best_eval": {k: self.best[k] for k in BEST_KEYS} if self.best is not None else None,
        }


#: fields added after runs were first written, with the value that reproduces those runs
_LEGACY = {"keep_best": False, "eval_envs": 1, "ship_actor": "online", "area_scales": None}


def config_from_run(run_dir: Path) -> TrainConfig:
    path = Path(run_dir) / "config.json"
    if not path.is_file():
        raise PolicyError(f"{str(run_dir)!r} is not a training run directory (no config.json)")
    try:
        saved = json.loads(path.read_text())
        for field, before in _LEGACY.items():  # a run from before a field existed resumes as it started
            saved.setdefault(field, before)
        return TrainConfig.model_validate(saved)
    except Exception as exc:
        raise PolicyError(f"{path}: unreadable run config ({type(exc).__name__})") from None
