"""Hand-written controllers: task state -> active force ``[n_envs, n_robots, 2]``.

They read the privileged task state (the shape pose is known exactly, as in the authors' environment),
so they serve as baselines and expert data sources, not as decentralised policies. Names map to
controllers in :mod:`lamarl.methods`.
"""

from lamarl.controllers.meanshift import MeanShiftConfig, MeanShiftController
from lamarl.controllers.random import RandomController
from lamarl.controllers.rule import RuleConfig, RuleController
from lamarl.controllers.terms import cosine_kernel

__all__ = [
    "MeanShiftConfig",
    "MeanShiftController",
    "RandomController",
    "RuleConfig",
    "RuleController",
    "cosine_kernel",
]
