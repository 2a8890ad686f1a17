"""argparse types that refuse a bad number with the flag's own name (argparse adds it)."""
from __future__ import annotations

import argparse


def positive_int(text: str) -> int:
    """An int >= 1.

    Examples:
        >>> positive_int("3")
        3
    """
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An int >= 0 (seeds).

    Examples:
        >>> non_negative_int("0")
        0
    """
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {value}")
    return value
