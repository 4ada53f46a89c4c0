"""LAMARL: LLM-aided multi-agent reinforcement learning for swarm shape assembly.

The names a user needs are importable from here (loaded on first use, so ``import lamarl`` stays cheap)::

    import lamarl
    policy = lamarl.load_policy("shipped")
    results, _ = lamarl.evaluate_shapes(lambda task: policy, ["R", "L"], policy.task_config, n_envs=4)
"""

from importlib import import_module
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lamarl")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

_EXPORTS = {
    "AssemblyConfig": "lamarl.tasks.assembly",
    "AssemblyTask": "lamarl.tasks.assembly",
    "Task": "lamarl.tasks.base",
    "StateView": "lamarl.tasks.base",
    "Controller": "lamarl.controllers.base",
    "get_shape": "lamarl.shapes",
    "load_bundle": "lamarl.functions.bundle",
    "FunctionBundle": "lamarl.functions.bundle",
    "load_policy": "lamarl.learn.policy_file",
    "Policy": "lamarl.learn.policy_file",
    "MeanShiftController": "lamarl.controllers",
    "RuleController": "lamarl.controllers",
    "make_controller": "lamarl.methods",
    "evaluate_shapes": "lamarl.evaluate",
    "evaluate_sequence": "lamarl.evaluate",
    "ShapeResult": "lamarl.evaluate",
    "TrainConfig": "lamarl.learn.config",
    "Trainer": "lamarl.learn.train",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'lamarl' has no attribute {name!r}")
