"""Layer 2, the minimal namespace (:mod:`lamarl.functions.safety.namespace`): facades and builtins."""

from __future__ import annotations

import pytest

from lamarl.functions.safety import namespace


def test_internal_importer_serves_numpy_only():
    # numpy's C code imports lazily through the generated code's builtins; nothing else may come through
    assert namespace._numpy_internal_import("numpy._core._methods") is None
    for name in ("os", "numpy.f2py", "numpy.ctypeslib", "subprocess"):
        with pytest.raises(ImportError):
            namespace._numpy_internal_import(name)


def test_facades_expose_their_list_only_and_are_read_only():
    np_facade = namespace.NP_FACADE
    assert np_facade.linalg.norm([3.0, 4.0]) == 5.0
    for name in ("f2py", "ctypeslib", "load", "random"):
        with pytest.raises(AttributeError, match="not available in generated code"):
            getattr(np_facade, name)
    with pytest.raises(AttributeError, match="read-only"):
        np_facade.zeros = None
    with pytest.raises(AttributeError, match="read-only"):
        namespace.MATH_FACADE.pi = 3


@pytest.mark.parametrize(
    "make",
    [
        lambda np: np.zeros((10**5, 10**4)),
        lambda np: np.full(10**9, 1.0),
        lambda np: np.arange(10**9),
        lambda np: np.linspace(0, 1, 10**9),
        lambda np: np.eye(10**5),
        lambda np: np.identity(10**5),
        lambda np: np.tile(np.ones(10**4), 10**5),
        lambda np: np.repeat(np.ones(10**4), 10**5),
    ],
)
def test_array_constructors_refuse_memory_bombs(make):
    with pytest.raises(MemoryError, match="refusing to create"):
        make(namespace.NP_FACADE)
