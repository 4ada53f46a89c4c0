"""lamarl experiment report: one page from experiment directories, each section with its commands."""

from __future__ import annotations

import json

import pytest
from conftest import TINY
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.experiments.prior_ablation import PriorAblationConfig, run_prior_ablation
from lamarl.experiments.report import kind_of, write_report

runner = CliRunner()


def test_report_collects_tables_figures_and_commands(tmp_path):
    compare_dir = tmp_path / "compare"
    args = ["experiment", "compare", "--methods", "meanshift,random", "--shapes", "R", "--steps", "5"]
    res = runner.invoke(
        app, [*args, "-o", str(compare_dir), "--fig5", str(compare_dir / "fig5.png"), "--figure-shapes", "R,L"]
    )
    assert res.exit_code == 0, res.output
    ablation_dir = tmp_path / "ablation"
    train = {k: v for k, v in TINY.items() if k not in ("episodes", "envs", "eval_every", "eval_steps", "eval_shapes")}
    cfg = PriorAblationConfig(shapes=("R",), seeds=(0,), episodes=2, eval_every=1, eval_steps=5, envs=2, train=train)
    run_prior_ablation(cfg, ablation_dir)
    assert kind_of(compare_dir) == "compare" and kind_of(ablation_dir) == "prior-ablation"
    provenance = [json.loads(line) for line in (ablation_dir / "provenance.jsonl").read_text().splitlines()]
    assert len(provenance) == 1 and "machine" in provenance[0]

    out = tmp_path / "results"
    res = runner.invoke(app, ["experiment", "report", str(ablation_dir), str(compare_dir), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    page = (out / "README.md").read_text()
    assert page.index("## Table I") < page.index("## Ablation 1")  # the paper's order, whatever the arguments'
    assert "`lamarl experiment compare --methods meanshift,random" in page and "Average SE" in page
    assert (out / "1-compare-fig5.png").is_file() and (out / "2-prior-ablation-fig6.png").is_file()
    assert "](1-compare-fig5.png)" in page and "#### M1 coverage" in page


def test_report_refuses_a_directory_that_is_no_experiment(tmp_path):
    with pytest.raises(ConfigError, match="not an experiment directory"):
        write_report([tmp_path], tmp_path / "out")
