"""A training run's logs: ``progress.csv`` (one row per rollout), ``eval.csv`` (one per evaluation),
``events.log`` and TensorBoard scalars under ``tb/``.

Metrics are namespaced as in TensorBoard: ``train/``, ``loss/``, ``eval/``.
"""

from __future__ import annotations

import csv
from pathlib import Path

from lamarl.runs import append_event

PROGRESS, EVAL = "progress.csv", "eval.csv"


def read_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV log (``[]`` when it does not exist yet)."""
    if not path.is_file():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def read_eval_log(run_dir: Path) -> list[dict[str, float]]:
    """A run's ``eval.csv`` as numbers: ``episode``, ``<shape>/m1``, ``mean/m1``, ... per evaluation."""
    return [{k: float(v) for k, v in row.items()} for row in read_rows(Path(run_dir) / EVAL)]


class RunLog:
    """Appends to the logs of ``run_dir``; :meth:`truncate_after` drops rows a resumed run writes again."""

    def __init__(self, run_dir: Path) -> None:
        self.run_dir = Path(run_dir)
        self._writer = None

    def __enter__(self) -> RunLog:
        from torch.utils.tensorboard import SummaryWriter  # imported here: it takes a second

        self._writer = SummaryWriter(str(self.run_dir / "tb"))
        return self

    def __exit__(self, *exc) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def event(self, message: str) -> None:
        append_event(self.run_dir / "events.log", message)

    def progress(self, row: dict, losses: dict) -> None:
        self._append(PROGRESS, row)
        episode = row["episode"]
        self._scalars("train", {k: row[k] for k in ("reward_mean", "noise", "steps_per_s")}, episode)
        self._scalars("loss", losses, episode)

    def evaluation(self, row: dict) -> None:
        self._append(EVAL, row)
        self._scalars("eval", {k: v for k, v in row.items() if k != "episode"}, row["episode"])

    def truncate_after(self, episode: int, *, evaluations_through: int | None = None) -> None:
        """Keep the rows of episodes <= ``episode`` (a resumed run restarts after it); ``eval.csv`` keeps those
        <= ``evaluations_through`` when given (an evaluation to be done again)."""
        for name, last in (
            (PROGRESS, episode),
            (EVAL, episode if evaluations_through is None else evaluations_through),
        ):
            path = self.run_dir / name
            if not path.is_file():
                continue
            with open(path, newline="") as fh:
                rows = list(csv.reader(fh))
            if not rows or rows[0][:1] != ["episode"]:  # empty, or a header lost to a crash: start again
                _set_aside(path)
                continue
            kept = [rows[0]] + [r for r in rows[1:] if r and _number(r[0]) <= last]
            tmp = path.with_name(path.name + ".tmp")
            with open(tmp, "w", newline="") as fh:
                csv.writer(fh).writerows(kept)
            tmp.replace(path)

    def _append(self, name: str, row: dict) -> None:
        path = self.run_dir / name
        header = None
        if path.exists():  # a run resumed by a newer version keeps its file's columns (a new one is left out)
            with open(path, newline="") as fh:
                header = next(csv.reader(fh), None)
            if not header or header[0] != "episode":  # empty, or cut before its header by a crash
                _set_aside(path)
                header = None
        with open(path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=header or list(row), restval="", extrasaction="ignore")
            if header is None:
                writer.writeheader()
            writer.writerow(row)

    def _scalars(self, namespace: str, values: dict, step: int) -> None:
        if self._writer is not None:
            for key, value in values.items():
                self._writer.add_scalar(f"{namespace}/{key}", value, step)


def _number(text: str) -> float:
    """An episode cell; a torn last line (empty or cut) sorts after every episode, so it is dropped."""
    try:
        return float(text)
    except ValueError:
        return float("inf")


def _set_aside(path: Path) -> None:
    """A log without its header cannot be appended to: keep it as ``NAME.unreadable`` (nothing is deleted)."""
    if path.stat().st_size == 0:
        path.unlink()
    else:
        path.replace(path.with_name(path.name + ".unreadable"))
