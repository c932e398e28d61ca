"""``python -m aptrl``: the command line of :mod:`aptrl.cli` without the installed script."""

import sys

from aptrl.cli import main

sys.exit(main())
