"""The error types (:mod:`lamarl.functions.safety.errors`): one line each, and they survive pickling."""

from __future__ import annotations

import pickle

from lamarl.functions.safety import FunctionError, FunctionRuntimeError


def test_errors_pickle_and_read_as_one_line():
    err = FunctionRuntimeError("ValueError: bad\nvalue", 7, "reward.py")
    again = pickle.loads(pickle.dumps(err))
    assert type(again) is FunctionRuntimeError and again.line == 7 and again.filename == "reward.py"
    assert str(again) == "reward.py:7: FunctionRuntimeError: ValueError: bad value"
    assert isinstance(err, FunctionError)


def test_long_reasons_are_cut():
    err = FunctionError("x" * 10_000)
    assert len(err.reason) == 600 and err.reason.endswith("...")
    assert str(err).startswith("<generated>: FunctionError: xxx")
