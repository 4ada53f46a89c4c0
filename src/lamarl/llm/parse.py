"""Parsing LLM replies: ``<think>`` sections, fenced code and JSON blocks, splitting code by function.

Model output is data, never code to evaluate here: JSON goes through :func:`json.loads`, Python through
:func:`ast.parse` only. Every failure is a :class:`ReplyFormatError` whose message is written to be sent
back to the model in a repair round.
"""

from __future__ import annotations

import ast
import functools
import json
import re
from collections.abc import Sequence
from dataclasses import dataclass

from lamarl.errors import LamarlError
from lamarl.functions.safety import AST_LOCK

PYTHON_TAGS = {"python", "py", "python3", "py3"}
#: imports of what the namespace already provides (``np``, ``math``); dropped rather than rejected
PROVIDED_IMPORTS = {("numpy", "np"), ("math", "math"), ("math", None), ("numpy", None)}


# CPython 3.11 races when threads build ASTs at once ("SystemError: AST constructor recursion depth
# mismatch", python/cpython#106905): every AST use that may run beside another thread holds AST_LOCK,
# the lock the safe loader also takes around its own parsing and compiling.


def _ast_locked(fn):
    @functools.wraps(fn)
    def locked(*args, **kwargs):
        with AST_LOCK:
            return fn(*args, **kwargs)

    return locked


class ReplyFormatError(LamarlError):
    """A reply does not have the requested form (no code, missing function, bad JSON, ...)."""


@dataclass(frozen=True)
class Block:
    lang: str  # lower-case info string ("" when untagged)
    body: str
    closed: bool


_THINK = re.compile(r"<think>.*?</think>", re.DOTALL | re.IGNORECASE)
_FENCE = re.compile(r"^[ \t]*(`{3,}|~{3,})[ \t]*([\w+-]*)[^\n]*$", re.MULTILINE)


def strip_think(text: str) -> str:
    """Remove ``<think>...</think>`` sections; a dangling ``</think>`` drops everything before it (servers
    that strip the opening tag), a dangling ``<think>`` everything after it."""
    text = _THINK.sub("", text)
    low = text.lower()
    if "</think>" in low:
        text = text[low.rindex("</think>") + len("</think>") :]
    elif "<think>" in low:
        text = text[: low.index("<think>")]
    return text.strip()


def fenced_blocks(text: str) -> list[Block]:
    """Fenced blocks in order. A fence closes at a line with the same fence characters; an unclosed last
    block runs to the end of the text."""
    blocks: list[Block] = []
    pos = 0
    while True:
        m = _FENCE.search(text, pos)
        if m is None:
            break
        fence, lang = m.group(1), m.group(2).lower()
        start = m.end() + 1
        close = re.compile(rf"^[ \t]*{re.escape(fence[0])}{{{len(fence)},}}[ \t]*$", re.MULTILINE)
        c = close.search(text, start)
        if c is None:
            blocks.append(Block(lang, text[start:], closed=False))
            break
        blocks.append(Block(lang, text[start : c.start()], closed=True))
        pos = c.end()
    return blocks


@_ast_locked
def extract_python(text: str, required: Sequence[str]) -> str:
    """The Python source that defines the ``required`` functions.

    Takes the Python-tagged fenced blocks (else untagged ones) that parse, and joins those defining
    something; without any fence, or with only a closing fence, the text from the first top-level ``def``
    on. Imports of numpy and math are dropped (the namespace provides ``np`` and ``math``).
    """
    text = strip_think(text)
    blocks = fenced_blocks(text)
    candidates = [b for b in blocks if b.body.strip() and b.lang in PYTHON_TAGS]
    candidates = candidates or [b for b in blocks if b.body.strip() and b.lang == ""]
    parsed, syntax = _parse_blocks(candidates)
    defining = [(b, t) for b, t in parsed if any(isinstance(n, ast.FunctionDef) for n in t.body)]
    if not defining:  # no usable fence: code in the prose (e.g. a closing fence without an opening one)
        bare = _bare_code(text)
        if bare is None and not candidates:
            raise ReplyFormatError("the reply contains no Python code; put the functions in a ```python fenced block")
        if bare is not None:
            more, more_syntax = _parse_blocks([Block("python", bare, closed=False)])
            defining = [(b, t) for b, t in more if any(isinstance(n, ast.FunctionDef) for n in t.body)]
            if not syntax:  # the bare code is the fenced code again: its error would be reported twice
                syntax += more_syntax
    if not defining:
        if syntax:
            raise ReplyFormatError("the Python code does not parse: " + "; ".join(syntax))
        raise ReplyFormatError("the Python code defines no function")
    source = "\n\n".join(_drop_provided_imports(b.body, t) for b, t in defining).strip() + "\n"
    names = [n.name for _, t in defining for n in t.body if isinstance(n, ast.FunctionDef)]
    missing = [r for r in required if r not in names]
    if missing:
        msg = f"the code does not define {', '.join(missing)} (it defines: {', '.join(names)})"
        if syntax:
            msg += "; another block does not parse: " + "; ".join(syntax)
        raise ReplyFormatError(msg)
    return source


