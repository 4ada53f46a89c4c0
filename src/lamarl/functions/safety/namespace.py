"""Layer 2, the minimal namespace: what generated code can name.

``np`` and ``math`` are read-only *facades* over an explicit list of numeric functions, never the modules
(``np.f2py.subprocess`` and ``np.ctypeslib.ctypes`` reach the OS without a single underscore); the array
constructors refuse memory bombs. The name lists here are also the static allow-list's (:mod:`.static`).
"""

from __future__ import annotations

import importlib
import math

import numpy as np

from lamarl.functions.api import CONSTANTS_DOC, api_names

NUMPY_NAMES = tuple(
    """array asarray copy zeros zeros_like ones ones_like full full_like arange linspace eye identity where
    clip sqrt square cbrt exp log log1p log2 log10 abs absolute fabs sum mean median std var prod min max amin
    amax minimum maximum fmin fmax argmin argmax argsort sort partition argpartition dot matmul inner outer
    einsum stack vstack hstack column_stack concatenate expand_dims squeeze reshape transpose swapaxes moveaxis
    broadcast_to broadcast_arrays tile repeat any all isfinite isnan isinf nan_to_num pi e inf nan float64
    float32 int64 int32 bool_ cos sin tan arccos arcsin arctan arctan2 sinh cosh tanh hypot sign copysign round
    around floor ceil trunc cumsum cumprod diff take take_along_axis put_along_axis count_nonzero nonzero
    flatnonzero argwhere unique logical_and logical_or logical_not logical_xor newaxis power divide true_divide
    multiply add subtract mod remainder floor_divide negative reciprocal deg2rad rad2deg degrees radians isclose
    allclose array_equal atleast_1d atleast_2d meshgrid diag trace tril triu searchsorted interp nanmin nanmax
    nanmean nansum average percentile quantile bincount flip roll finfo less greater equal not_equal less_equal
    greater_equal heaviside""".split()
)
LINALG_NAMES = ("norm", "det", "inv", "solve", "pinv", "eig", "eigh", "eigvals", "svd", "matrix_rank", "lstsq")
MATH_NAMES = tuple(
    """sqrt exp log log2 log10 log1p expm1 sin cos tan asin acos atan atan2 sinh cosh tanh hypot dist pi e tau
    inf nan isfinite isnan isinf isclose floor ceil trunc fabs copysign degrees radians fsum fmod pow""".split()
)
# Methods/attributes of values (arrays, lists, dicts, sets, numpy scalars, finfo) that reveal nothing of the
# interpreter. Deliberately absent: base, data, ctypes, view, flat, flags, setflags, tofile, tobytes, dump(s),
# getfield/setfield, format/format_map, mro, type, every frame/generator/traceback/code attribute.
VALUE_ATTRS = frozenset(
    """T shape ndim size dtype real imag copy reshape flatten ravel squeeze transpose swapaxes astype sum mean
    std var prod min max argmin argmax argsort sort clip round cumsum cumprod any all nonzero dot tolist item
    fill diagonal trace repeat take conj conjugate searchsorted is_integer append extend insert pop remove
    index count reverse clear get items keys values update setdefault add discard union intersection
    difference issubset issuperset eps tiny join split strip lower upper startswith endswith replace""".split()
)
# Creating an array larger than this is refused in-process (a memory bomb at training time).
MAX_CREATED_ELEMENTS = 100_000_000


def _facade(label: str, items: dict) -> object:
    """A read-only object exposing an explicit set of attributes (the ``np``/``math`` seen by generated code).

    It is the one instance of a class of its own whose attributes are the items, so that ``np.zeros`` is a plain
    attribute lookup (generated code names ``np`` a few times per robot and step); it has no instance state."""

    def missing(self, name: str):
        raise AttributeError(f"{label}.{name} is not available in generated code")

    def read_only(self, name, value):
        raise AttributeError("the facade is read-only")

    attributes = {name: staticmethod(value) for name, value in items.items()}
    attributes.update(
        __slots__=(),
        __getattr__=missing,
        __setattr__=read_only,
        __repr__=lambda self: f"<{label} (restricted)>",
    )
    return type("Facade", (), attributes)()


def _size_of(shape) -> int:
    if type(shape) is int:  # the common np.zeros(2), without the general conversion
        return shape
    dims = (shape,) if np.isscalar(shape) else tuple(shape)
    return math.prod(int(d) for d in dims)


def _check_created(n: int) -> None:
    if n > MAX_CREATED_ELEMENTS:
        raise MemoryError(f"refusing to create an array of {n} elements (limit {MAX_CREATED_ELEMENTS})")


def _guard_shape(fn):
    def guarded(shape, *args, **kwargs):
        _check_created(_size_of(shape))
        return fn(shape, *args, **kwargs)

    return guarded


