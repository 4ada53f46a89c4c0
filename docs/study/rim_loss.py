"""Where coverage is lost once the swarm has assembled (round 14 of docs/study_collisions.md).

A cell counts as covered (M1) when a robot is within r_avoid of it. Over the last 100 steps of the
per-shape protocol this script splits each controller's M1 into

* ``m1_full_disks``: the M1 the robots would reach if every robot's r_avoid disk held the cells that the
  shape's lattice, extended past the shape, puts in it (what the robots' places on the lattice allow);
* ``lost_at_rim``: the cells that disks reaching past the shape's rim miss (``m1_full_disks - lost_at_rim
  - lost_to_overlap = m1``);
* ``lost_to_overlap``: cells counted twice because two disks overlap (robots closer than 2 r_avoid);
* ``robots_at_rim``: the share of robots whose disk misses at least one cell that way;
* ``nearest_neighbour_m``: the mean distance from a robot to its nearest other robot (the swarm's spacing).

    python docs/study/rim_loss.py meanshift,shipped,shipped-authors OUT.json [SHAPES]
    python docs/study/rim_loss.py meanshift,shipped OUT.png R      # the last step, rim robots marked
    python docs/study/rim_loss.py meanshift,shipped OUT.json --reward paper   # where the reward is 1

``--reward BUNDLE`` scores the same rollouts with a bundle's generated reward, its functions given
``--function-r-avoid`` (default 0.13 m, the tuned preset's margin), and reports, over the last 100 steps,
how often the reward is 1 for a robot whose disk the rim cuts and for one whose disk it does not.
``--area A`` runs every rollout on shapes of A m^2 (default: the evaluation's 1.6).

SHAPES defaults to the 26 letters and "plus"; the rollouts are ``lamarl eval --protocol per-shape
--steps 300 --seed 0``'s.
"""

import argparse
import json
import math
import sys

import torch

from lamarl.evaluate import evaluate_shapes
from lamarl.functions.bundle import load_bundle
from lamarl.methods import resolve
from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

LETTERS = [chr(c) for c in range(ord("A"), ord("Z") + 1)] + ["plus"]
KEYS = ("m1", "m1_full_disks", "lost_at_rim", "lost_to_overlap", "robots_at_rim", "nearest_neighbour_m")


def _full_counts(pos: torch.Tensor, cells: torch.Tensor, l_cell: float, r: float) -> torch.Tensor:
    """``[N]`` the lattice points within ``r`` of each robot, the lattice extended past the shape."""
    k = math.ceil(r / l_cell) + 1
    grid = torch.arange(-k, k + 1, dtype=torch.float64)
    offsets = torch.cartesian_prod(grid, grid) * l_cell  # [(2k+1)^2, 2]
    origin = cells[0]
    nearest_point = origin + torch.round((pos - origin) / l_cell) * l_cell  # [N, 2]
    points = nearest_point.unsqueeze(1) + offsets.unsqueeze(0)  # the extended lattice round each robot
    return ((points - pos.unsqueeze(1)).norm(dim=-1) < r).sum(1).double()


def split_coverage(pos: torch.Tensor, cells: torch.Tensor, l_cell: float, r: float) -> dict[str, float]:
    """The split above for one swarm ``pos`` [N, 2] on the shape's cells [C, 2] (unrotated lattice)."""
    pos, cells = pos.double(), cells.double()
    inside = torch.cdist(pos, cells) < r
    held = inside.sum(1).double()
    full = _full_counts(pos, cells, l_cell, r)
    n = cells.shape[0]
    union = inside.any(0).double().sum()
    return {
        "m1": float(union / n),
        "m1_full_disks": float(full.sum() / n),
        "lost_at_rim": float((full - held).sum() / n),
        "lost_to_overlap": float((held.sum() - union) / n),
        "robots_at_rim": float((full > held).double().mean()),
        "nearest_neighbour_m": float(torch.cdist(pos, pos).fill_diagonal_(math.inf).min(1).values.mean()),
    }


def _config(cfg: AssemblyConfig | None, area: float | None) -> AssemblyConfig:
    cfg = cfg or AssemblyConfig()
    return cfg if area is None else cfg.model_copy(update={"area": area})


def _rollout(name: str, shape: str, area: float | None = None):
    """The per-shape rollout of ``name`` on ``shape`` and the cells it was scored on."""
    make_controller, cfg = resolve(name)
    cfg = _config(cfg, area)
    _, runs = evaluate_shapes(make_controller, [shape], cfg, steps=300, seed=0, record=True)
    task = AssemblyTask(cfg.model_copy(update={"shapes": (shape,), "max_steps": None}), n_envs=1)
    task.reset(seed=0)
    task.set_target(0, 0.0, (0.0, 0.0))  # the evaluation's pose: the cells the rollout was scored on
    s = task.state
    return next(iter(runs.values())), s.cells[0][s.cell_valid[0]], float(s.l_cell[0]), cfg.r_avoid


