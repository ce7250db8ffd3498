"""``python -m magician.service`` is the ``magician-service`` console script."""

from .cli import main

raise SystemExit(main())
