"""Simulator throughput benchmark (run on demand; not part of the test suite).

Measures robot-steps per second (n_envs * n_robots * steps / wall time) for

* (a) physics only: :func:`lamarl.sim.physics.integrate` (contacts, walls, semi-implicit Euler);
* (b) the full task step: :meth:`lamarl.tasks.assembly.AssemblyTask.step` (physics, perception,
  observation building; 26 letters, paper layout, 190-dim observations);
* (c) Mean-shift in closed loop at N = 30: controller + task step;
* (d) grid against dense cell sensing (:mod:`lamarl.tasks.sensing`), ``task.step`` in the same run, and
  the scaling of Mean-shift's closed loop with N in one env: cost per robot-step from N = 30 to 1000,
  against dense cell sensing and against the robot-robot pair matrix (:mod:`lamarl.sim.neighbours`).

Actions are uniform random in [-1, 1]^2, drawn inside the timed loop (cheap next to the step). Each
number is the median over several repeats after five warm-up steps; one torch thread. Combinations whose
estimated peak memory exceeds ``--max-gb`` (default 4) are skipped and marked in the table. Every swarm
runs on shapes of the default density (area ~ N r_avoid^2, cells of 0.056 m): a larger swarm has
proportionally more cells, which is what a 1000-robot assembly costs.

Usage::

    python benchmarks/bench_sim.py            # full run (minutes)
    python benchmarks/bench_sim.py --quick    # short run (~1-2 min on 2 cores)
"""

from __future__ import annotations

import argparse
import math
import platform
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from lamarl.controllers import MeanShiftController
from lamarl.sim.physics import PhysicsConfig, integrate
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

N_ROBOTS = (30, 100, 1000)
N_ENVS = (1, 64, 1024)
C_MAX = 500  # most cells of any built-in letter at 30 robots (plus: 500); it grows like N at the default density


def physics_bytes(E: int, N: int) -> float:
    # contact_forces: diff [E,N,N,2], dist, overlap, scale [E,N,N], scale*diff [E,N,N,2] (float32)
    return 4.0 * E * N * N * 7


def task_bytes(E: int, N: int, M: int = 80) -> float:
    pair = 4.0 * E * N * N * 4  # cdist, masked copy, topk / bool masks
    cells = 4.0 * E * N * (C_MAX * N / 30) * 6  # cell distances, masked copy, bool masks, random keys / scores
    obs = 4.0 * E * N * (M * 4 + 200)  # gathered cell positions, observation pieces
    return physics_bytes(E, N) + pair + cells + obs


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_steps(
    step: Callable[[], None], device: torch.device, repeats: int, target_s: float, max_steps: int, warm_steps: int = 5
):
    """Median seconds per step: ``warm_steps`` warm-up steps, then ``repeats`` runs of k steps (k sized to
    ~target_s). The first steps of a large batch are up to 2x slower while the allocator settles (fresh
    memory pays page faults): one warm-up step measured them, not the steady state."""
    for _ in range(max(1, warm_steps)):
        _sync(device)
        t0 = time.perf_counter()
        step()
        _sync(device)
        warm = time.perf_counter() - t0
    k = int(max(1, min(max_steps, round(target_s / max(warm, 1e-7)))))
    per_step = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        for _ in range(k):
            step()
        _sync(device)
        per_step.append((time.perf_counter() - t0) / k)
    return statistics.median(per_step), k


def bench_physics(E: int, N: int, device: torch.device, gen: torch.Generator, **kw) -> float:
    cfg = PhysicsConfig()
    inner = cfg.arena_half - cfg.body_radius
    state = {
        "pos": (torch.rand(E, N, 2, generator=gen, device=device) * 2 - 1) * inner,
        "vel": torch.rand(E, N, 2, generator=gen, device=device) - 0.5,
    }

    def step():
        action = torch.rand(E, N, 2, generator=gen, device=device) * 2 - 1
        state["pos"], state["vel"] = integrate(state["pos"], state["vel"], action, cfg)

    with torch.no_grad():
        return time_steps(step, device, **kw)[0]


def make_task(
    E: int, N: int, device: torch.device, sensing: str = "auto", layout: str = "paper", pairs: str = "auto"
) -> AssemblyTask:
    cfg = AssemblyConfig(n_robots=N, max_steps=None, obs_layout=layout)
    task = AssemblyTask(cfg, n_envs=E, device=device, sensing=sensing, pairs=pairs)
    task.reset(seed=0)
    return task