def figure(names: list[str], out: str, shape: str, area: float | None = None) -> None:
    """Each controller's swarm at the last step on ``shape``: r_avoid disks, red where the rim cuts them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 4.4), squeeze=False)
    for ax, name in zip(axes[0], names):
        run, cells, l_cell, r = _rollout(name, shape, area)
        pos = run.positions[-1][0]
        split = split_coverage(pos, cells, l_cell, r)
        full = _full_counts(pos.double(), cells.double(), l_cell, r)
        held = (torch.cdist(pos.double(), cells.double()) < r).sum(1)
        ax.scatter(cells[:, 0], cells[:, 1], s=6, marker="s", color="0.85", linewidths=0)
        for p, cut in zip(pos.tolist(), (full > held).tolist()):
            ax.add_patch(plt.Circle(p, r, fill=False, color="tab:red" if cut else "tab:blue", lw=1.2))
        ax.set_title(f"{name}: M1 {split['m1']:.3f}, lost at the rim {split['lost_at_rim']:.3f}", fontsize=9)
        ax.set_aspect("equal")
        ax.axis("off")
    fig.suptitle(f"{shape}, step 300 of the per-shape protocol (seed 0); red: a disk the rim cuts", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")


def reward_by_place(name: str, shape: str, bundle, function_r_avoid: float, area: float | None = None) -> dict:
    """The per-shape rollout of ``name`` on ``shape`` again, its last 100 steps scored with ``bundle``'s reward:
    robot-steps at the rim and inside, and how many of each earned 1."""
    make_controller, cfg = resolve(name)
    cfg = _config(cfg, area).model_copy(
        update={"shapes": (shape,), "max_steps": None, "function_r_avoid": function_r_avoid, "reward_r_avoid": None}
    )
    task = AssemblyTask(cfg, n_envs=1, reward_fn=bundle.reward)
    task.reset(seed=0)
    task.set_target(0, 0.0, (0.0, 0.0))  # the evaluation's start and pose: the same rollout as _rollout's
    controller = make_controller(task)
    s = task.state
    cells, l_cell = s.cells[0][s.cell_valid[0]].double(), float(s.l_cell[0])
    counts = dict.fromkeys(("rim_steps", "rim_rewarded", "inside_steps", "inside_rewarded"), 0.0)
    with torch.no_grad():
        for t in range(300):
            _, reward, _, _, _ = task.step(controller(task))
            if t < 200:
                continue
            pos = task.state.position[0].double()
            held = (torch.cdist(pos, cells) < cfg.r_avoid).sum(1).double()
            at_rim = _full_counts(pos, cells, l_cell, cfg.r_avoid) > held
            won = reward[0] > 0.5
            counts["rim_steps"] += float(at_rim.sum())
            counts["rim_rewarded"] += float((won & at_rim).sum())
            counts["inside_steps"] += float((~at_rim).sum())
            counts["inside_rewarded"] += float((won & ~at_rim).sum())
    return counts


def _reward_summary(counts: dict[str, float]) -> dict[str, float]:
    rewarded = counts["rim_rewarded"] + counts["inside_rewarded"]
    return {
        "p_reward_at_rim": counts["rim_rewarded"] / max(counts["rim_steps"], 1.0),
        "p_reward_inside": counts["inside_rewarded"] / max(counts["inside_steps"], 1.0),
        "rewarded_share_at_rim": counts["rim_rewarded"] / max(rewarded, 1.0),
        "share_at_rim": counts["rim_steps"] / max(counts["rim_steps"] + counts["inside_steps"], 1.0),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", help="controllers or policies, comma-separated (as lamarl eval takes them)")
    parser.add_argument("out", help="OUT.json, or OUT.png for the figure")
    parser.add_argument("shapes", nargs="?", default=",".join(LETTERS))
    parser.add_argument("--reward", help="score the rollouts with this bundle's reward instead")
    parser.add_argument("--function-r-avoid", type=float, default=0.13)
    parser.add_argument("--area", type=float, help="the shapes' area (m^2) of every rollout; default 1.6")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    names, shapes = args.names.split(","), args.shapes.split(",")
    if args.out.endswith(".png"):
        figure(names, args.out, shapes[0], args.area)
        return
    doc = {"command": "python docs/study/rim_loss.py " + " ".join(sys.argv[1:]), "results": {}}
    bundle = load_bundle(args.reward) if args.reward else None
    for name in names:
        if bundle is not None:
            rows = {shape: reward_by_place(name, shape, bundle, args.function_r_avoid, args.area) for shape in shapes}
            total = {k: sum(r[k] for r in rows.values()) for k in next(iter(rows.values()))}
            doc["results"][name] = {"shapes": rows, "all": {**total, **_reward_summary(total)}}
            print(name, {k: round(v, 4) for k, v in _reward_summary(total).items()}, flush=True)
            continue
        rows = {}
        for shape in shapes:
            run, cells, l_cell, r = _rollout(name, shape, args.area)
            steps = [split_coverage(run.positions[t][0], cells, l_cell, r) for t in range(-100, 0)]
            rows[shape] = {k: sum(row[k] for row in steps) / len(steps) for k in KEYS}
        doc["results"][name] = rows
        mean = {k: round(sum(r[k] for r in rows.values()) / len(rows), 4) for k in KEYS}
        print(name, mean, flush=True)
    with open(args.out, "w") as fh:
        json.dump(doc, fh, indent=1)


if __name__ == "__main__":
    main()
