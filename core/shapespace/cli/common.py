"""What every command shares: one-line argument errors, help with defaults and an example, output checks."""
from __future__ import annotations

import argparse
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``shapespace fit: error: argument --units: invalid choice ...``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


class _Help(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the examples' line breaks and shows every option's default."""


def add_parser(sub, name, help, example, **kw):
    """A subcommand whose help ends with an example."""
    return sub.add_parser(name, help=help, description=help[0].upper() + help[1:] + ".",
                          epilog=f"example:\n  {example}", formatter_class=_Help, **kw)


def out_path(path) -> Path:
    """The output path, checked before any work: its folder exists and accepts a new file."""
    from ..io.atomic import check_writable
    return check_writable(path)
