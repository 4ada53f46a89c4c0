"""Layer 3, the child process: a fresh ``python -I`` interpreter, its payload, its frames, its kill.

The parent (:func:`run_child`) starts the child with a scrubbed environment in a fresh temp dir as its own
process group, sends a pickled payload (parent to child only: the child's output is never unpickled), reads
capped output frames until the wall-clock deadline, then kills the group and reaps it. The child
(:func:`child_main`) hardens itself (:func:`~lamarl.functions.safety.oslayers.harden`) before any
generated code runs, and evaluates every function on every snapshot twice.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from lamarl.functions.safety.errors import FunctionError, Limits, SandboxUnavailable, Timeout
from lamarl.functions.safety.inprocess import Program, SandboxTimeout, changed_state, raise_timeout
from lamarl.functions.safety.oslayers import SRC_ROOT, harden

# Frames on the child's output pipe: 1-byte type, 4-byte big-endian length, payload.
#   L: JSON {"layers": [...], "notes": [...]}  (written before any generated code runs)
#   P: JSON {"kind", "pass", "snapshot"}      (evaluation started: attributes a kill to a function)
#   R: JSON result record; A: float64 array bytes belonging to the preceding R record
_FRAME_HEADER = struct.Struct(">cI")


def _frame(kind: bytes, payload: bytes) -> bytes:
    return _FRAME_HEADER.pack(kind, len(payload)) + payload


#: the child's ``send(kind, obj)``: JSON-encodes ``obj`` unless it is already bytes
Send = Callable[[bytes, object], None]


def child_main() -> None:
    """The production child: evaluate the payload's generated functions (see :func:`serve`)."""
    import pickle

    serve(pickle.load(sys.stdin.buffer), _evaluate)  # from the trusted parent


def serve(payload: dict, work: Callable[[dict, Send], None], *, seccomp: bool = True) -> None:
    """Child side: harden this process, report its layers (frame L), run ``work(payload, send)`` under the
    payload's time budget, and exit. Tests serve their own ``work`` through the same hardening."""
    import warnings

    layers, notes, out_fd = harden(payload["limits"], seccomp=seccomp)
    out = os.fdopen(out_fd, "wb", buffering=0)

    def send(kind: bytes, obj) -> None:
        out.write(_frame(kind, obj if isinstance(obj, bytes) else json.dumps(obj).encode()))

    send(b"L", {"layers": layers, "notes": notes})
    warnings.simplefilter("ignore")
    signal.signal(signal.SIGALRM, raise_timeout)
    signal.signal(signal.SIGPROF, raise_timeout)
    signal.setitimer(signal.ITIMER_REAL, max(0.2, payload["wall_budget"] - 0.6))
    used = time.process_time()
    signal.setitimer(signal.ITIMER_PROF, max(0.2, payload["limits"]["cpu_seconds"] - used - 0.3))
    work(payload, send)
    signal.setitimer(signal.ITIMER_REAL, 0)
    signal.setitimer(signal.ITIMER_PROF, 0)
    out.close()
    os._exit(0)


def _error_record(e: FunctionError) -> dict:
    return {"status": "error", "type": type(e).__name__, "reason": e.reason, "line": e.line}


def _evaluate(payload: dict, send: Send) -> None:
    """Load each program, then run every program on every snapshot twice (the second time with robots in
    reverse order: a deterministic function of the state does not care), streaming one record per call."""
    mode, snapshots = payload["mode"], payload["snapshots"]
    max_elements = payload["limits"]["max_output_elements"]
    programs: dict[str, Program] = {}
    baseline: dict[str, dict] = {}
    record: dict = {}
    try:
        for kind, (source, filename) in payload["sources"].items():
            record = {"kind": kind, "pass": -1, "snapshot": -1}
            send(b"P", record)
            try:
                programs[kind] = Program(source, filename, mode, kind, wall_seconds=None, max_elements=max_elements)
                baseline[kind] = programs[kind].state()
            except FunctionError as e:
                send(b"R", {**record, **_error_record(e)})
                if isinstance(e, Timeout):
                    return
        for pass_index in (0, 1):
            for k, snapshot in enumerate(snapshots):
                for kind in list(programs):
                    record = {"kind": kind, "pass": pass_index, "snapshot": k}
                    send(b"P", record)
                    start = time.perf_counter()
                    try:
                        values = programs[kind].raw(snapshot, reverse=pass_index == 1)
                    except FunctionError as e:
                        send(b"R", {**record, **_error_record(e)})
                        if isinstance(e, Timeout):
                            return  # the time budget is spent: stop, blaming nobody else
                        del programs[kind]
                        continue
                    values = np.ascontiguousarray(values, dtype="<f8")
                    send(
                        b"R",
                        {**record, "status": "ok", "shape": list(values.shape), "seconds": time.perf_counter() - start},
                    )
                    send(b"A", values.tobytes())
        for kind, program in programs.items():  # hidden state that did not (yet) change an output
            changed = changed_state(baseline[kind], program.state())
            if changed:
                reason = f"keeps state between calls: {changed.split()[0]!r} changed; the functions must be pure"
                send(
                    b"R",
                    {
                        "kind": kind,
                        "pass": -1,
                        "snapshot": -1,
                        "status": "error",
                        "type": "ContractViolation",
                        "reason": reason,
                        "line": program.def_line,
                    },
                )
    except SandboxTimeout:  # the alarm fired in harness code between calls
        send(b"R", {**record, "status": "error", "type": "Timeout", "reason": "time limit exceeded", "line": None})


def _read_frames(data: bytes) -> list[tuple[bytes, bytes]]:
    frames, pos = [], 0
    while pos + _FRAME_HEADER.size <= len(data):
        kind, length = _FRAME_HEADER.unpack_from(data, pos)
        pos += _FRAME_HEADER.size
        if pos + length > len(data):
            break  # truncated by a kill
        frames.append((kind, data[pos : pos + length]))
        pos += length
    return frames


