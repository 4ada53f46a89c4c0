"""The CUDA benchmark of ``gpu_check.sh``: simulator and training speed on the GPU, printed as one table
against the goals, each beside a CPU baseline measured in the same run (1 torch thread).

Run it through ``bash benchmarks/gpu_check.sh`` (which runs the CUDA tests first); alone:
``python benchmarks/gpu_check.py [--json out.json]``. Without CUDA it exits 1 with one line.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import bench_sim  # noqa: E402  (the benchmarks folder is not a package)
import bench_train  # noqa: E402

GOAL_ROBOT_STEPS = 50e6  # task.step at N = 30, n_envs >= 16k
GOAL_EPISODE_S = 0.05  # one training episode-equivalent (200 steps + 20 updates of 512)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument("--max-gb", type=float, default=40.0, help="skip batch sizes estimated above this")
    ap.add_argument("--device", default="cuda", help=argparse.SUPPRESS)  # cpu + --smoke: the suite's own check
    ap.add_argument("--smoke", action="store_true", help="tiny sizes, to check the script itself (seconds)")
    args = ap.parse_args(argv)
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(
            f"gpu_check: torch {torch.__version__} sees no CUDA device; run this on a machine with a GPU",
            file=sys.stderr,
        )
        return 1
    torch.set_num_threads(1)
    cuda, cpu = torch.device(args.device), torch.device("cpu")
    card = torch.cuda.get_device_name(cuda) if cuda.type == "cuda" else "no GPU (smoke run)"
    print(f"# lamarl GPU check: {card}, torch {torch.__version__}, CUDA {torch.version.cuda}, {platform.machine()}\n")
    kw = dict(repeats=1, target_s=0.01, max_steps=2) if args.smoke else dict(repeats=3, target_s=0.3, max_steps=500)
    batches, big_n, train_envs = ((64, 128), 100, (2,)) if args.smoke else ((1024, 16384, 65536), 1000, (8, 64))
    short = dict(episode_length=20, updates_per_episode=2, batch_size=64) if args.smoke else {}
    dev = "CUDA" if cuda.type == "cuda" else cuda.type.upper()
    gen = {"cpu": torch.Generator().manual_seed(0), "cuda": torch.Generator(device=cuda).manual_seed(0)}
    rows, numbers = [], {"card": card, "torch": torch.__version__}

    def row(what: str, value: str, goal: str = "", met: bool | None = None) -> None:
        rows.append((what, value, goal, "" if met is None else ("yes" if met else "no")))
        print(f"{what}: {value}", flush=True)

    E0 = batches[0]
    cpu_s = bench_sim.bench_task(E0, 30, cpu, gen["cpu"], **kw)
    numbers["cpu_task_robot_steps_per_s"] = E0 * 30 / cpu_s
    row(f"task.step, N = 30, {E0} envs, CPU 1 thread (baseline)", f"{E0 * 30 / cpu_s / 1e6:.2f} M robot-steps/s")
    for E in batches:
        if bench_sim.task_bytes(E, 30) / 1e9 > args.max_gb:
            row(f"task.step, N = 30, {E} envs, {dev}", f"skipped (~{bench_sim.task_bytes(E, 30) / 1e9:.0f} GB)")
            continue
        phys = bench_sim.bench_physics(E, 30, cuda, gen["cuda"], **kw)
        task = bench_sim.bench_task(E, 30, cuda, gen["cuda"], **kw)
        rate = E * 30 / task
        numbers[f"cuda_task_robot_steps_per_s_{E}"] = rate
        numbers[f"cuda_physics_robot_steps_per_s_{E}"] = E * 30 / phys
        row(f"physics alone, N = 30, {E} envs, {dev}", f"{E * 30 / phys / 1e6:.1f} M robot-steps/s")
        big = E >= 16384
        row(
            f"task.step, N = 30, {E} envs, {dev}",
            f"{rate / 1e6:.2f} M robot-steps/s ({rate / numbers['cpu_task_robot_steps_per_s']:.0f}x the CPU baseline)",
            ">= 50 M" if big else "",
            rate >= GOAL_ROBOT_STEPS if big else None,
        )
        if cuda.type == "cuda":
            torch.cuda.empty_cache()
    ms = bench_sim.bench_meanshift(1, big_n, cuda, settle=2 if args.smoke else 100, **kw)
    numbers[f"cuda_meanshift_{big_n}_steps_per_s"] = 1 / ms
    row(f"Mean-shift closed loop, N = {big_n}, one env, {dev}", f"{1 / ms:.1f} steps/s", ">= 100", 1 / ms >= 100)

    base = bench_train.one_iteration(train_envs[0], "official", 1 if args.smoke else 2, **short)
    numbers["cpu_episode_s"] = base["seconds_per_episode"]
    row(f"training, {train_envs[0]} envs, CPU 1 thread (baseline)", f"{base['seconds_per_episode']:.3f} s / episode")
    for envs, precision in [(e, "fp32") for e in train_envs] + [(train_envs[-1], "bf16")]:
        r = bench_train.one_iteration(
            envs, "official", 1 if args.smoke else 3, precision=precision, device=args.device, **short
        )
        s = r["seconds_per_episode"]
        numbers[f"cuda_episode_s_{envs}_{precision}"] = s
        row(
            f"training, {envs} envs, {precision}, {dev}",
            f"{s:.3f} s / episode ({base['seconds_per_episode'] / s:.1f}x the CPU baseline; updates {r['updates']:.3f} s)",
            "<= 0.05",
            s <= GOAL_EPISODE_S,
        )
    eff = bench_train.update_efficiency(device=args.device, repeats=1 if args.smoke else 5)
    numbers["cuda_update"] = eff
    row(
        f"one update (batch 512), {dev}",
        f"{eff['update_ms']:.2f} ms, {eff['update_gflops']:.0f} GFLOP/s; a [512, 180] @ [180, 180] matmul "
        f"{eff['matmul_gflops']:.0f} GFLOP/s",
    )

    print("\n| check | value | goal | met |\n|---|---|---|---|")
    for r in rows:
        print("| " + " | ".join(r) + " |")
    if args.json:
        args.json.write_text(json.dumps({"rows": rows, "numbers": numbers}, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
