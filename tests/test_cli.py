"""The CLI end to end with tiny budgets: shapes, simulate, demo; errors are one line with exit code 2."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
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
    result = lamarl("simulate", "--shape", "I", "--robots", "200", "--area", "1.6", "--steps", "1")
    assert result.returncode == 2
    assert "shape 'I' is too small for 200 robots" in result.stderr and "at most 40 robots fit" in result.stderr


def test_simulate_sequence_json_and_media(tmp_path):
    png, gif = tmp_path / "traj.png", tmp_path / "run.gif"
    result = runner.invoke(
        app,
        [
            "simulate",
            "--controller",
            "meanshift",
            "--shape",
            "R",
            "--shape",
            "plus",
            "--steps",
            "15",
            "--envs",
            "2",
            "--png",
            str(png),
            "--gif",
            str(gif),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [r["shape"] for r in doc["results"]] == ["R", "plus"]
    assert all(0 <= r["m1_mean"] <= 1 for r in doc["results"]) and doc["robot_steps_per_s"] > 0
    assert png.stat().st_size > 1000 and gif.stat().st_size > 1000


def test_simulate_prior_reports_reward():
    result = runner.invoke(
        app, ["simulate", "--controller", "prior", "--functions", "paper", "--shape", "O", "--steps", "10", "--json"]
    )
    assert result.exit_code == 0, result.output
    assert 0 <= json.loads(result.stdout)["results"][0]["mean_reward"] <= 1
    result = lamarl("simulate", "--controller", "prior", "--steps", "1")
    assert result.returncode == 2 and "needs --functions" in result.stderr


def test_demo_writes_its_run_directory(tmp_path):
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "--out", str(out), "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert set(doc["methods"]) == {"meanshift", "lamarl", "generated"} and len(doc["methods"]["meanshift"]) == 6
    for name in ("metrics.md", "metrics.json", "meanshift_trajectories.png", "meanshift.gif"):
        assert (out / name).is_file()
    assert "lamarl demo" in (out / "metrics.md").read_text()


def one_line_error(result: subprocess.CompletedProcess, *needles: str) -> None:
    assert result.returncode == 2, result.stderr
    assert result.stderr.startswith("error: ") and result.stderr.count("\n") == 1, result.stderr
    for needle in needles:
        assert needle in result.stderr, result.stderr


@pytest.mark.slow
def test_zero_steps_or_envs_is_one_line():
    one_line_error(lamarl("simulate", "--steps", "0"), "--steps")
    one_line_error(lamarl("simulate", "--envs", "0"), "--envs")
    one_line_error(lamarl("eval", "--controller", "meanshift", "--steps", "0"), "--steps")


def test_unknown_shape_name_lists_the_names():
    result = lamarl("simulate", "--shape", "Rr", "--steps", "1")
    one_line_error(result, "'Rr'", "neither a built-in shape", "plus", "nor an image file")


def test_version():
    result = lamarl("--version")
    assert result.returncode == 0 and result.stdout.startswith("lamarl ")


def test_height_scaling_simulates():
    # the README's --scaling height: every letter tall enough for 30 robots runs (l_cell was a numpy float64)
    result = runner.invoke(app, ["simulate", "--scaling", "height", "--shape", "T", "--steps", "3", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["results"][0]["shape"] == "T"


def test_pictures_go_into_folders_that_do_not_exist_yet(tmp_path):
    deep = tmp_path / "a" / "b"
    result = runner.invoke(
        app,
        ["simulate", "--shape", "O", "--steps", "5", "--png", str(deep / "s.png"), "--gif", str(deep / "g" / "s.gif")],
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(
        app, ["eval", "--controller", "rule", "--shapes", "O", "--steps", "5", "--png", str(deep / "e" / "e.png")]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["shapes", "render", "plus", "-o", str(deep / "r" / "plus.png")])
    assert result.exit_code == 0, result.output
    for path in ("s.png", "g/s.gif", "e/e.png", "r/plus.png"):
        assert (deep / path).stat().st_size > 500


def test_gif_honours_the_frame_rate(tmp_path):
    for fps in (10, 4):
        gif = tmp_path / f"run{fps}.gif"
        result = runner.invoke(app, ["simulate", "--shape", "O", "--steps", "10", "--gif", str(gif), "--fps", str(fps)])
        assert result.exit_code == 0, result.output
        with Image.open(gif) as img:
            assert img.info["duration"] == pytest.approx(1000 / fps, abs=1)  # milliseconds per frame


def test_mp4_and_gif_at_the_requested_size_and_rate(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    import imageio.v3 as iio

    mp4, gif = tmp_path / "run.mp4", tmp_path / "run.gif"
    args = ["eval", "--controller", "meanshift", "--shapes", "R", "--steps", "20", "--size", "200", "--fps", "8"]
    result = runner.invoke(app, [*args, "--mp4", str(mp4), "--gif", str(gif), "--json"])
    assert result.exit_code == 0, result.output
    video = iio.imread(mp4)
    assert video.shape == (5, 200, 200, 3) and iio.immeta(mp4)["fps"] == pytest.approx(8)
    assert iio.imread(gif).shape == (5, 200, 200, 3)
    # trails coloured by speed: the later frames hold more than the grey cells and the blue disks
    assert len(np.unique(video[-1].reshape(-1, 3) // 32, axis=0)) > len(
        np.unique(video[0].reshape(-1, 3) // 32, axis=0)
    )


def test_eval_pictures_show_the_rollouts_of_the_table(tmp_path):
    # per-shape: the animation is the first shape's own rollout (11 states, a frame every 5 steps -> 3 frames),
    # not a re-simulation of all shapes in sequence
    gif = tmp_path / "first.gif"
    result = runner.invoke(
        app, ["eval", "--controller", "meanshift", "--shapes", "R,L", "--steps", "10", "--gif", str(gif), "--json"]
    )
    assert result.exit_code == 0, result.output
    with Image.open(gif) as img:
        assert img.n_frames == 3
    seq = tmp_path / "seq.gif"
    result = runner.invoke(
        app,
        [
            "eval",
            "--controller",
            "meanshift",
            "--shapes",
            "R,L",
            "--steps",
            "10",
            "--protocol",
            "sequential",
            "--gif",
            str(seq),
            "--json",
        ],
    )
    assert result.exit_code == 0, result.output
    with Image.open(seq) as img:
        assert img.n_frames == 5  # the whole sequence: 21 states


def test_eval_protocols_and_collision_keys():
    keys = {"collisions_per_step", "collisions_per_step_last_100", "m2_official_mean", "m2n_mean", "m1_mean"}
    docs = {}
    for protocol in ("per-shape", "sequential"):
        result = runner.invoke(
            app, ["eval", "--controller", "rule", "--shapes", "R,O", "--steps", "6", "--protocol", protocol, "--json"]
        )
        assert result.exit_code == 0, result.output
        docs[protocol] = json.loads(result.stdout)
        assert docs[protocol]["protocol"] == protocol
        assert keys <= set(docs[protocol]["results"][0])
    # the sequential swarm starts O where R left it: a different run from O's own seeded start
    assert docs["per-shape"]["results"][1]["m1_mean"] != docs["sequential"]["results"][1]["m1_mean"]
    result = runner.invoke(
        app, ["eval", "--controller", "rule", "--shapes", "O", "--steps", "3", "--robots", "12", "--json"]
    )
    assert result.exit_code == 0 and json.loads(result.stdout)["robots"] == 12
    assert lamarl("eval", "--controller", "rule", "--protocol", "zigzag").returncode == 2


def test_avg_row_averages_every_column():
    from lamarl.evaluate import ShapeResult, average_row

    fields = dict(
        m1_std=0,
        m2_mean=0,
        m2_std=0,
        m2_official_mean=0,
        m2_official_std=0,
        collision_steps=0,
        m1_last_100=0,
        m2_last_100=0,
        collisions_per_step_last_100=0,
        collisions_entry=0,
        collisions_edge=0,
        collisions_interior=0,
        mean_reward=0,
        steps=300,
        n_envs=1,
    )
    rows = [
        ShapeResult(shape="a", m1_mean=0.2, collisions=10, collisions_per_step=1.0, **fields),
        ShapeResult(shape="b", m1_mean=0.4, collisions=30, collisions_per_step=3.0, **fields),
    ]
    avg = average_row(rows)
    assert (avg.m1_mean, avg.collisions, avg.collisions_per_step) == pytest.approx((0.3, 20.0, 2.0))


def test_experts_ctrl_c_says_what_is_kept_and_how_to_resume(tmp_path, monkeypatch, capsys):
    import lamarl.learn.experts as experts
    from lamarl.cli import main

    def interrupted(directory, spec, progress=None):
        progress(1, spec.chunks)
        raise KeyboardInterrupt

    monkeypatch.setattr(experts, "collect_experts", interrupted)
    out = tmp_path / "experts"
    monkeypatch.setattr(sys, "argv", ["lamarl", "experts", "collect", "-o", str(out), "--pairs", "100000"])
    with pytest.raises(SystemExit) as stop:
        main()
    assert stop.value.code == 130
    err = capsys.readouterr().err
    assert "interrupted: 1 of 3 chunks are complete" in err and "run the same command again to resume" in err
    assert "a chunk is 8 whole episodes" in err
