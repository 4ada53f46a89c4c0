"""What each stage's reply must hold: the schemas of the analysis, the plan and the review, and their parsers.

A parser turns a reply into a validated model or raises :class:`~lamarl.llm.parse.ReplyFormatError` with a
message written for the model (it is sent back in a repair round).
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from lamarl.errors import validation_message
from lamarl.llm.parse import ReplyFormatError, as_bool, extract_json


class Constraint(BaseModel):
    model_config = ConfigDict(extra="ignore")

    name: str = Field(min_length=1)
    kind: Literal["basic", "complex"]

    @field_validator("kind", mode="before")
    @classmethod
    def _lower(cls, v):
        return v.strip().lower() if isinstance(v, str) else v


class ConstraintAnalysis(BaseModel):
    """Stage 2's answer: constraints (basic or complex), basic skills, key sub-goals."""

    model_config = ConfigDict(extra="ignore")

    constraints: list[Constraint] = Field(min_length=1)
    basic_skills: list[str] = Field(min_length=1)
    key_sub_goals: list[str] = Field(min_length=1)


class FunctionPlan(BaseModel):
    """What the functions implement, listed by the generation reply itself (``no_cot``, official)."""

    model_config = ConfigDict(extra="ignore")

    basic_skills: list[str] = Field(min_length=1)
    key_sub_goals: list[str] = Field(min_length=1)


class ReviewVerdict(BaseModel):
    """Stage 4's answer. ``policy_ok``/``reward_ok`` accept JSON booleans and "true"/"false" strings."""

    model_config = ConfigDict(extra="ignore")

    policy_ok: bool
    reward_ok: bool
    missing_skills: list[str] = Field(default_factory=list)
    policy_issues: list[str] = Field(default_factory=list)
    missing_sub_goals: list[str] = Field(default_factory=list)
    reward_issues: list[str] = Field(default_factory=list)

    @property
    def ok(self) -> bool:
        return self.policy_ok and self.reward_ok

    def findings(self) -> list[str]:
        out = []
        if not self.policy_ok:
            out += [f"robot_policy does not implement the skill: {s}" for s in self.missing_skills]
            out += [f"robot_policy: {s}" for s in self.policy_issues]
            if not (self.missing_skills or self.policy_issues):
                out.append("the review rejected robot_policy without giving a reason")
        if not self.reward_ok:
            out += [f"compute_reward does not check the sub-goal: {s}" for s in self.missing_sub_goals]
            out += [f"compute_reward: {s}" for s in self.reward_issues]
            if not (self.missing_sub_goals or self.reward_issues):
                out.append("the review rejected compute_reward without giving a reason")
        return out


def _parse_model(text: str, keys: tuple[str, ...], model: type[BaseModel], what: str):
    """The reply's JSON block (holding ``keys``) validated as ``model``; a mismatch is a format error."""
    data = extract_json(text, keys)
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ReplyFormatError(
            f"the {what} does not match the requested form ({validation_message(exc, limit=4)})"
        ) from None


def parse_analysis(text: str) -> ConstraintAnalysis:
    return _parse_model(text, ("basic_skills", "key_sub_goals"), ConstraintAnalysis, "analysis JSON")


def parse_plan(text: str) -> FunctionPlan:
    return _parse_model(text, ("basic_skills", "key_sub_goals"), FunctionPlan, "JSON block")


def parse_review(text: str) -> ReviewVerdict:
    return _parse_model(text, ("policy_ok", "reward_ok"), ReviewVerdict, "review JSON")


def parse_official_plan(text: str) -> FunctionPlan:
    data = extract_json(text, ("key_task_sub_goal", "basic_capabilities"))
    try:
        return FunctionPlan(basic_skills=data["basic_capabilities"], key_sub_goals=data["key_task_sub_goal"])
    except ValidationError as exc:
        raise ReplyFormatError(
            f"the json block does not match the requested form ({validation_message(exc, limit=4)})"
        ) from None


def parse_official_review(text: str) -> ReviewVerdict:
    """``{"review_output": [{"is_policy_function_ok": ..., "description": ...}, {"is_reward_function_ok": ...}]}``."""
    data = extract_json(text, ("review_output",))
    items = data["review_output"]
    if isinstance(items, dict):
        items = [items]
    if not isinstance(items, list):
        raise ReplyFormatError("review_output must be a list of objects")
    found: dict[str, tuple[bool, str]] = {}
    for item in items:
        if not isinstance(item, dict):
            continue
        for key, name in (("is_policy_function_ok", "policy"), ("is_reward_function_ok", "reward")):
            if key in item:
                verdict = as_bool(item[key])
                if verdict is None:
                    raise ReplyFormatError(f"{key} must be true or false, got {item[key]!r}")
                found[name] = (verdict, str(item.get("description", "")))
    missing = [k for k in ("policy", "reward") if k not in found]
    if missing:
        raise ReplyFormatError(f"review_output lacks is_{missing[0]}_function_ok")
    (p_ok, p_desc), (r_ok, r_desc) = found["policy"], found["reward"]
    return ReviewVerdict(
        policy_ok=p_ok,
        reward_ok=r_ok,
        policy_issues=[p_desc] if (p_desc and not p_ok) else [],
        reward_issues=[r_desc] if (r_desc and not r_ok) else [],
    )
