"""Layer 1, the AST allow-list: reject bad code before anything runs, with a precise, line-numbered reason.

Allowed node types only; no imports, classes, decorators, ``try``/``with``/``match``/``global``/``async``; no
name or string containing ``__``; attribute names from an explicit allow-list (curated numpy/math names and
harmless value methods, so no ``gi_frame``, ``ctypes``, ``tofile``, ``format`` ...); every loaded name bound
in the code, an API name or a safe builtin. The reasons feed the LLM repair loop, so they stay stable.
"""

from __future__ import annotations

import ast
import math
import threading

from lamarl.functions.api import ENTRY_POINTS, MODES
from lamarl.functions.safety.errors import ContractViolation, UnsafeCode
from lamarl.functions.safety.namespace import (
    FORBIDDEN_BUILTINS,
    LINALG_NAMES,
    MATH_NAMES,
    NUMPY_NAMES,
    RESERVED_NAMES,
    SAFE_BUILTINS,
    VALUE_ATTRS,
    namespace_names,
)

KIND_ENTRY = {"policy": "robot_policy", "reward": "compute_reward"}
#: held while this package converts source <-> AST (``ast.parse``, ``compile(tree)``): CPython 3.11 can fail
#: when threads build ASTs at once (python/cpython#106905). Other modules parsing code may share it.
AST_LOCK = threading.RLock()
MAX_SOURCE_CHARS = 200_000

_ALLOWED_NODES = (
    ast.Module,
    ast.FunctionDef,
    ast.arguments,
    ast.arg,
    ast.Return,
    ast.Assign,
    ast.AugAssign,
    ast.For,
    ast.While,
    ast.If,
    ast.Expr,
    ast.Pass,
    ast.Break,
    ast.Continue,
    ast.Raise,
    ast.Assert,
    ast.Delete,
    ast.BoolOp,
    ast.NamedExpr,
    ast.BinOp,
    ast.UnaryOp,
    ast.Lambda,
    ast.IfExp,
    ast.Dict,
    ast.Set,
    ast.ListComp,
    ast.SetComp,
    ast.DictComp,
    ast.GeneratorExp,
    ast.Compare,
    ast.Call,
    ast.keyword,
    ast.FormattedValue,
    ast.JoinedStr,
    ast.Constant,
    ast.Attribute,
    ast.Subscript,
    ast.Starred,
    ast.Name,
    ast.List,
    ast.Tuple,
    ast.Slice,
    ast.comprehension,
    ast.expr_context,
    ast.boolop,
    ast.operator,
    ast.unaryop,
    ast.cmpop,
)
_REJECT_HINTS = {
    ast.Import: "import statements are not allowed: np and math are already provided",
    ast.ImportFrom: "import statements are not allowed: np and math are already provided",
    ast.ClassDef: "class definitions are not allowed",
    ast.AsyncFunctionDef: "async functions are not allowed",
    ast.Await: "await is not allowed",
    ast.AsyncFor: "async for is not allowed",
    ast.AsyncWith: "async with is not allowed",
    ast.With: "with statements are not allowed",
    ast.Try: "try/except is not allowed (errors are reported to you instead)",
    ast.Global: "global statements are not allowed",
    ast.Nonlocal: "nonlocal statements are not allowed",
    ast.Yield: "generator functions (yield) are not allowed",
    ast.YieldFrom: "generator functions (yield from) are not allowed",
    ast.Match: "match statements are not allowed",
}
if hasattr(ast, "TryStar"):
    _REJECT_HINTS[ast.TryStar] = "try/except* is not allowed"


