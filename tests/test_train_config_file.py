"""lamarl train --config FILE: every hyperparameter from a YAML or JSON file, flags override it, and the run
directory keeps the resolved config in the file's format (which --config reads back to the same run)."""

from __future__ import annotations

import itertools
import json

import pytest
import yaml
from conftest import TINY
from typer.testing import CliRunner

from lamarl.cli import app
from lamarl.errors import ConfigError
from lamarl.learn.config import TrainConfig, read_config_file

runner = CliRunner()


def _tiny(**more) -> dict:
    data = {k: v for k, v in TINY.items() if k != "eval_shapes"}
    data["eval_shapes"] = ["R"]
    return {**data, **more}


def test_config_file_sets_everything_and_flags_win(tmp_path):
    path = tmp_path / "run.yaml"
    settings = _tiny(
        episodes=6, lr_critic=5e-4, gamma=0.9, hidden=32, layers=2, task={"area": 2.0, "shapes": ["R", "L"]}
    )
    path.write_text(yaml.safe_dump(settings))
    out = tmp_path / "run"
    res = runner.invoke(app, ["train", "--config", str(path), "--episodes", "2", "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    cfg = TrainConfig.model_validate_json((out / "config.json").read_text())
    assert cfg.episodes == 2 and cfg.lr_critic == 5e-4 and cfg.gamma == 0.9 and cfg.hidden == 32
    assert cfg.task.area == 2.0 and cfg.task.shapes == ("R", "L")
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["episodes"] == 2 and saved["task"]["area"] == 2.0
    # the saved file reproduces the run's settings exactly
    again = tmp_path / "again"
    res = runner.invoke(app, ["train", "--config", str(out / "config.yaml"), "--out", str(again), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads((again / "config.json").read_text()) == json.loads((out / "config.json").read_text())


def test_settings_beside_a_saved_config_derive_the_task_again(tmp_path):
    """A run's saved config holds the task fields its settings derived (margins, curriculum); read back, they
    are derived again, so the flags given beside it win over them too."""
    out = tmp_path / "run"
    res = runner.invoke(app, ["train", "--config", _write(tmp_path, _tiny(episodes=2)), "--out", str(out), "--json"])
    assert res.exit_code == 0, res.output
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["task"]["areas"] == [2.0, 2.4] and saved["task"]["function_r_avoid"] == 0.13  # resolved
    cases = {
        "plain": ([], (2.0, 2.4), 0.13),
        "no_curriculum": (["--set", "area_scales=null"], None, 0.13),
        "denser": (["--set", "task.area=2.0", "--set", "function_margin=1.2"], (2.5, 3.0), 0.12),
    }
    for (name, (flags, areas, r_avoid)), suffix in itertools.product(cases.items(), ("yaml", "json")):
        again = tmp_path / f"{name}_{suffix}"
        args = ["train", "--config", str(out / f"config.{suffix}"), "--out", str(again), "--episodes", "1", *flags]
        res = runner.invoke(app, [*args, "--json"])
        assert res.exit_code == 0, res.output
        cfg = TrainConfig.model_validate_json((again / "config.json").read_text())
        assert (cfg.task.areas, cfg.task.function_r_avoid) == (areas, r_avoid), (name, suffix)
    explicit = _tiny(area_scales=[1.5], task={"areas": [3.0], "function_r_avoid": 0.2})  # written by hand: kept
    assert read_config_file(_write(tmp_path, explicit))["task"] == {"areas": [3.0], "function_r_avoid": 0.2}


def _write(tmp_path, settings: dict) -> str:
    path = tmp_path / "settings.yaml"
    path.write_text(yaml.safe_dump(settings))
    return str(path)


def test_bad_config_files_are_clear(tmp_path):
    broken = tmp_path / "broken.yaml"
    broken.write_text("episodes: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        read_config_file(broken)
    with pytest.raises(ConfigError, match="does not exist"):
        read_config_file(tmp_path / "missing.yaml")
    with pytest.raises(ConfigError, match=r"\.yaml, \.yml or \.json"):
        read_config_file(tmp_path / "run.toml")
    unknown = tmp_path / "unknown.json"
    unknown.write_text(json.dumps({"learning_rate": 0.1}))
    res = runner.invoke(app, ["train", "--config", str(unknown), "--out", str(tmp_path / "x")])
    assert res.exit_code != 0 and "learning_rate" in str(res.exception)


@pytest.mark.parametrize("native", [False, True])
def test_bf16_on_a_machine_without_native_bf16_warns(tmp_path, monkeypatch, native):
    """bf16 is emulated on CPUs without AVX512-BF16 / AMX (several times slower than fp32): say so, and train."""
    monkeypatch.setattr("lamarl.cli.train.has_native_bf16", lambda device: native)
    path = tmp_path / "run.json"
    path.write_text(json.dumps(_tiny(episodes=1, precision="bf16")))
    res = runner.invoke(app, ["train", "--config", str(path), "--out", str(tmp_path / "run"), "--json"])
    assert res.exit_code == 0, res.output
    assert ("no native bf16" in res.stderr) is not native


@pytest.mark.parametrize(("major", "native"), [(7, False), (8, True)])
def test_native_bf16_on_a_gpu_is_the_compute_capability_not_torchs_emulation(monkeypatch, major, native):
    """torch.cuda.is_bf16_supported() counts emulation (a V100 or T4 says yes); the check reads the capability
    of the device asked for."""
    import types

    import torch

    from lamarl.device import has_native_bf16

    asked = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.version, "hip", None)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(
        torch.cuda, "get_device_properties", lambda i: asked.append(i) or types.SimpleNamespace(major=major)
    )
    assert has_native_bf16("cuda:1") is native and asked == [1]
    assert has_native_bf16("cuda") is native and asked == [1, 0]
