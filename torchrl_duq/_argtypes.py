"""argparse types that refuse a bad number with the flag's own name (argparse adds it), and the
boolean reader that the transform's and the config's arguments share."""
from __future__ import annotations

import argparse
import json
from typing import Any


def scalar_bool(value: Any) -> bool | None:
    """``value`` as a Python bool if it is one boolean, else None.

    One boolean: Python's, or a numpy or torch bool array of one element (a numpy bool scalar,
    ``np.array([True])``, ``torch.tensor(True)``). Not a string (``"no"`` is truthy), a number,
    an array of several or a meta tensor (which holds no value to read).

    Examples:
        >>> import numpy as np, torch
        >>> scalar_bool(np.bool_(False)), scalar_bool(torch.tensor([True])), scalar_bool(np.array([True, False]))
        (False, True, None)
        >>> scalar_bool("false"), scalar_bool(1)
        (None, None)
    """
    if isinstance(value, bool):
        return value
    if is_bool_array(value) and _size(value) == 1 and not getattr(value, "is_meta", False):
        return bool(value)
    return None


def is_bool_array(value: Any) -> bool:
    """Whether ``value`` is a numpy (scalar included) or torch array of booleans, of any size."""
    dtype = getattr(value, "dtype", None)  # (by name: the console script imports this module without torch)
    return getattr(dtype, "kind", None) == "b" or str(dtype) == "torch.bool"


def _size(array: Any) -> int:
    size = getattr(array, "size", None)  # numpy's attribute; torch's is a method
    return size if isinstance(size, int) else array.numel()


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


def json_object(text: str) -> dict:
    """A JSON object, e.g. ``'{"phi": 0.1}'`` (keys quoted, as JSON has them)."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not JSON ({err.msg} at column {err.colno}); write e.g. '{{\"phi\": 0.1}}'") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"must be a JSON object ({{...}}), got {type(value).__name__}")
    return value


json_object.__name__ = "JSON object"
