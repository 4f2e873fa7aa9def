"""The progress display of :func:`~kbmap_torch.calibration.calibrate`."""

from __future__ import annotations

import math
import sys
import time
from typing import Any

import torch

F64 = torch.float64

_PLAIN_EVERY_S = 10.0  # plain progress lines (not a terminal): at least this often


class _Progress:
    """A tqdm bar on a terminal; else (a log file, a pipe, no tqdm) plain timestamped lines
    ``[HH:MM:SS] calibrate: k/total what``: one per candidate, a skipped sweep, every
    ``_PLAIN_EVERY_S`` seconds within a candidate, and the last."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.bar: Any = None
        self.enabled = enabled
        self.n = 0
        self.total = total
        self.last_t = -math.inf
        self.last_what = ""
        self.shown = -1
        if enabled and sys.stderr.isatty():
            try:
                from tqdm.auto import tqdm

                self.bar = tqdm(total=total, desc="calibrate", unit="fit", file=sys.stderr)
            except ImportError:  # the optional `progress` extra; fall back to plain lines
                self.bar = None

    def _line(self, what: str, force: bool = False) -> None:
        now = time.monotonic()
        head = what.split(" λ=")[0]
        if force or head != self.last_what or now - self.last_t >= _PLAIN_EVERY_S:
            stamp = time.strftime("%H:%M:%S")
            print(f"[{stamp}] calibrate: {self.n}/{self.total} {what}", file=sys.stderr, flush=True)
            self.last_t, self.last_what, self.shown = now, head, self.n

    def step(self, what: str) -> None:
        self.n += 1
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(1)
        elif self.enabled:
            self._line(what, force=self.n >= self.total)

    def skip(self, k: int, what: str) -> None:
        """Counts ``k`` planned fits that will not run (a ridge sweep stopped early, a
        candidate skipped), so the bar still ends at its total."""
        if k <= 0:
            return
        self.n += k
        if self.bar is not None:
            self.bar.set_postfix_str(what, refresh=False)
            self.bar.update(k)
        elif self.enabled:
            self._line(what, force=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled and self.shown != self.n:
            self._line("done", force=True)
