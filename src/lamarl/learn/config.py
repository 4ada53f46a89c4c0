"""The one source of a training run's settings: every field, its unit, its default and its presets.

A field's default is the ``tuned`` preset's value (the default preset: the authors' code with a 1.3 r_avoid
margin in the functions, a stronger prior weight, the paper's exploration rate, normalised observations and
1000 episodes; docs/study_collisions.md).
Where the paper or the authors' code use another value, the field carries it as ``paper=`` / ``authors=``; the ``paper`` and ``official`` presets apply those values
to every field the user did not set. The command line reads its defaults and help from here.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, field_validator, model_validator

from lamarl.errors import ConfigError
from lamarl.faults import FaultConfig
from lamarl.methods import TRAINABLE, trainable_method
from lamarl.shapes import LETTERS
from lamarl.tasks.assembly import AssemblyConfig

Preset = Literal["paper", "official", "tuned"]
PRESETS: tuple[str, ...] = ("tuned", "official", "paper")
#: The field metadata key each preset reads (``tuned`` is the defaults).
_PRESET_KEY = {"paper": "paper", "official": "authors"}


def setting(default: Any, description: str, *, paper: Any = ..., authors: Any = ..., **constraints) -> Any:
    """A config field whose ``paper`` / ``authors`` values (when given) define those presets."""
    extra = {k: v for k, v in (("paper", paper), ("authors", authors)) if v is not ...}
    return Field(default, description=description, json_schema_extra=extra or None, **constraints)


class TrainConfig(BaseModel):
    """One training run (``lamarl train``); a field the user sets wins over the preset's value."""

    model_config = ConfigDict(extra="forbid")

    method: str = Field("lamarl", description="what is trained: " + ", ".join(TRAINABLE))
    functions: str | None = Field(
        None, description="function bundle (name or directory) giving the reward and the prior; unset: the method's"
    )
    preset: Preset = Field("tuned", description="tuned (default) | official (the authors' code) | paper (its text)")
    episodes: int = setting(
        1000,
        "training episodes (one swarm for episode_length steps); tuned: 1000, where the periodic evaluation "
        "peaks (longer runs lose coverage, docs/study_collisions.md round 8)",
        paper=3000,
        authors=3000,
        ge=1,
    )
    episode_length: int = setting(200, "steps per episode (dt = 0.1 s: 20 s)", paper=200, authors=200, ge=1)
    envs: int = Field(8, ge=1, description="environments simulated in parallel (the authors': 1)")
    batch_size: int = setting(512, "rows per gradient step", paper=512, authors=512, ge=1)
    hidden: int = setting(180, "units per hidden layer of actor and critic", paper=180, authors=180, ge=1)
    layers: int = setting(3, "hidden layers of actor and critic", paper=3, authors=3, ge=1)
    action_scale: float = setting(
        1.0,
        "the actor's output range [-s, s] in N (tanh x s; explored actions and the prior it is pulled to are "
        "clamped to it); 1: the task's whole force range, as in the paper and the authors' code",
        paper=1.0,
        authors=1.0,
        gt=0,
        le=1,
    )
    lr_actor: float = setting(1e-4, "actor learning rate (Adam)", paper=1e-4, authors=1e-4, gt=0)
    lr_critic: float = setting(1e-3, "critic learning rate (Adam)", paper=1e-3, authors=1e-3, gt=0)
    gamma: float = setting(
        0.95,
        "discount factor; the paper states 0.99, the authors' code uses 0.95",
        paper=0.99,
        authors=0.95,
        ge=0,
        le=1,
    )
    tau: float = setting(0.01, "soft target update rate (not stated in the paper)", authors=0.01, gt=0, le=1)
    alpha: float = setting(
        0.25,
        "prior weight on ||a - a_prior||^2 in the actor loss; not stated in the paper, whose preset takes the "
        "authors' effective 0.015 (0.03 x a per-component MSE); tuned: 0.25 (keeps epsilon 0.6 collision-free)",
        paper=0.015,
        authors=0.015,
        ge=0,
    )
    alpha_warmup: float = setting(
        0.15,
        "prior weight of the first alpha_warmup_updates updates (tuned: the authors' 0.15)",
        paper=0.015,
        authors=0.15,
        ge=0,
    )
    alpha_warmup_updates: int = setting(
        20, "updates that use alpha_warmup (the authors': the 20 after episode 0)", paper=0, authors=20, ge=0
    )
    prior_mask: bool = setting(
        True, "skip rows whose prior action is ~0 (|component| < 0.01) in the prior term", paper=False, authors=True
    )
    epsilon: float = setting(
        0.6,
        "P(the whole swarm acts uniformly at random) per step; the paper's 'exploration rate 0.6' (the authors' "
        "code: 0.1)",
        paper=0.6,
        authors=0.1,
        ge=0,
        le=1,
    )
    noise_start: float = setting(
        0.9,
        "Gaussian exploration std at episode 0 (N, whatever action_scale); the paper's 'noise scale 0.1'",
        paper=0.1,
        authors=0.9,
        ge=0,
    )
    noise_end: float = setting(0.5, "floor of the exploration std", paper=0.1, authors=0.5, ge=0)
    noise_decay: float = setting(
        0.9 / 3000,
        "std decrease per episode (0.9/3000: the floor at episode ~1334)",
        paper=0.0,
        authors=0.9 / 3000,
        ge=0,
    )
    updates_per_episode: int = setting(20, "gradient steps per episode (x envs per rollout)", authors=20, ge=0)
    buffer_rows: int = setting(
        600_000, "replay buffer capacity in robot-steps (100 episodes of 30 robots)", authors=600_000, ge=1
    )
    obs_layout: Literal["paper", "official"] = setting(
        "official",
        "observation: paper (190 numbers, its Section III) | official (192, the authors' code)",
        paper="paper",
        authors="official",
    )
    obs_norm: bool = setting(
        True,
        "divide each observation component by its physical range (arena half-width, r_sense, v_max) before "
        "actor and critic; neither the paper nor the authors' code do (tuned: on)",
        paper=False,
        authors=False,
    )
    function_margin: float | None = setting(
        1.3,
        "the generated prior and reward get r_avoid x this (a safety margin: 0.13 m at the default 0.1 m); "
        "unset: the task's r_avoid. An explicit task.function_r_avoid wins",
        paper=None,
        authors=None,
        gt=0,
    )
    area_scales: tuple[PositiveFloat, ...] | None = setting(
        (1.25, 1.5),
        "a density curriculum: train on every shape at each of these multiples of the task's area (2.0 and 2.4 m^2 "
        "at the default 1.6), sparse enough for the reward's collision test at the margin to be met once "
        "assembled; validation and evaluation stay at the task's area. Unset: the task's area. Off for AIRL, "
        "whose demonstrations are at the task's area, and for scaling='height', unless set. An explicit task.areas "
        "wins (tuned: on, docs/study_collisions.md round 15)",
        paper=None,
        authors=None,
        min_length=1,
    )
    reward_margin: float | None = Field(
        None,
        gt=0,
        description="the generated reward alone gets r_avoid x this, while the prior keeps function_margin's; "
        "unset: the reward gets what the prior gets (1.0 covers a little more and collides, "
        "docs/study_collisions.md round 11). An explicit task.reward_r_avoid wins",
    )
    overlap_updates: bool = Field(
        False,
        description="run each rollout while the previous rollout's updates run on a second thread (two cores "
        "busy): the rollout acts with the actor from before those updates, one iteration older, and the updates "
        "draw their batches from a generator of their own. Same seed, same numbers; not those of a run without it",
    )
    precision: Literal["fp32", "bf16"] = Field(
        "fp32",
        description="bf16: autocast matmuls in the updates (faster where the CPU or GPU has bf16 in hardware; "
        "emulated, several times slower, elsewhere)",
    )
    seed: int = Field(0, description="seed of every generator (the authors' code: 226)")
    device: str = Field("cpu", description="cpu or cuda")
    eval_every: int = Field(50, ge=1, description="evaluate every this many episodes")
    eval_shapes: tuple[str, ...] = Field(
        ("R", "L", "T", "E", "M", "O"),
        description="shapes of the periodic evaluation (its starts: seed 12345, never the evaluation's)",
    )
    keep_best: bool = setting(
        True,
        "policy.pt is the actor of the best periodic evaluation (highest mean M1 among those with at most "
        "best_max_pairs colliding pairs per step over their last 100 steps; none such: the last actor), not the "
        "last one; policy_last.pt keeps the last. The periodic evaluation has its own starts (seed 12345), never "
        "the evaluation's",
        paper=False,
        authors=False,
    )
    ship_actor: Literal["online", "target"] = setting(
        "target",
        "the actor that the periodic evaluation scores, keep_best keeps and the policy files hold: online (the one "
        "the updates train) | target (its soft-updated copy, an average over the last ~1/tau updates, which the "
        "critic's targets use; tuned: it collides less once assembled, docs/study_collisions.md round 13)",
        paper="online",
        authors="online",
    )
    best_max_pairs: float = Field(
        0.01,
        ge=0,
        description="keep_best: the most colliding pairs per step over the last 100 steps a best actor may have "
        "(0.01: below Mean-shift's 0.015-0.018 once assembled)",
    )
    eval_steps: int = Field(300, ge=1, description="steps of each periodic evaluation")
    eval_envs: int = Field(2, ge=1, description="initial states per shape in each periodic evaluation")
    keep_policies: bool = Field(
        False, description="also write the actor of every periodic evaluation as policies/episode_NNNNNN.pt"
    )
    condition_every: int = Field(
        10,
        ge=0,
        description="a reward that names its sub-goal conditions (reward_conditions): measure each every this many "
        "steps of training, logged as cond/<name> in progress.csv (0: never)",
    )
    checkpoint_every: int = Field(50, ge=1, description="checkpoint every this many episodes")
    task: AssemblyConfig | None = Field(None, description="the task; unset: the 26 letters, episode_length steps")
    faults: FaultConfig = Field(
        default_factory=FaultConfig,
        description="domain randomisation: train under these faults of real robots (lamarl.faults; the actor, the "
        "prior and the buffer see the swarm as sensed, the reward the true one; the periodic evaluations run "
        "without faults), e.g. --set 'faults={\"message_drop\": 0.3}'",
    )
    experts: str | None = Field(None, description="AIRL: expert directory ('lamarl experts collect')")
    disc_hidden: int = setting(180, "AIRL discriminator: units per hidden layer", paper=180, authors=180, ge=1)
    disc_layers: int = setting(4, "AIRL discriminator: hidden layers of g and h", paper=4, authors=4, ge=1)
    lr_discriminator: float = setting(1e-3, "AIRL discriminator learning rate (Adam)", paper=1e-3, authors=1e-3, gt=0)
    expert_batch: int = setting(
        3072, "AIRL: expert rows per discriminator update (with batch_size policy rows)", paper=3072, authors=3072, ge=1
    )
    disc_updates: int = setting(20, "AIRL: discriminator updates per round", authors=20, ge=0)
    disc_every: int = setting(3, "AIRL: a discriminator round every this many episodes", authors=3, ge=1)

    @field_validator("method")
    @classmethod
    def _known_method(cls, name: str) -> str:
        trainable_method(name)
        return name

    @model_validator(mode="after")
    def _fill(self) -> TrainConfig:
        explicit = set(self.model_fields_set)
        if self.preset in _PRESET_KEY:
            for name, value in preset_values(self.preset).items():
                if name not in self.model_fields_set:
                    setattr(self, name, value)
        method = trainable_method(self.method)
        if self.functions is None:
            self.functions = method.default_functions
        if method.needs_experts and not self.experts:
            raise ConfigError(f"method {self.method!r} needs --experts DIR (collect it with 'lamarl experts collect')")
        if method.needs_experts and self.action_scale != 1.0:
            raise ConfigError(
                f"method {self.method!r} learns from Mean-shift's actions in [-1, 1]; action_scale must be 1, "
                f"got {self.action_scale}"
            )
        if not method.uses_prior:
            self.alpha = self.alpha_warmup = 0.0
        elif self.alpha == 0:
            raise ConfigError(f"method {self.method!r} needs alpha > 0 (use --method no-prior for alpha = 0)")
        if self.task is None:
            self.task = AssemblyConfig(obs_layout=self.obs_layout, shapes=LETTERS, max_steps=self.episode_length)
        if self.faults.dead_robots > self.task.n_robots:
            raise ConfigError(
                f"faults.dead_robots {self.faults.dead_robots} but the swarm has {self.task.n_robots} robots"
            )
        update = {"obs_layout": self.obs_layout, "max_steps": self.episode_length}
        if self.function_margin is not None and self.task.function_r_avoid is None:  # scales with any r_avoid
            update["function_r_avoid"] = _scaled(self.function_margin, self.task.r_avoid)
        if self.reward_margin is not None and self.task.reward_r_avoid is None:
            update["reward_r_avoid"] = _scaled(self.reward_margin, self.task.r_avoid)
        if "area_scales" not in explicit and (method.needs_experts or self.task.scaling != "area"):
            self.area_scales = None
        if self.area_scales is not None and self.task.areas is None:
            if self.task.scaling != "area":
                raise ConfigError(
                    f"area_scales needs the task's scaling='area', got {self.task.scaling!r} (set area_scales=null)"
                )
            update["areas"] = self.curriculum_areas(self.task)
        self.task = self.task.model_copy(update=update)
        if self.buffer_rows < self.batch_size:
            raise ConfigError(f"buffer_rows ({self.buffer_rows}) must be >= batch_size ({self.batch_size})")
        return self

    def curriculum_areas(self, task: AssemblyConfig) -> tuple[float, ...] | None:
        """The areas ``area_scales`` gives ``task`` (None without a curriculum)."""
        return None if self.area_scales is None else tuple(_scaled(k, task.area) for k in self.area_scales)

    @property
    def validation_task(self) -> AssemblyConfig:
        """The periodic evaluation's task: untruncated, at the task's area (without the density curriculum)."""
        return self.task.model_copy(update={"max_steps": None, "areas": None})


