"""``python -m shapespace``: the command line (see :mod:`shapespace.cli`)."""
import sys

from .cli import main

sys.exit(main())
