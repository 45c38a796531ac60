"""Live progress: one bar redrawn in place where the output is a terminal, plain lines where it is not.

On an interactive stream (``isatty()``) the status is one line rewritten after a ``\\r`` at most every
:data:`BAR_EVERY_S` and ended with a newline by :meth:`Display.close`; elsewhere (CI, a pipe) it is a plain line
at most every :data:`PLAIN_EVERY_S`, and the final one, so logs stay short. What a status says is formatted by
pure functions of typed inputs (:func:`format_run`, :func:`format_sweep`).
"""

from __future__ import annotations

import math
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TextIO

BAR_EVERY_S = 0.2  # five redraws a second look live and cost nothing
PLAIN_EVERY_S = 5.0  # a 60 s paper run is a handful of lines in a CI log
BAR_CELLS = (10, 40)  # the bar's narrowest and widest (characters); the text gets the rest of the line


@dataclass(frozen=True)
class RunStatus:
    """Where a run is.

    Attributes:
        steps: steps recorded.
        total_steps: the run's steps K.
        sim_s: simulated time (s).
        wall_s: wall time since the start (s).
        solves: solves of all agents so far.
        broadcasts: plans broadcast by all agents so far.
        error_m: the formation |distance error| at the last recorded step, worst follower (m; NaN before any).
        in_flight: link messages sent and neither delivered nor dropped yet.
    """

    steps: int
    total_steps: int
    sim_s: float
    wall_s: float
    solves: int
    broadcasts: int
    error_m: float
    in_flight: int

    @property
    def fraction(self) -> float:
        """The share of the run done, in [0, 1]."""
        return min(self.steps / self.total_steps, 1.0) if self.total_steps else 1.0


@dataclass(frozen=True)
class SweepStatus:
    """Where a sweep of runs is.

    Attributes:
        done: runs finished.
        running: runs in progress.
        total: runs of the sweep.
        elapsed_s: wall time since the sweep started (s).
        eta_s: the estimated time left (s; None before a run has finished).
    """

    done: int
    running: int
    total: int
    elapsed_s: float
    eta_s: float | None

    @property
    def waiting(self) -> int:
        """Runs not started yet."""
        return self.total - self.done - self.running

    @property
    def fraction(self) -> float:
        """The share of the runs finished, in [0, 1]."""
        return self.done / self.total if self.total else 1.0


def _error(error_m: float, width: int) -> str:
    """The formation error right-aligned in ``width``; ``n/a`` before a step has one (not ``nan``)."""
    return f"{error_m:{width}.3f}" if math.isfinite(error_m) else "n/a".rjust(width)


def format_run(s: RunStatus) -> str:
    """``t =  12.4 s  step  62/300  formation |error|  0.034 m  solves   120  broadcasts   80  wall   3.1 s ...``.

    Fixed widths keep a redrawn bar from jumping; the most telling first, as a narrow terminal cuts the end.
    """
    width = len(str(s.total_steps))
    return (f"t = {s.sim_s:5.1f} s  step {s.steps:{width}d}/{s.total_steps}  "
            f"formation |error| {_error(s.error_m, 6)} m  solves {s.solves:5d}  broadcasts {s.broadcasts:4d}  "
            f"wall {s.wall_s:5.1f} s  in flight {s.in_flight:3d}")


def format_run_short(s: RunStatus) -> str:
    """The bar's text on a narrow terminal: ``  62/300   12.4 s  err 0.034 m  solves  120  bcast   80  wall   3 s
    ...``, the same fields in 66 characters for the paper's 300 steps, so an 80-column bar keeps all but the
    messages in flight."""
    width = len(str(s.total_steps))
    return (f"{s.steps:{width}d}/{s.total_steps}  {s.sim_s:5.1f} s  err {_error(s.error_m, 5)} m  "
            f"solves {s.solves:4d}  bcast {s.broadcasts:4d}  wall {s.wall_s:3.0f} s  in flight {s.in_flight:2d}")


