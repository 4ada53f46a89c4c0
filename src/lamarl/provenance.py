"""Where a result came from: the command line, the code's git commit, the machine.

Every file of results (policy headers, tables) records these, so a number can always be traced back."""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def provenance() -> dict:
    """How a file was produced: the command line and the git commit of the code (when in a checkout)."""
    from lamarl import __version__

    command = " ".join(["lamarl", *sys.argv[1:]]) if Path(sys.argv[0]).name in ("lamarl", "__main__.py") else None
    try:
        commit = (
            subprocess.run(
                ["git", "rev-parse", "HEAD"],
                cwd=HERE,
                capture_output=True,
                text=True,
                timeout=5,
                check=True,
            ).stdout.strip()
            or None
        )
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=HERE,
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        if commit and dirty:
            commit += "+dirty"
    except (OSError, subprocess.SubprocessError):
        commit = None
    return {"command": command, "git_commit": commit, "lamarl_version": __version__}


def machine() -> str:
    """One line describing the machine and the torch build, e.g. for the head of a results table."""
    import torch

    return (
        f"{platform.machine()} CPU, {os.cpu_count()} cores, {platform.python_implementation()} "
        f"{platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} torch thread(s)"
    )
