"""A dependency-free progress bar for the command-line tools (training, synthesis, evaluation).

On a terminal the bar redraws one line in place::

    train [#########...............]  375/1000  38% | 1.21 s/step | ETA 12:36 | loss 0.8123

Anywhere else (a log file, a CI job, a pipe) it writes whole lines, at most one every
``interval`` seconds plus the first and the last, so a log stays readable::

    train 375/1000 (38%) 1.21 s/step ETA 12:36 loss 0.8123
"""

from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

__all__ = ['ProgressBar', 'format_duration']


def format_duration(seconds: float) -> str:
    """``M:SS`` below an hour, ``H:MM:SS`` above; ``?`` for a negative or non-finite value."""
    if not seconds >= 0 or seconds == float('inf'):
        return '?'
    whole = int(round(seconds))
    hours, rest = divmod(whole, 3600)
    minutes, secs = divmod(rest, 60)
    return f'{hours}:{minutes:02d}:{secs:02d}' if hours else f'{minutes}:{secs:02d}'


class ProgressBar:
    """Progress of ``total`` units of work (steps, pairs, registrations) on a text stream.

    :param total: the number of units, or None when unknown (then only the count is shown).
    :param unit: what one unit is called (``step``, ``pair``, ``reg``).
    :param label: printed first on each line.
    :param stream: where to write (default: ``sys.stderr`` at the time of each write).
    :param interval: smallest time between two lines when the stream is not a terminal [s].
    :param width: characters of the bar itself.
    :param tty: force terminal (True) or line (False) mode; default: ``stream.isatty()``.
    :param clock: monotonic clock in seconds (tests pass a fake one).
    """

    def __init__(self, total: int | None, unit: str, *, label: str = '',
                 stream: TextIO | None = None, interval: float = 5.0, width: int = 24,
                 tty: bool | None = None, clock: Callable[[], float] = time.monotonic) -> None:
        self.total = total
        self.unit = unit
        self.label = label
        self.done = 0
        self._stream = stream
        self._interval = interval
        self._width = width
        self._tty = tty
        self._clock = clock
        self._start = clock()
        self._start_done = 0
        self._last_line = None
        self._held = None   # the last line held back by the interval (line mode)
        self._drawn = 0
        self._closed = False

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stderr

    def _is_tty(self) -> bool:
        if self._tty is not None:
            return self._tty
        isatty = getattr(self.stream, 'isatty', None)
        try:
            return bool(isatty()) if isatty is not None else False
        except ValueError:  # a closed stream
            return False

    def restart_rate(self) -> None:
        """Measure the rate from now on (e.g. after resuming at a later step)."""
        self._start, self._start_done = self._clock(), self.done

    def update(self, done: int, text: str = '', *, total: int | None = None) -> None:
        """Set the units done so far (absolute, not an increment) and the trailing text."""
        if self._closed:
            return
        if total is not None:
            self.total = total
        self.done = done
        now = self._clock()
        finished = self.total is not None and done >= self.total
        if self._is_tty():
            self._write('\r' + self._line(now, text, bar=True), pad=True)
            return
        if (self._last_line is None or finished
                or now - self._last_line >= self._interval):
            self._last_line = now
            self._held = None
            self._write(self._line(now, text, bar=False) + '\n')
        else:
            self._held = self._line(now, text, bar=False)

    def close(self) -> None:
        """End the bar (a terminal bar gets its newline); later updates are ignored."""
        if self._closed:
            return
        self._closed = True
        if self._drawn and self._is_tty():
            self._write('\n')
        elif self._held is not None:
            # The last state, held back by the interval (a run that stopped early): written,
            # so that a log ends where the work did.
            self._write(self._held + '\n')
            self._held = None

    def __enter__(self) -> 'ProgressBar':
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _line(self, now: float, text: str, *, bar: bool) -> str:
        parts = [self.label] if self.label else []
        total = self.total
        share = (min(max(self.done / total, 0.0), 1.0)
                 if total is not None and total > 0 else None)
        if bar and share is not None:
            filled = int(round(share * self._width))
            parts.append('[' + '#' * filled + '.' * (self._width - filled) + ']')
        if total is None:
            parts.append(f'{self.done} {self.unit}s')
        else:
            digits = len(str(total)) if bar else 0
            count = f'{self.done:>{digits}}/{total}'
            percent = f'{100 * share:3.0f}%' if share is not None else ''
            parts.append(f'{count} {percent}' if bar else f'{count} ({percent.strip()})')
        elapsed = now - self._start
        progressed = self.done - self._start_done
        fields = []
        if progressed > 0 and elapsed > 0:
            per_unit = elapsed / progressed
            fields.append(f'{per_unit:.2f} s/{self.unit}' if per_unit >= 0.1
                          else f'{1 / per_unit:.1f} {self.unit}/s')
            if total is not None and self.done < total:
                fields.append(f'ETA {format_duration(per_unit * (total - self.done))}')
        else:
            fields.append(f'elapsed {format_duration(elapsed)}')
        if text:
            fields.append(text)
        separator = ' | ' if bar else ' '
        return ' '.join(parts) + separator + separator.join(fields)

    def _write(self, text: str, *, pad: bool = False) -> None:
        if pad:
            # Blank what a longer previous line left on the terminal.
            visible = len(text) - 1
            text = text + ' ' * max(self._drawn - visible, 0)
            self._drawn = visible
        self.stream.write(text)
        self.stream.flush()
