"""One progress display (training steps, evaluation pairs, reconstruction pairs).

On a terminal it is a bar redrawn in place: `[####....] i/n ... ETA`. When the stream is not a
terminal (a log file, a pipe, CI) carriage returns would pile up into one endless line, so it
prints a plain line at each 10 % of the total instead (and at the last item), each complete with
its newline.
"""

from __future__ import annotations

import sys
import time


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class Progress:
    """`update(i, note)` reports item i of `total` (counted from `start`, so a resumed run's rate and
    ETA are its own); `close()` ends the display.

    `tty=None` asks the stream (`isatty()`); True / False force the bar / the line-per-10 % mode."""

    def __init__(self, total: int, start: int = 0, *, unit: str = "", stream=None, tty: bool | None = None):
        self.total, self.start, self.unit = total, start, unit
        self.stream = sys.stderr if stream is None else stream
        self.tty = _isatty(self.stream) if tty is None else bool(tty)
        self.t0 = time.time()
        self._decile = None  # the last 10 % step printed in line mode
        self._drawn = False  # a bar is on the current line (tty mode)

    def _text(self, i: int, note: str) -> tuple[str, str]:
        el = time.time() - self.t0
        rate = (i - self.start) / el if el > 0 else 0.0
        eta = (self.total - i) / rate if rate > 0 else None
        eta_s = time.strftime("%H:%M:%S", time.gmtime(eta)) if eta is not None else "--:--:--"
        unit = f" {self.unit}" if self.unit else ""
        return f"{i}/{self.total}{unit} {note + ' ' if note else ''}", eta_s

    def update(self, i: int, note: str = "") -> None:
        frac = min(i / max(self.total, 1), 1.0)
        body, eta_s = self._text(i, note)
        if self.tty:
            bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
            self.stream.write(f"\r[{bar}] {body}ETA {eta_s}")
            self._drawn = True
        else:
            decile = int(10 * frac)
            if decile == self._decile and i < self.total:
                return
            self._decile = decile
            self.stream.write(f"{int(100 * frac):3d}% {body}ETA {eta_s}\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
