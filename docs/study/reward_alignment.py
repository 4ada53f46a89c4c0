"""Round 9: does the generated reward rank controllers as coverage does?

    python docs/study/reward_alignment.py OUT_JSON METHOD [METHOD ...]

Each METHOD (``meanshift``, a run directory or a policy file) runs on R, L, T and "+" (1.6 m², 300 steps,
2 starts, seed 0, the per-shape protocol). Its mean reward under the ``paper`` bundle is read twice: with
the r_avoid the trained policies were given (the ``tuned`` preset's 1.3 margin: 0.13 m) and with the task's
own 0.1 m. Printed and written to OUT_JSON beside M1 and M2.
"""

import json
import sys
from pathlib import Path

from lamarl.evaluate import evaluate_shapes
from lamarl.functions.bundle import load_bundle
from lamarl.methods import resolve
from lamarl.tasks.assembly import AssemblyConfig

SHAPES = ["R", "L", "T", "plus"]


def main() -> None:
    out, methods = Path(sys.argv[1]), sys.argv[2:]
    bundle = load_bundle("paper")
    doc = {"command": "python docs/study/reward_alignment.py " + " ".join(sys.argv[1:]), "results": {}}
    for method in methods:
        make, cfg = resolve(method, bundle=bundle)
        cfg = (cfg or AssemblyConfig()).model_copy(update={"area": 1.6, "max_steps": None})
        row = {}
        for label, r_avoid in (("reward_margin_1.3", 1.3 * cfg.r_avoid), ("reward_no_margin", None)):
            task_cfg = cfg.model_copy(update={"function_r_avoid": r_avoid})
            results, _ = evaluate_shapes(make, SHAPES, task_cfg, steps=300, seed=0, n_envs=2, reward_fn=bundle.reward)
            row[label] = sum(r.mean_reward for r in results) / len(results)
            row["m1"] = sum(r.m1_mean for r in results) / len(results)
            row["m2"] = sum(r.m2_mean for r in results) / len(results)
        doc["results"][method] = row
        print(method, {k: round(v, 4) for k, v in row.items()}, flush=True)
    out.write_text(json.dumps(doc, indent=2))


if __name__ == "__main__":
    main()
