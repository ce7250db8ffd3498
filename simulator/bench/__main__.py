"""``python -m magician.simulator.bench``: the ``magician-bench`` command."""

import sys

from .cli import main

sys.exit(main())
