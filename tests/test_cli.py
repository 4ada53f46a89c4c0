"""The CLI end to end with tiny budgets: shapes, simulate, demo; errors are one line with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from PIL import Image
from typer.testing import CliRunner

from lamarl.cli import app

runner = CliRunner()


def lamarl(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lamarl", *args], capture_output=True, text=True, timeout=300)


def test_shapes_commands(tmp_path):
    result = runner.invoke(app, ["shapes", "list", "--json"])
    assert result.exit_code == 0
    shapes = json.loads(result.stdout)["shapes"]
    assert len(shapes) == 27 and all(s["feasible_for"]["ok"] for s in shapes)
    result = runner.invoke(app, ["shapes", "info", "R", "--json"])
    info = json.loads(result.stdout)
    assert info["shape"] == "R" and info["max_robots"] >= 30 and abs(info["area"] - 1.6) < 1e-9
    img = Image.new("L", (300, 300), 255)
    img.paste(0, (50, 50, 250, 250))
    img.save(tmp_path / "square.png")
    out = tmp_path / "cells.png"
    result = runner.invoke(app, ["shapes", "render", str(tmp_path / "square.png"), "-o", str(out)])
    assert result.exit_code == 0 and out.stat().st_size > 1000


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: None, "does not exist"),
        (lambda p: p.write_text("not an image"), "not a readable image"),
        (lambda p: Image.new("L", (64, 64), 255).save(p, format="PNG"), "uniformly white"),
        (lambda p: Image.new("L", (64, 64), 0).save(p, format="PNG"), "uniformly black"),
    ],
)
def test_bad_shape_images_give_one_line_and_exit_2(tmp_path, make, message):
    path = tmp_path / "shape.png"
    make(path)
    result = lamarl("shapes", "info", str(path))
    assert result.returncode == 2
    assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr


def test_infeasible_swarm_is_a_clear_error():
    result = lamarl("simulate", "--shape", "I", "--robots", "200", "--steps", "1")
    assert result.returncode == 2
    assert "shape 'I' is too small for 200 robots" in result.stderr and "at most 40 robots fit" in result.stderr


def test_simulate_sequence_json_and_media(tmp_path):
    png, gif = tmp_path / "traj.png", tmp_path / "run.gif"
    result = runner.invoke(app, ["simulate", "--controller", "meanshift", "--shape", "R", "--shape", "plus",
                                 "--steps", "15", "--envs", "2", "--png", str(png), "--gif", str(gif), "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [r["shape"] for r in doc["results"]] == ["R", "plus"]
    assert all(0 <= r["m1_mean"] <= 1 for r in doc["results"]) and doc["robot_steps_per_s"] > 0
    assert png.stat().st_size > 1000 and gif.stat().st_size > 1000


def test_simulate_prior_reports_reward():
    result = runner.invoke(app, ["simulate", "--controller", "prior", "--functions", "paper", "--shape", "O",
                                 "--steps", "10", "--json"])
    assert result.exit_code == 0, result.output
    assert 0 <= json.loads(result.stdout)["results"][0]["mean_reward"] <= 1
    result = lamarl("simulate", "--controller", "prior", "--steps", "1")
    assert result.returncode == 2 and "needs --functions" in result.stderr


def test_demo_writes_its_run_directory(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "--out", str(out), "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert "meanshift" in doc["methods"] and len(doc["methods"]["meanshift"]) == 6
    for name in ("metrics.md", "metrics.json", "meanshift_trajectories.png", "meanshift.gif"):
        assert (out / name).is_file()
    assert "lamarl demo" in (out / "metrics.md").read_text()
