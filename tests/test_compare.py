"""`lamarl experiment compare`: every method through one protocol, next to the paper's Table I."""

from __future__ import annotations

import json

from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.experiments.compare import PAPER_TABLE_I, compare


def test_compare_runs_every_method_with_the_same_protocol():
    table = compare(["meanshift", "random"], ["R", "O"], steps=8)
    assert list(table) == ["meanshift", "random"]
    assert [r.shape for r in table["meanshift"]] == ["R", "O", "Avg"]
    avg = table["meanshift"][-1]
    assert abs(avg.m1_mean - (table["meanshift"][0].m1_mean + table["meanshift"][1].m1_mean) / 2) < 1e-12


def test_compare_cli_writes_tables(tmp_path):
    result = CliRunner().invoke(
        app,
        [
            "experiment",
            "compare",
            "--methods",
            "rule,prior",
            "--shapes",
            "plus",
            "--steps",
            "5",
            "-o",
            str(tmp_path),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc["avg"]) == {"rule", "prior"}
    text = (tmp_path / "table.md").read_text()
    assert text.startswith("Produced by `lamarl experiment compare --methods rule,prior")
    assert "0.5837 (0.07)" in text  # the paper's LAMARL Avg M1 is printed for reference
    assert json.loads((tmp_path / "table.json").read_text())["paper_table_i"]["AIRL"]["T"] == [
        list(x) for x in PAPER_TABLE_I["AIRL"]["T"]
    ]


def test_curves_cli_plots_several_runs(tmp_path):
    from conftest import TINY

    from lamarl.learn.train import TrainConfig, Trainer

    tiny = dict(TINY, updates_per_episode=1, eval_every=2, eval_steps=5, eval_shapes=("O",), buffer_rows=2000)
    Trainer(TrainConfig(**tiny), tmp_path / "with").run()
    Trainer(TrainConfig(method="no-prior", **tiny), tmp_path / "without").run()
    out = tmp_path / "curves.png"
    result = CliRunner().invoke(
        app,
        [
            "experiment",
            "curves",
            str(tmp_path / "with"),
            str(tmp_path / "without"),
            "--labels",
            "prior,no prior",
            "-o",
            str(out),
        ],
    )
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 1000
    bad = CliRunner().invoke(app, ["experiment", "curves", str(tmp_path), "-o", str(out)])
    assert bad.exit_code != 0
