"""``python -m robustemg``: the command line (see :mod:`robustemg.cli`)."""

from .cli import main

raise SystemExit(main())
