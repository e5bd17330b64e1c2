"""Progress display: a tqdm bar on a terminal, plain progress lines everywhere else.

A tqdm bar redraws itself with carriage returns; written to a log file (``bin/train > log
2>&1``) every redraw stays in the file. :func:`progress_bar` therefore draws a bar only when
its stream is a terminal and otherwise prints one plain line every ``every_steps`` updates or
``every_s`` seconds (whichever comes first) and one at the end. Both answer the part of tqdm's
interface the library uses: iteration, ``update``, ``set_description``, ``set_postfix``,
``close`` and use as a context manager.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any, TextIO

from tqdm.auto import tqdm

# A log line every 5% of the work or every 30 s: about 20-40 lines for a run of any length.
LINES_PER_RUN = 20
EVERY_S = 30.0


class PlainProgress:
    """tqdm's used surface as plain lines: ``desc n/total unit (pct), rate, postfix``."""

    def __init__(
        self,
        iterable: Iterable | None,
        total: int | None,
        desc: str,
        unit: str,
        initial: int,
        stream: TextIO,
        every_steps: int,
        every_s: float,
    ) -> None:
        self.iterable, self.total, self.desc, self.unit = iterable, total, desc, unit
        self.n = initial
        self.stream, self.every_steps, self.every_s = stream, every_steps, every_s
        self.postfix = ""
        self._start = self._last_time = time.monotonic()
        self._initial = self._last_n = initial
        self._closed = False

    def __iter__(self) -> Iterator:
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def set_description(self, desc: str, refresh: bool = True) -> None:
        del refresh
        self.desc = desc

    def set_postfix(self, refresh: bool = True, **values: Any) -> None:
        del refresh
        self.postfix = ", ".join(f"{k}={v}" for k, v in values.items())

    def update(self, count: int = 1) -> None:
        self.n += count
        now = time.monotonic()
        if self.n - self._last_n >= self.every_steps or now - self._last_time >= self.every_s:
            self._print(now)

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            if self.n != self._last_n:
                self._print(time.monotonic())

    def _print(self, now: float) -> None:
        self._last_n, self._last_time = self.n, now
        elapsed = now - self._start
        done = f"{self.n}/{self.total}" if self.total else f"{self.n}"
        parts = [f"{self.desc + ': ' if self.desc else ''}{done} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.0f}%)"
        if elapsed > 0 and self.n > self._initial:
            parts.append(f"{(self.n - self._initial) / elapsed:.3g} {self.unit}/s")
        parts.append(f"{elapsed:.0f} s")
        if self.postfix:
            parts.append(self.postfix)
        print(", ".join(parts), file=self.stream, flush=True)


def progress_bar(
    iterable: Iterable | None = None,
    *,
    total: int | None = None,
    desc: str = "",
    unit: str = "it",
    initial: int = 0,
    disable: bool = False,
    stream: TextIO | None = None,
    every_s: float = EVERY_S,
    **tqdm_options: Any,
) -> Any:
    """A tqdm bar on a terminal ``stream`` (default stderr), else a :class:`PlainProgress`.

    ``tqdm_options`` (``leave``, ``dynamic_ncols``, ...) apply to the bar only. ``total``
    defaults to ``len(iterable)`` when it has one.
    """
    stream = sys.stderr if stream is None else stream
    if total is None and iterable is not None and hasattr(iterable, "__len__"):
        total = len(iterable)
    is_terminal = getattr(stream, "isatty", lambda: False)()
    if disable or is_terminal:
        return tqdm(
            iterable,
            total=total,
            desc=desc or None,
            unit=unit,
            initial=initial,
            disable=disable,
            file=stream,
            **tqdm_options,
        )
    every_steps = max(1, (total or 0) // LINES_PER_RUN) if total else sys.maxsize
    return PlainProgress(iterable, total, desc, unit, initial, stream, every_steps, every_s)
