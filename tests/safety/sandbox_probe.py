"""Tests only: a sandboxed child that runs trusted, unvalidated code under the production hardening.

It shows what the OS layers stop, independently of the static layers; never pass generated code here. The
production child (:func:`lamarl.functions.safety.child.child_main`) has no such mode: :func:`probe_child`
starts this module's :func:`probe_main` in its place, through the same :func:`~lamarl.functions.safety.child.serve`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from lamarl.functions.safety import Limits
from lamarl.functions.safety.child import run_child, serve
from lamarl.functions.safety.oslayers import SRC_ROOT


def probe_child(code: str, limits: Limits = Limits(), *, seccomp: bool = True) -> dict:
    """Run ``code`` (it sets ``result`` to JSON-able data) in a sandboxed child; its layers, result, error."""
    run = run_child(
        {"probe": code, "seccomp": seccomp},
        limits,
        output_cap=1 << 20,
        entry="sandbox_probe:probe_main",
        path=(SRC_ROOT, str(Path(__file__).parent)),
    )
    report = {
        "layers": [],
        "notes": [],
        "result": None,
        "error": None,
        "returncode": run.returncode,
        "timed_out": run.timed_out,
        "stderr": run.stderr,
    }
    for kind, body in run.frames:
        obj = json.loads(body)
        if kind == b"L":
            report["layers"], report["notes"] = obj.get("layers", []), obj.get("notes", [])
        elif kind == b"R":
            report["result"], report["error"] = obj.get("probe"), obj.get("probe_error")
    return report


def probe_main() -> None:
    """The child's entry point (imported by the child's bootstrap, from this directory)."""
    import pickle

    payload = pickle.load(sys.stdin.buffer)
    serve(payload, _probe, seccomp=payload["seccomp"])


def _probe(payload: dict, send) -> None:
    scope: dict = {}
    try:
        exec(payload["probe"], scope)
        send(b"R", {"probe": scope.get("result")})
    except BaseException as e:  # noqa: BLE001 - reported to the test
        send(b"R", {"probe_error": f"{type(e).__name__}: {e}"})