def _parse_blocks(blocks: list[Block]) -> tuple[list[tuple[Block, ast.Module]], list[str]]:
    parsed, syntax = [], []
    for b in blocks:
        try:
            parsed.append((b, ast.parse(b.body)))
        except SyntaxError as exc:
            syntax.append(f"line {exc.lineno}: {exc.msg}" + (f" ({exc.text.strip()})" if exc.text else ""))
    return parsed, syntax


def _bare_code(text: str) -> str | None:
    m = re.search(r"^def \w+\s*\(", text, re.MULTILINE)
    if m is None:
        return None
    rest = text[m.start() :]
    end = re.search(r"^[ \t]*(`{3,}|~{3,})", rest, re.MULTILINE)
    return rest[: end.start()] if end else rest


def _drop_provided_imports(source: str, tree: ast.Module) -> str:
    lines = source.splitlines()
    drop: set[int] = set()
    for node in tree.body:
        if isinstance(node, ast.Import) and all((a.name, a.asname) in PROVIDED_IMPORTS for a in node.names):
            drop.update(range(node.lineno - 1, node.end_lineno))
    return "\n".join(line for i, line in enumerate(lines) if i not in drop)


@_ast_locked
def split_functions(source: str, entry_points: Sequence[str]) -> dict[str, str]:
    """One source per entry point: the module without the *other* entry points' definitions, so shared
    helpers and constants are kept in each. When an entry point is defined twice (a draft, then the
    final version), the last definition is kept. ``source`` must parse."""
    tree = ast.parse(source)
    lines = source.splitlines()
    spans: dict[str, list[tuple[int, int]]] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name in entry_points:
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            spans.setdefault(node.name, []).append((first - 1, node.end_lineno))
    missing = [e for e in entry_points if e not in spans]
    if missing:
        raise ReplyFormatError(f"the code does not define {', '.join(missing)}")
    out = {}
    for name in entry_points:
        skip: set[int] = set()
        for other, ranges in spans.items():
            for a, b in ranges if other != name else ranges[:-1]:
                skip.update(range(a, b))
        kept = [line for i, line in enumerate(lines) if i not in skip]
        out[name] = re.sub(r"\n{3,}", "\n\n", "\n".join(kept)).strip() + "\n"
    return out


@_ast_locked
def drop_stubs(source: str, names: Sequence[str]) -> str:
    """Remove top-level definitions of ``names`` whose body is only a docstring, ``pass`` or ``...``:
    models often copy the API stubs of the prompt, which would shadow the real APIs."""
    tree = ast.parse(source)
    lines = source.splitlines()
    skip: set[int] = set()
    for node in tree.body:
        if (
            isinstance(node, ast.FunctionDef)
            and node.name in names
            and all(
                isinstance(s, ast.Pass) or (isinstance(s, ast.Expr) and isinstance(s.value, ast.Constant))
                for s in node.body
            )
        ):
            first = min([node.lineno] + [d.lineno for d in node.decorator_list])
            skip.update(range(first - 1, node.end_lineno))
    if not skip:
        return source
    kept = [line for i, line in enumerate(lines) if i not in skip]
    return re.sub(r"\n{3,}", "\n\n", "\n".join(kept)).strip() + "\n"


def extract_json(text: str, required_keys: Sequence[str] = ()) -> dict:
    """The first JSON object in the reply that has ``required_keys``: ```json blocks first, then other
    fenced blocks, then balanced ``{...}`` spans of the prose. Parsed with :func:`json.loads` only."""
    text = strip_think(text)
    blocks = fenced_blocks(text)
    ordered = [b.body for b in blocks if b.lang == "json"] + [b.body for b in blocks if b.lang != "json"]
    errors: list[str] = []
    for body in ordered + _brace_spans(text):
        body = body.strip()
        if not body.startswith("{"):
            continue
        try:
            value = json.loads(body)
        except json.JSONDecodeError as exc:
            errors.append(f"{exc.msg} at line {exc.lineno} column {exc.colno}")
            continue
        if isinstance(value, dict) and all(k in value for k in required_keys):
            return value
        if isinstance(value, dict):
            errors.append(f"object without the keys {', '.join(k for k in required_keys if k not in value)}")
    want = f" with the keys {', '.join(required_keys)}" if required_keys else ""
    detail = f" ({'; '.join(dict.fromkeys(errors))})" if errors else ""
    raise ReplyFormatError(f"the reply contains no valid JSON object{want}{detail}; put it in a ```json block")


def _brace_spans(text: str) -> list[str]:
    """Top-level balanced ``{...}`` spans (string-aware), in order."""
    spans, depth, start, in_str, esc = [], 0, None, False, False
    for i, ch in enumerate(text):
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
            continue
        if ch == '"' and depth > 0:
            in_str = True
        elif ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}" and depth > 0:
            depth -= 1
            if depth == 0:
                spans.append(text[start : i + 1])
    return spans


def as_bool(value) -> bool | None:
    """A model's verdict value as a bool: ``true``/``"true"``/``"yes"`` -> True, ``"false"``/``"no"`` ->
    False, anything else -> None."""
    if isinstance(value, bool):
        return value
    if isinstance(value, str):
        v = value.strip().strip(".").lower()
        if v in {"true", "yes", "ok", "pass", "passed", "1"}:
            return True
        if v in {"false", "no", "fail", "failed", "0"}:
            return False
    return None
