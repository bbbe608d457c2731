"""Exceptions raised by shapespace.

Every error that a user can cause (a bad file, a bad argument) is a
:class:`ShapespaceError` whose message is one line naming the problem
(file, field, value). The CLI prints that line and exits non-zero.
"""


class ShapespaceError(ValueError):
    """A user-facing error: one line that names the file, field or value."""


def one_line(exc: BaseException) -> str:
    """Return an exception's message squeezed onto one line."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
