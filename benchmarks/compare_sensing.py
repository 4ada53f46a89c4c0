"""This tree's compiled dense sensing against another tree's, in one process (run on demand).

Whole ``task.step`` medians on a shared machine vary by more than a kernel change saves, so this loads the
other tree's ``lamarl/tasks/sensing_kernel.py`` beside this one's, checks that both give the same tensors (the
listed cells' positions included), and alternates calls on the same state, each first in every other round: the
noise then hits both alike. Run it with this tree as the other one too, to see the spread that noise alone gives.

Usage::

    git worktree add /tmp/before HEAD~1       # or any checkout of the commit to compare with
    python benchmarks/compare_sensing.py /tmp/before [--envs 1024] [--rounds 25]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

import lamarl.tasks.sensing_kernel as this_tree
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask
from lamarl.tasks.sensing import SensingRule, random_keys


def load_other(tree: Path):
    path = tree / "src" / "lamarl" / "tasks" / "sensing_kernel.py"
    if not path.is_file():
        raise SystemExit(f"compare_sensing: no {path}")
    spec = importlib.util.spec_from_file_location("other_sensing_kernel", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # numba's on-disk cache finds the module again by this name
    spec.loader.exec_module(module)
    return module


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("other", type=Path, help="the other tree's root (it holds src/lamarl)")
    parser.add_argument("--envs", type=int, default=1024)
    parser.add_argument("--robots", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=25)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    other = load_other(args.other)
    E, N = args.envs, args.robots
    print(f"sense_kernel, {E} envs of {N} robots after 10 random steps, {args.rounds} alternations, 1 thread")
    print("| layout | other ms (least) | this ms (least) | this / other |\n|---|---:|---:|---:|")
    for layout in ("official", "paper"):
        task = AssemblyTask(AssemblyConfig(n_robots=N, max_steps=None, obs_layout=layout), n_envs=E)
        task.reset(seed=0)
        g = torch.Generator().manual_seed(0)
        with torch.no_grad():
            for _ in range(10):
                task.step(torch.rand(E, N, 2, generator=g) * 2 - 1)
        cfg = task.config
        rule = SensingRule(r_avoid=cfg.r_avoid, r_sense=cfg.r_sense, layout=cfg.obs_layout, n_hc=cfg.n_hc)
        keys = random_keys(task.generator, E, task.cells.shape[1], task.device) if layout == "paper" else None
        call = (task.pos, task.cells, task.cell_valid, task.l_cell, rule, keys)
        mine, theirs = this_tree.sense_kernel(*call), other.sense_kernel(*call)
        outputs = lambda c: {**c.tensors(), "obs_xy": c.obs_xy, "free_xy": c.free_xy}
        mine, theirs = outputs(mine), outputs(theirs)
        differ = [k for k in mine if not torch.equal(mine[k], theirs[k])]
        if differ:
            raise SystemExit(f"compare_sensing: the trees differ on {layout}: {', '.join(differ)}")
        times = {"other": [], "this": []}
        pair = [("other", other), ("this", this_tree)]
        for r in range(args.rounds):
            for name, module in pair if r % 2 == 0 else pair[::-1]:  # neither always runs first
                t0 = time.perf_counter()
                module.sense_kernel(*call)
                times[name].append(time.perf_counter() - t0)
        med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
        least = {k: min(v) * 1e3 for k, v in times.items()}
        print(
            f"| {layout} | {med['other']:.2f} ({least['other']:.2f}) | {med['this']:.2f} ({least['this']:.2f}) "
            f"| {med['this'] / med['other']:.2f}x |"
        )


if __name__ == "__main__":
    main()
