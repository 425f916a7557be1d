"""`python -m stagejax ...`: the same command line as `stagejax ...`."""

import sys

from .cli import main

sys.exit(main())