def bench_task(E: int, N: int, device: torch.device, gen: torch.Generator, sensing="auto", layout="paper", **kw):
    task = make_task(E, N, device, sensing, layout)

    def step():
        action = torch.rand(E, N, 2, generator=gen, device=device) * 2 - 1
        task.step(action)

    with torch.no_grad():
        return time_steps(step, device, **kw)[0]


def bench_meanshift(
    E: int, N: int, device: torch.device, sensing: str = "auto", settle: int = 0, pairs: str = "auto", **kw
) -> float:
    """Seconds per closed-loop step; ``settle`` steps first (with grid sensing, the same states whatever
    ``sensing`` and ``pairs``), so that the swarm has entered the shape."""
    task = make_task(E, N, device, sensing, pairs=pairs)
    ctrl = MeanShiftController()

    def step():
        task.step(ctrl(task))

    with torch.no_grad():
        if settle:
            lead = make_task(E, N, device, "grid")
            for _ in range(settle):
                lead.step(ctrl(lead))
            task.pos, task.vel = lead.pos.clone(), lead.vel.clone()
            task.perception = task.perceive()
        return time_steps(step, device, **kw)[0]


def bench_policy(N: int, device: torch.device, settle: int = 30, **kw) -> float:
    """Seconds per closed-loop step of the shipped policy on letter R, N robots at the default density."""
    import lamarl

    policy = lamarl.load_policy("shipped")
    cfg = policy.task_config.with_swarm(n_robots=N, shapes=("R",)).model_copy(update={"max_steps": None})
    task = AssemblyTask(cfg, n_envs=1, device=device)
    task.reset(seed=0)

    def step():
        task.step(policy(task))

    with torch.no_grad():
        for _ in range(settle):
            step()
        return time_steps(step, device, **kw)[0]


def fmt_rate(seconds: float, E: int, N: int) -> str:
    return f"{E * N / seconds:,.0f}"


def per_robot_reference_step(pos, vel, act, cells, rng, r_avoid=0.1, r_sense=0.4, n_hn=6, n_hc=80, l_cell=0.06):
    """Baseline: one env stepped the way the authors' environment is written, robot by robot (numpy).

    Same physics and the same observation content as the task (contacts, walls, clip, neighbours,
    target cell, unoccupied cells with a random subset), with a Python loop over robots.
    """
    n = len(pos)
    force = act.copy()
    for i in range(n):
        for j in range(n):
            if i != j:
                d = pos[i] - pos[j]
                dist = np.hypot(*d)
                if 0 < dist < 0.07:
                    force[i] += 30.0 * (0.07 - dist) * d / dist
    for axis in range(2):
        low, high = 0.035 - (pos[:, axis] + 2.4), 0.035 - (2.4 - pos[:, axis])
        force[:, axis] += (
            100.0 * (np.maximum(low, 0) - np.maximum(high, 0)) - 5.0 * ((low > 0) | (high > 0)) * vel[:, axis]
        )
    vel = np.clip(vel + force * 0.1, -0.8, 0.8)
    pos = pos + vel * 0.1
    occupied = np.zeros(len(cells), dtype=bool)
    for i in range(n):
        occupied |= np.hypot(*(cells - pos[i]).T) < r_avoid
    obs = np.zeros((n, 6 + 4 * n_hn + 2 * n_hc))
    for i in range(n):
        rel = pos - pos[i]
        dist = np.hypot(*rel.T)
        dist[i] = np.inf
        nbrs = [j for j in np.argsort(dist)[:n_hn] if dist[j] < r_sense]
        obs[i, :2], obs[i, 2:4] = pos[i], vel[i]
        for k, j in enumerate(nbrs):
            obs[i, 4 + 4 * k : 8 + 4 * k] = [*rel[j], *(vel[j] - vel[i])]
        d_cell = np.hypot(*(cells - pos[i]).T)
        near = int(np.argmin(d_cell))
        base = 4 + 4 * n_hn
        if d_cell[near] >= np.sqrt(2) / 2 * l_cell:
            obs[i, base : base + 2] = cells[near] - pos[i]
        free = np.flatnonzero((d_cell < r_sense) & ~occupied)
        if len(free) > n_hc:
            free = rng.choice(free, n_hc, replace=False)
        obs[i, base + 2 : base + 2 + 2 * len(free)] = (cells[free] - pos[i]).ravel()
    return pos, vel, obs


