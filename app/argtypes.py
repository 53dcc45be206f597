"""Range-checked numbers for command-line options, checked like config values (import-light)."""

from __future__ import annotations

import argparse
import math


def bounded(kind: type, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False):
    """An argparse ``type`` accepting a finite ``kind`` value in [lo, hi] ((lo, hi] with ``lo_open``)."""
    low = "" if lo is None else ("(" if lo_open else "[") + f"{lo}"
    allowed = f"{low or '(-inf'}, {'inf)' if hi is None else f'{hi}]'}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r} is not {'an integer' if kind is int else 'a number'}; allowed: {allowed}"
            ) from None
        too_low = lo is not None and (value <= lo if lo_open else value < lo)
        if not math.isfinite(value) or too_low or (hi is not None and value > hi):
            raise argparse.ArgumentTypeError(f"{text} is outside the allowed range {allowed}")
        return value

    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse
