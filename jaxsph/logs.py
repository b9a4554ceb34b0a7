"""Messages and progress of long runs, through Python's :mod:`logging` under the ``"jaxsph"`` logger.

A driver (an impact run, a calibration) wraps its work in :func:`log_to`, which sends every message of the
package to the run's log file (timestamped lines) and, unless the run is quiet, to stderr (the plain
message).  :class:`Progress` draws a live bar on a terminal (tqdm), prints plain lines when stderr is a file
or a pipe, and logs every progress line to the log file as well.  Without :func:`log_to`, the messages reach
whatever handlers the application configured (``logging.basicConfig``), as any library's do.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time

logger = logging.getLogger("jaxsph")

_FILE_FORMAT = logging.Formatter("[%(asctime)s] %(message)s", "%Y-%m-%d %H:%M:%S")


class _Echo(logging.StreamHandler):
    """The plain message on stderr; progress lines are left to :class:`Progress` (bar or lines)."""

    def __init__(self):
        super().__init__(sys.stderr)
        self.setFormatter(logging.Formatter("%(message)s"))

    def filter(self, record):
        return not getattr(record, "progress", False)


@contextlib.contextmanager
def log_to(path: str, *, echo: bool):
    """Within the block, every ``jaxsph`` message is appended to ``path`` and, with ``echo``, printed on stderr.
    Nested blocks on the same file (a pipeline around a run) add no second handler."""
    path = os.path.abspath(path)
    added = []
    if not any(isinstance(h, logging.FileHandler) and h.baseFilename == path for h in logger.handlers):
        fh = logging.FileHandler(path, encoding="utf-8")
        fh.setFormatter(_FILE_FORMAT)
        added.append(fh)
    if echo and not any(isinstance(h, _Echo) for h in logger.handlers):
        added.append(_Echo())
    saved = logger.level, logger.propagate
    for h in added:
        logger.addHandler(h)
    logger.setLevel(logging.INFO)
    logger.propagate = False  # the block's handlers say everything once
    try:
        yield logger
    finally:
        for h in added:
            logger.removeHandler(h)
            h.close()
        logger.setLevel(saved[0])
        logger.propagate = saved[1]


def _duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = max(0.0, s)
    return f"{s:.0f} s" if s < 120 else (f"{s / 60:.1f} min" if s < 7200 else f"{s / 3600:.1f} h")


class Progress:
    """Progress of a run over simulated time [t0, t_end]: step, dt, wall time and the ETA.

    ``expected_end``: where a run that may stop early (``end_time = "auto"``) is expected to end, e.g. its
    earliest settled end; the ETA is shown against it (and against ``t_end`` once it has been passed)."""

    def __init__(self, t0: float, t_end: float, stream=None, enabled: bool = True,
                 expected_end: float | None = None):
        self.t0, self.t_end, self.wall0 = t0, t_end, time.perf_counter()
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.expected_end = expected_end
        self.step_offset = 0  # steps done before this ``simulate`` call (a driver over segments sets it)
        self._bar = None

    def _target(self, t: float) -> tuple[float, str]:
        if self.expected_end is not None and t < self.expected_end * (1 - 1e-12):
            return self.expected_end, f"to the expected end t = {self.expected_end:.4g} s"
        label = "to t_max" if self.expected_end is not None else "to the end"
        return self.t_end, label

    def __call__(self, t: float, step: int, dt: float, rebuilds: int):
        wall = time.perf_counter() - self.wall0
        end, label = self._target(t)
        frac = (t - self.t0) / max(end - self.t0, 1e-300)
        eta = wall * (1 - frac) / frac if frac > 0 else float("nan")
        line = (f"  t = {t:.4e} s ({100 * frac:5.1f} % {label})  step {step + self.step_offset:6d}  dt = {dt:.3e} s  "
                f"rebuilds {rebuilds:4d}  wall {_duration(wall)}  ETA {_duration(eta)}")
        logger.info(line, extra={"progress": True})
        if not self.enabled:
            return
        if getattr(self.stream, "isatty", lambda: False)():
            self._draw(t, end, label, step, dt)
        else:
            print(line, file=self.stream, flush=True)

    def _draw(self, t, end, label, step, dt):
        from tqdm import tqdm

        total = float(end - self.t0)
        if self._bar is None or self._bar.total != total:
            if self._bar is not None:
                self._bar.close()
            self._bar = tqdm(total=total, file=self.stream, unit="s", unit_scale=False, dynamic_ncols=True,
                             desc=f"t ({label})", bar_format="{desc}: {percentage:5.1f}%|{bar}| {postfix} "
                             "[{elapsed}<{remaining}]")
        self._bar.n = min(float(t - self.t0), total)
        self._bar.set_postfix_str(f"t = {t:.4g} s, step {step + self.step_offset}, dt = {dt:.2e} s", refresh=False)
        self._bar.refresh()

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
