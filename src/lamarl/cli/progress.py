"""Progress of LLM work on stderr: which stage, which round, tokens so far, time spent.

On a terminal a live status line is redrawn as chunks arrive; otherwise (a log file, CI) plain lines are
printed: one when a request goes out, one when its reply is in, and one every ``every`` seconds while a
reply streams, so a slow server never leaves an empty screen.
"""

from __future__ import annotations

import threading
import time

from rich.console import Console

from lamarl.llm.pipeline import stage_name


class LLMProgress:
    """A ``progress(event)`` callback for :class:`lamarl.llm.pipeline.FunctionGenerator` (thread-safe)."""

    def __init__(self, console: Console, *, every: float = 15.0) -> None:
        self.console = console
        self.every = every
        self.live = console.is_terminal
        self._status = console.status("starting") if self.live else None
        self._lock = threading.Lock()
        self._last_line = 0.0

    def __enter__(self) -> LLMProgress:
        if self._status is not None:
            self._status.start()
        return self

    def __exit__(self, *exc) -> None:
        if self._status is not None:
            self._status.stop()

    def __call__(self, event: dict, label: str = "") -> None:
        what = (f"{label}: " if label else "") + stage_name(event["stage"])
        total = f"{event['elapsed']:.0f} s in all"
        kind = event["event"]
        if kind == "request":
            text, plain = f"{what}: waiting for the server ({total})", True
        elif kind == "tokens":
            text = f"{what}: {event['tokens']:,} tokens in {event['seconds']:.0f} s ({total})"
            plain = False
        else:
            source = "from the cache" if event.get("cached") else f"in {event['seconds']:.1f} s"
            text, plain = f"{what}: reply of {event['tokens']:,} tokens {source} ({total})", True
        with self._lock:
            if self._status is not None:
                self._status.update(text)
                return
            now = time.monotonic()
            if plain or now - self._last_line >= self.every:
                self._last_line = now
                self.console.print(text, highlight=False, soft_wrap=True)
