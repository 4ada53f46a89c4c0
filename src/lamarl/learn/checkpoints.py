"""Checkpoints of a training run: the newest two, each complete on disk before it replaces the older.

A checkpoint is a dict of tensors and plain values (loaded with ``weights_only=True``, so a tampered
file cannot run code). Saving writes ``checkpoint.new.pt`` in full, then rotates
``checkpoint.pt -> checkpoint.prev.pt`` and ``checkpoint.new.pt -> checkpoint.pt``: a crash at any
point leaves at least one readable checkpoint.
"""

from __future__ import annotations

from pathlib import Path

import torch

from lamarl.errors import torch_load_problem
from lamarl.learn.policy_file import PolicyError, atomic_torch_save


class Checkpointer:
    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self.latest = self.run_dir / "checkpoint.pt"
        self.previous = self.run_dir / "checkpoint.prev.pt"

    def save(self, state: dict) -> None:
        fresh = self.run_dir / "checkpoint.new.pt"
        atomic_torch_save(state, fresh)
        if self.latest.exists():
            self.latest.replace(self.previous)
        fresh.replace(self.latest)

    def load(self, restore, map_location: str) -> tuple[Path, list[str]] | None:
        """Hand the newest readable checkpoint to ``restore(state)``; ``None`` when the run has none yet.

        Returns the file used and the problems of the newer ones it skipped; raises :class:`PolicyError`
        when none is readable."""
        errors: list[str] = []
        candidates = [p for p in (self.latest, self.previous) if p.exists()]
        if not candidates:
            return None
        for path in candidates:
            try:
                state = torch.load(path, map_location=map_location, weights_only=True)
                restore(state)
            except Exception as exc:  # torn file, foreign file, wrong shapes
                errors.append(f"{path.name}: {torch_load_problem(exc)}")
                continue
            return path, errors
        raise PolicyError(f"no readable checkpoint in {str(self.run_dir)!r}: " + "; ".join(errors))