def _strip_annotations(tree: ast.Module) -> ast.Module:
    """Drop annotations: they are never executed, so ``-> np.ndarray`` or ``List[int]`` need no checking."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            node.returns = None
            a = node.args
            for arg in [*a.posonlyargs, *a.args, *a.kwonlyargs, a.vararg, a.kwarg]:
                if arg is not None:
                    arg.annotation = None
        for name in ("body", "orelse", "finalbody"):
            stmts = getattr(node, name, None)
            if isinstance(stmts, list):
                for i, stmt in enumerate(stmts):
                    if isinstance(stmt, ast.AnnAssign):
                        new = ast.Assign(targets=[stmt.target], value=stmt.value) if stmt.value else ast.Pass()
                        stmts[i] = ast.copy_location(new, stmt)
    return tree


def _bound_names(tree: ast.AST) -> set[str]:
    bound: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Name) and isinstance(node.ctx, (ast.Store, ast.Del)):
            bound.add(node.id)
        elif isinstance(node, ast.FunctionDef):
            bound.add(node.name)
        elif isinstance(node, ast.arg):
            bound.add(node.arg)
    return bound


def _is_name(node: ast.AST, name: str) -> bool:
    return isinstance(node, ast.Name) and node.id == name


def _attribute_error(node: ast.Attribute) -> str | None:
    attr = node.attr
    if attr.startswith("_"):
        return f"attribute '{attr}' is not allowed (names starting with '_' are blocked)"
    if isinstance(node.ctx, (ast.Store, ast.Del)):
        return f"assigning or deleting attribute '{attr}' is not allowed"
    if _is_name(node.value, "np"):
        if attr in NUMPY_NAMES or attr == "linalg":
            return None
        return (
            f"np.{attr} is not available (only a numeric subset of numpy is provided, no np.random or file/OS access)"
        )
    if isinstance(node.value, ast.Attribute) and node.value.attr == "linalg" and _is_name(node.value.value, "np"):
        return None if attr in LINALG_NAMES else f"np.linalg.{attr} is not available"
    if _is_name(node.value, "math"):
        return None if attr in MATH_NAMES else f"math.{attr} is not available"
    if attr not in VALUE_ATTRS:
        return f"attribute '{attr}' is not allowed"
    return None


def _parse(source: str, filename: str) -> ast.Module:
    if not isinstance(source, str):
        raise ContractViolation(f"source must be a string, got {type(source).__name__}", None, filename)
    if len(source) > MAX_SOURCE_CHARS:
        raise UnsafeCode(f"source is too long ({len(source)} characters, limit {MAX_SOURCE_CHARS})", None, filename)
    try:
        return ast.parse(source, filename=filename)
    except SyntaxError as e:
        raise UnsafeCode(f"syntax error: {e.msg}", e.lineno, filename) from None
    except (RecursionError, MemoryError, ValueError) as e:
        raise UnsafeCode(f"cannot parse: {type(e).__name__}: {e}", None, filename) from None


class _Rules(ast.NodeVisitor):
    """The allow-list, one ``visit_*`` per rule. Collects every problem; :func:`check_tree` reports the first.

    :func:`check_tree` hands it every node from ``ast.walk``, so ``generic_visit`` does not recurse: the walk is
    iterative and breadth-first, so long flat expressions do not hit the recursion limit and a parent is
    visited before its children (which take its line when they have none of their own).
    """

    def __init__(self, tree: ast.Module, mode: str) -> None:
        self.api = namespace_names(mode)
        self.known = _bound_names(tree) | set(SAFE_BUILTINS) | self.api | RESERVED_NAMES
        self.problems: list[tuple[int, bool, int, int, str]] = []
        self.lines: dict[int, int] = {}  # nodes without a position (withitem, comprehension) take their parent's line

    def bad(self, node: ast.AST, reason: str) -> None:
        # first in source order; of nested nodes starting at one place the innermost (``np.f2py`` of
        # ``np.f2py.subprocess.run``); nodes without their own position after the statement they are in
        own = getattr(node, "lineno", None)
        key = (
            own or self.lines.get(id(node), 0),
            own is None,
            getattr(node, "col_offset", 0),
            getattr(node, "end_col_offset", 0),
        )
        self.problems.append((*key, reason))

    def visit(self, node: ast.AST) -> None:
        """Any node type off the allow-list is rejected; the others go to their rule, if they have one."""
        line = getattr(node, "lineno", None) or self.lines.get(id(node), 0)
        for child in ast.iter_child_nodes(node):
            self.lines[id(child)] = getattr(child, "lineno", None) or line
        if isinstance(node, _ALLOWED_NODES):
            super().visit(node)
        else:
            self.bad(node, _REJECT_HINTS.get(type(node), f"{type(node).__name__} is not allowed"))

    def generic_visit(self, node: ast.AST) -> None:
        """No rule for this node type, and no recursion (see the class docstring)."""

    def visit_Module(self, node: ast.Module) -> None:
        """At module level only function definitions, a docstring and constant assignments."""
        for stmt in node.body:
            if isinstance(stmt, ast.FunctionDef):
                continue
            if (
                isinstance(stmt, ast.Expr)
                and isinstance(stmt.value, ast.Constant)
                and isinstance(stmt.value.value, str)
            ):
                continue  # docstring
            if isinstance(stmt, (ast.Assign, ast.Pass)):
                self._module_assignment(stmt)
                continue
            hint = _REJECT_HINTS.get(type(stmt))
            self.bad(
                stmt,
                hint
                or f"only function definitions and constant assignments are allowed at module level, not {type(stmt).__name__}",
            )

    def _module_assignment(self, stmt: ast.stmt) -> None:
        """A module constant may not shadow an API or a builtin, nor read an API (it depends on the state)."""
        for sub in ast.walk(stmt):
            if (
                isinstance(sub, ast.Name)
                and isinstance(sub.ctx, ast.Store)
                and (sub.id in self.api | set(SAFE_BUILTINS))
            ):
                self.bad(sub, f"module-level assignment to the reserved name '{sub.id}'")
            elif isinstance(sub, ast.Name) and isinstance(sub.ctx, ast.Load) and sub.id in self.api:
                self.bad(sub, f"'{sub.id}' is only available inside functions (it depends on the state); use it there")

    def visit_Name(self, node: ast.Name) -> None:
        """No dunder names, no rebinding of a facade, and every name read must be known."""
        if node.id.startswith("__"):
            self.bad(node, f"name '{node.id}' is not allowed (dunder names are blocked)")
        elif isinstance(node.ctx, ast.Store) and node.id in RESERVED_NAMES:
            self.bad(node, f"'{node.id}' is reserved (the provided module facade)")
        elif isinstance(node.ctx, ast.Load) and node.id not in self.known:
            if node.id in FORBIDDEN_BUILTINS:
                self.bad(node, f"'{node.id}' is not available in generated code")
            else:
                self.bad(node, f"unknown name '{node.id}' (not defined, not a basic API and not an allowed builtin)")

    def visit_Attribute(self, node: ast.Attribute) -> None:
        """Attribute names from the allow-list only (see :func:`_attribute_error`)."""
        reason = _attribute_error(node)
        if reason:
            self.bad(node, reason)

    def visit_Constant(self, node: ast.Constant) -> None:
        """No ``__`` inside strings either: ``"{0.__class__}".format(x)`` and friends."""
        value = node.value
        if (isinstance(value, str) and "__" in value) or (isinstance(value, bytes) and b"__" in value):
            self.bad(node, "string constants containing '__' are not allowed")

    def visit_FunctionDef(self, node: ast.FunctionDef) -> None:
        """No decorators (they run code at definition time), no dunder function names."""
        if node.decorator_list:
            self.bad(node.decorator_list[0], "decorators are not allowed")
        if node.name.startswith("__"):
            self.bad(node, f"function name '{node.name}' is not allowed")
        self._positional_only(node)

    def visit_Lambda(self, node: ast.Lambda) -> None:
        self._positional_only(node)

    def _positional_only(self, node: ast.FunctionDef | ast.Lambda) -> None:
        # positional-only parameters have shadowed guard names in other sandboxes (RestrictedPython, 2026)
        if node.args.posonlyargs:
            self.bad(node, "positional-only parameters are not allowed")

    def visit_arg(self, node: ast.arg) -> None:
        """Parameters follow the name rules: no dunders, no facade names."""
        if node.arg.startswith("__"):
            self.bad(node, f"parameter name '{node.arg}' is not allowed")
        elif node.arg in RESERVED_NAMES:
            self.bad(node, f"'{node.arg}' is reserved (the provided module facade)")

    def visit_comprehension(self, node: ast.comprehension) -> None:
        if node.is_async:
            self.bad(node, "async comprehensions are not allowed")

    def visit_Delete(self, node: ast.Delete) -> None:
        """``del`` of names and items only: deleting an attribute would change a shared object."""
        for target in node.targets:
            if isinstance(target, ast.Attribute):
                self.bad(target, "deleting attributes is not allowed")

    def visit_BinOp(self, node: ast.BinOp) -> None:
        """Constant integer bombs (see :func:`_constant_bomb`)."""
        reason = _constant_bomb(node)
        if reason:
            self.bad(node, reason)


def check_tree(tree: ast.Module, filename: str, mode: str) -> None:
    """Raise :class:`UnsafeCode` for the first disallowed construct (in source order)."""
    rules = _Rules(tree, mode)
    for node in ast.walk(tree):
        rules.visit(node)
    if rules.problems:
        line, *_, reason = min(rules.problems)
        raise UnsafeCode(reason, line or None, filename)


_HUGE = object()


def _const_int(node: ast.AST):
    """Value of a constant integer expression, ``_HUGE`` when it would exceed 10^4 bits, None if not constant."""
    if isinstance(node, ast.Constant):
        return node.value if isinstance(node.value, int) and not isinstance(node.value, bool) else None
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        v = _const_int(node.operand)
        return -v if isinstance(v, int) else v
    if not (isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Pow, ast.Mult, ast.Add, ast.Sub, ast.LShift))):
        return None
    a, b = _const_int(node.left), _const_int(node.right)
    if a is None or b is None:
        return None
    if a is _HUGE or b is _HUGE:
        return _HUGE
    bits = _result_bits(node.op, a, b)
    if bits > 10_000:
        return _HUGE
    try:
        value = {
            ast.Pow: lambda: a**b,
            ast.Mult: lambda: a * b,
            ast.Add: lambda: a + b,
            ast.Sub: lambda: a - b,
            ast.LShift: lambda: a << b,
        }[type(node.op)]()
    except (ValueError, ZeroDivisionError, OverflowError):
        return None
    return value if isinstance(value, int) else None


def _result_bits(op: ast.operator, a: int, b: int) -> float:
    if isinstance(op, ast.Pow):
        return b * math.log2(abs(a)) if b > 0 and abs(a) > 1 else 1
    if isinstance(op, ast.LShift):
        return a.bit_length() + max(b, 0)
    return a.bit_length() + b.bit_length()


def _constant_bomb(node: ast.BinOp) -> str | None:
    """Constant integer powers/shifts with absurdly large results: they run in C, ignoring signals, at any
    stage (also in-process at training time), so they are refused statically."""
    if not isinstance(node.op, (ast.Pow, ast.LShift)):
        return None
    a, b = _const_int(node.left), _const_int(node.right)
    if a is None or b is None:
        return None
    if a is _HUGE or b is _HUGE or _result_bits(node.op, a, b) > 100_000:
        return f"constant integer {'power' if isinstance(node.op, ast.Pow) else 'shift'} with a huge result"
    return None


def _entry_point(tree: ast.Module, filename: str, mode: str, kind: str) -> ast.FunctionDef:
    name = KIND_ENTRY[kind]
    params = ENTRY_POINTS[mode][name]
    wanted = f"{name}({', '.join(params)})"
    defs = [s for s in tree.body if isinstance(s, ast.FunctionDef) and s.name == name]
    if not defs:
        raise ContractViolation(
            f"missing function: the {kind} must define `def {wanted}:` at module level", None, filename
        )
    fn = defs[-1]
    a = fn.args
    got = f"{name}({ast.unparse(a)})"
    if a.vararg or a.kwarg or a.kwonlyargs or a.posonlyargs or a.defaults or len(a.args) != len(params):
        raise ContractViolation(f"wrong signature `{got}`: expected `{wanted}` ({mode} mode)", fn.lineno, filename)
    return fn


def _check_mode_kind(mode: str, kind: str) -> None:
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if kind not in KIND_ENTRY:
        raise ValueError(f"kind must be one of {tuple(KIND_ENTRY)}, got {kind!r}")


def validated(source: str, filename: str, mode: str, kind: str) -> tuple[ast.Module, int]:
    """Parse + allow-list + entry point; returns the annotation-free tree and the entry point's line."""
    _check_mode_kind(mode, kind)
    with AST_LOCK:
        tree = _strip_annotations(_parse(source, filename))
    try:
        check_tree(tree, filename, mode)
    except RecursionError:
        raise UnsafeCode("expressions are nested too deeply", None, filename) from None
    return tree, _entry_point(tree, filename, mode, kind).lineno


def validate_source(source: str, filename: str, mode: str, kind: str) -> None:
    """Static validation of one generated source (``kind``: ``"policy"`` or ``"reward"``).

    Raises :class:`UnsafeCode` (first disallowed construct, with its line) or :class:`ContractViolation`
    (missing entry point or wrong parameters, per :data:`lamarl.functions.api.ENTRY_POINTS`).
    """
    validated(source, filename, mode, kind)
