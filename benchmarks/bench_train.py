"""Training wall time per episode (200 steps + 20 updates of 512) and the split between parts.

Run on demand (not a test):  python benchmarks/bench_train.py [--quick] [--threads 1]
Baseline measured in the same run: one environment at a time (the authors' loop structure); the
vectorised configurations print their speed-up over it. The authors' own code takes 0.75-0.82 s per
episode on the 2-core reference machine (measured once with their training loop, 1 torch thread; their
code is not part of this repository, so that number is not re-measured here).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from lamarl.learn.train import TrainConfig, Trainer


def one_iteration(envs: int, preset: str, repeats: int, precision: str = "fp32") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(preset=preset, episodes=10_000, envs=envs, seed=0, precision=precision)
        trainer = Trainer(cfg, Path(tmp))
        trainer.rollout()  # fill the buffer past one batch, warm up
        per_episode, parts = [], []
        for _ in range(repeats):
            before = dict(trainer.timing)
            t0 = time.perf_counter()
            trainer.rollout()
            trainer.train_steps()
            per_episode.append((time.perf_counter() - t0) / envs)
            parts.append(
                {k: (trainer.timing[k] - before[k]) / envs for k in ("simulation", "functions", "policy", "updates")}
            )
    split = {k: statistics.median(p[k] for p in parts) for k in parts[0]}
    return {"envs": envs, "precision": precision, "seconds_per_episode": statistics.median(per_episode), **split}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="fewer repeats and configurations")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--preset", default="official")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    repeats = 2 if args.quick else 5
    configs = (1, 8) if args.quick else (1, 8, 32)
    rows = [one_iteration(e, args.preset, repeats) for e in configs]
    rows.append(one_iteration(configs[-1], args.preset, repeats, precision="bf16"))
    base = rows[0]["seconds_per_episode"]
    print(f"torch threads: {args.threads}, preset: {args.preset}, medians of {repeats} iterations\n")
    print(
        "| envs | updates | s / episode | x vs 1 env | simulation | functions | policy | updates | 3000 episodes (min) |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['envs']} | {r['precision']} | {r['seconds_per_episode']:.3f} | {base / r['seconds_per_episode']:.2f} | "
            f"{r['simulation']:.3f} | {r['functions']:.3f} | {r['policy']:.3f} | {r['updates']:.3f} | "
            f"{3000 * r['seconds_per_episode'] / 60:.1f} |"
        )


if __name__ == "__main__":
    main()
