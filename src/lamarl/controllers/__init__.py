"""Hand-written controllers: task state -> active force ``[n_envs, n_robots, 2]``.

They read the privileged task state (the shape pose is known exactly, as in the authors' environment),
so they serve as baselines and expert data sources, not as decentralised policies.
"""

from lamarl.controllers.meanshift import MeanShiftConfig, MeanShiftController, cosine_kernel
from lamarl.controllers.random import RandomController
from lamarl.controllers.rule import RuleConfig, RuleController

__all__ = [
    "CONTROLLERS",
    "make_controller",
    "MeanShiftConfig",
    "MeanShiftController",
    "RandomController",
    "RuleConfig",
    "RuleController",
    "cosine_kernel",
]


CONTROLLERS = ("meanshift", "rule", "random", "prior")


def make_controller(name: str, bundle=None):
    """A controller by name; ``prior`` runs a function bundle's prior policy alone (the paper's
    "LLM-generated policy" row) and needs ``bundle`` (an object with ``prior_action(task)``)."""
    from lamarl.errors import ConfigError

    if name == "meanshift":
        return MeanShiftController()
    if name == "rule":
        return RuleController()
    if name == "random":
        return RandomController()
    if name == "prior":
        if bundle is None:
            raise ConfigError("--controller prior needs --functions BUNDLE (a bundled name or a directory)")
        if not bundle.has_prior:
            raise ConfigError(f"bundle {bundle.describe()} has no prior policy to run")
        return bundle.prior_action
    raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
