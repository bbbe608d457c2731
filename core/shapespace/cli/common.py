"""What every command shares: one-line argument errors, help with defaults and an example, output checks."""
from __future__ import annotations

import argparse
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``shapespace fit: error: argument --units: invalid choice ...``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


class Deferred(str):
    """A help text made when the help is shown, from a module that the parser must not import.

    Building the parser loads no numpy (``shapespace --help``); a help text
    that needs a numerical module's constants (the landmark suffixes) is
    made by ``make()`` when a command's help is formatted.
    """

    def __new__(cls, make):
        self = super().__new__(cls, "(see --help)")
        self.make = make
        return self


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the examples' line breaks and shows each option's default once.

    No default is added for None (the help says what happens), for a switch
    that is off, or where the help text already gives one (``%(default)s``,
    added by :func:`shapespace.options.add_arguments`, or ``default:`` in
    words).
    """

    def _get_help_string(self, action):
        text = action.help.make() if isinstance(action.help, Deferred) else (action.help or "")
        default = action.default
        if ("%(default)" in text or "default:" in text or default is None or default is argparse.SUPPRESS
                or (default is False and action.nargs == 0)):
            return text
        if action.option_strings or action.nargs in (argparse.OPTIONAL, argparse.ZERO_OR_MORE):
            text += " (default: %(default)s)"
        return text


def add_parser(sub, name, help, example, **kw):
    """A subcommand whose help ends with an example."""
    return sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".",
                          epilog=f"example:\n  {example}", formatter_class=_Help, **kw)


def refuse_overwriting(outputs, inputs) -> None:
    """Refuse, before any work, an output that is the same file as an input or as another output.

    Parameters
    ----------
    outputs, inputs : iterable of (str, path or None)
        What each file is (``"-o"``, ``"the scan"``) and its path; None
        entries are skipped. Paths are compared as files
        (:func:`os.path.samefile`: links and other spellings of one file
        match) where both exist, else as resolved paths.

    Raises
    ------
    ShapespaceError
        One line naming the output, the input it would overwrite and its path.
    """
    from ..errors import ShapespaceError
    outputs = [(what, Path(p)) for what, p in outputs if p is not None]
    inputs = [(what, Path(p)) for what, p in inputs if p is not None]
    for k, (what, out) in enumerate(outputs):
        for label, path in inputs:
            if same_file(out, path):
                raise ShapespaceError(f"{out}: {what} would overwrite {label} ({path}); "
                                      "name another output file")
        for other, path in outputs[:k]:
            if same_file(out, path):
                raise ShapespaceError(f"{out}: {what} and {other} ({path}) are the same file; "
                                      "name different output files")


def same_file(a, b) -> bool:
    """Whether paths ``a`` and ``b`` name one file (both existing: the same inode; else equal resolved paths)."""
    import os
    try:
        if os.path.exists(a) and os.path.exists(b):
            return os.path.samefile(a, b)
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, RuntimeError, ValueError):
        return False


class DeferredInterrupts:
    """Ctrl-C (SIGINT) raises KeyboardInterrupt at once, except where that would crash the process:
    then as soon as the main thread is out of there.

    Two places are not safe to leave by an exception:

    * an import: a KeyboardInterrupt raised inside one can leave an
      extension module half initialised, and a module that runs Python code
      while it initialises (Cython's, scipy's, trimesh's optional imports)
      may swallow it, so the command ran on to exit status 0;
    * starting or joining threads: scipy's ``cKDTree.query(workers=...)``
      runs the query in threads it starts and joins; interrupted there, the
      main thread unwinds and frees the arrays the threads still write
      into: a segmentation fault (exit status 139) after "interrupted".

    The commands import numpy, scipy, trimesh and Pillow on first use, at
    any stage, and query KD-trees in every stage, so the signal handler
    looks at what the main thread is doing: inside ``importlib``'s frames or
    in ``threading``'s ``Thread.start`` / ``Thread.join`` it defers the
    interrupt and retries every ``retry_s`` seconds (through
    :func:`_thread.interrupt_main`, which calls the handler again).

    Installed only in the main thread and only over Python's own SIGINT
    handler (not over a host's, a test runner's, or an ignored SIGINT);
    the previous handler is put back on exit. An interrupt still deferred
    on exit is raised then.
    """

    def __init__(self, retry_s: float = 0.02):
        self.retry_s = retry_s
        self._previous = None
        self._timer = None
        self.pending = False

    def __enter__(self):
        import signal
        import threading
        if (threading.current_thread() is threading.main_thread()
                and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
            self._previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, kind, value, tb):
        import signal
        if self._timer is not None:
            self._timer.cancel()
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None
        if self.pending and kind is None:
            self.pending = False
            raise KeyboardInterrupt
        return False

    def _handler(self, signum, frame):
        if not safe_to_interrupt(frame):
            self.pending = True
            import _thread
            import threading
            if self._timer is not None:
                self._timer.cancel()            # (this call may be its own: it is done then)
            self._timer = threading.Timer(self.retry_s, _thread.interrupt_main)
            self._timer.daemon = True
            self._timer.start()
            return
        self.pending = False
        raise KeyboardInterrupt


def safe_to_interrupt(frame) -> bool:
    """Whether an exception may be raised in ``frame``: neither it nor a frame that called it imports a
    module (``importlib``'s frames) or starts or joins a thread (``threading.Thread.start`` / ``join``)."""
    import threading
    threading_file = threading.__file__
    while frame is not None:
        code = frame.f_code
        if code.co_filename.startswith("<frozen importlib"):
            return False
        if code.co_filename == threading_file and code.co_name in ("start", "join"):
            return False
        frame = frame.f_back
    return True


def out_path(path) -> Path:
    """The output path, checked before any work: its folder exists and accepts a new file."""
    from ..io.atomic import check_writable
    return check_writable(path)
