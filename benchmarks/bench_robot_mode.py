"""Robot-mode bundles against the batched one: the generated functions' seconds per training episode.

Run on demand (not a test)::

    python benchmarks/bench_robot_mode.py [--quick] [--train] [--other TREE]

Each bundle gives the prior and the reward of two episodes of the training task (8 envs of 30 robots, 200
steps), timed as the trainer times them (snapshot, functions, tensors), 1 torch thread, medians of several
rounds: ``explore`` is driven by uniform random actions (an untrained actor's exploration: robots near their
starts, outside the shape), ``assemble`` by Mean-shift (robots outside, entering and inside the shape, close
to their neighbours). The batched ``paper`` bundle is the baseline of the same run. For a robot-mode bundle,
the generated code's own share is the time of its functions called robot by robot with every API answer
prepared beforehand (no copies, no output checks) over the time of the real call, on ten states of the
assembling episode: the rest is the harness's. ``--train`` adds whole training iterations
(``bench_train.one_iteration``, the tuned preset): seconds per episode and its parts. ``--other TREE``
measures another checkout too (``git worktree add /tmp/before HEAD``), alternating with this one round by
round in fresh processes, so that a loaded machine's noise hits both alike.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from lamarl.controllers.meanshift import MeanShiftController
from lamarl.functions.api import Snapshot, api_names, api_namespace, snapshot_from_task
from lamarl.functions.bundle import load_bundle
from lamarl.learn.config import TrainConfig
from lamarl.tasks.assembly import AssemblyTask

BUNDLES = ("paper", "paper-robot", "frontier-robot-1")
THIS_TREE = Path(__file__).resolve().parents[1]
EPISODE_LENGTH = 200
DRIVES = ("explore", "assemble")


def functions_seconds(bundle, envs: int, steps: int, drive: str, seed: int = 0) -> tuple[float, list[Snapshot]]:
    """Seconds the bundle's prior and reward take over ``steps`` steps of an episode driven by random actions
    (``explore``) or Mean-shift (``assemble``), and ten of its states."""
    task = AssemblyTask(TrainConfig().task, n_envs=envs)
    task.reset(seed=seed)
    generator = torch.Generator().manual_seed(seed)

    def explore(t):
        return torch.rand(t.pos.shape, generator=generator) * 2 - 1

    controller = MeanShiftController() if drive == "assemble" else explore
    spent, states = 0.0, []
    with torch.no_grad():
        for step in range(steps):
            t0 = time.perf_counter()
            bundle.prior_action(task)
            bundle.reward(task)
            spent += time.perf_counter() - t0
            if step % max(1, steps // 10) == 0:
                states.append(snapshot_from_task(task))
            task.step(controller(task))
    return spent, states


def generated_code_share(compiled, states: list[Snapshot]) -> float:
    """Seconds of the robot-mode functions alone (API answers prepared beforehand) over those of the real call."""
    programs = [p for p in (compiled._policy, compiled._reward) if p is not None]
    prepared = []  # per program, state and env: the globals to set, every API's answer for every robot
    for p in programs:
        for s in states:
            namespace, api = api_namespace(s, "robot", kind=p.kind)
            for e in range(s.n_envs):
                api.bind(e)
                answers = {n: [getattr(api, n)(i) for i in range(s.n_robots)] for n in api_names("robot")}
                prepared.append((p, {**namespace, **{n: a.__getitem__ for n, a in answers.items()}}, e, s))

    def alone() -> None:
        for p, names, e, s in prepared:
            p.globals.update(names, l_cell=float(s.l_cell[e]))
            for i in range(s.n_robots):
                p.fn(i)

    def real() -> None:
        for s in states:
            if compiled.has_policy:
                compiled.policy(s)
            compiled.reward(s)

    times = {alone: [], real: []}
    for _ in range(3):
        for fn in times:
            t0 = time.perf_counter()
            fn()
            times[fn].append(time.perf_counter() - t0)
    return min(times[alone]) / min(times[real])


def measure(job: dict) -> dict:
    """One round in this process: per bundle, the functions' seconds per episode of each drive, the generated
    code's share (robot mode) and (``train``) one_iteration's row."""
    torch.set_num_threads(1)
    envs, steps = job["envs"], job["steps"]
    out = {}
    for name in BUNDLES:
        bundle = load_bundle(name)
        out[name] = {}
        for drive in DRIVES:  # the assembling episode's states stay for the share
            seconds, states = functions_seconds(bundle, envs, steps, drive)
            out[name][drive] = seconds / envs * EPISODE_LENGTH / steps
        if bundle.meta.mode == "robot":
            out[name]["code_share"] = generated_code_share(bundle.compiled, states)
    if job["train"]:
        sys.path.insert(0, str(THIS_TREE / "benchmarks"))
        from bench_train import one_iteration

        for name in BUNDLES:
            out[name]["train"] = one_iteration(envs, "tuned", 1, functions=name)
    return out


def in_tree(tree: Path, job: dict) -> dict:
    """:func:`measure` in a fresh interpreter that imports ``lamarl`` from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", json.dumps(job)], env=env, cwd=tmp, capture_output=True, text=True
        )
    if proc.returncode != 0:
        raise SystemExit(f"bench_robot_mode: the run in {tree} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def median_of(rounds: list[dict], bundle: str, key: str, part: str | None = None) -> float | None:
    values = [r[bundle][key] if part is None else r[bundle][key][part] for r in rounds if key in r[bundle]]
    return statistics.median(values) if values else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 rounds of 50 steps (scaled to 200), 1 of training")
    parser.add_argument("--train", action="store_true", help="also whole training iterations (minutes)")
    parser.add_argument("--other", type=Path, help="another checkout's root (it holds src/lamarl), measured too")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(json.loads(args.worker))))
        return
    rounds, train_rounds = (3, 1) if args.quick else (5, 3)
    steps = 50 if args.quick else EPISODE_LENGTH
    trees = {"this": THIS_TREE} if args.other is None else {"other": args.other.resolve(), "this": THIS_TREE}
    results = {name: [] for name in trees}
    for r in range(rounds):
        for name in list(trees)[:: 1 if r % 2 == 0 else -1]:  # each tree first in every other round
            job = {"envs": args.envs, "steps": steps, "train": args.train and r < train_rounds}
            results[name].append(in_tree(trees[name], job))
    base = {d: median_of(results["this"], "paper", d) for d in DRIVES}
    print(
        f"{args.envs} envs x 30 robots, episodes of {EPISODE_LENGTH} steps ({steps} timed), 1 torch thread, medians "
        f"of {rounds} rounds; x paper: over this tree's batched paper bundle in the same episodes\n"
    )
    print(
        "| bundle | tree | explore: functions (s / episode) | x paper | assemble: functions (s / episode) | x paper "
        "| generated code's share |\n|---|---|---:|---:|---:|---:|---:|"
    )
    for b in BUNDLES:
        for name in trees:
            cells = []
            for d in DRIVES:
                t = median_of(results[name], b, d)
                cells += [f"{t:.3f}", f"{t / base[d]:.1f}"]
            share = median_of(results[name], b, "code_share")
            print(f"| {b} | {name} | {' | '.join(cells)} | {'' if share is None else f'{share:.0%}'} |")
    if args.train:
        print(
            f"\ntraining iterations ({args.envs} envs, tuned preset), seconds per episode, medians of {train_rounds}\n"
        )
        print("| bundle | tree | s / episode | functions | functions' share | simulation | policy | updates |")
        print("|---|---|---:|---:|---:|---:|---:|---:|")
        for b in BUNDLES:
            for name in trees:
                row = {k: median_of(results[name], b, "train", k) for k in ("seconds_per_episode", "functions")}
                row.update({k: median_of(results[name], b, "train", k) for k in ("simulation", "policy", "updates")})
                print(
                    f"| {b} | {name} | {row['seconds_per_episode']:.3f} | {row['functions']:.3f} | "
                    f"{row['functions'] / row['seconds_per_episode']:.0%} | {row['simulation']:.3f} | "
                    f"{row['policy']:.3f} | {row['updates']:.3f} |"
                )


if __name__ == "__main__":
    main()
