"""lamarl experiment table1: trains what each method needs per seed, resumes, aggregates across seeds."""

from __future__ import annotations

import json

import pytest
from conftest import TINY as TINY_FIELDS
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.experiments.table1 import t_half_width

runner = CliRunner()
TINY = [
    "--set",
    "episode_length=10",
    "--set",
    "batch_size=32",
    "--set",
    "updates_per_episode=1",
    "--set",
    "eval_steps=5",
    "--set",
    'eval_shapes=["R"]',
    "--set",
    "buffer_rows=4000",
    "--set",
    "expert_batch=64",
    "--set",
    "disc_updates=1",
]


def test_t_interval():
    assert t_half_width([1.0]) is None
    # two values 0 and 2: mean 1, sd sqrt(2), t(0.975, 1) = 12.706
    assert t_half_width([0.0, 2.0]) == pytest.approx(12.7062 * 2**0.5 / 2**0.5, rel=1e-4)


@pytest.mark.slow
def test_table1_trains_evaluates_resumes_and_aggregates(tmp_path):
    out = tmp_path / "t1"
    args = [
        "experiment",
        "table1",
        "-o",
        str(out),
        "--methods",
        "mdr,meanshift,airl",
        "--seeds",
        "0,1",
        "--shapes",
        "R,L",
        "--episodes",
        "1",
        "--envs",
        "1",
        "--steps",
        "20",
        "--expert-pairs",
        "300",
        *TINY,
        "--json",
    ]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    for seed in (0, 1):
        assert (out / "runs" / f"mdr__seed{seed}" / "policy.pt").is_file()
        assert (out / "runs" / f"airl__seed{seed}" / "policy.pt").is_file()
        assert (out / "experts" / f"seed{seed}" / "experts.json").is_file()
    doc = json.loads((out / "table.json").read_text())
    assert set(doc["rows"]) == {"R", "L", "Avg"}
    cell = doc["rows"]["Avg"]["meanshift"]["coverage M1"]
    assert len(cell["per_seed"]) == 2 and cell["ci95"] is not None and 0 < cell["mean"] < 1
    md = (out / "table.md").read_text()
    assert "### coverage M1" in md and "**" in md and "The paper's Table I" in md
    assert (out / "fig5.png").stat().st_size > 10_000  # Fig. 5: the three methods on R then L
    # a rerun trains nothing and gives the same table
    stamp = (out / "runs" / "mdr__seed0" / "policy.pt").stat().st_mtime_ns
    (out / "eval" / "seed1.json").unlink()  # as if the run had stopped before evaluating seed 1
    again = runner.invoke(app, args)
    assert again.exit_code == 0, again.output
    assert (out / "runs" / "mdr__seed0" / "policy.pt").stat().st_mtime_ns == stamp
    assert json.loads((out / "table.json").read_text())["rows"] == doc["rows"]
    other = runner.invoke(app, [*args[:-1], "--steps", "30"])
    assert other.exit_code != 0 and "other settings" in str(other.exception)


def _tiny_table1(out, **how):
    from lamarl.experiments.table1 import Table1Config, run_table1

    train = {k: v for k, v in TINY_FIELDS.items() if k not in ("episodes", "envs")}
    cfg = Table1Config(
        methods=("lamarl", "mdr"), seeds=(0,), shapes=("R",), protocol="per-shape", steps=15, episodes=2, envs=1,
        train=train,
    )  # fmt: skip
    return run_table1(cfg, out, **how)


def test_a_process_pool_gives_the_inline_table(tmp_path):
    inline = _tiny_table1(tmp_path / "inline")
    pooled = _tiny_table1(tmp_path / "pool", workers=2)
    assert pooled["rows"] == inline["rows"]
    assert {p.name for p in (tmp_path / "pool" / "runs").iterdir()} == {"lamarl__seed0", "mdr__seed0"}


def test_a_failed_run_is_reported_and_the_others_are_kept(tmp_path):
    from lamarl.experiments.jobs import ExperimentError, Job, run_jobs

    fine = Job("fine", "lamarl.experiments.table1:t_half_width", {"values": [1.0, 2.0]})
    broken = Job("broken", "lamarl.experiments.table1:t_half_width", {"values": "not numbers"})
    dies = Job("dies", "os:_exit", {"status": 3})  # a worker that dies outright costs its own job only
    assert run_jobs([fine], workers=1)[0] == pytest.approx(6.353, abs=1e-3)
    with pytest.raises(
        ExperimentError, match=r"2 of 4 runs failed \(broken: .*; dies: the worker died \(exit code 3\)\)"
    ):
        run_jobs([fine, broken, dies, fine], workers=2)


@pytest.mark.slow
def test_ray_gives_the_inline_table(tmp_path):
    pytest.importorskip("ray")  # the optional extra lamarl[ray]; skipped where it is not installed
    inline = _tiny_table1(tmp_path / "inline")
    on_ray = _tiny_table1(tmp_path / "ray", ray_address="local")
    assert on_ray["rows"] == inline["rows"]
