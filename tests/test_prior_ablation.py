"""Ablation 1: the convergence rule on synthetic curves, and the command end to end on a tiny budget."""

from __future__ import annotations

import json
import math
import random

import pytest
from conftest import TINY

from lamarl.experiments.prior_ablation import PriorAblationConfig, analyse, converged_at, run_prior_ablation


def decay(episodes, start, floor, tau, noise=0.0, seed=0):
    rng = random.Random(seed)
    return [floor + (start - floor) * math.exp(-e / tau) + floor * noise * rng.gauss(0, 1) for e in episodes]


def test_convergence_of_a_noisy_exponential_is_found_near_where_it_settles():
    episodes = list(range(100, 3100, 100))
    for seed in range(5):
        values = decay(episodes, 400, 40, tau=300, noise=0.08, seed=seed)
        at = converged_at(episodes, values)
        # within 15 % of the floor once (start - floor) e^-t/tau < 0.15 floor: t > 300 ln(360 / 6) = 1228
        assert at is not None and 800 <= at <= 1800, (seed, at)


def test_a_slower_curve_converges_later_and_the_ratio_is_the_se():
    episodes = list(range(100, 4100, 100))
    fast = converged_at(episodes, decay(episodes, 400, 40, tau=200))
    slow = converged_at(episodes, decay(episodes, 400, 40, tau=500))
    assert fast < slow and slow / fast == pytest.approx(2.5, rel=0.2)


def test_a_dip_that_does_not_last_is_not_convergence():
    episodes = list(range(100, 2100, 100))
    values = [200.0] * 5 + [40.0] + [200.0] * 4 + [40.0] * 10  # a lucky evaluation at 600
    assert converged_at(episodes, values) == 1300.0  # the first 3-average of settled values only


def test_a_curve_still_falling_or_too_short_has_no_convergence():
    episodes = list(range(100, 1100, 100))
    assert converged_at(episodes, [1000.0 / (k + 1) ** 2 for k in range(10)]) is None
    assert converged_at([100, 200], [5.0, 5.0]) is None
    with pytest.raises(ValueError):
        converged_at([100], [1.0, 2.0])


def test_prior_ablation_trains_both_arms_resumes_and_reports(tmp_path):
    train = {k: v for k, v in TINY.items() if k not in ("episodes", "envs", "eval_every", "eval_steps", "eval_shapes")}
    cfg = PriorAblationConfig(
        shapes=("R", "L"), seeds=(0,), episodes=6, eval_every=1, eval_steps=10, envs=2, window=2, hold=2, train=train
    )
    doc = run_prior_ablation(cfg, tmp_path)
    assert set(doc["shapes"]) == {"R", "L"}
    entry = doc["shapes"]["R"]["per_seed"][0]
    # a rollout of 2 envs is 2 episodes: an evaluation after each
    assert entry["lamarl"]["episodes"] == [2, 4, 6] and len(entry["no-prior"]["m2"]) == 3
    with_prior = json.loads((tmp_path / "runs" / "lamarl__seed0" / "config.json").read_text())
    without = json.loads((tmp_path / "runs" / "no-prior__seed0" / "config.json").read_text())
    assert with_prior["alpha"] > 0 and without["alpha"] == 0 and without["method"] == "no-prior"
    table = (tmp_path / "table.md").read_text()
    assert "prior-ablation" in table and "| R | 0 |" in table and (tmp_path / "fig6.png").stat().st_size > 0
    mtime = (tmp_path / "runs" / "lamarl__seed0" / "policy.pt").stat().st_mtime
    again = run_prior_ablation(cfg, tmp_path)  # resumes: nothing is trained again
    assert (tmp_path / "runs" / "lamarl__seed0" / "policy.pt").stat().st_mtime == mtime
    assert again["shapes"]["R"]["per_seed"][0]["lamarl"]["m2"] == entry["lamarl"]["m2"]


def test_se_is_a_lower_bound_when_the_run_without_the_prior_never_converges(tmp_path, monkeypatch):
    import lamarl.learn.run_log as run_log

    falling = [{"episode": float(e), "R/m2": 1000.0 / e**2, "R/collisions": 5.0} for e in range(1, 11)]
    flat = [{"episode": float(e), "R/m2": 40.0, "R/collisions": 0.0} for e in range(1, 11)]
    monkeypatch.setattr(run_log, "read_eval_log", lambda path: flat if path.name == "lamarl" else falling)
    cfg = PriorAblationConfig(shapes=("R",), seeds=(0,), episodes=10, eval_every=1)
    doc = analyse(cfg, {("lamarl", 0): tmp_path / "lamarl", ("no-prior", 0): tmp_path / "no-prior"})
    entry = doc["shapes"]["R"]["per_seed"][0]
    assert entry["lamarl"]["converged_at"] == 3.0 and entry["no-prior"]["converged_at"] is None
    assert entry["se_bound"] and entry["se"] == pytest.approx(10 / 3)


def test_the_papers_collision_statement_on_l_and_t_is_checked_and_stated(tmp_path, monkeypatch):
    import lamarl.learn.run_log as run_log
    from lamarl.experiments.prior_ablation import to_markdown

    def log(collide_without: float, collide_with: float):
        def read(path):
            c = collide_with if path.name == "lamarl" else collide_without
            return [
                {"episode": float(e), **{f"{s}/m2": 40.0 for s in "RLT"}, **{f"{s}/collisions": c for s in "RLT"}}
                for e in range(1, 11)
            ]

        return read

    cfg = PriorAblationConfig(shapes=("R", "L", "T"), seeds=(0,), episodes=10, eval_every=1)
    runs = {("lamarl", 0): tmp_path / "lamarl", ("no-prior", 0): tmp_path / "no-prior"}
    monkeypatch.setattr(run_log, "read_eval_log", log(12.0, 0.0))
    doc = analyse(cfg, runs)
    claim = doc["collision_claim"]
    assert claim["holds"] is True and claim["shapes"]["L"] == {"lamarl": [0.0], "no-prior": [12.0]}
    assert set(claim["shapes"]) == {"L", "T"} and claim["paper_episodes"] == 4000
    text = to_markdown(doc)
    assert "without the prior L and T still collide at the end of training** holds after 10 episodes" in text
    assert "this budget is shorter" in text and "in 2 last evaluations" in text
    monkeypatch.setattr(run_log, "read_eval_log", log(0.0, 0.0))
    assert analyse(cfg, runs)["collision_claim"]["holds"] is False
    cfg_r = PriorAblationConfig(shapes=("R",), seeds=(0,), episodes=10, eval_every=1)
    doc_r = analyse(cfg_r, runs)
    assert doc_r["collision_claim"]["holds"] is None and "still collide" not in to_markdown(doc_r)
    for missing in (None, float("nan")):  # no number logged: nothing measured, no verdict
        monkeypatch.setattr(run_log, "read_eval_log", log(missing, 0.0))
        nothing = analyse(cfg, runs)
        assert nothing["collision_claim"]["holds"] is None and "still collide" not in to_markdown(nothing)
