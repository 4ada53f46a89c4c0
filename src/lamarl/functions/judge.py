"""Behavioural judge: is a candidate bundle logically the paper's functions (its Fig. 4)?

The paper judged Table II's "success" by hand ("logical consistency of the generated policy and reward
function with those in Fig. 4"). This judge replaces the hand with a differential test against the
reference bundle (``paper``), on one fixed battery of states built from one seed:

Reward (0/1 per robot; values > 0.5 count as 1):

* **agreement**: Cohen's kappa between the candidate and the reference's logic (in the region AND no
  listed neighbour closer than c AND the centroid of the sensed unoccupied cells within tau of the robot)
  over every robot of the natural states - reset and Mean-shift rollout states (:func:`sample_snapshots`)
  and states of a rollout of the reference prior - and of the flip cases below, must be at least
  ``KAPPA_MIN``. The two constants are free within ``COLLISION_DISTANCES`` x ``INTERIOR_TOLERANCES``
  (the best pair counts): the paper fixes the logic, not the constants (the authors' own Python comment
  uses 0.07 m where their C++ uses 0.05 m), and natural rewarded robots sit close to both boundaries.
* **flip agreement**, per key sub-goal: take robots the reference rewards, re-centre their sensed
  unoccupied cells on them (so every sub-goal holds with margin), then change exactly one sub-goal by
  editing the snapshot: *region* - mark the robot outside the region with its nearest cell one cell away;
  *collision* - put a neighbour at ``0.8 r_avoid`` (the collision distance is ``2 r_avoid``);
  *interior* - drop the sensed unoccupied cells on one side of the robot so their centroid moves off it.
  Cases where the reference does not drop to 0 are discarded. The candidate "flips like the reference"
  when it rewards the base state and not the flipped one; the fraction must be at least
  ``FLIP_AGREEMENT_MIN`` for every sub-goal.

Policy (forces):

* **skill probes** on hand-built states (one probed robot, the others parked out of sensing range):
  *attraction* - a robot outside the region, target cell in direction u, must be pushed along u;
  *repulsion* - a neighbour at 0.5 or 0.9 ``r_avoid`` in direction u must push the robot along -u;
  *synchronisation* - a neighbour beyond the collision distance moving with velocity w must pull the
  robot along w. A case passes when the force has norm > 1e-6 and cosine >= ``PROBE_COS_MIN`` with the
  expected direction; each skill must pass ``PROBE_PASS_MIN`` of its 16 cases (8 directions x 2 sizes).
* **closed loop**: the candidate prior alone drives the swarm for a short rollout; its final coverage
  (M1, mean of the last 10 steps) must reach ``COVERAGE_RATIO_MIN`` of the reference prior's on the same
  seeds.

A candidate passes when every check holds. The thresholds are fixed here before any ablation is run.
The candidate runs in-process through :func:`compile_functions`, so only judge code that passed the safe
loader's checks (the pipeline writes no bundle otherwise).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import LamarlError
from lamarl.functions.api import Mode, Snapshot, snapshot_from_task

KAPPA_MIN = 0.8
FLIP_AGREEMENT_MIN = 0.9
PROBE_COS_MIN = 0.5
PROBE_PASS_MIN = 0.9
COVERAGE_RATIO_MIN = 0.8
COLLISION_DISTANCES = (1.0, 1.5, 2.0)  # x r_avoid
INTERIOR_TOLERANCES = (0.025, 0.035, 0.05, 0.07, 0.1)  # metres
SKILLS = ("attraction", "repulsion", "synchronization")


class JudgeError(LamarlError):
    """The judge cannot be set up (e.g. the battery holds too few rewarded robots to flip)."""


class JudgeConfig(BaseModel):
    """Size of the battery; the defaults are what the prompt-ablation uses."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    n_states: int = Field(8, ge=2, description="sample_snapshots envs (half reset, half Mean-shift rollout)")
    prior_rollout_envs: int = Field(4, ge=1)
    prior_rollout_steps: int = Field(60, ge=1)
    flips_per_goal: int = Field(24, ge=1)
    min_flips: int = Field(5, ge=1)
    closed_loop_envs: int = Field(2, ge=1)
    closed_loop_steps: int = Field(100, ge=10, description="the closed-loop M1 is the mean of the last 10 steps")
    seed: int = 0


