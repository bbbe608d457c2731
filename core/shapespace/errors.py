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


#: how each front end names the inputs that core messages point the user to
_INPUT_NAMES = {
    "landmarks": {
        "cli": "--landmarks FILE on the command line",
        "meshlab": "the filter's 'landmarks' parameter: a MeshLab .pp picked-points file",
        "blender": "vertex groups or empties named lmk.<name> after the model's landmarks on the scan, "
                   "Alignment 'Landmarks' in the Shape Space panel",
    },
    "align_none": {
        "cli": "--align none",
        "meshlab": "alignment 'none'",
        "blender": "Alignment 'None'",
    },
    "model_landmarks": {
        "cli": "--model-landmarks on the command line",
        "meshlab": "the filter's 'model_landmarks' parameter",
        "blender": "vertex group names on the scan",
    },
}
_front_end = None


def set_front_end(name: str | None) -> None:
    """Say which front end shows the core's messages: ``"cli"`` (default), ``"meshlab"`` or ``"blender"``.

    Messages that point to an input (:func:`input_name`) then name it the way
    that front end does (a filter parameter, a panel field). ``None`` goes
    back to the default, which is also read from ``$SHAPESPACE_FRONT_END``
    (the MeshLab plugin sets it for the command line it runs).
    """
    global _front_end
    if name is not None and name not in ("cli", "meshlab", "blender"):
        raise ShapespaceError(f"front end must be cli, meshlab or blender, got {name!r}")
    _front_end = name


def front_end() -> str:
    """The front end set by :func:`set_front_end`, else ``$SHAPESPACE_FRONT_END``, else ``"cli"``."""
    import os
    name = _front_end or os.environ.get("SHAPESPACE_FRONT_END", "cli")
    return name if name in ("cli", "meshlab", "blender") else "cli"


class using_front_end:
    """``with using_front_end("blender"): ...``: :func:`set_front_end` for a block, then back."""

    def __init__(self, name: str):
        self.name = name

    def __enter__(self):
        self.previous = _front_end
        set_front_end(self.name)
        return self

    def __exit__(self, *exc):
        set_front_end(self.previous)
        return False


def input_name(key: str) -> str:
    """How the current front end names an input (``"landmarks"``, ``"model_landmarks"``, ``"align_none"``)."""
    return _INPUT_NAMES[key][front_end()]
