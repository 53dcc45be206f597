"""`python -m drivers.mock`: the same as `nova-uad mock`."""

import sys

from app.cli import main

sys.exit(main(["mock", *sys.argv[1:]]))