@dataclass
class JudgeVerdict:
    passed: bool
    reasons: list[str] = field(default_factory=list)
    kappa: float | None = None
    constants: dict = field(default_factory=dict)  # the reference constants that agree best
    flip_agreement: dict[str, float] = field(default_factory=dict)
    probes: dict[str, float] = field(default_factory=dict)
    coverage: float | None = None
    reference_coverage: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def cohen_kappa(a: np.ndarray, b: np.ndarray) -> float:
    """Cohen's kappa of two 0/1 label vectors (1.0 when both are constant and equal)."""
    a, b = np.asarray(a, bool).ravel(), np.asarray(b, bool).ravel()
    po = float(np.mean(a == b))
    pa, pb = float(a.mean()), float(b.mean())
    pe = pa * pb + (1 - pa) * (1 - pb)
    if pe >= 1.0:
        return 1.0 if po == 1.0 else 0.0
    return (po - pe) / (1 - pe)


# ---------------------------------------------------------------------------------------------- snapshot edits
def _copy(s: Snapshot) -> Snapshot:
    return s.select(np.arange(s.n_envs))


def _put_neighbor_first(s: Snapshot, i: int, j: int) -> None:
    """Make j robot i's nearest listed neighbour (env 0), keeping the others in order."""
    ids = [int(k) for k, ok in zip(s.neighbor_ids[0, i], s.neighbor_mask[0, i]) if ok and int(k) != j]
    ids = ([j] + ids)[: s.neighbor_ids.shape[-1]]
    s.neighbor_ids[0, i] = -1
    s.neighbor_mask[0, i] = False
    s.neighbor_ids[0, i, : len(ids)] = ids
    s.neighbor_mask[0, i, : len(ids)] = True


def flip_region(s: Snapshot, i: int, rng: np.random.Generator) -> Snapshot:
    f = _copy(s)
    u = _unit(rng.uniform(-np.pi, np.pi))
    f.in_region[0, i] = False
    f.target_cell[0, i] = f.position[0, i] + float(f.l_cell[0]) * u
    return f


def flip_collision(s: Snapshot, i: int, rng: np.random.Generator) -> Snapshot:
    f = _copy(s)
    if f.neighbor_mask[0, i, 0]:
        j = int(f.neighbor_ids[0, i, 0])
    else:
        d = np.linalg.norm(f.position[0] - f.position[0, i], axis=-1)
        d[i] = -1
        j = int(np.argmax(d))
    offset = f.position[0, j] - f.position[0, i]
    norm = np.linalg.norm(offset)
    u = offset / norm if norm > 0 else _unit(rng.uniform(-np.pi, np.pi))
    f.position[0, j] = f.position[0, i] + 0.8 * f.r_avoid * u
    _put_neighbor_first(f, i, j)
    _put_neighbor_first(f, j, i)
    return f


def flip_interior(s: Snapshot, i: int, rng: np.random.Generator) -> Snapshot | None:
    f = _copy(s)
    mask = f.cell_mask[0, i]
    rel = f.cell_pos[0, i] - f.position[0, i]
    start = rng.uniform(-np.pi, np.pi)
    for k in range(8):
        keep = mask & (rel @ _unit(start + k * np.pi / 4) > 0)
        if keep.any() and not keep.all():
            f.cell_mask[0, i] = keep
            f.cell_pos[0, i] = np.where(keep[:, None], f.cell_pos[0, i], 0.0)
            return f
    return None


def recenter_cells(s: Snapshot, i: int) -> Snapshot:
    """Translate robot i's sensed unoccupied cells (env 0) so that their centroid is the robot."""
    f = _copy(s)
    mask = f.cell_mask[0, i]
    if mask.any():
        shift = f.cell_pos[0, i][mask].mean(0) - f.position[0, i]
        f.cell_pos[0, i] = np.where(mask[:, None], f.cell_pos[0, i] - shift, 0.0)
    return f


