"""A trained policy as ONNX, for robots: torch's dynamo exporter, input ``obs`` ``[robots, obs_dim]`` with a
dynamic robot dimension, output ``action`` ``[robots, 2]``, and the metadata a robot needs to build its
observation (:mod:`lamarl.deploy` reads it). The export is checked against torch with onnxruntime."""

from __future__ import annotations

import json
import logging
import tempfile
import warnings
from pathlib import Path

import torch

from lamarl.errors import ConfigError

#: the task settings a robot needs to build the observation the policy was trained on
METADATA_FIELDS = ("obs_layout", "r_avoid", "r_sense", "n_hn", "n_hc", "n_robots")


def export_onnx(policy_ref: str, out: str | Path, *, check_robots: tuple[int, ...] = (1, 7, 30, 200)) -> dict:
    """Write ``out`` and return ``{"path", "metadata", "max_abs_error"}`` (onnxruntime against torch on
    random observations for each robot count of ``check_robots``)."""
    try:
        import onnx
        import onnxruntime
    except ImportError:
        raise ConfigError("ONNX export needs onnx, onnxscript and onnxruntime: pip install 'lamarl[onnx]'") from None
    from lamarl import __version__
    from lamarl.learn.policy_file import load_policy_file, resolve_policy

    out = Path(out)
    if out.suffix.lower() != ".onnx":
        raise ConfigError(f"the output must end in .onnx, got {out.name!r}")
    actor, header = load_policy_file(resolve_policy(policy_ref))
    actor = actor.float().eval()
    task = header["task"]
    metadata = {k: task[k] for k in METADATA_FIELDS}
    metadata.update(
        obs_dim=actor.obs_dim,
        act_dim=actor.act_dim,
        action_scale=actor.scale,
        dt=task["physics"]["dt"],
        lamarl_version=__version__,
        source=str(policy_ref),
        bundle=header.get("bundle") or header.get("functions"),
    )
    example = torch.zeros(30, actor.obs_dim)
    out.parent.mkdir(parents=True, exist_ok=True)
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    # the exporter may write its weights beside the graph (x.onnx.data); it writes into a scratch folder, and
    # the saved model holds them inline, so that x.onnx is one self-contained file
    with tempfile.TemporaryDirectory(dir=out.parent) as scratch:
        exported = Path(scratch) / out.name
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(
                actor,
                (example,),
                str(exported),
                dynamo=True,
                input_names=["obs"],
                output_names=["action"],
                dynamic_shapes={"obs": {0: torch.export.Dim("robots", min=1)}},
                verbose=False,
            )
        model = onnx.load(str(exported))
        for key, value in metadata.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = key, json.dumps(value)
        onnx.save(model, str(exported), save_as_external_data=False)
        exported.replace(out)
    stale = out.with_name(out.name + ".data")  # an earlier export's external weights: this model does not read them
    if stale.is_file():
        stale.unlink()
    session = onnxruntime.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    generator = torch.Generator().manual_seed(0)
    error = 0.0
    for n in check_robots:
        obs = torch.randn(n, actor.obs_dim, generator=generator)
        with torch.no_grad():
            expected = actor(obs).numpy()
        got = session.run(["action"], {"obs": obs.numpy()})[0]
        error = max(error, float(abs(got - expected).max()))
    return {"path": str(out), "metadata": metadata, "max_abs_error": error}
