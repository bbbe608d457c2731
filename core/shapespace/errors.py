"""Exceptions raised by shapespace.

Every error that a user can cause (a bad file, a bad argument) is a
:class:`ShapespaceError` whose message is one line naming the problem
(file, field, value). The CLI prints that line and exits non-zero.
"""


class ShapespaceError(ValueError):
    """A user-facing error: one line that names the file, field or value."""
