"""`python -m stagejax ...`: the same command line as `stagejax ...`."""

from .cli import run

run()
