"""Progress on a terminal: a tqdm bar for the stages of a fit."""
from __future__ import annotations

import sys

__all__ = ["ProgressBar", "ByteProgress"]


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


def _megabytes(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


class ByteProgress:
    """Progress of a download in bytes on stderr, for ``download_source(progress=...)``.

    A tqdm bar (bytes done of the total, rate, ETA) when the stream is a
    terminal; otherwise a plain line each time another ``step`` of the total is
    done (``downloaded 40.5 MB of 404.8 MB (10 %)``).
    """

    def __init__(self, stream=None, step: float = 0.1):
        self.stream = stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.steps = max(1, round(1 / step))
        self._bar = None
        self._level = 0

    def __call__(self, stage, done, total):
        if total <= 0:
            return
        if not self.tty:
            level = done * self.steps // total
            if level > self._level:
                self._level = level
                print(f"downloaded {_megabytes(done)} of {_megabytes(total)} ({100 * done / total:.0f} %)",
                      file=self.stream, flush=True)
            return
        if self._bar is None:
            from tqdm import tqdm
            self._bar = tqdm(total=total, file=self.stream, leave=False, dynamic_ncols=True, unit="B",
                             unit_scale=True, unit_divisor=1000,
                             bar_format="{desc:<22} {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                                        "{rate_fmt} {elapsed}<{remaining}")
        self._bar.set_description_str(str(stage), refresh=False)
        self._bar.n = done
        self._bar.refresh()

    def close(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None
