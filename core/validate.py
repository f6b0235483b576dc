"""Checks of single loaded values: every number a file or a device gives is one of these.

Each function returns the value converted to its Python type, or raises
:class:`~reflectlab.core.errors.FormatError` naming the source (a file, a
device reply), the field and what was found, so that a bad value is refused
where it enters and never surfaces later as a misleading error (a negative
fall-off coefficient loaded, then "the light is dark at 500 mm").
"""
from __future__ import annotations

import math
from typing import Any, Optional

from .errors import FormatError

#: Deepest nesting of lists/objects accepted in free-form metadata.
MAX_JSON_DEPTH = 32
#: Longest free text accepted in a metadata field (characters).
MAX_TEXT = 4096


def number(value: Any, field: str, source: str, *, lo: Optional[float] = None, hi: Optional[float] = None,
           lo_open: bool = False, integer: bool = False) -> float:
    """A finite real number (not a bool, not a string) within [lo, hi] (``lo_open``: lo excluded).

    ``integer``: it must also be integral; an ``int`` is returned.
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        try:
            import numpy as np

            if isinstance(value, (np.integer, np.floating)) and not isinstance(value, np.bool_):
                value = value.item()
            else:
                raise TypeError
        except TypeError:
            kind = "an integer" if integer else "a number"
            raise FormatError(f"{source}: {field} must be {kind}, found {value!r} ({type(value).__name__})") from None
    if not math.isfinite(value):
        raise FormatError(f"{source}: {field} must be a finite number, found {value!r}")
    if integer:
        if value != int(value):
            raise FormatError(f"{source}: {field} must be a whole number, found {value!r}")
        value = int(value)
    if lo is not None and (value < lo or (lo_open and value == lo)):
        raise FormatError(f"{source}: {field} must be {'>' if lo_open else '>='} {lo:g}, found {value!r}")
    if hi is not None and value > hi:
        raise FormatError(f"{source}: {field} must be <= {hi:g}, found {value!r}")
    return value


def text(value: Any, field: str, source: str, *, max_len: int = MAX_TEXT) -> str:
    """A string of at most ``max_len`` characters that encodes as UTF-8 (no lone surrogates)."""
    if not isinstance(value, str):
        raise FormatError(f"{source}: {field} must be text, found {type(value).__name__}")
    if len(value) > max_len:
        raise FormatError(f"{source}: {field} is {len(value)} characters long, more than {max_len}")
    return utf8_text(value, field, source)


def utf8_text(value: str, field: str, source: str) -> str:
    """``value`` if it encodes as UTF-8; a lone surrogate (e.g. from a JSON ``"\\ud800"``) is refused."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:
        raise FormatError(f"{source}: {field} holds a character that is not valid Unicode text "
                          f"(code point U+{ord(value[exc.start]):04X} at position {exc.start}); "
                          "use plain text") from None
    return value


def json_tree(value: Any, field: str, source: str, *, max_depth: int = MAX_JSON_DEPTH,
              max_items: int = 100_000) -> Any:
    """Free-form JSON data (dicts, lists, text, finite numbers, bools, null), bounded in depth and size."""
    count = 0
    stack = [(value, 1, field)]
    while stack:
        node, depth, where = stack.pop()
        count += 1
        if count > max_items:
            raise FormatError(f"{source}: {field} holds more than {max_items} values")
        if depth > max_depth:
            raise FormatError(f"{source}: {field} is nested more than {max_depth} levels deep")
        if isinstance(node, dict):
            for k, v in node.items():
                if not isinstance(k, str):
                    raise FormatError(f"{source}: {where} has a key that is not text ({k!r})")
                utf8_text(k, f"a key of {where}", source)
                stack.append((v, depth + 1, f"{where}.{k}"))
        elif isinstance(node, (list, tuple)):
            stack.extend((v, depth + 1, f"{where}[{i}]") for i, v in enumerate(node))
        elif isinstance(node, str):
            utf8_text(node, where, source)
        elif isinstance(node, float) and not math.isfinite(node):
            raise FormatError(f"{source}: {where} is {node!r}; JSON data must be finite numbers")
        elif node is not None and not isinstance(node, (bool, int, float)):
            raise FormatError(f"{source}: {where} has a value of type {type(node).__name__}, not JSON data")
    return value
