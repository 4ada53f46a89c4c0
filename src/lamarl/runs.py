"""Runs are directories: one owner for their names, for claiming one, and for their append-only logs.

A run lives in ``runs/<task>__<method>__<detail>...__<YYYYmmdd-HHMMSS>/`` unless the user names the
directory. Its logs are appended line by line (JSONL and ``events.log``), so a killed run keeps every
line it wrote.
"""

from __future__ import annotations

import json
import threading
import time
from datetime import datetime
from pathlib import Path

from lamarl.errors import ConfigError

RUNS_ROOT = Path("runs")


def default_run_dir(*parts: object, root: Path = RUNS_ROOT) -> Path:
    """``root/<part>__<part>__...__<time>``: the parts name what ran (task, method, bundle, seed)."""
    return root / "__".join([*(str(p) for p in parts), datetime.now().strftime("%Y%m%d-%H%M%S")])


def claim_run_dir(path: Path, config_json: str, *, unique: bool = False) -> Path:
    """Create ``path`` and write its ``config.json`` exclusively, so two runs can never share a directory.

    A directory that already holds a run is refused (or, with ``unique``, ``path-2``, ``path-3``, ... is
    tried), since writing into it would overwrite its results and interleave its logs."""
    for n in range(1, 10_000):
        candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
        candidate.mkdir(parents=True, exist_ok=True)
        try:
            with open(candidate / "config.json", "x") as fh:
                fh.write(config_json)
            return candidate
        except FileExistsError:
            if not unique:
                raise ConfigError(
                    f"{str(candidate)!r} already holds a training run; continue it with "
                    f"'lamarl train --resume {candidate}' or choose another --out"
                ) from None
    raise ConfigError(f"no free run directory next to {str(path)!r}")


def now() -> str:
    """Local time with its UTC offset, as every log line records it."""
    return time.strftime("%Y-%m-%dT%H:%M:%S%z")


_JSONL_LOCK = threading.Lock()


def append_jsonl(path: Path, record: dict) -> None:
    """Append ``{"time": now(), **record}`` as one line; safe from several threads of one process."""
    line = json.dumps({"time": now(), **record}, ensure_ascii=False, default=str)
    with _JSONL_LOCK, open(path, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")


def append_event(path: Path, message: str) -> None:
    """One human-readable line in a run's ``events.log``."""
    with _JSONL_LOCK, open(path, "a", encoding="utf-8") as fh:
        fh.write(f"{now()} {message}\n")
