"""Robot-mode bundles against the batched one: the generated functions' seconds per training episode.

Run on demand (not a test)::

    python benchmarks/bench_robot_mode.py [--quick] [--train] [--other TREE]

Each bundle gives the prior and the reward of Mean-shift episodes (the training task, 8 envs of 30 robots,
200 steps: robots outside, entering and inside the shape), timed as the trainer times them (snapshot,
functions, tensors), 1 torch thread, medians of several rounds; the batched ``paper`` bundle is the
baseline of the same run. ``--train`` adds whole training iterations (``bench_train.one_iteration``, the
tuned preset): seconds per episode and the functions' share. ``--other TREE`` measures another checkout
too (``git worktree add /tmp/before HEAD``), alternating with this one round by round in fresh processes,
so that a loaded machine's noise hits both alike.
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
from lamarl.functions.bundle import load_bundle
from lamarl.learn.config import TrainConfig
from lamarl.tasks.assembly import AssemblyTask

BUNDLES = ("paper", "paper-robot", "frontier-robot-1")
THIS_TREE = Path(__file__).resolve().parents[1]


def functions_seconds(bundle_name: str, envs: int, steps: int, seed: int = 0) -> float:
    """Seconds the bundle's prior and reward take over ``steps`` steps of a Mean-shift episode."""
    bundle = load_bundle(bundle_name)
    task = AssemblyTask(TrainConfig().task, n_envs=envs)
    task.reset(seed=seed)
    controller = MeanShiftController()
    spent = 0.0
    with torch.no_grad():
        for _ in range(steps):
            t0 = time.perf_counter()
            bundle.prior_action(task)
            bundle.reward(task)
            spent += time.perf_counter() - t0
            task.step(controller(task))
    return spent


def measure(args: dict) -> dict:
    """One process's rounds: per bundle, the functions' seconds per episode and (``train``) one_iteration's row."""
    torch.set_num_threads(1)
    envs, steps, episode_length = args["envs"], args["steps"], args["episode_length"]
    functions = {b: [] for b in BUNDLES}
    for _ in range(args["rounds"]):
        for b in BUNDLES:
            functions[b].append(functions_seconds(b, envs, steps) / envs * episode_length / steps)
    out = {b: {"functions": functions[b]} for b in BUNDLES}
    if args["train"]:
        sys.path.insert(0, str(THIS_TREE / "benchmarks"))
        from bench_train import one_iteration

        for b in BUNDLES:
            out[b]["train"] = one_iteration(envs, "tuned", args["train_repeats"], functions=b)
    return out


def in_tree(tree: Path, args: dict) -> dict:
    """:func:`measure` in a fresh interpreter that imports ``lamarl`` from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree / "src")}
    with tempfile.TemporaryDirectory() as tmp:
        proc = subprocess.run(
            [sys.executable, __file__, "--worker", json.dumps(args)], env=env, cwd=tmp, capture_output=True, text=True
        )
    if proc.returncode != 0:
        raise SystemExit(f"bench_robot_mode: the run in {tree} failed:\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def merge(runs: list[dict]) -> dict:
    """The rounds of several processes, per bundle."""
    merged = {b: {"functions": [x for r in runs for x in r[b]["functions"]]} for b in BUNDLES}
    for r in runs:
        for b in BUNDLES:
            if "train" in r[b]:  # the one training run, if any
                merged[b]["train"] = r[b]["train"]
    return merged


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 rounds of 50 steps (scaled to 200)")
    parser.add_argument("--train", action="store_true", help="also whole training iterations (minutes)")
    parser.add_argument("--other", type=Path, help="another checkout's root (it holds src/lamarl), measured too")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(measure(json.loads(args.worker))))
        return
    rounds = 3 if args.quick else 5
    job = {"envs": args.envs, "steps": 50 if args.quick else 200, "episode_length": 200, "rounds": 1, "train": False}
    trees = {"this": THIS_TREE} if args.other is None else {"other": args.other.resolve(), "this": THIS_TREE}
    runs = {name: [] for name in trees}
    for r in range(rounds):  # alternate which tree goes first
        for name in list(trees)[:: 1 if r % 2 == 0 else -1]:
            runs[name].append(in_tree(trees[name], job))
    if args.train:
        for name, tree in trees.items():
            runs[name].append(
                in_tree(tree, {**job, "rounds": 0, "train": True, "train_repeats": 2 if args.quick else 3})
            )
    results = {name: merge(rs) for name, rs in runs.items()}
    base = statistics.median(results["this"]["paper"]["functions"])
    print(
        f"{args.envs} envs x 30 robots, Mean-shift episodes of 200 steps ({job['steps']} timed), 1 torch thread, "
        f"medians of {rounds} rounds; baseline: this tree's batched paper bundle"
    )
    print("\n| bundle | tree | functions (s / episode) | x paper (batched) | ms / step |\n|---|---|---:|---:|---:|")
    for b in BUNDLES:
        for name in trees:
            t = statistics.median(results[name][b]["functions"])
            print(f"| {b} | {name} | {t:.3f} | {t / base:.1f} | {t * args.envs / 200 * 1e3:.1f} |")
    if args.train:
        print(
            "\n| bundle | tree | s / episode | functions | functions' share | updates |\n|---|---|---:|---:|---:|---:|"
        )
        for b in BUNDLES:
            for name in trees:
                row = results[name][b]["train"]
                share = row["functions"] / row["seconds_per_episode"]
                print(
                    f"| {b} | {name} | {row['seconds_per_episode']:.3f} | {row['functions']:.3f} | {share:.0%} | "
                    f"{row['updates']:.3f} |"
                )


if __name__ == "__main__":
    main()
