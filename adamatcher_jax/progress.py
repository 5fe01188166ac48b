"""One progress bar for the terminal (training steps, evaluation pairs): `[####....] i/n ... ETA`."""

from __future__ import annotations

import sys
import time


class Progress:
    """`update(i, note)` redraws the bar at item i of `total` (counted from `start`, so a resumed run's
    rate and ETA are its own); `close()` ends the line."""

    def __init__(self, total: int, start: int = 0, *, unit: str = "", stream=None):
        self.total, self.start, self.unit = total, start, unit
        self.stream = sys.stderr if stream is None else stream
        self.t0 = time.time()

    def update(self, i: int, note: str = "") -> None:
        el = time.time() - self.t0
        rate = (i - self.start) / el if el > 0 else 0.0
        eta = (self.total - i) / rate if rate > 0 else None
        frac = min(i / max(self.total, 1), 1.0)
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta is not None else "--:--:--"
        unit = f" {self.unit}" if self.unit else ""
        self.stream.write(f"\r[{bar}] {i}/{self.total}{unit} {note + ' ' if note else ''}ETA {eta_s}")
        self.stream.flush()

    def close(self) -> None:
        self.stream.write("\n")
        self.stream.flush()