def _scaled(scale: float, base: float) -> float:
    """A task size a setting derives from another (a margin's r_avoid, a curriculum's area), rounded so that
    it reads back as written."""
    return round(scale * base, 12)


def preset_values(preset: str) -> dict[str, Any]:
    """The fields a preset sets: the defaults for ``tuned``, else each field's ``paper`` / ``authors`` value."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    values = {}
    for name, field in TrainConfig.model_fields.items():
        extra = field.json_schema_extra or {}
        if preset == "tuned" and extra:
            values[name] = field.default
        elif preset in _PRESET_KEY and _PRESET_KEY[preset] in extra:
            values[name] = extra[_PRESET_KEY[preset]]
    return values


def field_help(name: str) -> str:
    """A field's description and default, for the command line's ``--help``, in click's ``[default: ...]`` form
    (the preset values beside it), so that every option shows its default one way."""
    field = TrainConfig.model_fields[name]
    extra = field.json_schema_extra or {}
    values = [f"{k}: {extra[v]}" for k, v in _PRESET_KEY.items() if v in extra and extra[v] != field.default]
    if field.default is None:
        return field.description
    return f"{field.description} [default: {field.default}" + "".join(f"; {v}" for v in values) + "]"


def noise_at(cfg: TrainConfig, episode: int) -> float:
    """The authors' schedule: ``max(noise_end, noise_start - noise_decay * episode)``."""
    return max(cfg.noise_end, cfg.noise_start - cfg.noise_decay * episode)