def reference_logic(s: Snapshot, collision_distance: float, tolerance: float) -> np.ndarray:
    """``[E, N]`` bool: the paper reward's logic with its two constants as arguments."""
    pos = s.position
    env = np.arange(s.n_envs)[:, None, None]
    neighbor = pos[env, np.where(s.neighbor_mask, s.neighbor_ids, 0)]
    gap = np.where(s.neighbor_mask, np.linalg.norm(neighbor - pos[:, :, None], axis=-1), np.inf)
    no_collision = ~np.any(gap < collision_distance, axis=-1)
    count = s.cell_mask.sum(-1)
    centroid = (s.cell_pos * s.cell_mask[..., None]).sum(2) / np.maximum(count, 1)[..., None]
    interior = (count > 0) & (np.linalg.norm(centroid - pos, axis=-1) < tolerance)
    return s.in_region & no_collision & interior


def _unit(angle: float) -> np.ndarray:
    return np.array([np.cos(angle), np.sin(angle)])


# ---------------------------------------------------------------------------------------------- probes
def _neighbors(position: np.ndarray, k: int, r_sense: float) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(position[:, None] - position[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    order = np.argsort(d, axis=-1, kind="stable")[:, :k]
    near = np.take_along_axis(d, order, -1) < r_sense
    return np.where(near, order, -1), near


def probe_battery(n_robots: int, r_avoid: float, r_sense: float, l_cell: float, k: int, m: int, half: float = 2.4):
    """Hand-built probe states: ``{skill: (snapshot, expected unit directions [E, 2])}`` for robot 0."""
    spacing = 1.25 * r_sense
    axis = np.arange(-half + 0.3, half - 0.3 + 1e-9, spacing)
    park = np.array([(x, y) for x in axis for y in axis if np.hypot(x, y) > 3 * r_sense])
    if len(park) < n_robots - 2:
        raise JudgeError(f"cannot park {n_robots - 2} robots out of sensing range in the arena")
    directions = [_unit(a) for a in np.arange(8) * np.pi / 4 + np.pi / 16]
    cases: dict[str, list[tuple]] = {s: [] for s in SKILLS}
    d_sync = 2.5 * r_avoid if 2.5 * r_avoid < r_sense else 0.5 * (2 * r_avoid + r_sense)
    for u in directions:
        perp = np.array([-u[1], u[0]])
        for size in (0, 1):
            cases["attraction"].append((False, (0.3, 1.0)[size] * u, None, None, u))
            cases["repulsion"].append((True, None, (0.5, 0.9)[size] * r_avoid * u, np.zeros(2), -u))
            cases["synchronization"].append((True, None, d_sync * u, (0.3, 0.6)[size] * perp, perp))
    out = {}
    for skill, rows in cases.items():
        E = len(rows)
        pos = np.zeros((E, n_robots, 2))
        vel = np.zeros((E, n_robots, 2))
        pos[:, 2:] = park[: n_robots - 2]
        pos[:, 1] = park[n_robots - 2] if len(park) > n_robots - 2 else -park[0]
        in_region = np.ones((E, n_robots), bool)
        target = pos.copy()
        expected = np.zeros((E, 2))
        for e, (inside, to_target, neighbor_offset, neighbor_velocity, want) in enumerate(rows):
            in_region[e, 0] = inside
            if to_target is not None:
                target[e, 0] = to_target
            if neighbor_offset is not None:
                pos[e, 1] = neighbor_offset
                vel[e, 1] = neighbor_velocity
                target[e, 1] = pos[e, 1]
            expected[e] = want
        ids = np.zeros((E, n_robots, k), np.int64)
        nmask = np.zeros((E, n_robots, k), bool)
        for e in range(E):
            ids[e], nmask[e] = _neighbors(pos[e], k, r_sense)
        snap = Snapshot(
            position=pos,
            velocity=vel,
            neighbor_ids=ids,
            neighbor_mask=nmask,
            target_cell=target,
            in_region=in_region,
            cell_pos=np.zeros((E, n_robots, m, 2)),
            cell_mask=np.zeros((E, n_robots, m), bool),
            l_cell=np.full(E, l_cell),
            r_avoid=r_avoid,
            r_sense=r_sense,
        )
        out[skill] = (snap, expected)
    return out


def probe_pass_rate(force: np.ndarray, expected: np.ndarray) -> float:
    """Fraction of cases where robot 0's force points along the expected direction."""
    f = np.asarray(force, dtype=float)[:, 0, :]
    norm = np.linalg.norm(f, axis=-1)
    cos = np.einsum("ij,ij->i", f, expected) / np.maximum(norm, 1e-12)
    return float(np.mean((norm > 1e-6) & np.isfinite(cos) & (cos >= PROBE_COS_MIN)))


# ---------------------------------------------------------------------------------------------- the judge
@dataclass
class _FlipSet:
    base: Snapshot
    flipped: Snapshot
    robots: np.ndarray  # [F] the edited robot of each case


class Judge:
    """Build the battery once (from the reference bundle and ``config.seed``), then judge many candidates."""

    def __init__(self, reference: str | Path = "paper", config: JudgeConfig = JudgeConfig(), task_config=None) -> None:
        from lamarl.functions.bundle import load_bundle, sample_snapshots
        from lamarl.tasks.assembly import AssemblyConfig

        self.config = config
        self.task_config = task_config or AssemblyConfig()
        self.reference = load_bundle(reference, validate=False).compiled
        rng = np.random.default_rng(config.seed)
        natural = sample_snapshots(config.n_states, config.seed, self.task_config)
        natural.append(self._prior_rollout_states())
        self.natural = Snapshot.concat(natural)
        self.ref_natural = self._binary(self.reference.reward(self.natural))
        self.flips = self._build_flips(rng)
        self.family = self._family_labels()
        t = self.task_config
        self.probes = probe_battery(t.n_robots, t.r_avoid, t.r_sense, t.cell_size, t.n_hn, t.n_hc)
        reference_verdict = self.judge_compiled(self.reference)  # before reference_coverage: no closed loop
        if not reference_verdict.passed:
            raise JudgeError("the reference fails its own battery: " + "; ".join(reference_verdict.reasons))
        self.reference_coverage = self._closed_loop(self.reference)

    @staticmethod
    def _binary(reward) -> np.ndarray:
        return np.asarray(reward, dtype=float) > 0.5

    def _prior_rollout_states(self) -> Snapshot:
        from lamarl.tasks.assembly import AssemblyTask

        task = AssemblyTask(self.task_config, n_envs=self.config.prior_rollout_envs)
        task.reset(seed=self.config.seed + 1)
        with torch.no_grad():
            for _ in range(self.config.prior_rollout_steps):
                task.step(
                    torch.as_tensor(np.asarray(self.reference.policy(snapshot_from_task(task))), dtype=torch.float32)
                )
        return snapshot_from_task(task)

    def _build_flips(self, rng: np.random.Generator) -> dict[str, _FlipSet]:
        envs, robots = np.nonzero(self.ref_natural)
        order = rng.permutation(len(envs))
        editors = {"region": flip_region, "collision": flip_collision, "interior": flip_interior}
        flips = {}
        for goal, edit in editors.items():
            bases, flipped, chosen = [], [], []
            for idx in order:
                if len(chosen) >= self.config.flips_per_goal:
                    break
                e, i = int(envs[idx]), int(robots[idx])
                base = recenter_cells(self.natural.select([e]), i)
                f = edit(base, i, rng)
                if f is None or not self._binary(self.reference.reward(base))[0, i]:
                    continue
                if self._binary(self.reference.reward(f))[0, i]:
                    continue
                bases.append(base)
                flipped.append(f)
                chosen.append(i)
            if len(chosen) < self.config.min_flips:
                raise JudgeError(
                    f"only {len(chosen)} '{goal}' flip cases (need {self.config.min_flips}); enlarge the battery"
                )
            flips[goal] = _FlipSet(Snapshot.concat(bases), Snapshot.concat(flipped), np.array(chosen))
        return flips

    def _family_labels(self) -> dict[tuple[float, float], np.ndarray]:
        """Labels of the reference logic for every pair of constants, over the kappa population."""
        r = self.task_config.r_avoid
        out = {}
        for c in COLLISION_DISTANCES:
            for tau in INTERIOR_TOLERANCES:
                parts = [reference_logic(self.natural, c * r, tau).ravel()]
                for fs in self.flips.values():
                    rows = np.arange(len(fs.robots))
                    parts.append(reference_logic(fs.base, c * r, tau)[rows, fs.robots])
                    parts.append(reference_logic(fs.flipped, c * r, tau)[rows, fs.robots])
                out[(c, tau)] = np.concatenate(parts)
        return out

    def _closed_loop(self, compiled) -> float:
        from lamarl.evaluate import rollout
        from lamarl.tasks.assembly import AssemblyTask

        task = AssemblyTask(self.task_config, n_envs=self.config.closed_loop_envs)
        task.reset(seed=self.config.seed + 2)

        def controller(t):
            return torch.as_tensor(
                np.asarray(compiled.policy(snapshot_from_task(t)), dtype=np.float64), dtype=torch.float32
            )

        run = rollout(task, controller, self.config.closed_loop_steps)
        return float(run.coverage[-10:].mean())

    # ------------------------------------------------------------------ judging
    def judge_bundle(self, path: str | Path) -> JudgeVerdict:
        from lamarl.functions.bundle import read_meta, read_sources, resolve_bundle

        directory = resolve_bundle(path)
        meta = read_meta(directory)
        policy, reward = read_sources(directory)
        return self.judge_sources(policy, reward, meta.mode)

    def judge_sources(self, policy_source: str | None, reward_source: str, mode: Mode) -> JudgeVerdict:
        from lamarl.functions.safety import compile_functions

        try:
            compiled = compile_functions(policy_source, reward_source, mode)
        except Exception as exc:  # a candidate is untrusted input: any failure is a verdict
            return JudgeVerdict(False, [f"does not compile: {type(exc).__name__}: {exc}"])
        return self.judge_compiled(compiled)

    def judge_compiled(self, compiled) -> JudgeVerdict:
        verdict = JudgeVerdict(False, reference_coverage=getattr(self, "reference_coverage", None))
        reasons = verdict.reasons
        try:
            self._judge_reward(compiled, verdict)
        except Exception as exc:
            reasons.append(f"reward failed on the battery: {type(exc).__name__}: {exc}")
        if not getattr(compiled, "has_policy", True):
            reasons.append("no prior policy")
        else:
            try:
                self._judge_policy(compiled, verdict)
            except Exception as exc:
                reasons.append(f"policy failed on the battery: {type(exc).__name__}: {exc}")
        verdict.passed = not reasons
        return verdict

    def _judge_reward(self, compiled, verdict: JudgeVerdict) -> None:
        cand_natural = self._binary(compiled.reward(self.natural))
        if cand_natural.shape != self.ref_natural.shape:
            raise ValueError(f"reward has shape {cand_natural.shape}, expected {self.ref_natural.shape}")
        labels = [cand_natural.ravel()]
        for goal, fs in self.flips.items():
            rows = np.arange(len(fs.robots))
            base = self._binary(compiled.reward(fs.base))[rows, fs.robots]
            flipped = self._binary(compiled.reward(fs.flipped))[rows, fs.robots]
            labels += [base, flipped]
            rate = float(np.mean(base & ~flipped))
            verdict.flip_agreement[goal] = rate
            if rate < FLIP_AGREEMENT_MIN:
                verdict.reasons.append(
                    f"reward ignores the '{goal}' sub-goal: flips like the reference in {rate:.0%} of cases "
                    f"(need {FLIP_AGREEMENT_MIN:.0%})"
                )
        candidate = np.concatenate(labels)
        (c, tau), kappa = max(
            ((key, cohen_kappa(ref, candidate)) for key, ref in self.family.items()), key=lambda kv: kv[1]
        )
        verdict.kappa = kappa
        verdict.constants = {"collision_distance": c * self.task_config.r_avoid, "interior_tolerance": tau}
        if kappa < KAPPA_MIN:
            verdict.reasons.append(
                f"reward agrees poorly with the reference logic: Cohen's kappa {kappa:.2f} < {KAPPA_MIN} "
                "(best over its constants)"
            )

    def _judge_policy(self, compiled, verdict: JudgeVerdict) -> None:
        for skill, (snap, expected) in self.probes.items():
            rate = probe_pass_rate(compiled.policy(snap), expected)
            verdict.probes[skill] = rate
            if rate < PROBE_PASS_MIN:
                verdict.reasons.append(
                    f"policy lacks the '{skill}' skill: right direction in {rate:.0%} of probes (need {PROBE_PASS_MIN:.0%})"
                )
        ref = getattr(self, "reference_coverage", None)
        if ref is None:  # judging the reference itself during set-up
            return
        coverage = self._closed_loop(compiled)
        verdict.coverage = coverage
        if coverage < COVERAGE_RATIO_MIN * ref:
            verdict.reasons.append(
                f"prior alone covers {coverage:.2f} of the shape, below {COVERAGE_RATIO_MIN:.0%} of the reference's {ref:.2f}"
            )
