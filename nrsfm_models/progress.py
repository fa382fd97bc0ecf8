"""A dependency-free progress bar: one redrawn line on a terminal, a plain line every
``every`` steps otherwise (log files, CI), so the output stays readable in both."""
from __future__ import annotations

import sys
import time


class ProgressBar:
    def __init__(self, total: int, every: int = 25, stream=None, width: int = 24, start: int = 0):
        self.total, self.every, self.width = total, max(every, 1), width
        self.stream = stream or sys.stderr
        self.interactive = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.started, self.first = time.perf_counter(), start
        self.fields: dict = {}

    def _line(self, step: int) -> str:
        done = step / self.total
        filled = int(round(self.width * done))
        elapsed = time.perf_counter() - self.started
        rate = (step - self.first) / elapsed if elapsed > 0 else 0.0
        eta = (self.total - step) / rate if rate > 0 else float("nan")
        shown = "  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in self.fields.items())
        return (f"[{'#' * filled}{'.' * (self.width - filled)}] {step}/{self.total}  {shown}  "
                f"{rate:.1f} it/s  eta {eta:.0f}s")

    def update(self, step: int, **fields) -> None:
        self.fields.update(fields)
        if self.interactive:
            self.stream.write("\r" + self._line(step))
            if step == self.total:
                self.stream.write("\n")
            self.stream.flush()
        elif step % self.every == 0 or step == self.total:
            self.stream.write(self._line(step) + "\n")
            self.stream.flush()
