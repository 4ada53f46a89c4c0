"""One registry of methods: every name a user can evaluate or train, and what it means.

Three kinds of names:

* **controllers** (:data:`CONTROLLERS`): hand-written or generated control laws that need no training
  (Mean-shift, the rule controller, random actions, a bundle's prior policy alone);
* **trainable methods** (:data:`TRAINABLE`): what ``lamarl train --method`` learns and with which reward
  and prior (LAMARL, LAMARL without the prior, the manual-reward baseline MDR);
* **policies**: anything else is a trained policy - a shipped policy (``shipped``, ``shipped-authors``, ``shipped-mdr``, ``shipped-airl``), a run directory or a
  policy file - evaluated with the task settings it was trained with.

Adding a method is one entry here; the CLI, the evaluation and the experiments read this table. The
factories import their modules lazily, so this table stays importable from every layer.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from lamarl.errors import ConfigError


@dataclass(frozen=True)
class ControllerMethod:
    """A controller needing no training; ``needs_bundle``: it runs a function bundle (``--functions``)."""

    summary: str
    factory: Callable[[object], Callable]
    needs_bundle: bool = False


@dataclass(frozen=True)
class TrainableMethod:
    """What ``lamarl train --method NAME`` optimises: the bundle's reward, with or without its prior."""

    summary: str
    default_functions: str
    uses_prior: bool
    needs_experts: bool = False


def _meanshift(bundle):
    from lamarl.controllers.meanshift import MeanShiftController

    return MeanShiftController()


def _rule(bundle):
    from lamarl.controllers.rule import RuleController

    return RuleController()


def _random(bundle):
    from lamarl.controllers.random import RandomController

    return RandomController()


def _prior(bundle):
    if bundle is None:
        raise ConfigError("--controller prior needs --functions BUNDLE (a bundled name or a directory)")
    if not bundle.has_prior:
        raise ConfigError(f"bundle {bundle.describe()} has no prior policy to run")
    return bundle.prior_action


CONTROLLERS: dict[str, ControllerMethod] = {
    "meanshift": ControllerMethod("Mean-shift (Sun et al. 2023), the hand-designed baseline", _meanshift),
    "rule": ControllerMethod("the paper's three skills as a hand-written control law", _rule),
    "random": ControllerMethod("uniform random forces", _random),
    "prior": ControllerMethod("a function bundle's prior policy alone", _prior, needs_bundle=True),
}

TRAINABLE: dict[str, TrainableMethod] = {
    "lamarl": TrainableMethod("LAMARL: the bundle's sparse reward plus its prior policy", "paper", True),
    "no-prior": TrainableMethod("LAMARL without the prior policy (ablation 1)", "paper", False),
    "mdr": TrainableMethod("MADDPG with the manual reward of the authors' code (Table I's MDR)", "mdr", False),
    # the bundle's reward is only logged: AIRL's discriminator gives the reward
    "airl": TrainableMethod("AIRL (Fu et al. 2018) from expert demonstrations (--experts)", "mdr", False, True),
}


def choices(table: dict) -> str:
    return " | ".join(table)


def controller_method(name: str) -> ControllerMethod:
    if name not in CONTROLLERS:
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]


def trainable_method(name: str) -> TrainableMethod:
    if name not in TRAINABLE:
        raise ConfigError(f"unknown method {name!r}; choose one of {', '.join(TRAINABLE)}")
    return TRAINABLE[name]


def make_controller(name: str, bundle=None) -> Callable:
    """A controller by name; ``bundle`` (an object with ``prior_action(task)``) for ``prior``."""
    return controller_method(name).factory(bundle)


def resolve(name: str, bundle=None) -> tuple[Callable, object | None]:
    """``(make_controller(task), task config)`` for a controller or a trained policy (``shipped``, a run
    directory, a policy file); a controller that runs a bundle gets ``paper`` unless ``bundle`` is given.

    The task config is ``None`` for controllers (any task suits them) and, for a trained policy, the one
    it was trained with (its observation layout included), less a density curriculum (``areas``)."""
    if name in CONTROLLERS:
        if CONTROLLERS[name].needs_bundle and bundle is None:  # the paper's functions by default
            from lamarl.functions.bundle import load_bundle

            bundle = load_bundle("paper")
        controller = make_controller(name, bundle)
        return (lambda task: controller), None
    from lamarl.learn.policy_file import SHIPPED, ActorController, UnknownPolicy, load_policy_file, resolve_policy
    from lamarl.tasks.assembly import AssemblyConfig

    try:
        path = resolve_policy(name)
    except UnknownPolicy:
        raise ConfigError(
            f"unknown method {name!r}: neither a controller ({', '.join(CONTROLLERS)}), a shipped policy "
            f"({', '.join(SHIPPED)}), a run directory nor a policy file"
        ) from None
    actor, header = load_policy_file(path)
    controller = ActorController(actor)
    task = AssemblyConfig.model_validate(header["task"])  # evaluated at its area, not a training curriculum's
    return (lambda task: controller), task.model_copy(update={"areas": None})
