"""`python -m stagejax ...`: the same command line as the `stagejax` script."""

from .cli import main

raise SystemExit(main())