def _guarded_arange(*args, **kwargs):
    nums = [a for a in args if np.isscalar(a)]
    if len(nums) == len(args) and 1 <= len(args) <= 3:
        start, stop, step = (0, args[0], 1) if len(args) == 1 else (args[0], args[1], args[2] if len(args) == 3 else 1)
        if step != 0:
            _check_created(max(0, math.ceil((float(stop) - float(start)) / float(step))))
    return np.arange(*args, **kwargs)


def _guarded_linspace(start, stop, num=50, *args, **kwargs):
    _check_created(int(num))
    return np.linspace(start, stop, num, *args, **kwargs)


def _guarded_eye(n, m=None, *args, **kwargs):
    _check_created(int(n) * int(n if m is None else m))
    return np.eye(n, m, *args, **kwargs)


def _guarded_tile(a, reps):
    _check_created(np.size(a) * _size_of(reps))
    return np.tile(a, reps)


def _guarded_repeat(a, repeats, axis=None):
    if np.ndim(repeats) == 0:
        n = np.size(a) * int(repeats)
    else:
        n = int(np.sum(repeats)) * (1 if axis is None else np.size(a) // max(1, np.shape(a)[axis]))
    _check_created(n)
    return np.repeat(a, repeats, axis=axis)


def _make_numpy_facade() -> object:
    items = {n: getattr(np, n) for n in NUMPY_NAMES}
    items.update(
        zeros=_guard_shape(np.zeros),
        ones=_guard_shape(np.ones),
        full=_guard_shape(np.full),
        arange=_guarded_arange,
        linspace=_guarded_linspace,
        eye=_guarded_eye,
        identity=lambda n, *a, **k: _guarded_eye(n, None, *a, **k),
        tile=_guarded_tile,
        repeat=_guarded_repeat,
        linalg=_facade("np.linalg", {n: getattr(np.linalg, n) for n in LINALG_NAMES}),
    )
    return _facade("np", items)


NP_FACADE = _make_numpy_facade()
MATH_FACADE = _facade("math", {n: getattr(math, n) for n in MATH_NAMES})


def _no_print(*args, **kwargs) -> None:
    """``print`` is accepted and ignored (no output channel for generated code)."""


_IMPORT_DENIED = ("numpy.f2py", "numpy.ctypeslib", "numpy.testing", "numpy.distutils", "numpy._pyinstaller")


def _numpy_internal_import(name, globals=None, locals=None, fromlist=(), level=0):
    """``__import__`` for numpy's own lazy imports from C (e.g. ``ndarray.sum(axis=...)`` first loads
    ``numpy._core._methods``): ``PyImport_Import`` looks ``__import__`` up in the builtins of the *calling*
    frame, i.e. the generated code's. Generated code cannot name it (dunder); it imports numpy internals
    only and returns None (the C caller reads ``sys.modules`` itself), so it hands out no module."""
    if level != 0 or not name.startswith("numpy.") or name.startswith(_IMPORT_DENIED):
        raise ImportError(f"import of {name!r} is not allowed")
    importlib.import_module(name)


SAFE_BUILTINS = {
    "abs": abs,
    "min": min,
    "max": max,
    "sum": sum,
    "len": len,
    "range": range,
    "enumerate": enumerate,
    "zip": zip,
    "map": map,
    "filter": filter,
    "float": float,
    "int": int,
    "bool": bool,
    "list": list,
    "tuple": tuple,
    "dict": dict,
    "set": set,
    "frozenset": frozenset,
    "round": round,
    "sorted": sorted,
    "reversed": reversed,
    "any": any,
    "all": all,
    "divmod": divmod,
    "pow": pow,
    "next": next,
    "iter": iter,
    "str": str,
    "slice": slice,
    "print": _no_print,
    "__import__": _numpy_internal_import,
    "ValueError": ValueError,
    "RuntimeError": RuntimeError,
    "ZeroDivisionError": ZeroDivisionError,
    "IndexError": IndexError,
    "AssertionError": AssertionError,
    "Exception": Exception,
}
FORBIDDEN_BUILTINS = frozenset(
    """exec eval compile open getattr setattr delattr hasattr globals locals vars __import__ input breakpoint help
    dir type object super memoryview isinstance issubclass id hash chr ord format classmethod staticmethod property
    exit quit bytearray callable repr ascii __builtins__ __loader__ __spec__""".split()
)
RESERVED_NAMES = frozenset({"np", "math"})


def namespace_names(mode: str) -> frozenset[str]:
    """The basic APIs and constants of ``mode``: known names inside functions, reserved at module level."""
    return frozenset(api_names(mode)) | frozenset(CONSTANTS_DOC)