def bench_reference(repeats: int, steps: int = 50) -> float:
    """Seconds per step of the per-robot baseline (N = 30, one env, letter R)."""
    task = AssemblyTask(AssemblyConfig(shapes="R"), n_envs=1)
    task.reset(seed=0)
    rng = np.random.default_rng(0)
    pos, vel = task.pos[0].double().numpy(), task.vel[0].double().numpy()
    cells = task.cells[0][task.cell_valid[0]].double().numpy()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            pos, vel, _ = per_robot_reference_step(pos, vel, rng.uniform(-1, 1, (30, 2)), cells, rng)
        times.append((time.perf_counter() - t0) / steps)
    return statistics.median(times)


def simulator_table(args, device: torch.device, gen: torch.Generator, kw: dict, results: dict) -> None:
    """(a) and (b): physics alone and the task step, over N and n_envs."""
    print("| N | n_envs | physics only (robot-steps/s) | task.step with obs (robot-steps/s) | task.step ms/step |")
    print("|---:|---:|---:|---:|---:|")
    for N in N_ROBOTS:
        for E in N_ENVS:
            cells = []
            pb, tb = physics_bytes(E, N) / 1e9, task_bytes(E, N) / 1e9
            if pb > args.max_gb:
                cells.append(f"skipped (~{pb:.0f} GB)")
            else:
                s = bench_physics(E, N, device, gen, **kw)
                results[("physics", N, E)] = s
                cells.append(fmt_rate(s, E, N))
            if tb > args.max_gb:
                cells += [f"skipped (~{tb:.0f} GB)", "-"]
            else:
                s = bench_task(E, N, device, gen, **kw)
                results[("task", N, E)] = s
                cells += [fmt_rate(s, E, N), f"{s * 1e3:.2f}"]
            print(f"| {N} | {E} | " + " | ".join(cells) + " |", flush=True)
    one, wide = results.get(("task", 30, 1)), [(E, s) for (k, N, E), s in results.items() if (k, N) == ("task", 30)]
    wide = [(E, s) for E, s in wide if E >= 1024]
    if one is not None and wide:
        E, s = min(wide, key=lambda es: es[1] / es[0])
        print(
            f"\nGoals (issue 12), task.step with observations at N = 30: one env {one * 1e3:.2f} ms/step "
            f"(goal <= 0.5); {E * 30 / s / 1e3:,.0f} k robot-steps/s at {E} envs (goal >= 1,000 k)."
        )


