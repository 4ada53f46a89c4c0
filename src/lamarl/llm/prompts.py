"""Prompts built from named, versioned parts.

Every part has a name and a version; a prompt records which parts (and versions) it was built from, and
the bundle's provenance keeps that record, so a result can be traced to the exact wording. Bump a part's
version whenever its text changes. The basic-API part is rendered from the API code
(:func:`lamarl.functions.api.render_api_section`); its version is the hash of the rendered text.

Two protocols:

* ``stages`` (default, the paper's Fig. 2a): constraint analysis (the CoT questions, answered as JSON),
  function generation, review (JSON verdict), repair rounds;
* ``official``: the authors' two calls (docs/authors_code.md#llm-pipeline): one generation reply with "### Reasoning", a
  python block with both functions and a json block ``{"key_task_sub_goal", "basic_capabilities"}``, then
  one review reply ``{"review_output": [{"is_policy_function_ok"}, {"is_reward_function_ok"}]}``.

Ablations (Table II): ``no_cot`` drops the chain-of-thought questions (and, in ``stages``, the analysis
stage: the generation reply then lists its skills and sub-goals itself); ``no_api`` drops the API section.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lamarl.functions.api import ENTRY_POINTS, Mode, render_api_section
from lamarl.llm.client import Message, sha256_text
from lamarl.llm.tasks import TaskDefinition


@dataclass(frozen=True)
class PromptPart:
    name: str
    version: int | str
    text: str

    @property
    def ref(self) -> str:
        return f"{self.name}@{self.version}"


@dataclass
class Prompt:
    """Messages plus the parts they were built from (``{name: version}``)."""

    messages: list[Message]
    parts: dict[str, str] = field(default_factory=dict)

    def add(self, *parts: PromptPart) -> None:
        for p in parts:
            self.parts[p.name] = str(p.version)


# ---------------------------------------------------------------------------------------------- general parts
ROLE_STAGES = PromptPart(
    "role.stages",
    1,
    "You are an expert in robotics and multi-robot control. You design, in Python, the prior policy and the "
    "sparse reward function that a multi-agent reinforcement-learning method will use to train a robot swarm.",
)

COT_GENERAL = PromptPart(
    "cot.general",
    1,
    "\n".join(
        [
            "1. What constraints may the robots need to satisfy to complete the task?",
            "2. Which of these constraints are basic (simple conditions with few steps, such as collision "
            "avoidance) and which are complex (more steps and intricate conditions, such as exploration)?",
            "3. Based on the basic constraints, what basic skills should each robot have? (The prior policy "
            "will create one action per basic skill and combine them.)",
            "4. Based on the basic and complex constraints, what key sub-goals must hold for the task to be "
            "complete? (The reward will check one condition per sub-goal.)",
        ]
    ),
)

FORMAT_ANALYSIS = PromptPart(
    "format.analysis",
    1,
    "Answer the questions in order, briefly, then give the answers as one ```json block of exactly this "
    "form:\n```json\n"
    '{"constraints": [{"name": "...", "kind": "basic"}, {"name": "...", "kind": "complex"}],\n'
    ' "basic_skills": ["..."],\n'
    ' "key_sub_goals": ["..."]}\n```',
)

FORMAT_GENERATION = PromptPart(
    "format.generation",
    1,
    "Now write the functions. In robot_policy create one action per basic skill and return their "
    "combination; in compute_reward check one condition per key sub-goal and return 1 only when all of them "
    "hold. Reply with one ```python block that defines robot_policy and compute_reward (and any helper "
    "functions they use).",
)

FORMAT_GENERATION_PLAN = PromptPart(
    "format.generation_plan",
    1,
    "Reply with one ```python block that defines robot_policy and compute_reward (and any helper functions "
    "they use), then one ```json block listing what they implement:\n```json\n"
    '{"basic_skills": ["..."], "key_sub_goals": ["..."]}\n```',
)

REVIEW_ROLE = PromptPart(
    "role.review",
    1,
    "You review Python functions written for a robot-swarm task. Judge only what you are asked to check, "
    "and report concrete defects.",
)

REVIEW_TASK = PromptPart(
    "format.review",
    1,
    "Check (1) that robot_policy implements every expected basic skill as an action and returns their "
    "combination, and (2) that compute_reward checks every key sub-goal and returns 1 only when all of them "
    "hold (0 otherwise). Reply with one ```json block of exactly this form:\n```json\n"
    '{"policy_ok": true, "missing_skills": [], "policy_issues": [],\n'
    ' "reward_ok": true, "missing_sub_goals": [], "reward_issues": []}\n```\n'
    "Use false and list the missing items and issues when a check fails.",
)

REPAIR = PromptPart(
    "repair",
    1,
    "The functions were checked and have these problems:\n{problems}\n\nFix them. Reply with the complete "
    "corrected code: one ```python block that defines robot_policy and compute_reward (and any helpers).",
)

REPAIR_FORMAT = PromptPart(
    "repair.format",
    1,
    "Your reply could not be used: {problem}\nReply again in the requested format.",
)

REPAIR_LENGTH = PromptPart(
    "repair.length",
    1,
    "Your previous reply stopped at the {budget:,}-token budget before it was complete. Reply again, much "
    "shorter: no explanation, only what was asked for, in the requested format.",
)


def _contract(mode: Mode, with_api: bool) -> PromptPart:
    tools = "the basic APIs and constants above, " if with_api else ""
    if mode == "robot":
        text = (
            "Write two Python functions, each called for every robot in every state:\n"
            "- `robot_policy(robot_id)` returns the robot's active force, a numpy array of shape (2,) with each "
            "component in [-1, 1] (clip it);\n"
            "- `compute_reward(robot_id)` returns 1 when the robot has completed the task and 0 otherwise."
        )
    else:
        text = (
            "Write two Python functions over all robots of all environments at once (E environments, N robots "
            "each):\n"
            "- `robot_policy()` returns the active forces, a numpy array [E, N, 2] with each component in "
            "[-1, 1] (clip it);\n"
            "- `compute_reward()` returns a numpy array [E, N] holding 1 where a robot has completed the task "
            "and 0 elsewhere.\nWork on whole arrays and use the masks for padded entries."
        )
    text += (
        f"\nUse only {tools}`np` (numpy) and `math`, which are already available (write no imports), and plain "
        "Python; helper functions are allowed; no classes, no file, network or system access."
    )
    return PromptPart(f"contract.{mode}{'' if with_api else '.no_api'}", 1, text)


def api_part(mode: Mode) -> PromptPart:
    text = render_api_section(mode)
    return PromptPart(f"api.{mode}", sha256_text(text)[:12], text)


def task_parts(task: TaskDefinition) -> tuple[PromptPart, PromptPart, PromptPart, PromptPart]:
    """Environment, task description, task-specific CoT questions, notes."""
    v = task.version
    first = len(COT_GENERAL.text.splitlines()) + 1
    cot = "\n".join(f"{first + i}. {q}" for i, q in enumerate(task.cot_questions))
    notes = "\n".join(f"- {n}" for n in task.notes)
    return (
        PromptPart(f"environment.{task.name}", v, task.environment),
        PromptPart(f"task.{task.name}", v, task.task),
        PromptPart(f"cot.{task.name}", v, cot),
        PromptPart(f"notes.{task.name}", v, notes),
    )


def _sections(*items: tuple[str, str]) -> str:
    return "\n\n".join(f"## {title}\n{body}" for title, body in items if body)


# ---------------------------------------------------------------------------------------------- stages protocol
def stages_opening(task: TaskDefinition, mode: Mode, *, no_cot: bool, no_api: bool) -> Prompt:
    """The first messages of the generation conversation: the analysis request (CoT) or, with ``no_cot``,
    directly the generation request."""
    env, desc, cot, notes = task_parts(task)
    contract = _contract(mode, with_api=not no_api)
    api = None if no_api else api_part(mode)
    prompt = Prompt([])
    prompt.add(ROLE_STAGES, env, desc, notes, contract)
    if api is not None:
        prompt.add(api)
    sections = [
        ("Environment", env.text),
        ("Task", desc.text),
        ("Basic APIs", api.text if api else ""),
        ("Functions to write", contract.text),
        ("Notes", notes.text),
    ]
    if no_cot:
        prompt.add(FORMAT_GENERATION_PLAN)
        sections.append(("Output", FORMAT_GENERATION_PLAN.text))
    else:
        prompt.add(COT_GENERAL, cot, FORMAT_ANALYSIS)
        sections.append(("Analyse the task first", COT_GENERAL.text + "\n" + cot.text + "\n\n" + FORMAT_ANALYSIS.text))
    prompt.messages = [
        {"role": "system", "content": ROLE_STAGES.text},
        {"role": "user", "content": _sections(*sections)},
    ]
    return prompt


def generation_request() -> Message:
    return {"role": "user", "content": FORMAT_GENERATION.text}


def repair_request(problems: list[str]) -> Message:
    return {"role": "user", "content": REPAIR.text.format(problems="\n".join(f"- {p}" for p in problems))}


def format_repair_request(problem: str) -> Message:
    return {"role": "user", "content": REPAIR_FORMAT.text.format(problem=problem)}


def length_repair_request(budget: int) -> Message:
    return {"role": "user", "content": REPAIR_LENGTH.text.format(budget=budget)}


REFLECT = PromptPart(
    "reflect",
    1,
    "Revise the functions so that the trained swarm does the task better, guided by the measurements above: "
    "keep what works, change what the numbers show to be wrong. The learner, its settings and the "
    "measurements stay the same from round to round; only your functions change.\n"
    "Write the reward with one named condition per key sub-goal: define `reward_conditions` with the same "
    "arguments as compute_reward, returning a dict literal that maps a short snake_case name per sub-goal to "
    "a boolean value of the reward's shape, and make compute_reward return 1 exactly where all of them hold "
    "(0 elsewhere). The conditions are measured by name in the next round.\n"
    "Reply with one ```python block that defines robot_policy, compute_reward and reward_conditions (and any "
    "helper functions they use), then one ```json block listing what they implement:\n```json\n"
    '{"basic_skills": ["..."], "key_sub_goals": ["..."]}\n```',
)


def reflection_prompt(
    task: TaskDefinition,
    mode: Mode,
    previous: tuple[str | None, str],
    plan,
    feedback: str,
) -> Prompt:
    """One self-contained request for revised functions (reflection): the structured prompt of a generation
    without its analysis questions, the present functions with their skills and sub-goals, the measurements
    of training them (``feedback``, markdown), and the revision request."""
    env, desc, _, notes = task_parts(task)
    contract = _contract(mode, with_api=True)
    api = api_part(mode)
    prompt = Prompt([])
    prompt.add(ROLE_STAGES, env, desc, notes, contract, api, REFLECT)
    policy, reward = previous
    code = "\n\n".join(f"```python\n{src.strip()}\n```" for src in (policy, reward) if src)
    prompt.messages = [
        {"role": "system", "content": ROLE_STAGES.text},
        {
            "role": "user",
            "content": _sections(
                ("Environment", env.text),
                ("Task", desc.text),
                ("Basic APIs", api.text),
                ("Functions to write", contract.text),
                ("Notes", notes.text),
                ("The present functions", code),
                ("Their basic skills", _enumerate(list(plan.basic_skills))),
                ("Their key sub-goals", _enumerate(list(plan.key_sub_goals))),
                ("What training them gave", feedback.strip()),
                ("Revise them", REFLECT.text),
            ),
        },
    ]
    return prompt


def _enumerate(items: list[str]) -> str:
    return "\n".join(f"{i}. {s}" for i, s in enumerate(items, 1)) or "(none given)"


def review_prompt(
    basic_skills: list[str],
    key_sub_goals: list[str],
    policy_source: str,
    reward_source: str,
    mode: Mode,
    *,
    no_api: bool,
) -> Prompt:
    prompt = Prompt([])
    prompt.add(REVIEW_ROLE, REVIEW_TASK)
    api = None if no_api else api_part(mode)
    if api is not None:
        prompt.add(api)
    user = _sections(
        ("Expected basic skills", _enumerate(basic_skills)),
        ("Key task sub-goals", _enumerate(key_sub_goals)),
        ("Basic APIs the functions may call", api.text if api else ""),
        ("Functions", f"```python\n{policy_source.strip()}\n```\n\n```python\n{reward_source.strip()}\n```"),
        ("Your check", REVIEW_TASK.text),
    )
    prompt.messages = [{"role": "system", "content": REVIEW_ROLE.text}, {"role": "user", "content": user}]
    return prompt


# ---------------------------------------------------------------------------------------------- official protocol
OFFICIAL_ROLE = PromptPart(
    "official.role",
    1,
    "You are a reward engineer and robotics expert. Write a reward function `compute_reward` that returns 1 "
    "when the robot has completed the task and 0 otherwise, and a prior policy `robot_policy` that gives the "
    "robots the basic capabilities the task needs.",
)
OFFICIAL_REASONING = PromptPart(
    "official.reasoning",
    1,
    "Work through the following considerations, numbered, before writing code:",
)
OFFICIAL_REASONING_FREE = PromptPart("official.reasoning_free", 1, "Explain your design briefly before writing code.")
OFFICIAL_NOTES = PromptPart(
    "official.notes",
    1,
    "- Reason first, then write the code.\n- Follow the output format strictly.\n"
    "- compute_reward is evaluated for every robot; together its outputs form a 1 x n reward.",
)
OFFICIAL_REVIEW = PromptPart(
    "official.review",
    1,
    "You check code for a robot-swarm task: check that the policy function implements each expected basic "
    "skill, and that the reward function evaluates each key task sub-goal. Answer with one ```json block:\n"
    "```json\n"
    '{"review_output": [{"is_policy_function_ok": "true/false", "description": "..."},\n'
    '                   {"is_reward_function_ok": "true/false", "description": "..."}]}\n```',
)


def _official_skeleton(mode: Mode) -> str:
    args = {name: ", ".join(a) for name, a in ENTRY_POINTS[mode].items()}
    who = "robot `robot_id`" if mode == "robot" else "every robot (array [E, N])"
    force = "(2,)" if mode == "robot" else "[E, N, 2]"
    return (
        "```python\n"
        f"def compute_reward({args['compute_reward']}):\n"
        f'    """Return 1 if {who} has completed the task, else 0."""\n    ...\n\n'
        f"def robot_policy({args['robot_policy']}):\n"
        f'    """Return the active force {force}, each component in [-1, 1]."""\n    ...\n'
        "```\n```json\n"
        '{"key_task_sub_goal": ["..."], "basic_capabilities": ["..."]}\n```'
    )


def official_generation_prompt(task: TaskDefinition, mode: Mode, *, no_cot: bool, no_api: bool) -> Prompt:
    env, desc, cot, notes = task_parts(task)
    api = None if no_api else api_part(mode)
    prompt = Prompt([])
    prompt.add(env, desc, OFFICIAL_ROLE, OFFICIAL_NOTES, notes)
    if api is not None:
        prompt.add(api)
    if no_cot:
        prompt.add(OFFICIAL_REASONING_FREE)
        reasoning = OFFICIAL_REASONING_FREE.text
    else:
        prompt.add(OFFICIAL_REASONING, COT_GENERAL, cot)
        reasoning = f"{OFFICIAL_REASONING.text}\n{COT_GENERAL.text}\n{cot.text}"
    skeleton = PromptPart(f"official.skeleton.{mode}", 1, _official_skeleton(mode))
    prompt.add(skeleton)
    output = f"### Reasoning\n{reasoning}\n\n### Code\n{skeleton.text}"
    user = _sections(
        ("Environment description", env.text),
        ("Task description", desc.text),
        ("Robot APIs", f"The robot can call these functions:\n{api.text}" if api else ""),
        ("Role", OFFICIAL_ROLE.text),
        ("Output format", output),
        ("Notes", OFFICIAL_NOTES.text + ("\n" + notes.text if notes.text else "")),
    )
    prompt.messages = [{"role": "user", "content": user}]
    return prompt


def official_review_prompt(basic_capabilities: list[str], key_sub_goals: list[str], code: str) -> Prompt:
    prompt = Prompt([])
    prompt.add(OFFICIAL_REVIEW)
    user = _sections(
        ("Role and output format", OFFICIAL_REVIEW.text),
        ("Expected basic skills", _enumerate(basic_capabilities)),
        ("Key task sub-goals", _enumerate(key_sub_goals)),
        ("Code", f"```python\n{code.strip()}\n```"),
    )
    prompt.messages = [{"role": "user", "content": user}]
    return prompt
