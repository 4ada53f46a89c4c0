"""A reward's sub-goal conditions by name, so that reflection can say which of them held and how often.

A reward may define, beside ``compute_reward``, a helper ``reward_conditions`` with the same arguments that
returns a dict *literal* mapping a name per key sub-goal to a boolean of the reward's shape; the reward is 1
exactly where all of them hold. The names are read from the source (no code runs), and each condition is
measured as a reward of its own: the reward's module with a ``compute_reward`` that returns that condition,
loaded and guarded like any generated reward (:func:`condition_bundles`). A reward without the helper has
no named conditions, which is not an error.
"""

from __future__ import annotations

import ast
from pathlib import Path

from lamarl.errors import LamarlError

CONDITIONS_FUNCTION = "reward_conditions"


class ConditionsError(LamarlError):
    """``reward_conditions`` is there but its names cannot be read."""


def _definition(tree: ast.Module, name: str) -> ast.FunctionDef | None:
    found = [n for n in tree.body if isinstance(n, ast.FunctionDef) and n.name == name]
    return found[-1] if found else None  # the last definition is the one that runs


def condition_names(reward_source: str) -> list[str]:
    """The names of ``reward_conditions``' dict literal, in order; [] when the reward has no such helper."""
    try:
        tree = ast.parse(reward_source)
    except SyntaxError as exc:
        raise ConditionsError(f"reward.py does not parse: {exc.msg} (line {exc.lineno})") from None
    node = _definition(tree, CONDITIONS_FUNCTION)
    if node is None:
        return []
    returns = [r for r in ast.walk(node) if isinstance(r, ast.Return)]
    names: list[str] | None = None
    for r in returns:
        if not isinstance(r.value, ast.Dict) or not all(
            isinstance(k, ast.Constant) and isinstance(k.value, str) for k in r.value.keys
        ):
            raise ConditionsError(
                f"{CONDITIONS_FUNCTION} (line {r.lineno}) must return a dict literal with a string name per "
                'sub-goal, e.g. return {"in_region": inside, "no_collision": ~collide}'
            )
        keys = [k.value for k in r.value.keys]
        if names is not None and keys != names:
            raise ConditionsError(f"{CONDITIONS_FUNCTION}'s returns name different conditions: {names} and {keys}")
        names = keys
    if not names:
        raise ConditionsError(f"{CONDITIONS_FUNCTION} returns no named condition")
    if len(set(names)) != len(names):
        raise ConditionsError(f"{CONDITIONS_FUNCTION} names a condition twice: {names}")
    return names


def condition_reward_source(reward_source: str, name: str, mode: str) -> str:
    """The reward module whose ``compute_reward`` is condition ``name`` (1 where it holds) or, with
    ``name`` None, the conjunction of every condition."""
    tree = ast.parse(reward_source)
    reward = _definition(tree, "compute_reward")
    args = ", ".join(a.arg for a in reward.args.args) if reward is not None else ("robot_id" if mode == "robot" else "")
    value = f"{CONDITIONS_FUNCTION}({args})"
    held = (
        f"np.asarray({value}[{name!r}], dtype=bool)"
        if name is not None
        else f"np.all(np.stack([np.asarray(c, dtype=bool) for c in {value}.values()]), axis=0)"
    )
    body = f"float(bool(np.all({held})))" if mode == "robot" else f"{held}.astype(np.float32)"
    return f"{reward_source.rstrip()}\n\n\ndef compute_reward({args}):\n    return {body}\n"


def condition_bundles(bundle_dir: str | Path, out_dir: str | Path) -> dict[str, Path]:
    """A reward-only bundle per named condition of ``bundle_dir``'s reward, written under ``out_dir``
    (``{}`` when the reward names none); load them with :func:`lamarl.functions.bundle.load_bundle`."""
    from lamarl.functions.bundle import read_meta, read_sources, write_bundle

    bundle_dir, out_dir = Path(bundle_dir), Path(out_dir)
    meta = read_meta(bundle_dir)
    _, reward = read_sources(bundle_dir)
    names = condition_names(reward)
    if not names:
        return {}
    bundles = {}
    for name in names:
        derived = meta.model_copy(
            update={"provenance": {"condition_of": str(bundle_dir), "condition": name, "author": "derived"}}
        )
        bundles[name] = write_bundle(
            out_dir / name,
            policy_source=None,
            reward_source=condition_reward_source(reward, name, meta.mode),
            meta=derived,
        )
    return bundles
