"""Per-step cost of generated functions: the paper's per-robot form vs our batched form.

Run on demand (not a test):  python benchmarks/bench_functions.py [--quick]
Both bundles implement the paper's prior policy and reward (tests prove they agree); the per-robot
form (``paper-robot``) is the baseline, measured in the same run. The snapshot copy from the simulator
(shared by both) is timed separately.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from lamarl.functions.api import snapshot_from_task
from lamarl.functions.bundle import load_bundle
from lamarl.tasks.assembly import AssemblyTask


def median_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1000)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    repeats = 3 if args.quick else 7
    robot = load_bundle("paper-robot").compiled
    batched = load_bundle("paper").compiled
    print("| n_envs | snapshot (ms) | per-robot policy+reward (ms) | batched policy+reward (ms) | speed-up |")
    print("|---|---|---|---|---|")
    for n_envs in (1, 64):
        task = AssemblyTask(n_envs=n_envs)
        task.reset(seed=0)
        snap = snapshot_from_task(task)
        t_snap = median_ms(lambda task=task: snapshot_from_task(task), repeats)
        t_robot = median_ms(lambda snap=snap: (robot.policy(snap), robot.reward(snap)), repeats)
        t_batch = median_ms(lambda snap=snap: (batched.policy(snap), batched.reward(snap)), repeats)
        print(f"| {n_envs} | {t_snap:.2f} | {t_robot:.2f} | {t_batch:.2f} | {t_robot / t_batch:.1f}x |")


if __name__ == "__main__":
    main()
