"""Validated settings dataclasses: ranges declared next to each field, checked on creation.

A field declared with `setting(default, low, high, doc)` carries its allowed range in its
metadata; `check_ranges(obj)` (called from `__post_init__`) raises `SettingError` naming
the field, the bad value and the range. The application's TOML loader reads the same
metadata to name the key and the range in its own messages.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from .errors import PicklesByState


class SettingError(PicklesByState, ValueError):
    """A setting has a value outside its allowed range or of the wrong kind; the message shows
    the value as TOML (`toml_value`), as the configuration file spells it."""

    def __init__(self, key: str, value: Any, allowed: str) -> None:
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"{key} = {toml_value(value)} is not allowed; expected {allowed}")


def setting(default: Any, low: float | None = None, high: float | None = None, doc: str = "",
            choices: tuple | None = None) -> Any:
    """A dataclass field with an inclusive range [low, high] (or a set of choices) and a doc."""
    meta = {"low": low, "high": high, "doc": doc, "choices": choices}
    if isinstance(default, (list, tuple)):
        return dataclasses.field(default_factory=lambda: tuple(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def allowed_text(f: dataclasses.Field, key: str = "") -> str:
    """What field `f` (at `key` in the TOML file, e.g. `real.ports`) accepts, in words: its
    choices, its range ("a whole number in [0, 10]" for an int), or its kind."""
    meta = f.metadata
    if meta.get("allowed"):
        return meta["allowed"]
    if meta.get("choices"):
        return "one of " + ", ".join(toml_value(c) for c in meta["choices"])
    kind = (f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type)))
    kind = kind.removesuffix(" | None")
    many = kind.startswith("tuple[")
    element = kind[len("tuple["):].split(",")[0].strip(" ]") if many else kind
    noun = {"int": "whole number", "float": "number"}.get(element, "number")
    if many:
        noun = f"list of {noun}s" if element in ("int", "float") else noun
    low, high = meta.get("low"), meta.get("high")
    if low is not None and high is not None:
        return f"a {noun} in [{low:g}, {high:g}]"
    if low is not None:
        return f"a {noun} >= {low:g}"
    if high is not None:
        return f"a {noun} <= {high:g}"
    if many and element not in ("int", "float", "str"):
        return f"an array of tables ([[{key}]])" if key else "an array of tables ([[...]])"
    return {"bool": "true or false", "str": "a string", "int": "a whole number",
            "float": "a number"}.get(kind, f"a value of type {kind}")


def _in_range(value: Any, low: float | None, high: float | None) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    if not math.isfinite(value):
        return False
    return (low is None or value >= low) and (high is None or value <= high)


def check_ranges(obj: Any, prefix: str = "") -> None:
    """Raise `SettingError` for the first field of `obj` outside its declared range."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f"{prefix}{f.name}"
        meta = f.metadata
        if isinstance(value, str) and "\x00" in value:  # no path, port or name holds one
            raise SettingError(key, value, allowed_text(f) + " without a NUL character")
        if meta.get("choices"):
            if value not in meta["choices"]:
                raise SettingError(key, value, allowed_text(f))
            continue
        low, high = meta.get("low"), meta.get("high")
        if low is None and high is None:
            continue
        items = value if isinstance(value, tuple) else (value,)
        for item in items:
            if item is None and f.default is None:
                continue
            if not _in_range(item, low, high):
                raise SettingError(key, value, allowed_text(f))


_TOML_ESCAPES = {"\\": "\\\\", '"': '\\"', "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f",
                 "\r": "\\r"}


def toml_value(value: Any) -> str:
    """A setting's value as TOML text (booleans, strings, numbers, lists; other objects by
    their repr, which nested settings define as an inline table): what a configuration file
    is written with, and how every configuration message shows a value (`true`, `[1, 2]`,
    `"raw"`, not Python's `True`, `(1, 2)`, `'raw'`)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):  # a TOML basic string: backslash, quote and controls escaped
        return '"' + "".join(_TOML_ESCAPES.get(c) or (f"\\u{ord(c):04x}" if ord(c) < 0x20
                                                     or ord(c) == 0x7f else c)
                             for c in value) + '"'
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):  # an inline table, as a TOML table given in place of a value
        return "{ " + ", ".join(f"{_toml_key(k)} = {toml_value(v)}"
                                for k, v in value.items()) + " }" if value else "{}"
    return repr(value)


def _toml_key(key: Any) -> str:
    """A key of an inline table: bare when TOML allows it, else a quoted string."""
    text = str(key)
    return text if text and all(c.isascii() and (c.isalnum() or c in "-_") for c in text) \
        else toml_value(text)
