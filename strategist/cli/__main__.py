"""``python -m strategist.cli``: the command line, as the ``strategist`` script."""

import sys

from . import main

if __name__ == "__main__":  # not when a spawned process imports the parent's main module
    sys.exit(main())
