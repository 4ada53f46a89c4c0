"""Coverage against collisions once assembled, for every trained policy of the study's 27-shape tables.

    python docs/study/frontier.py OUT_PNG TABLE_JSON [TABLE_JSON ...]

Each `lamarl experiment compare --protocol sequential` table over the 26 letters and "+" gives one point per
trained policy: its mean M1 over the 300 steps of every shape, against its colliding pairs per step in the
last 100 steps of every shape. A policy that appears in several tables (the shipped one, compared again in
each round) is drawn once, from the first table that holds it. Mean-shift is drawn from every table that
holds it, so its spread shows what the same controller gives across the rounds' commits. The points are
printed too, with the best coverage a trained policy reaches at or below Mean-shift's collisions.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)

SHAPES = 27


def summary(rows: list[dict]) -> tuple[float, float]:
    """Mean M1 and mean last-100 colliding pairs per step over the shapes (the table's "Avg" row left out)."""
    rows = [r for r in rows if r["shape"] != "Avg"]
    if len(rows) != SHAPES:
        raise SystemExit(f"frontier: a table has {len(rows)} shapes, not {SHAPES}")
    mean = lambda key: sum(r[key] for r in rows) / len(rows)
    return mean("m1_mean"), mean("collisions_per_step_last_100")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out")
    parser.add_argument("tables", nargs="+")
    args = parser.parse_args()
    policies: dict[tuple[float, float], tuple[str, str]] = {}  # point -> (round, method), first table wins
    meanshift: list[tuple[float, float]] = []
    for table in args.tables:
        doc = json.loads(Path(table).read_text())
        if "--protocol sequential" not in doc.get("command", "") and "sequential" not in table:
            raise SystemExit(f"frontier: {table} is not a sequential-protocol table")
        where = Path(table).parent.parent.name or Path(table).parent.name
        for method, rows in doc["results"].items():
            point = tuple(round(v, 4) for v in summary(rows))
            if method == "meanshift":
                meanshift.append(point)
            elif point not in policies:
                policies[point] = (where, Path(method).name)
    if not meanshift:
        raise SystemExit("frontier: no table holds Mean-shift")
    ms_m1 = min(p[0] for p in meanshift)
    ms_pairs = max(p[1] for p in meanshift)
    print("| round | policy | sequential M1 | pairs / step, last 100 |\n|---|---|---:|---:|")
    for (m1, pairs), (where, name) in sorted(policies.items(), key=lambda kv: -kv[0][0]):
        print(f"| {where} | {name} | {m1:.3f} | {pairs:.4f} |")
    under = [m1 for m1, pairs in policies if pairs <= ms_pairs]
    print(
        f"\n{len(policies)} trained policies, best M1 {max(m1 for m1, _ in policies):.3f}; Mean-shift M1 "
        f"{ms_m1:.3f}-{max(p[0] for p in meanshift):.3f} at {min(p[1] for p in meanshift):.4f}-{ms_pairs:.4f} pairs "
        f"per step; best trained M1 at or below {ms_pairs:.4f} pairs: " + (f"{max(under):.3f}" if under else "none")
    )

    fig, ax = plt.subplots(figsize=(7.5, 4.8), dpi=110)
    rounds = sorted({where for where, _ in policies.values()})
    cmap = plt.get_cmap("tab20")
    for k, where in enumerate(rounds):
        pts = [p for p, (w, _) in policies.items() if w == where]
        ax.scatter([p[1] for p in pts], [p[0] for p in pts], s=22, color=cmap(k % 20), label=where)
    ax.scatter([p[1] for p in meanshift], [p[0] for p in meanshift], s=90, marker="*", color="black",
               label="Mean-shift", zorder=3)  # fmt: skip
    ax.axhline(ms_m1, color="black", lw=0.6, ls=":")
    ax.axvline(ms_pairs, color="black", lw=0.6, ls=":")
    ax.set_xscale("symlog", linthresh=0.001)
    ax.set_xlim(0, 1.5 * max(p[1] for p in [*policies, *meanshift]))
    ax.set_xlabel("colliding pairs per step, last 100 steps (mean of 27 shapes; symlog)")
    ax.set_ylabel("sequential M1 (mean of 27 shapes)")
    ax.set_title("Every trained policy of the study against Mean-shift: up and left is better", fontsize=10)
    ax.legend(fontsize=6, ncol=2, loc="lower right")
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
