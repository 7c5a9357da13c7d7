"""A minimal progress indication on stderr (no dependency): ``[label] 12/40  30% 3.2s``."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


class Progress:
    """Count steps of a long job and redraw one status line on stderr (a new line when not a tty)."""

    def __init__(self, total: int, label: str, enabled: bool = True, stream=None) -> None:
        self.total = max(int(total), 0)
        self.label = label
        self.done = 0
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.start = time.perf_counter()
        self._last = 0.0
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def step(self, n: int = 1, note: str = "") -> None:
        self.done += n
        now = time.perf_counter()
        if not self.enabled or (now - self._last < (0.2 if self._tty else 5.0) and self.done < self.total):
            return
        self._last = now
        pct = 100.0 * self.done / self.total if self.total else 100.0
        line = f"[{self.label}] {self.done}/{self.total} {pct:3.0f}% {now - self.start:.1f}s {note}".rstrip()
        self.stream.write(("\r" + line + ("\n" if self.done >= self.total else "")) if self._tty else line + "\n")
        self.stream.flush()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled and self._tty and self.done < self.total:
            self.stream.write("\n")


def track(items: Iterable[T], total: int, label: str, enabled: bool = True) -> Iterator[T]:
    """Iterate ``items`` while showing progress."""
    with Progress(total, label, enabled) as bar:
        for item in items:
            yield item
            bar.step()
