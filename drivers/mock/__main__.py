"""`python -m drivers.mock`: the same as `nova-uad mock`, without the application's CLI."""

import argparse
import sys

from drivers.mock.standalone import add_arguments, run

parser = argparse.ArgumentParser(prog="python -m drivers.mock", description="the Dobot controller simulator")
add_arguments(parser)
sys.exit(run(parser.parse_args()))
