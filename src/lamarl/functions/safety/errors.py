"""What a check can reject, and the limits it measures against (shared by the training path and the check)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from lamarl.errors import LamarlError

MAX_REASON_CHARS = 600


class FunctionError(LamarlError):
    """A generated function was rejected; ``str()`` is one line ``file:line: Kind: reason``."""

    def __init__(self, reason: str, line: int | None = None, filename: str | None = None) -> None:
        text = " ".join(str(reason).split())
        self.reason = text if len(text) <= MAX_REASON_CHARS else text[: MAX_REASON_CHARS - 3] + "..."
        self.line = line
        self.filename = filename
        super().__init__(self.reason)

    def __str__(self) -> str:
        where = self.filename or "<generated>"
        if self.line is not None:
            where += f":{self.line}"
        return f"{where}: {type(self).__name__}: {self.reason}"

    def __reduce__(self):
        return type(self), (self.reason, self.line, self.filename)


class UnsafeCode(FunctionError):
    """Rejected by static analysis (syntax error, disallowed construct, name or attribute)."""


class ContractViolation(FunctionError):
    """Wrong entry point or signature, or an output of the wrong shape/dtype, non-finite, reward not in
    {0, 1}, or non-deterministic."""


class Timeout(FunctionError):
    """Wall-clock or CPU time limit exceeded."""


class ResourceLimit(FunctionError):
    """Memory, output-size or file-size limit exceeded."""


class FunctionRuntimeError(FunctionError):
    """An exception raised inside the generated code (``line`` is the generated line)."""


class SandboxUnavailable(LamarlError):
    """The sandbox process itself could not start (an installation problem, not the generated code's fault)."""


#: the child reports errors by class name; the parent turns the name back into the class
ERROR_TYPES = {c.__name__: c for c in (UnsafeCode, ContractViolation, Timeout, ResourceLimit, FunctionRuntimeError)}


class Limits(BaseModel):
    """Limits of one :func:`~lamarl.functions.safety.check_functions` run (seconds, MiB of address space, output
    elements); :func:`~lamarl.functions.safety.compile_functions` takes its per-call defaults from here."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    wall_seconds: float = Field(10.0, gt=0)
    cpu_seconds: float = Field(8.0, gt=0)
    memory_mb: int = Field(1024, ge=64)
    max_output_elements: int = Field(10_000_000, ge=1)