def alpha_at(cfg: TrainConfig, update: int) -> float:
    """Prior weight of gradient step ``update`` (0-based): the warm-up weight first, then ``alpha``."""
    if cfg.alpha == 0:
        return 0.0
    return cfg.alpha_warmup if update < cfg.alpha_warmup_updates else cfg.alpha


# ---------------------------------------------------------------------------------------------- config files
CONFIG_SUFFIXES = (".yaml", ".yml", ".json")


def read_config_file(path) -> dict[str, Any]:
    """The settings of a YAML or JSON file: TrainConfig fields, with the task's under ``task:``. Unknown
    fields are refused when the config is built (with the field's name)."""
    from pathlib import Path

    path = Path(path)
    if path.suffix.lower() not in CONFIG_SUFFIXES:
        raise ConfigError(f"--config takes a .yaml, .yml or .json file, got {path.name!r}")
    if not path.is_file():
        raise ConfigError(f"config file {str(path)!r} does not exist")
    text = path.read_text(encoding="utf-8")
    try:
        if path.suffix.lower() == ".json":
            import json

            data = json.loads(text)
        else:
            import yaml

            data = yaml.safe_load(text)
    except Exception as exc:  # yaml.YAMLError / json.JSONDecodeError: say where
        raise ConfigError(f"{path} is not valid {path.suffix[1:].upper()}: {str(exc).splitlines()[0]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict) or ("task" in data and not isinstance(data["task"], dict | None)):
        raise ConfigError(f"{path} must hold a mapping of TrainConfig fields (and a 'task' mapping)")
    return _leave_derived_to_settings(dict(data))


def _leave_derived_to_settings(data: dict[str, Any]) -> dict[str, Any]:
    """A saved config holds the task fields its settings derived (the margins' r_avoid, the curriculum's
    areas). Unset them where they are exactly what the file's own settings derive, so that they are derived
    again, and the flags given beside the file (``--set area_scales=null``, ``--set task.area=2.0``) win."""
    task = dict(data.get("task") or {})
    r_avoid, area = task.get("r_avoid"), task.get("area")
    derived = {"function_r_avoid": ("function_margin", r_avoid), "reward_r_avoid": ("reward_margin", r_avoid)}
    for name, (setting_name, base) in derived.items():
        scale = data.get(setting_name)
        if scale is not None and base is not None and task.get(name) == _scaled(scale, base):
            task[name] = None
    scales = data.get("area_scales")
    if scales is not None and area is not None and task.get("areas") == [_scaled(k, area) for k in scales]:
        task["areas"] = None
    if task:
        data["task"] = task
    return data


def write_config_file(cfg: TrainConfig, path) -> None:
    """The resolved config (every field explicit) in the format of ``path``'s suffix: ``--config`` reads it
    back to the same run settings."""
    import json
    from pathlib import Path

    path = Path(path)
    data = cfg.model_dump(mode="json")
    if path.suffix.lower() == ".json":
        path.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    else:
        import yaml

        path.write_text(yaml.safe_dump(data, sort_keys=False), encoding="utf-8")
