"""Progress of long work, for the terminal: a bar on a TTY, a line per step elsewhere (logs, CI)."""
from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str, stream=None):
        self.total, self.label, self.done = total, label, 0
        self.stream = stream or sys.stderr
        self.started = time.perf_counter()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def update(self, n: int = 1, note: str = "") -> None:
        self.done += n
        elapsed = time.perf_counter() - self.started
        rate = elapsed / self.done if self.done else 0.0
        eta = rate * (self.total - self.done)
        filled = int(30 * self.done / max(self.total, 1))
        text = (f"{self.label} [{'#' * filled}{'.' * (30 - filled)}] {self.done}/{self.total} "
                f"{elapsed:.0f}s elapsed, {rate:.1f}s each, {eta:.0f}s left" + (f"  {note}" if note else ""))
        if self.tty:
            self.stream.write("\r" + text + ("\n" if self.done >= self.total else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
