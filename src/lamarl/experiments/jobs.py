"""Independent runs of an experiment, here, on a local process pool or on a Ray cluster.

An experiment is a few phases of independent jobs (collect demonstrations, train, evaluate). A job is a
top-level function named by ``"module:function"`` with JSON-like arguments: it derives every random
generator from its own seed, writes only its own directory and returns something small. So a job runs the
same in this process, in a pool worker or on a Ray node, a crashed worker costs one job, and the
experiment aggregates from the files: rerunning the command resumes it.

* ``workers=1`` (default): in this process, one after the other.
* ``workers=N``: at most N jobs at once, each in its own ``spawn`` process.
* ``ray_address``: Ray core tasks on the cluster at that address (``auto``, ``HOST:PORT``), or on a local
  instance started for the run (``local``). Ray is the optional extra ``lamarl[ray]``.

Every job runs with ``threads`` torch threads (float reductions, hence digits, depend on it), so the three
ways give the same numbers on one machine.
"""

from __future__ import annotations

import importlib
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from multiprocessing import get_context
from typing import Any

from lamarl.errors import ConfigError, LamarlError


class ExperimentError(LamarlError):
    """Some runs of an experiment failed (the others are kept; rerunning the command resumes)."""


@dataclass(frozen=True)
class Job:
    name: str  # what the log shows, e.g. "train mdr, seed 1"
    fn: str  # "module:function", importable in a worker
    kwargs: dict = field(default_factory=dict)


def call(fn: str, kwargs: dict, threads: int) -> Any:
    """Run one job with ``threads`` torch threads (restored afterwards: inline jobs share the process)."""
    import torch

    module, _, name = fn.partition(":")
    target = getattr(importlib.import_module(module), name)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        return target(**kwargs)
    finally:
        torch.set_num_threads(previous)


def run_jobs(
    jobs: Sequence[Job],
    *,
    workers: int = 1,
    ray_address: str | None = None,
    threads: int = 1,
    log: Callable[[str], None] = lambda _: None,
) -> list[Any]:
    """Every job's result, in order. A job that fails does not stop the others; when any failed, an
    :class:`ExperimentError` lists them after all have ended."""
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if not jobs:
        return []
    if ray_address is not None:
        outcomes = _on_ray(jobs, ray_address, threads, log)
    elif workers == 1:
        outcomes = []
        for job in jobs:
            log(f"{job.name}: started")
            outcomes.append(_guarded(lambda job=job: call(job.fn, job.kwargs, threads)))
            log(f"{job.name}: {'done' if outcomes[-1][0] else 'failed'}")
    else:
        outcomes = _on_pool(jobs, workers, threads, log)
    failed = [(job, error) for job, (ok, error) in zip(jobs, outcomes) if not ok]
    if failed:
        listing = "; ".join(f"{job.name}: {error}" for job, error in failed[:5])
        raise ExperimentError(
            f"{len(failed)} of {len(jobs)} runs failed ({listing}); the finished runs are kept, rerun the command "
            "to resume"
        )
    return [value for _, value in outcomes]


def _guarded(thunk: Callable[[], Any]) -> tuple[bool, Any]:
    try:
        return True, thunk()
    except Exception as exc:  # one job's failure is reported with the others, not raised here
        return False, f"{type(exc).__name__}: {exc}"


def _child(fn: str, kwargs: dict, threads: int, conn) -> None:
    """A pool worker: one job, its outcome sent back through ``conn``."""
    conn.send(_guarded(lambda: call(fn, kwargs, threads)))
    conn.close()


def _on_pool(jobs: Sequence[Job], workers: int, threads: int, log) -> list[tuple[bool, Any]]:
    """At most ``workers`` jobs at once, each in its own ``spawn`` process: a worker that dies (killed,
    out of memory, a segfault) costs its own job only, and Ctrl-C stops every running job at once."""
    ctx = get_context("spawn")
    outcomes: list[tuple[bool, Any] | None] = [None] * len(jobs)
    queue = list(range(len(jobs)))
    running: dict[int, tuple[Any, Any]] = {}  # job index -> (process, receiving end)
    try:
        while queue or running:
            while queue and len(running) < workers:
                i = queue.pop(0)
                receive, send = ctx.Pipe(duplex=False)
                process = ctx.Process(target=_child, args=(jobs[i].fn, jobs[i].kwargs, threads, send), daemon=True)
                process.start()
                send.close()
                running[i] = (process, receive)
                log(f"{jobs[i].name}: started (pid {process.pid})")
            for i, (process, receive) in list(running.items()):
                if receive.poll(0.2):
                    try:
                        outcomes[i] = receive.recv()
                    except EOFError:
                        outcomes[i] = None
                    process.join()
                elif not process.is_alive():
                    process.join()
                    outcomes[i] = (False, f"the worker died (exit code {process.exitcode})")
                else:
                    continue
                if outcomes[i] is None:
                    outcomes[i] = (False, f"the worker died (exit code {process.exitcode})")
                receive.close()
                del running[i]
                log(f"{jobs[i].name}: {'done' if outcomes[i][0] else 'failed: ' + str(outcomes[i][1])}")
    finally:
        for process, receive in running.values():  # Ctrl-C or an error here: stop what still runs
            process.terminate()
            process.join(5)
            receive.close()
    return outcomes  # type: ignore[return-value]


def _on_ray(jobs: Sequence[Job], address: str, threads: int, log) -> list[tuple[bool, Any]]:
    try:
        import ray
    except ImportError:
        raise ConfigError("--ray-address needs Ray: pip install 'lamarl[ray]'") from None
    started = not ray.is_initialized()
    if started:
        if address == "local":
            ray.init(include_dashboard=False, log_to_driver=True)
        else:
            ray.init(address=address, log_to_driver=True)
    try:
        remote = ray.remote(num_cpus=threads, max_retries=0)(call)
        refs = [remote.remote(job.fn, job.kwargs, threads) for job in jobs]
        for job in jobs:
            log(f"{job.name}: submitted to Ray")
        outcomes = []
        for job, ref in zip(jobs, refs):
            outcomes.append(_guarded(lambda ref=ref: ray.get(ref)))
            log(f"{job.name}: {'done' if outcomes[-1][0] else 'failed'}")
        return outcomes
    finally:
        if started:
            ray.shutdown()


# ---------------------------------------------------------------------------------------------- the jobs
def train_run(run_dir: str, fields: dict, label: str = "", every: float = 60.0) -> str:
    """Train (or finish) the run in ``run_dir``: a finished run is kept, a started one resumed. Prints a
    progress line to stderr at most every ``every`` seconds."""
    from pathlib import Path

    from lamarl.learn.config import TrainConfig
    from lamarl.learn.train import Trainer

    run = Path(run_dir)
    if (run / "policy.pt").is_file():
        return str(run)
    last = [0.0]

    def progress(episode: int, total: int, row: dict) -> None:
        now = time.monotonic()
        if now - last[0] >= every or episode >= total:
            last[0] = now
            m1 = row.get("mean/m1")
            extra = f", eval M1 {m1:.3f}" if isinstance(m1, float) else ""
            print(f"[{label or run.name}] episode {episode}/{total}{extra}", file=sys.stderr, flush=True)

    trainer = (
        Trainer.resume(run, progress=progress)
        if (run / "config.json").is_file()
        else Trainer(TrainConfig(**fields), run, progress=progress)
    )
    trainer.run()
    return str(run)