def controller_table(device: torch.device, kw: dict, results: dict) -> None:
    """(c): Mean-shift in closed loop at N = 30."""
    print("\n| controller | N | n_envs | closed loop (robot-steps/s) | ms/step |")
    print("|---|---:|---:|---:|---:|")
    for E in (1, 64):
        s = bench_meanshift(E, 30, device, **kw)
        results[("meanshift", 30, E)] = s
        print(f"| Mean-shift + task.step | 30 | {E} | {fmt_rate(s, E, 30)} | {s * 1e3:.2f} |", flush=True)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short run: 3 repeats of ~0.15 s each")
    ap.add_argument("--repeats", type=int, default=None, help="repeats per number (median reported)")
    ap.add_argument("--device", default="cpu", help="torch device (default cpu)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--max-gb", type=float, default=4.0, help="skip combinations estimated above this")
    ap.add_argument(
        "--sections",
        default="simulator,sensing,scaling,reference",
        help="comma-separated: simulator (physics, task.step), sensing (grid vs dense), scaling (Mean-shift "
        "N = 30..1000), reference (Mean-shift at N = 30 and the robot-by-robot baseline)",
    )
    args = ap.parse_args(argv)
    sections = set(args.sections.split(","))

    torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    repeats = args.repeats or (3 if args.quick else 7)
    kw = dict(repeats=repeats, target_s=0.15 if args.quick else 1.0, max_steps=200 if args.quick else 2000)
    gen = torch.Generator(device=device).manual_seed(0)

    print(f"# lamarl simulator benchmark{' (--quick)' if args.quick else ''}\n")
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), device {device}, "
        f"{platform.processor() or platform.machine()}, python {platform.python_version()}; "
        f"median of {repeats} repeats; robot-steps/s = n_envs * N * steps / s\n"
    )

    results = {}
    if "simulator" in sections:
        simulator_table(args, device, gen, kw, results)
    if "reference" in sections:
        controller_table(device, kw, results)
    if "sensing" in sections:
        print(
            "\n| sensing (task.step, random actions) | layout | N | n_envs | dense ms/step | grid ms/step "
            "| grid speed-up | kernel ms/step | kernel speed-up | grid-kernel ms/step | grid-kernel speed-up |"
        )
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for layout in ("official", "paper"):
            for N, E in ((30, 1), (30, 1024), (300, 1), (1000, 1)):
                if task_bytes(E, N) / 1e9 > args.max_gb:
                    continue
                dense = bench_task(E, N, device, gen, sensing="dense", layout=layout, **kw)
                grid = bench_task(E, N, device, gen, sensing="grid", layout=layout, **kw)
                # the compiled kernels run on the CPU only
                kernel, grid_kernel = (
                    bench_task(E, N, device, gen, sensing=s, layout=layout, **kw) if device.type == "cpu" else math.nan
                    for s in ("kernel", "grid-kernel")
                )
                print(
                    f"| | {layout} | {N} | {E} | {dense * 1e3:.2f} | {grid * 1e3:.2f} | {dense / grid:.2f}x "
                    f"| {kernel * 1e3:.2f} | {dense / kernel:.2f}x | {grid_kernel * 1e3:.2f} | {dense / grid_kernel:.2f}x |",
                    flush=True,
                )

    if "scaling" in sections:
        print(
            "\n| Mean-shift closed loop, one env, after 100 steps | N | steps/s | us per robot-step | vs N = 30 "
            "| dense sensing, us per robot-step | speed-up over dense | torch grid sensing, us per robot-step "
            "| speed-up over torch grid | pair matrix, us per robot-step | speed-up over the pair matrix |"
        )
        print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        base = None
        for N in (30, 100, 300, 1000):
            s = bench_meanshift(1, N, device, settle=100, **kw)
            d = bench_meanshift(1, N, device, sensing="dense", settle=100, **kw)
            g = bench_meanshift(1, N, device, sensing="grid", settle=100, **kw)
            m = bench_meanshift(1, N, device, settle=100, pairs="dense", **kw)
            base = base or s / 30
            print(
                f"| | {N} | {1 / s:,.1f} | {s / N * 1e6:.1f} | {s / N / base:.2f}x | {d / N * 1e6:.1f} | {d / s:.2f}x "
                f"| {g / N * 1e6:.1f} | {g / s:.2f}x | {m / N * 1e6:.1f} | {m / s:.2f}x |",
                flush=True,
            )
        goal = 100.0  # steps/s at N = 1000 in one env (issue 12)
        p = bench_policy(1000, device, **kw)
        print(
            f"\nOne env, N = 1000, closed loop with task.step: Mean-shift {1 / s:,.1f} steps/s "
            f"({s * goal:.2f}x the goal's {1e3 / goal:.0f} ms), the shipped policy {1 / p:,.1f} steps/s "
            f"({p * goal:.2f}x the goal's time; < 1 meets it)."
        )
    if "reference" not in sections:
        return

    ref = bench_reference(repeats, steps=20 if args.quick else 100)
    print(
        "\nBaseline measured in this run: the same step written robot by robot in numpy (the authors' "
        f"structure), N = 30, 1 env: {fmt_rate(ref, 1, 30)} robot-steps/s ({ref * 1e3:.2f} ms/step)."
    )
    print("| N = 30 | n_envs | task.step speed-up over the per-robot baseline |")
    print("|---|---:|---:|")
    for E in N_ENVS:
        if ("task", 30, E) in results:
            ratio = (E / results[("task", 30, E)]) / (1 / ref)
            print(f"| task.step with obs | {E} | {ratio:.1f}x |")

    if not {("physics", 30, 1), ("task", 30, 1), ("meanshift", 30, 1)} <= results.keys():
        return
    print(
        "\nms/step at n_envs=1, N=30: "
        f"physics {results[('physics', 30, 1)] * 1e3:.3f} ms, "
        f"task.step {results[('task', 30, 1)] * 1e3:.3f} ms, "
        f"Mean-shift + task.step {results[('meanshift', 30, 1)] * 1e3:.3f} ms "
        f"(a 200-step episode: {results[('task', 30, 1)] * 200:.2f} s of task.step)"
    )


if __name__ == "__main__":
    main()