def _child_env() -> dict[str, str]:
    env = {
        "PATH": "/usr/bin:/bin",
        "LANG": "C.UTF-8",
        "OPENBLAS_NUM_THREADS": "1",
        "OMP_NUM_THREADS": "1",
        "MKL_NUM_THREADS": "1",
    }
    for key in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if key in os.environ:
            env[key] = os.environ[key]
    return env


@dataclass
class ChildRun:
    """What the parent saw of one child: its complete frames, how it ended, and its stderr."""

    frames: list[tuple[bytes, bytes]]
    returncode: int | None
    timed_out: bool
    output_exceeded: bool
    cpu_seconds: float
    wall_seconds: float
    stderr: str


def run_child(
    payload: dict,
    limits: Limits,
    output_cap: int,
    *,
    entry: str = f"{__name__}:child_main",
    path: Sequence[str] = (SRC_ROOT,),
) -> ChildRun:
    """Start the sandbox interpreter, exchange data under the wall-clock deadline, kill and reap it.

    ``entry`` (``module:function``, importable from ``path``) is the child's main: :func:`child_main`, or a
    test's own child (which, like the production one, should run under :func:`serve`).
    """
    import pickle

    start = time.monotonic()
    deadline = start + limits.wall_seconds
    module, function = entry.split(":")
    bootstrap = f"import sys; sys.path[:0] = {list(path)!r}; from {module} import {function}; {function}()"
    payload = {**payload, "limits": limits.model_dump(), "wall_budget": limits.wall_seconds - 0.3}
    data_in = pickle.dumps(payload, protocol=pickle.HIGHEST_PROTOCOL)
    workdir = tempfile.mkdtemp(prefix="lamarl-sandbox-")
    try:
        try:
            proc = subprocess.Popen(
                [sys.executable, "-I", "-B", "-c", bootstrap, f"lamarl-sandbox-of-{os.getpid()}"],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                cwd=workdir,
                env=_child_env(),
                close_fds=True,
                start_new_session=True,
            )
        except OSError as e:
            raise SandboxUnavailable(f"cannot start the sandbox interpreter {sys.executable}: {e}") from e
        reaped = False
        try:
            out, err, timed_out, exceeded = _exchange(proc, data_in, deadline, output_cap)
            returncode, cpu = _reap(proc, 0.0 if (timed_out or exceeded) else deadline + 1.0)
            reaped = True
        finally:
            if not reaped:  # interrupted (e.g. KeyboardInterrupt): leave nothing running
                _reap(proc, 0.0)
            for stream in (proc.stdin, proc.stdout, proc.stderr):
                if not stream.closed:
                    stream.close()
        return ChildRun(
            _read_frames(out),
            returncode,
            timed_out,
            exceeded,
            cpu,
            time.monotonic() - start,
            err.decode("utf-8", "replace"),
        )
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


def _exchange(
    proc: subprocess.Popen, data_in: bytes, deadline: float, output_cap: int
) -> tuple[bytes, bytes, bool, bool]:
    """Write the payload and read stdout (at most ``output_cap`` bytes) and stderr (first 64 KiB) until EOF,
    the deadline, or shortly after the child exits (a grandchild may hold the pipes open).
    Returns (stdout, stderr, timed_out, output_exceeded)."""
    out, err = bytearray(), bytearray()
    view, written = memoryview(data_in), 0
    open_readers, drain_until = 2, None
    os.set_blocking(proc.stdin.fileno(), False)
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdin, selectors.EVENT_WRITE)
        sel.register(proc.stdout, selectors.EVENT_READ)
        sel.register(proc.stderr, selectors.EVENT_READ)
        while open_readers:
            now = time.monotonic()
            if drain_until is None and _exited(proc.pid):
                drain_until = now + 0.2
            if drain_until is not None and now > drain_until:
                break
            if now >= deadline:
                return bytes(out), bytes(err), True, False
            events = sel.select(timeout=min(deadline - now, 0.05 if drain_until else 0.25))
            if not events and drain_until is not None:
                break
            for key, _ in events:
                if key.fileobj is proc.stdin:
                    try:
                        written += os.write(proc.stdin.fileno(), view[written : written + 65536])
                    except OSError:  # the child stopped reading (it died): nothing more to send
                        written = len(view)
                    if written >= len(view):
                        sel.unregister(proc.stdin)
                        proc.stdin.close()
                    continue
                chunk = os.read(key.fileobj.fileno(), 1 << 20)
                if not chunk:
                    sel.unregister(key.fileobj)
                    open_readers -= 1
                elif key.fileobj is proc.stdout:
                    out += chunk
                    if len(out) > output_cap:
                        return bytes(out), bytes(err), False, True
                elif len(err) < 65536:
                    err += chunk
    return bytes(out), bytes(err), False, False


def _exited(pid: int) -> bool:
    """Whether the child has exited, without reaping it."""
    try:
        return os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None
    except ChildProcessError:
        return True


def _reap(proc: subprocess.Popen, deadline: float) -> tuple[int | None, float]:
    """Wait (without reaping) until the child exits or ``deadline``, kill its process group, then reap it.

    Killing before reaping keeps the group id from being reused; it also removes any grandchildren.
    """
    while time.monotonic() < deadline and not _exited(proc.pid):
        time.sleep(0.005)
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    try:
        _, status, usage = os.wait4(proc.pid, 0)
    except ChildProcessError:
        return proc.returncode, 0.0
    proc.returncode = os.waitstatus_to_exitcode(status)
    return proc.returncode, usage.ru_utime + usage.ru_stime
