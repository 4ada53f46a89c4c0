"""Round 9's figure: each periodic evaluation of a run (its validation) beside the same actor on the 27 shapes.

    python docs/study/checkpoints.py OUT_PNG RUN_DIR:TABLE_JSON [RUN_DIR:TABLE_JSON ...]

RUN_DIR is a training run trained with ``--set keep_policies=true`` (its ``eval.csv`` is the validation);
TABLE_JSON is ``lamarl experiment compare --methods RUN_DIR/policies/episode_*.pt ...`` on the test shapes.
Two panels per run: M1 (validation and test) and colliding pairs per step over the last 100 steps, by episode;
the episode keep_best picked is marked.
"""

import argparse
import csv
import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("out")
    parser.add_argument("pairs", nargs="+", help="RUN_DIR:TABLE_JSON")
    args = parser.parse_args()
    fig, axes = plt.subplots(len(args.pairs), 2, figsize=(10, 3.2 * len(args.pairs)), dpi=110, squeeze=False)
    for row, pair in zip(axes, args.pairs):
        run, table = (Path(p) for p in pair.split(":"))
        with open(run / "eval.csv") as fh:
            val = {int(r["episode"]): r for r in csv.DictReader(fh)}
        test = {}
        for method, rows in json.loads(table.read_text())["results"].items():
            episode = int(re.search(r"episode_(\d+)\.pt$", method).group(1))
            test[episode] = rows[-1]  # the average row
        episodes = sorted(test)
        summary = json.loads((run / "summary.json").read_text())
        picked = (summary.get("best_eval") or {}).get("episode")
        for ax, key, test_key, title in (
            (row[0], "mean/m1", "m1_mean", "M1 (higher is better)"),
            (row[1], "mean/pairs_last_100", "collisions_per_step_last_100", "pairs / step, last 100 (lower)"),
        ):
            ax.plot(episodes, [float(val[e][key]) for e in episodes], "o-", label="validation (6 letters, seed 12345)")
            ax.plot(episodes, [test[e][test_key] for e in episodes], "s-", label="test (27 shapes, sequential)")
            if picked in test:
                ax.axvline(picked, color="grey", ls="--", lw=1, label=f"keep_best: episode {picked}")
            ax.set_title(f"{run.name}: {title}", fontsize=9)
            ax.set_xlabel("episode")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(args.out)


if __name__ == "__main__":
    main()
