"""Training wall time per episode (200 steps + 20 updates of 512) and the split between parts.

Run on demand (not a test):  python benchmarks/bench_train.py [--quick] [--threads 1]
Baseline measured in the same run: one environment at a time (the authors' loop structure); the
vectorised configurations print their speed-up over it. The authors' own code takes 0.75-0.82 s per
episode on the 2-core reference machine (measured once with their training loop, 1 torch thread; their
code is not part of this repository, so that number is not re-measured here). The overlapped row
(``overlap_updates``) runs each rollout beside the previous one's updates: its parts overlap in time, so they
add up to more than its seconds per episode.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch

from lamarl.device import has_native_bf16
from lamarl.learn.train import TrainConfig, Trainer


def one_iteration(
    envs: int, preset: str, repeats: int, precision: str = "fp32", device: str = "cpu", **overrides
) -> dict:
    """Median seconds per episode-equivalent of one rollout of ``envs`` episodes plus its updates
    (``overrides``: other TrainConfig fields)."""
    sync = (lambda: torch.cuda.synchronize(device)) if device.startswith("cuda") else (lambda: None)
    with tempfile.TemporaryDirectory() as tmp:
        cfg = TrainConfig(
            preset=preset, episodes=10_000, envs=envs, seed=0, precision=precision, device=device, **overrides
        )
        trainer = Trainer(cfg, Path(tmp))
        for _ in range(2 if overrides.get("overlap_updates") else 1):  # fill the buffer, warm the updates up
            trainer.iterate()
        per_episode, parts = [], []
        for _ in range(repeats):
            before = dict(trainer.timing)
            sync()
            t0 = time.perf_counter()
            trainer.iterate()  # with overlap_updates: this rollout beside the previous one's updates
            sync()
            per_episode.append((time.perf_counter() - t0) / envs)
            parts.append(
                {k: (trainer.timing[k] - before[k]) / envs for k in ("simulation", "functions", "policy", "updates")}
            )
    split = {k: statistics.median(p[k] for p in parts) for k in parts[0]}
    return {
        "envs": envs,
        "device": device,
        "precision": precision + (", overlapped" if overrides.get("overlap_updates") else ""),
        "seconds_per_episode": statistics.median(per_episode),
        **split,
    }


def update_efficiency(batch_size: int = 512, device: str = "cpu", repeats: int = 5) -> dict:
    """Achieved GFLOP/s of one MADDPG update (FLOPs counted by torch's FlopCounterMode) beside a plain matmul
    ``[batch, hidden] @ [hidden, hidden]`` timed in the same run: how far the update is from the machine's limit."""
    from torch.utils.flop_counter import FlopCounterMode

    from lamarl.learn.buffer import Batch
    from lamarl.learn.maddpg import MADDPG

    sync = (lambda: torch.cuda.synchronize(device)) if device.startswith("cuda") else (lambda: None)
    cfg = TrainConfig()
    obs_dim = cfg.task.obs_dim
    learner = MADDPG(obs_dim, 2, hidden=cfg.hidden, layers=cfg.layers, alpha=cfg.alpha, device=device)
    gen = torch.Generator(device=device).manual_seed(0)

    def rand(*shape):
        return torch.rand(*shape, generator=gen, device=device)

    batch = Batch(
        obs=rand(batch_size, obs_dim),
        act=rand(batch_size, 2) * 2 - 1,
        reward=(rand(batch_size) < 0.1).float(),
        next_obs=rand(batch_size, obs_dim),
        done=torch.zeros(batch_size, device=device),
        prior=rand(batch_size, 2) * 2 - 1,
    )
    with FlopCounterMode(display=False) as counter:
        learner.update(batch)
    flops = counter.get_total_flops()

    def timed(fn, k: int) -> float:
        fn()
        times = []
        for _ in range(repeats):
            sync()
            t0 = time.perf_counter()
            for _ in range(k):
                fn()
            sync()
            times.append((time.perf_counter() - t0) / k)
        return statistics.median(times)

    update_s = timed(lambda: learner.update(batch), 20)
    a, b = rand(batch_size, cfg.hidden), rand(cfg.hidden, cfg.hidden)
    matmul_s = timed(lambda: a @ b, 200)
    matmul_flops = 2 * batch_size * cfg.hidden * cfg.hidden
    return {
        "update_ms": update_s * 1e3,
        "update_gflops": flops / update_s / 1e9,
        "matmul_gflops": matmul_flops / matmul_s / 1e9,
        "update_mflop": flops / 1e6,
    }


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
    rows.append(one_iteration(8, args.preset, repeats, overlap_updates=True))
    eff = update_efficiency(repeats=repeats)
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
    print(
        f"\none update (batch 512): {eff['update_mflop']:.0f} MFLOP in {eff['update_ms']:.2f} ms = "
        f"{eff['update_gflops']:.1f} GFLOP/s; a plain [512, 180] @ [180, 180] matmul in the same run: "
        f"{eff['matmul_gflops']:.1f} GFLOP/s (the update reaches {eff['update_gflops'] / eff['matmul_gflops']:.0%} of it)"
    )
    if not has_native_bf16("cpu"):
        print("bf16: this CPU has no native bf16 matmuls (AVX512-BF16 / AMX), so torch emulates them")


if __name__ == "__main__":
    main()
