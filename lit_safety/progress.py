"""Progress bars that read well where they are written.

On a terminal (or in a notebook) a bar redraws in place several times a second. Written to a
file or a pipe (a log under ``nohup``, a batch scheduler's output), the same bar piles its
redraws, each begun by a carriage return, into a few lines of hundreds of kilobytes. There it
prints one plain line at most every ``LOG_INTERVAL`` seconds instead (``TQDM_MININTERVAL`` sets
another), and its last state when it closes.
"""

from __future__ import annotations

import os
import sys

from tqdm import tqdm

LOG_INTERVAL = 30.0  # seconds between a bar's lines in a log


class Bar(tqdm):
    """A tqdm bar whose postfix waits for the next draw: tqdm's own ``set_postfix`` redraws at
    once, which in a log would write a line for every postfix, whatever the interval.
    """

    def set_postfix(self, ordered_dict=None, refresh=False, **kwargs):
        super().set_postfix(ordered_dict, refresh, **kwargs)


def progress_bar(**kwargs) -> Bar:
    """A ``tqdm`` bar (same arguments) that writes lines, not redraws, where no one watches."""
    stream = kwargs.get("file") or sys.stderr
    if not is_interactive(stream):
        kwargs["file"] = LogLines(stream)
        interval = float(os.environ.get("TQDM_MININTERVAL", LOG_INTERVAL))
        kwargs.setdefault("mininterval", interval)
        # tqdm's monitor otherwise redraws a bar left alone for 10 s (its maxinterval)
        kwargs.setdefault("maxinterval", max(interval, 10.0))
    return Bar(**kwargs)


def is_interactive(stream) -> bool:
    """A terminal, or a notebook's output (which draws carriage returns in place)."""
    if type(stream).__module__.startswith("ipykernel"):
        return True
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class LogLines:
    """A stream on which each redraw of a bar is a line of its own.

    tqdm begins every redraw with a carriage return and pads it with spaces to cover a longer
    redraw before; here a carriage return ends the line (unless one just ended) and the padding
    is dropped.
    """

    def __init__(self, stream):
        self.stream = stream
        self.at_line_start = True

    def write(self, text: str) -> int:
        for i, piece in enumerate(text.split("\r")):
            if i and not self.at_line_start:
                self._put("\n")
            self._put("\n".join(line.rstrip(" ") for line in piece.split("\n")))
        return len(text)

    def _put(self, text: str) -> None:
        if text:
            self.stream.write(text)
            self.at_line_start = text.endswith("\n")

    def flush(self) -> None:
        self.stream.flush()

    def __getattr__(self, name):  # encoding, fileno, …: the stream's own
        return getattr(self.stream, name)
