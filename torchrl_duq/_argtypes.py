"""argparse types that refuse a bad number with the flag's own name (argparse adds it)."""
from __future__ import annotations

import argparse


def _int_at_least(low: int, words: str):
    def parse(text: str) -> int:
        value = int(text)
        if value < low:
            raise argparse.ArgumentTypeError(f"must be {words}, got {value}")
        return value

    parse.__name__ = f"int >= {low}"  # argparse names the type in "invalid ... value"
    return parse


#: an int >= 1 (sizes, counts, threads)
positive_int = _int_at_least(1, "a positive integer")
#: an int >= 0 (seeds)
non_negative_int = _int_at_least(0, "0 or more")
