"""The ``shapespace`` command line: one front end over the core, beside the MeshLab and Blender wrappers.

One module per command family: :mod:`~shapespace.cli.models` (train, info,
sample, export, stats, demo), :mod:`~shapespace.cli.fit`,
:mod:`~shapespace.cli.batch` and :mod:`~shapespace.cli.bench`, :mod:`~shapespace.cli.store` (models build, list,
download). No module of
the core imports this package.

Every error exits with status 1 and one line on stderr (``--debug`` shows
the traceback); argument errors exit with status 2 and one line.
"""
from __future__ import annotations

import sys

from ..errors import ShapespaceError
from .common import DeferredInterrupts, _Help, _Parser, add_parser, out_path

__all__ = ["main", "build_parser", "add_parser", "out_path", "model_summary"]


def model_summary(model) -> dict:
    """Facts shown by ``shapespace info`` (JSON-serialisable): :meth:`ShapeModel.summary`."""
    return model.summary()


def build_parser() -> _Parser:
    from .. import __version__
    p = _Parser(prog="shapespace", formatter_class=_Help,
                description="Statistical 3D shape spaces of human faces: train a global PCA or a local "
                            "wavelet-PCA model from registered meshes and fit it to noisy, incomplete "
                            "or occluded scans.",
                epilog="example:\n  shapespace demo --out demo\n"
                       "  shapespace fit model.npz scan.ply --align auto -o fit.ply\n"
                       "Run 'shapespace COMMAND --help' for a command's options. Outputs: -o/--output "
                       "names a file, --out a folder.")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    p.add_argument("--version", action="version", version=f"shapespace {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    from . import batch, bench, fit, models, sequence, store
    models.add_commands(sub)
    store.add_commands(sub)
    fit.add_commands(sub)
    batch.add_commands(sub)
    sequence.add_commands(sub)
    bench.add_commands(sub)
    return p


def main(argv=None) -> int:
    try:
        with DeferredInterrupts():      # Ctrl-C: not inside an import or a thread join
            return _main(argv)
    except BrokenPipeError:         # help, or a command's output, into a closed pipe
        return _reader_gone()
    except KeyboardInterrupt:
        print("shapespace: interrupted", file=sys.stderr)
        return 130


def _main(argv) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    if not [a for a in argv if a != "--debug"]:
        parser.print_help()
        sys.stdout.flush()
        return 0
    args = parser.parse_args(argv)
    try:
        status = args.func(args)
        sys.stdout.flush()          # a closed pipe shows here, not at the interpreter's exit
        return status
    except ShapespaceError as exc:
        if args.debug:
            raise
        print(f"shapespace: error: {exc}", file=sys.stderr)
        return 1


def _reader_gone() -> int:
    """The reader of stdout closed the pipe (``shapespace info M --landmarks | head``): end quietly.

    What is still buffered goes to /dev/null, so that Python's flush at exit
    does not raise again; the status is a shell's for SIGPIPE (128 + 13).
    """
    import os
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass
    return 141
