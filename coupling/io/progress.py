"""Progress lines and log set-up for the ``pdnscd`` commands.

A :class:`ProgressLine` redraws one status line in place (``\\r``) when stderr is a
terminal; when it is not (a ``run.log``, a SLURM output file, a pipe) it writes plain log
lines through :mod:`logging`, at most one every ``log_seconds``, so a log file holds no
carriage returns. An unknown remaining time is printed as ``ETA --``, never ``nan``.

:func:`setup_logging` is called once by :func:`coupling.cli.main.main`: messages of the
``pdnscd`` loggers go to whatever ``sys.stderr`` is at the time of the message (so a batch
case's redirected stderr, its ``run.log``, receives them).
"""

from __future__ import annotations

import logging
import math
import sys
import time

__all__ = [
    "ProgressLine",
    "setup_logging",
    "format_eta",
    "stderr_is_terminal",
    "LOGGER_NAME",
    "activity",
    "report_activity",
]

LOGGER_NAME = "pdnscd"


def stderr_is_terminal() -> bool:
    """Whether the current ``sys.stderr`` is an interactive terminal."""
    try:
        return bool(sys.stderr.isatty())
    except (AttributeError, ValueError):
        return False


def format_eta(seconds: float | None) -> str:
    """``ETA 12 s`` / ``ETA 3.5 min`` / ``ETA 1.2 h``; ``ETA --`` when not known (None, NaN, inf)."""
    if seconds is None or not math.isfinite(seconds) or seconds < 0:
        return "ETA --"
    if seconds < 120:
        return f"ETA {seconds:.0f} s"
    if seconds < 7200:
        return f"ETA {seconds / 60:.1f} min"
    return f"ETA {seconds / 3600:.1f} h"


class _CurrentStderrHandler(logging.StreamHandler):
    """A stream handler that writes to the ``sys.stderr`` of the moment (redirections follow)."""

    def __init__(self):
        super().__init__(sys.stderr)

    @property
    def stream(self):  # noqa: D401 - logging API
        return sys.stderr

    @stream.setter
    def stream(self, value):  # logging.StreamHandler.__init__ assigns it
        pass


def setup_logging(level: int | str = logging.INFO) -> logging.Logger:
    """Configure the ``pdnscd`` logger (idempotent): ``HH:MM:SS pdnscd: message`` on stderr."""
    log = logging.getLogger(LOGGER_NAME)
    if isinstance(level, str):
        level = getattr(logging, level.upper())
    log.setLevel(level)
    if not any(isinstance(h, _CurrentStderrHandler) for h in log.handlers):
        h = _CurrentStderrHandler()
        h.setFormatter(logging.Formatter("%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S"))
        log.addHandler(h)
    log.propagate = False
    return log


def get_logger(name: str = "") -> logging.Logger:
    """The ``pdnscd`` logger or one of its children (``pdnscd.run``, ``pdnscd.crush`` ...)."""
    return logging.getLogger(f"{LOGGER_NAME}.{name}" if name else LOGGER_NAME)


class ProgressLine:
    """One status line: redrawn in place on a terminal, logged every ``log_seconds`` otherwise.

    ``update(text)`` shows ``label: text`` (at most every ``every`` seconds on a terminal,
    unless ``force``); ``close()`` ends the line on a terminal and logs the last text
    elsewhere. ``enabled = False`` shows nothing. ``terminal`` (default: detect from
    stderr at each call) can be forced for tests.
    """

    def __init__(
        self,
        label: str,
        *,
        enabled: bool = True,
        every: float = 0.5,
        log_seconds: float = 30.0,
        terminal: bool | None = None,
        logger: logging.Logger | None = None,
    ):
        self.label = label
        self.enabled = enabled
        self.every = float(every)
        self.log_seconds = float(log_seconds)
        self._terminal = terminal
        if logger is None and not logging.getLogger(LOGGER_NAME).handlers:
            setup_logging()  # library use without the CLI: still show progress
        self.logger = logger or get_logger("progress")
        self._last_draw = -math.inf
        self._last_log = -math.inf
        self._drawn = False
        self._last_text = None
        self._logged_text = None

    @property
    def terminal(self) -> bool:
        return stderr_is_terminal() if self._terminal is None else self._terminal

    def update(self, text: str, *, force: bool = False) -> None:
        if not self.enabled:
            return
        self._last_text = text
        now = time.perf_counter()
        if self.terminal:
            if force or now - self._last_draw >= self.every:
                self._last_draw = now
                sys.stderr.write(f"\r{self.label}: {text}\x1b[K")
                sys.stderr.flush()
                self._drawn = True
        elif force or now - self._last_log >= self.log_seconds:
            self._last_log = now
            self._logged_text = text
            self.logger.info("%s: %s", self.label, text)

    def note(self, text: str) -> None:
        """A message of its own line (ends the status line on a terminal first)."""
        if not self.enabled:
            return
        if self.terminal and self._drawn:
            sys.stderr.write("\n")
            self._drawn = False
        self.logger.info("%s: %s", self.label, text)

    def close(self) -> None:
        if not self.enabled:
            return
        if self.terminal:
            if self._drawn:
                sys.stderr.write("\n")
                sys.stderr.flush()
            self._drawn = False
        elif self._last_text is not None and self._last_text != self._logged_text:
            self._logged_text = self._last_text
            self.logger.info("%s: %s", self.label, self._last_text)


#: the progress lines that long calls report to (innermost last): set by :func:`activity`
_ACTIVE: list = []


class activity:
    """``with activity(line, "screening at step 600"):`` — while the block runs, calls of
    :func:`report_activity` deep inside it (the PD batch's load steps) update ``line`` with
    ``"<prefix>: <text>"``; elsewhere they do nothing."""

    def __init__(self, line: ProgressLine | None, prefix: str):
        self.line, self.prefix = line, prefix

    def __enter__(self):
        _ACTIVE.append(self)
        return self

    def __exit__(self, *exc):
        _ACTIVE.remove(self)
        return False


def report_activity(text: str) -> None:
    """Progress of a long call, shown on the innermost :func:`activity` line (if any)."""
    if _ACTIVE and _ACTIVE[-1].line is not None:
        a = _ACTIVE[-1]
        a.line.update(f"{a.prefix}: {text}")
