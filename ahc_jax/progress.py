"""A small progress bar for long runs (tuning, sweeps): one line on stderr, rewritten in place
on a terminal and printed every ~10 % otherwise (logs stay readable)."""

from __future__ import annotations

import sys
import time


class Progress:
    def __init__(self, total: int, label: str, start: int = 0, stream=None):
        self.total, self.label, self.n = max(total, 1), label, start
        self.stream = stream or sys.stderr
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.t0 = time.perf_counter()
        self.start = start
        self._last_decile = -1

    def update(self, n: int | None = None, info: str = "") -> None:
        self.n = self.n + 1 if n is None else n
        frac = self.n / self.total
        done = self.n - self.start
        el = time.perf_counter() - self.t0
        eta = el / done * (self.total - self.n) if done else float("nan")
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        line = (
            f"[{self.label}] {bar} {self.n}/{self.total} {info} {el:.0f}s elapsed, ETA {eta:.0f}s"
        )
        decile = int(10 * frac)
        if self.tty:
            self.stream.write("\r" + line + ("\n" if self.n >= self.total else ""))
            self.stream.flush()
        elif decile != self._last_decile or self.n >= self.total:
            self._last_decile = decile
            print(line, file=self.stream, flush=True)