def format_sweep(s: SweepStatus) -> str:
    """``2 running, 3 left; 1.2 min elapsed, ~2.0 min to go`` (no estimate before a run has finished or after the
    last)."""
    eta = "" if s.eta_s is None or s.done == s.total else f", ~{_span(s.eta_s)} to go"
    return f"{s.running} running, {s.waiting} left; {_span(s.elapsed_s)} elapsed{eta}"


def _span(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 60 else f"{seconds / 60:.1f} min"


def eta_s(durations: Sequence[float], running: int, waiting: int, jobs: int) -> float | None:
    """The time left of a pool of ``jobs`` workers, from the durations of the runs finished so far (s).

    Each waiting run costs the mean duration and each running one half of it (on average it is half done); that
    work is shared by the workers that still have a run, at most ``jobs``: the last run alone takes its own time,
    not a share of it. None before a run has finished.
    """
    if not durations:
        return None
    left = running + waiting
    if left == 0:
        return 0.0
    mean = sum(durations) / len(durations)
    return mean * (waiting + running / 2) / min(jobs, left)


def render_bar(text: str, fraction: float, width: int, short: str | None = None) -> str:
    """``[#####-----] text``, exactly ``width - 1`` characters (writing the last column wraps some terminals).

    The bar takes what the text leaves, within :data:`BAR_CELLS`; where the line is too narrow for ``text``, the
    ``short`` text is shown instead if given, and the text loses its last fields (each two spaces and a letter
    after the one before), or is cut if no field fits.
    """
    room = width - 1
    if short is not None and len(text) + BAR_CELLS[0] + 3 > room:
        text = short
    lo, hi = BAR_CELLS
    cells = max(lo, min(hi, room - len(text) - 3))
    filled = int(cells * min(max(fraction, 0.0), 1.0))  # full only when done
    line = f"[{'#' * filled}{'-' * (cells - filled)}] {text}"
    if len(line) > room:
        fields = [i for i in range(cells + 3, room + 1) if line.startswith("  ", i) and line[i + 2:i + 3].isalpha()]
        line = line[:fields[-1]] if fields else line[:room]
    return line.ljust(room)


class Display:
    """Where a progress goes: a bar redrawn in place on a terminal, plain lines otherwise.

    Args:
        stream: the output (default: standard output).
        interactive: force the mode (default: whether ``stream`` is a terminal).
        clock: the time source of the rate limits (s).
    """

    def __init__(self, stream: TextIO | None = None, interactive: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.stream = stream if stream is not None else sys.stdout
        self.interactive = self.stream.isatty() if interactive is None else interactive
        self.clock = clock
        self._shown: float | None = None  # when the status was last shown
        self._bar: tuple[str, float, str | None] | None = None  # the bar on the current line, until closed

    def status(self, text: str, fraction: float, final: bool = False, short: str | None = None) -> None:
        """Show the status (``fraction`` of the work done), unless it was shown less than the mode's interval ago.

        ``final`` shows it whatever the time: the last status of a run is always seen. ``short``: the bar's text
        where ``text`` does not fit the terminal (plain lines are always ``text``).
        """
        now = self.clock()
        every = BAR_EVERY_S if self.interactive else PLAIN_EVERY_S
        if not final and self._shown is not None and now - self._shown < every:
            return
        self._shown = now
        if self.interactive:
            self._bar = (text, fraction, short)
            self._write("\r" + render_bar(text, fraction, _columns(), short))
        else:
            self._write(text + "\n")

    def line(self, text: str) -> None:
        """A line that stays; on a terminal it takes the bar's place and the bar is redrawn under it."""
        if self._bar is None:
            self._write(text + "\n")
        else:
            columns = _columns()
            bar, fraction, short = self._bar
            self._write("\r" + text.ljust(columns - 1) + "\n" + render_bar(bar, fraction, columns, short))

    def close(self) -> None:
        """End the bar's line, so what is printed next starts on its own line (nothing without a bar)."""
        if self._bar is not None:
            self._bar = None
            self._write("\n")

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()


def _columns() -> int:
    return shutil.get_terminal_size().columns


__all__ = ["Display", "RunStatus", "SweepStatus", "eta_s", "format_run", "format_run_short", "format_sweep",
           "render_bar"]
