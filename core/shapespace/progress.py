"""Progress on a terminal: a tqdm bar for the stages of a fit."""
from __future__ import annotations

import sys

__all__ = ["ProgressBar"]


class ProgressBar:
    """A tqdm progress bar on stderr for ``fit(progress=...)``, only when stderr is a terminal.

    Shows the stage (alignment, global fit, wavelet level k of 0..L), the
    share done, the elapsed time and an ETA.
    """

    def __init__(self, stream=None, enabled=True):
        self.stream = stream or sys.stderr
        self.enabled = bool(enabled) and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._bar = None
        self._total = None

    def __call__(self, stage, done, total):
        if not self.enabled or total <= 0:
            return
        if self._bar is None or total != self._total:
            self.close()
            from tqdm import tqdm
            self._bar = tqdm(total=total, file=self.stream, leave=False, dynamic_ncols=True,
                             bar_format="{desc:<18} {percentage:3.0f}%|{bar}| {elapsed}<{remaining}")
            self._total = total
        self._bar.set_description_str(stage, refresh=False)
        self._bar.n = done
        self._bar.refresh()

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
