"""Config field metadata shared by the drivers' and the application's typed configs."""

from __future__ import annotations


def in_range(lo: float | None = None, hi: float | None = None, *, lo_open: bool = False) -> dict:
    """Field metadata: an inclusive (or, for lo, open) numeric range for the value or each element."""
    return {"range": (lo, hi, lo_open)}
