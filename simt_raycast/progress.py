"""Progress of the long commands: a bar on a terminal, a plain line about once a minute in a log.

Every long command (``run``, ``table``, ``picture``, ``trace-dump``, ``simulate``,
``calibrate``, ``sweep``) shows its progress through :class:`Progress`, with a
total known up front, so that the bar gives an ETA. Where stderr is not a
terminal (a redirected log, a CI job) a bar's carriage-return frames would
pile up as one unreadable line, so the same progress is written instead as a
plain line at most once every :data:`LOG_INTERVAL_S` seconds::

    run: 1,234,567 of 3,932,160 rays (31%), 1:02 elapsed, about 2:18 left

and nothing at all for a command that ends sooner. ``--no-progress`` turns
both off.
"""

from __future__ import annotations

import sys
import time

#: Seconds between two progress lines in a log (stderr not a terminal).
LOG_INTERVAL_S = 60.0


def is_terminal(stream) -> bool:
    """Whether ``stream`` is an open terminal."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):  # no isatty, or a closed stream
        return False


def _clock_text(seconds: float) -> str:
    s = int(round(seconds))
    h, m, s = s // 3600, s // 60 % 60, s % 60
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """Progress of a long task: a tqdm bar on a terminal, a line about once a minute elsewhere.

    Use it as a context manager and call :meth:`update` (or the object itself, so it can be
    passed as a ``progress=`` callback) with the work finished since the last call.

    Args:
        total: the work of the whole task, in ``unit``; None when unknown (no ETA then).
            :meth:`add_total` corrects it as the task learns more (a ray set turns out smaller
            than its bound).
        desc: what is being done, the line's first words.
        unit: the unit of work (``"ray"``, ``"run"``, ``"cell"``).
        disable: show nothing (``--no-progress``).
        file: where to write (default: stderr).
        interval: seconds between two lines in log mode.
        clock: the time source (seconds; replaceable for tests).
    """

    def __init__(self, total: int | None = None, desc: str = "", *, unit: str = "ray", disable: bool = False,
                 file=None, interval: float = LOG_INTERVAL_S, clock=time.monotonic):
        self.file = sys.stderr if file is None else file
        self.total = None if total is None else int(total)
        self.desc, self.unit, self.interval, self.clock = desc, unit, float(interval), clock
        self.n = 0
        self.lines = 0  #: plain lines written (log mode)
        self._bar = None
        self._start = self._last = clock()
        if disable:
            self.mode = "off"
        elif is_terminal(self.file):
            from tqdm import tqdm

            self.mode = "bar"
            self._bar = tqdm(total=self.total, desc=desc, unit=unit, unit_scale=True, leave=False, file=self.file,
                             dynamic_ncols=True)
        else:
            self.mode = "log"

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close(done=exc[0] is None)

    def __call__(self, n: int = 1) -> None:
        self.update(n)

    def update(self, n: int = 1) -> None:
        """Count ``n`` more units of work done."""
        self.n += int(n)
        if self._bar is not None:
            self._bar.update(int(n))
        elif self.mode == "log" and self.clock() - self._last >= self.interval:
            self._line()

    def add_total(self, delta: int) -> None:
        """Correct the total by ``delta`` units (e.g. the rays a ray set has fewer than its bound)."""
        if self.total is None or not delta:
            return
        self.total = max(self.total + int(delta), self.n)
        if self._bar is not None:
            self._bar.total = self.total
            self._bar.refresh()

    def describe(self, desc: str) -> None:
        """Change the words before the count (e.g. to say how many of the runs have finished)."""
        self.desc = str(desc)
        if self._bar is not None:
            self._bar.set_description_str(self.desc)

    def text(self) -> str:
        """The progress so far as one plain line."""
        elapsed = self.clock() - self._start
        units = self.unit + ("" if self.unit.endswith("s") else "s")
        if self.total:
            line = f"{self.desc}: {self.n:,} of {self.total:,} {units} ({self.n / self.total:.0%}), "
        else:
            line = f"{self.desc}: {self.n:,} {units}, "
        line += f"{_clock_text(elapsed)} elapsed"
        if self.total and 0 < self.n < self.total and elapsed > 0:
            line += f", about {_clock_text((self.total - self.n) * elapsed / self.n)} left"
        return line

    def _line(self) -> None:
        self._last = self.clock()
        self.lines += 1
        print(self.text(), file=self.file, flush=True)

    def close(self, done: bool = True) -> None:
        """End the display: the bar is removed; a log that got progress lines gets a last one when done."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self.mode == "log" and self.lines and done:
            self._line()
        self.mode = "off"
