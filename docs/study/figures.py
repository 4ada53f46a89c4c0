"""Figures of docs/study_collisions.md from `lamarl experiment compare` tables.

    python docs/study/figures.py TABLE_JSON OUT_PNG [--labels a,b,...]

One row of panels: M1 (300 steps and the last 100), M2 of the last 100 steps, colliding pairs per step (all
steps and the last 100), and where the collisions happen (entry / edge / interior), averaged over the table's
shapes, one bar per method.
"""

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("table")
    parser.add_argument("out")
    parser.add_argument("--labels", default=None)
    args = parser.parse_args()
    doc = json.loads(Path(args.table).read_text())
    methods = list(doc["results"])
    labels = args.labels.split(",") if args.labels else [Path(m).name for m in methods]
    avg = [doc["results"][m][-1] for m in methods]
    panels = [
        ("M1 coverage, 300 steps (higher is better)", [a["m1_mean"] for a in avg]),
        ("M1, last 100 steps", [a["m1_last_100"] for a in avg]),
        ("M2 (Voronoi variance), last 100 (lower)", [a["m2_last_100"] for a in avg]),
        ("colliding pairs / step (lower)", [a["collisions_per_step"] for a in avg]),
        ("... in the last 100 steps (lower)", [a["collisions_per_step_last_100"] for a in avg]),
    ]
    fig, axes = plt.subplots(1, len(panels) + 1, figsize=(3.6 * (len(panels) + 1), 3.8), dpi=110)
    for ax, (title, values) in zip(axes, panels):
        ax.barh(labels, values, color="tab:blue")
        ax.set_title(title, fontsize=9)
        ax.invert_yaxis()
        for y, v in enumerate(values):
            ax.text(v, y, f" {v:.3g}", va="center", fontsize=7)
    ax = axes[-1]
    steps = [a["steps"] * a["n_envs"] for a in avg]
    left = [0.0] * len(avg)
    for key, colour in (
        ("collisions_entry", "tab:orange"),
        ("collisions_edge", "tab:red"),
        ("collisions_interior", "tab:purple"),
    ):
        values = [a[key] / s for a, s in zip(avg, steps)]
        ax.barh(labels, values, left=left, color=colour, label=key.split("_")[1])
        left = [x + v for x, v in zip(left, values)]
    ax.invert_yaxis()
    ax.set_title("where: pairs / step by place", fontsize=9)
    ax.legend(fontsize=7)
    for other in axes[1:]:
        other.set_yticklabels([])
    fig.suptitle(f"average over {', '.join(r['shape'] for r in doc['results'][methods[0]][:-1])}", fontsize=9)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
