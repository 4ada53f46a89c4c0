"""Trained policies on disk: actor weights + the task settings they were trained with.

A policy file is a torch state dict (loaded with ``weights_only=True``, so a malicious file cannot run
code) plus a JSON header. ``lamarl eval shipped`` uses the policy trained for this package.
"""

from __future__ import annotations

import copy
import json
import os
import zipfile
from pathlib import Path

import torch

from lamarl.errors import LamarlError, torch_load_problem
from lamarl.learn.networks import Actor

POLICY_DIR = Path(__file__).resolve().parent.parent / "policies"
SHIPPED_POLICY = POLICY_DIR / "lamarl_paper.pt"
#: Policies trained for this package: ``shipped`` (LAMARL with the ``paper`` bundle), ``shipped-authors``
#: (the ``authors`` bundle: the paper's prior with the MDR reward their code trains on), and the baselines.
SHIPPED = {
    "shipped": SHIPPED_POLICY,
    "shipped-authors": POLICY_DIR / "lamarl_authors.pt",
    "shipped-mdr": POLICY_DIR / "mdr.pt",  # Table I's MDR: the authors' manual reward, no prior
    "shipped-airl": POLICY_DIR / "airl.pt",  # Table I's AIRL: reward recovered from Mean-shift demonstrations
    "shipped-real-robots": POLICY_DIR / "real_robots.pt",  # the paper's real robots (--setting real-robots)
    # LAMARL with functions no person wrote: the best round of reflection from frontier-batched-1 (round 2, the
    # bundle frontier-batched-1-r2; docs/reflection.md)
    "shipped-generated": POLICY_DIR / "generated.pt",
}


class PolicyError(LamarlError):
    """A policy or checkpoint file is missing, corrupt or does not match the task."""


class UnknownPolicy(PolicyError):
    """A reference that names no shipped policy and is no path either."""


def atomic_torch_save(obj, path: Path) -> None:
    """Write to a temporary file and rename, so a crash never leaves a half-written file."""
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(obj, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def save_policy(path: str | Path, actor: Actor, meta: dict) -> Path:
    path = Path(path)
    header = {"obs_dim": actor.obs_dim, "act_dim": actor.act_dim, "action_scale": actor.scale, **meta}
    if actor.normalised:  # the divisor is also in the state dict; the header says so without loading it
        header["obs_ranges"] = actor.obs_ranges.tolist()
    atomic_torch_save({"header": json.dumps(header), "actor": actor.state_dict()}, path)
    return path


def load_policy_file(path: str | Path) -> tuple[Actor, dict]:
    path = Path(path)
    if not path.is_file():
        raise PolicyError(f"policy file {str(path)!r} does not exist")
    # torch.save writes a zip archive; what torch.load says of anything else ("KeyError: 101") tells nothing
    if not zipfile.is_zipfile(path):
        raise PolicyError(
            f"{str(path)!r} is not a lamarl policy file (a torch checkpoint written by lamarl train), or a corrupt one"
        )
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(data, dict) or "header" not in data or "actor" not in data:
            raise PolicyError(
                f"{str(path)!r} is a torch file but not a lamarl policy (no header and actor weights; "
                "lamarl train writes policy.pt)"
            )
        header = json.loads(data["header"])
        actor = Actor(
            header["obs_dim"],
            header["act_dim"],
            header.get("hidden", 180),
            header.get("layers", 3),
            header.get("action_scale", 1.0),
            header.get("obs_ranges"),
        )
        actor.load_state_dict(data["actor"])
    except PolicyError:
        raise
    except Exception as exc:  # corrupt zip, wrong keys, wrong shapes, unpickling refused
        raise PolicyError(
            f"policy file {str(path)!r} is corrupt or not a lamarl policy ({torch_load_problem(exc)})"
        ) from None
    actor.eval()
    return actor, header


def resolve_policy(ref: str) -> Path:
    """A name of :data:`SHIPPED`, a run directory (its ``policy.pt``), or a policy file."""
    if ref in SHIPPED:
        if not SHIPPED[ref].is_file():
            raise PolicyError(f"this installation has no {ref} policy ({SHIPPED[ref].name} missing)")
        return SHIPPED[ref]
    path = Path(ref)
    if not ref or not (path.exists() or path.suffix or "/" in ref):  # meant as a name ("" is none, not ".")
        raise UnknownPolicy(
            f"unknown policy {ref!r}: neither a shipped policy ({', '.join(SHIPPED)}) "
            "nor a run directory or policy file"
        )
    if path.is_dir():
        if (path / "policy.pt").is_file():
            return path / "policy.pt"
        raise PolicyError(f"run directory {ref!r} has no policy.pt yet (training not finished?)")
    return path


class Policy:
    """A trained policy with the task settings it was trained with (observation layout included).

    ``Policy`` is a controller (``policy(task) -> action``); ``make_task`` builds a task that gives the
    observations it expects, so a user never has to know which layout a policy file needs."""

    def __init__(self, actor: Actor, header: dict) -> None:
        self.actor, self.header = actor, header
        self._controller = ActorController(actor)

    @property
    def task_config(self):
        """The training task's :class:`~lamarl.tasks.assembly.AssemblyConfig`, untruncated (``max_steps=None``)
        and at its area alone (a training curriculum's ``areas`` dropped): the task to evaluate it on."""
        from lamarl.tasks.assembly import AssemblyConfig

        return AssemblyConfig.model_validate({**self.header["task"], "max_steps": None, "areas": None})

    def make_task(self, n_envs: int = 1, device: str = "cpu", **overrides):
        """An :class:`~lamarl.tasks.assembly.AssemblyTask` with the policy's settings; ``overrides`` replace
        task fields (``shapes=("R",)``, ``n_robots=...``) but not the observation layout."""
        from lamarl.tasks.assembly import AssemblyConfig, AssemblyTask

        if "obs_layout" in overrides and overrides["obs_layout"] != self.task_config.obs_layout:
            raise PolicyError(f"this policy needs obs_layout={self.task_config.obs_layout!r}")
        cfg = AssemblyConfig.model_validate({**self.task_config.model_dump(), **overrides})
        return AssemblyTask(cfg, n_envs=n_envs, device=device)

    def __call__(self, task) -> torch.Tensor:
        return self._controller(task)


def load_policy(ref: str | Path) -> Policy:
    """``"shipped"``, ``"shipped-authors"``, a run directory or a policy file -> :class:`Policy`."""
    actor, header = load_policy_file(resolve_policy(str(ref)))
    return Policy(actor, header)


class ActorController:
    """A deterministic learned policy as a controller: ``task -> actor(task.observation())``."""

    def __init__(self, actor: Actor) -> None:
        self.actor = actor
        self._copies: dict[torch.device, Actor] = {}

    def __call__(self, task) -> torch.Tensor:
        obs = task.observation()
        if obs.shape[-1] != self.actor.obs_dim:
            raise PolicyError(
                f"policy expects observations of {self.actor.obs_dim} numbers but the task gives {obs.shape[-1]} "
                "(check --obs-layout, n_hn, n_hc)"
            )
        with torch.no_grad():
            return self._on(obs.device)(obs)

    def _on(self, device: torch.device) -> Actor:
        """The actor on ``device``: a policy file loads on the CPU, the task may run elsewhere (a copy is
        kept per device, so the caller's actor never moves)."""
        if next(self.actor.parameters()).device == device:
            return self.actor
        if device not in self._copies:
            self._copies[device] = copy.deepcopy(self.actor).to(device)
        return self._copies[device]
