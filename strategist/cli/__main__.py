"""``python -m strategist.cli``: the command line, as the ``strategist`` script."""

import sys

from . import main

sys.exit(main())
