"""Progress of a long run on stderr: a tqdm bar on a terminal, a plain line every ``every`` of the
run elsewhere (a log file, a batch job's output), so that a log is never flooded by bar redraws.

``make_progress(total, initial, desc)`` returns an object with tqdm's ``update(n)``,
``set_postfix_str(text)`` and ``close()``; ``total`` and ``n`` are simulated seconds.
"""
from __future__ import annotations

import sys
import time

BAR_FORMAT = "{desc}: {percentage:3.0f}%|{bar}| t={n:.4g}/{total:.4g} s [{elapsed}<{remaining}{postfix}]"


class LineProgress:
    """One line per ``every`` (a fraction of ``total``) reached, and one at the end."""

    def __init__(self, total: float, initial: float = 0.0, desc: str = "", every: float = 0.1, file=None):
        self.total, self.n, self.desc, self.every = float(total), float(initial), desc, float(every)
        self.file = file if file is not None else sys.stderr
        self.postfix = ""
        self.t0 = time.perf_counter()
        self.next_mark = (int(self.fraction() / self.every) + 1) * self.every
        self.printed_at = None

    def fraction(self) -> float:
        return self.n / self.total if self.total > 0 else 1.0

    def update(self, n: float) -> None:
        self.n += n
        if self.fraction() >= self.next_mark - 1e-9:
            self._line()
            while self.next_mark <= self.fraction() + 1e-9:
                self.next_mark += self.every

    def set_postfix_str(self, text: str) -> None:
        self.postfix = text

    def _line(self) -> None:
        elapsed = time.perf_counter() - self.t0
        tail = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {100 * self.fraction():3.0f}% t={self.n:.4g}/{self.total:.4g} s, {elapsed:.1f} s elapsed{tail}",
              file=self.file, flush=True)
        self.printed_at = self.n

    def close(self) -> None:
        if self.printed_at != self.n:
            self._line()


def make_progress(total: float, initial: float = 0.0, desc: str = "", file=None, every: float = 0.1):
    """tqdm on a terminal (``file`` defaults to stderr), else ``LineProgress`` (a line every 10 %)."""
    file = file if file is not None else sys.stderr
    isatty = getattr(file, "isatty", None)
    if isatty is not None and isatty():
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit="s", unit_scale=False, desc=desc, file=file,
                    bar_format=BAR_FORMAT)
    return LineProgress(total, initial, desc, every=every, file=file)
